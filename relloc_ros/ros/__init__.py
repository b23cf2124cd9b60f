"""ROS 2 nodes (everything here imports rclpy): estimator, simulator, demo, message conversions.

Executables (``ros2 run relloc_ros <exe>``): ``estimator``, ``simulator``, ``demo``.
"""
