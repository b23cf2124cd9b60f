"""relloc_ros: relative pose of two UAVs from inter-UAV ranges (TOA) and bearings (AOA).

The core (this package without ``relloc_ros.ros``) never imports rclpy.
"""

__version__ = "0.1.0"
