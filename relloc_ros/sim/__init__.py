"""Trajectories and the simulation of noisy measurement windows."""
