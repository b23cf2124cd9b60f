"""Monte Carlo, the paper's figures, offline bag evaluation and the ROS-free CLI demo."""
