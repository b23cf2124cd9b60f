"""One window in, one published-ready answer out: estimate, CRLB covariance, health.

This is what the ROS estimator node and the offline bag evaluation call. It
never imports rclpy.

Covariance convention (ROS ``PoseWithCovariance``): row-major 6 x 6 over
``(x, y, z, rot X, rot Y, rot Z)``; the rotation perturbation is applied on the
left, ``R = exp([dtheta]x) R_hat``, so ``dtheta`` is about the axes of the
global frame (``frame_id``). The covariance is the CRLB evaluated at the estimate.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .crlb import Crlb, crlb
from .noise import NoiseModel
from .scenario import Pose, Window
from .sdr import METHODS, Estimate, estimate

__all__ = ["WindowResult", "solve_window", "ros_covariance", "PIPELINE_METHODS"]

PIPELINE_METHODS = METHODS
#: Fisher condition number above which the pose is called unobservable.
COND_LIMIT = 1e12


@dataclass(frozen=True)
class WindowResult:
    """The answer for one window.

    Attributes:
        method: estimator name.
        pose: the estimate (UAV 2 local -> global).
        cov_ros: 6 x 6 covariance in ROS order (x, y, z, rot X, rot Y, rot Z), left perturbation.
        bound: the CRLB at the estimate.
        sdr: the raw SDR estimate (before any refinement).
        status: "ok", "unobservable", "ambiguous" or "failed".
        message: human-readable reason for a status other than "ok".
        candidates: alternative poses when ambiguous.
        solve_time_s: wall time of the whole call.
    """

    method: str
    pose: Pose
    cov_ros: np.ndarray
    bound: Crlb
    sdr: Estimate
    status: str = "ok"
    message: str = ""
    candidates: tuple[Pose, ...] = field(default_factory=tuple)
    solve_time_s: float = 0.0

    @property
    def confident(self) -> bool:
        """True when the pose may be published as a confident estimate."""
        return self.status == "ok"


def ros_covariance(bound: Crlb) -> np.ndarray:
    """Reorder the left-perturbation CRLB ``(dtheta, t)`` to ROS ``(t, dtheta)``."""
    perm = [3, 4, 5, 0, 1, 2]
    c = bound.cov_left[np.ix_(perm, perm)]
    return 0.5 * (c + c.T)


def solve_window(
    method: str, w: Window, noise: NoiseModel, constraints: str = "tight", refine: bool = True
) -> WindowResult:
    """Estimate the pose of one window and attach the CRLB covariance and a status.

    ``refine`` asks for the maximum-likelihood refinement of the SDR answer
    (issue 6, being added in ``relloc_ros.refine``); the raw SDR answer stays in ``sdr``.

    Raises:
        ValueError: unknown method or an invalid window (see ``validate_window``).
    """
    if method not in PIPELINE_METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {PIPELINE_METHODS}")
    t0 = time.perf_counter()
    e = estimate(method, w, noise, constraints)
    pose = Pose(e.R, e.t_m)
    bound = crlb(pose, w.p1_m, w.p2_m, noise, with_bearings=method == "sdr_toa_aoa")
    status, message = "ok", ""
    if not bound.observable:
        status = "unobservable"
        message = f"Fisher information rank {bound.rank}/6, condition {bound.cond:.2e}"
    return WindowResult(method, pose, ros_covariance(bound), bound, e, status, message, (), time.perf_counter() - t0)
