"""The per-pair solve for the swarm node: ``pipeline.solve_window`` reduced to what the node publishes (no rclpy).

:class:`SolveOutcome` is what a solve hands back, in the node's solver thread or from a worker process
(:mod:`relloc_ros.swarm.pool`): the pose, its ROS covariance, the status and the timing; the full
:class:`~relloc_ros.estimation.pipeline.WindowResult` (candidates, certificate, SDR answer) stays where it
was computed, so a worker's answer crosses the pipe in a few hundred bytes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from relloc_ros import kernels
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.types import Pose, Window
from relloc_ros.estimation import pipeline

__all__ = ["SolveOutcome", "start_kernels", "solve_outcome"]


@dataclass(frozen=True)
class SolveOutcome:
    """One window's answer as the swarm node uses it.

    Attributes:
        pose: the estimate (neighbour's local frame -> ego's); for a withheld window the best candidate.
        cov_ros: 6 x 6 covariance in ROS order.
        status: the pipeline's status (``ok``, ``ambiguous``, ...); message: its explanation.
        solve_time_s: ``WindowResult.solve_time_s``; cpu_s: CPU time of the solving thread (s).
    """

    pose: Pose
    cov_ros: np.ndarray
    status: str
    message: str
    solve_time_s: float
    cpu_s: float

    @property
    def confident(self) -> bool:
        """True when the pose may be published (``WindowResult.confident``) and its covariance is finite."""
        return self.status == "ok" and bool(np.all(np.isfinite(self.cov_ros)))


def start_kernels() -> str:
    """Start loading or compiling the kernels in this process's background (numpy path meanwhile); the state."""
    kernels.start_warm_up()
    return kernels.state()


def solve_outcome(method: str, w: Window, noise: NoiseModel, constraints: str, refine: bool) -> SolveOutcome:
    """``pipeline.solve_window(method, w, noise, constraints, refine)`` as a :class:`SolveOutcome`."""
    cpu0 = time.thread_time()
    res = pipeline.solve_window(method, w, noise, constraints=constraints, refine=refine)
    cpu = time.thread_time() - cpu0
    return SolveOutcome(res.pose, np.asarray(res.cov_ros, float), res.status, res.message, float(res.solve_time_s),
                        cpu)
