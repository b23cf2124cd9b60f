"""Swarms of K UAVs, without ROS: topic names, a seeded K-UAV scenario, cycle consistency, SE(3) fusion.

Every directed pair (i, j) is one single-pair problem of the core: UAV i's local
(odometry) frame plays the global frame, UAV j's local frame the second frame,
and its windows are solved by :func:`relloc_ros.estimation.pipeline.solve_window` unchanged.
"""

from relloc_ros.swarm.consistency import CHI2_999_6DOF, CycleTest, cycle_test, reverse_tests, triangle_tests
from relloc_ros.swarm.frames import PoseEstimate, compose, invert, pose_error
from relloc_ros.swarm.fusion import FusionResult, fuse
from relloc_ros.swarm.scenario import SwarmMeasurements, SwarmScenario, all_pairs, make_swarm, simulate_swarm
from relloc_ros.swarm.topics import SwarmTopics, TopicError

__all__ = [
    "CHI2_999_6DOF",
    "CycleTest",
    "FusionResult",
    "PoseEstimate",
    "SwarmMeasurements",
    "SwarmScenario",
    "SwarmTopics",
    "TopicError",
    "all_pairs",
    "compose",
    "cycle_test",
    "fuse",
    "invert",
    "make_swarm",
    "pose_error",
    "reverse_tests",
    "simulate_swarm",
    "triangle_tests",
]
