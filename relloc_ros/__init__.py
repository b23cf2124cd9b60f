"""relloc_ros: relative pose of two UAVs from inter-UAV ranges (TOA) and bearings (AOA).

The core (this package without ``relloc_ros.ros``) never imports rclpy. The public API for
one window::

    from relloc_ros import solve_window, NoiseModel, make_scenario, simulate
"""

from .noise import NoiseModel
from .pipeline import solve_window
from .scenario import make_scenario, simulate

__version__ = "0.1.0"

__all__ = ["NoiseModel", "make_scenario", "simulate", "solve_window", "__version__"]
