"""The per-pair solve for the swarm node: ``pipeline.solve_window`` reduced to what the node publishes (no rclpy).

:class:`SolveOutcome` is what a solve hands back, in the node's solver thread or from a worker process
(:mod:`relloc_ros.swarm.pool`): the pose, its ROS covariance, the status and the timing; the full
:class:`~relloc_ros.estimation.pipeline.WindowResult` (candidates, certificate, SDR answer) stays where it
was computed, so a worker's answer crosses the pipe in a few hundred bytes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
from scipy.stats import chi2

from relloc_ros import kernels
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import quat_from_matrix
from relloc_ros.core.types import Pose, Window
from relloc_ros.estimation import pipeline
from relloc_ros.estimation.robust import CONSISTENCY_P
from relloc_ros.swarm.consistency import DenseBook
from relloc_ros.swarm.frames import PoseEstimate

__all__ = ["SolveOutcome", "start_kernels", "solve_outcome", "route_checked", "window_phase"]


@dataclass(frozen=True)
class SolveOutcome:
    """One window's answer as the swarm node uses it.

    Attributes:
        pose: the estimate (neighbour's local frame -> ego's); for a withheld window the best candidate.
        cov_ros: 6 x 6 covariance in ROS order.
        status: the pipeline's status (``ok``, ``ambiguous``, ...); message: its explanation.
        solve_time_s: ``WindowResult.solve_time_s``; cpu_s: CPU time of the solving thread in ``solve_window``
            (s); check_cpu_s: CPU time in the message's quaternion and the route test (:func:`route_checked`) (s).
        residual_chi2, residual_dof: the window's residual chi-square and its dof (``WindowResult.consistency_*``).
        residuals_clean: the window passed the residual chi-square test at ``CONSISTENCY_P`` (99.9 %) with no
            sample left out as an outlier.
        route_chi2, routes: the route test of a confident answer against the swarm's other estimates
            (:func:`route_checked`); ``routes = 0`` (chi2 NaN) when no other route was known or none was tested.
        quat_xyzw: ``quat_from_matrix(pose.R)`` of a confident answer, for its message (computed where it was
            solved).
    """

    pose: Pose
    cov_ros: np.ndarray
    status: str
    message: str
    solve_time_s: float
    cpu_s: float
    residuals_clean: bool = True
    residual_chi2: float = float("nan")
    residual_dof: int = 0
    route_chi2: float = float("nan")
    routes: int = 0
    quat_xyzw: np.ndarray | None = None
    check_cpu_s: float = 0.0

    @property
    def confident(self) -> bool:
        """True when the pose may be published (``WindowResult.confident``) and its covariance is finite."""
        return self.status == "ok" and bool(np.all(np.isfinite(self.cov_ros)))


def start_kernels() -> str:
    """Start loading or compiling the kernels in this process's background (numpy path meanwhile); the state."""
    kernels.start_warm_up()
    return kernels.state()


def residuals_clean(res: pipeline.WindowResult) -> bool:
    """No sample was left out as an outlier and the residual chi-square is below its ``CONSISTENCY_P`` point."""
    if res.range_outliers or res.bearing_outliers:
        return False
    dof = int(res.consistency_dof)
    return not (dof > 0 and np.isfinite(res.consistency_chi2)) or res.consistency_chi2 <= _chi2_point(dof)


@lru_cache(maxsize=512)
def _chi2_point(dof: int) -> float:
    return float(chi2.isf(1.0 - CONSISTENCY_P, dof))


def solve_outcome(method: str, w: Window, noise: NoiseModel, constraints: str, refine: bool) -> SolveOutcome:
    """``pipeline.solve_window(method, w, noise, constraints, refine)`` as a :class:`SolveOutcome` (not yet
    route-tested: :func:`route_checked`, where the swarm's book is)."""
    cpu0 = time.thread_time()
    res = pipeline.solve_window(method, w, noise, constraints=constraints, refine=refine)
    cpu1 = time.thread_time()
    cov = np.asarray(res.cov_ros, float)
    quat = quat_from_matrix(res.pose.R) if res.confident else None
    return SolveOutcome(res.pose, cov, res.status, res.message, float(res.solve_time_s), cpu1 - cpu0,
                        residuals_clean(res), float(res.consistency_chi2), int(res.consistency_dof),
                        quat_xyzw=quat, check_cpu_s=time.thread_time() - cpu1)


def route_checked(out: SolveOutcome, book: DenseBook, pair: tuple[int, int], threshold: float) -> SolveOutcome:
    """``out`` with the route test of a confident answer of ``pair`` against the swarm's other estimates in
    ``book`` (:meth:`relloc_ros.swarm.consistency.DenseBook.route_test`; the pair's own entry is never used);
    ``out`` itself when it is not confident, and ``routes = 0`` when no other route is known."""
    if not out.confident:
        return out
    cpu0 = time.thread_time()
    test = book.route_test(*pair, PoseEstimate(out.pose, out.cov_ros), threshold)
    cpu = out.check_cpu_s + time.thread_time() - cpu0
    if test is None:
        return replace(out, check_cpu_s=cpu)
    return replace(out, route_chi2=test.chi2, routes=test.routes, check_cpu_s=cpu)


def window_phase(a: int, b: int, num_uavs: int, stride: int) -> int:
    """The assembler's ``window_phase`` of the pair {a, b} of a ``num_uavs`` swarm: the pair's index among all
    ``num_uavs (num_uavs - 1) / 2`` pairs modulo ``stride`` (both directions alike, so their windows share their
    stamps); the pairs' windows complete spread evenly over the stride's samples instead of all at one."""
    lo, hi = min(a, b), max(a, b)
    if not 0 <= lo < hi < num_uavs or stride < 1:
        raise ValueError(f"pair ({a}, {b}) of {num_uavs} UAVs with stride {stride}: need distinct ids below "
                         f"num_uavs and stride >= 1")
    return (lo * (2 * num_uavs - lo - 1) // 2 + hi - lo - 1) % stride
