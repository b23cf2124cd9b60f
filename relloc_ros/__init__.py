"""relloc_ros: relative pose of two UAVs from inter-UAV ranges (TOA) and bearings (AOA).

The core (this package without ``relloc_ros.ros``) never imports rclpy. The public API for
one window::

    from relloc_ros import solve_window, NoiseModel, make_scenario, simulate

Every error it raises on purpose is a :class:`RellocError`.
"""

from relloc_ros.core.errors import RellocError
from relloc_ros.core.noise import NoiseModel
from relloc_ros.estimation.pipeline import solve_window
from relloc_ros.sim.scenario import make_scenario, simulate
from relloc_ros.version import __version__

__all__ = ["NoiseModel", "RellocError", "make_scenario", "simulate", "solve_window", "__version__"]
