"""Relative poses with covariances: composition, inversion and the error vector, in the ROS convention.

A :class:`PoseEstimate` of the pair (i, j) maps UAV j's local frame to UAV i's:
``p_i = R p_j + t``. Its covariance is 6 x 6 in ROS order ``(x, y, z, rot X, rot Y, rot Z)``
with the rotation perturbation on the left, ``R = exp([dtheta]x) R_hat`` (about i's axes),
exactly as :func:`relloc_ros.estimation.pipeline.solve_window` publishes it. The first-order
propagation of composition and inversion below is checked against finite differences in
``test/test_swarm_core.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relloc_ros.core.so3 import exp_left, hat, project_to_so3, so3_log
from relloc_ros.core.types import Pose

__all__ = ["PoseEstimate", "compose", "invert", "pose_error", "perturb", "point_with_covariance"]


@dataclass(frozen=True)
class PoseEstimate:
    """A pose (frame j -> frame i) with its 6 x 6 covariance (ROS order, left perturbation) and stamp (ns)."""

    pose: Pose
    cov_ros: np.ndarray
    stamp_ns: int = 0

    @property
    def information(self) -> np.ndarray:
        """The inverse covariance (raises ``LinAlgError`` when singular)."""
        return np.linalg.inv(self.cov_ros)


def pose_error(truth: Pose, estimate: Pose) -> np.ndarray:
    """6-dof error in ROS order ``[t - t_hat; log(R R_hat^T)]`` (left perturbation, frame i's axes)."""
    e_t = np.asarray(truth.t_m, float) - np.asarray(estimate.t_m, float)
    return np.concatenate([e_t, so3_log(project_to_so3(truth.R @ estimate.R.T))])


def perturb(pose: Pose, delta_ros: np.ndarray) -> Pose:
    """``pose`` moved by ``delta = (dt, dtheta)``: ``R' = exp([dtheta]x) R``, ``t' = t + dt``."""
    d = np.asarray(delta_ros, float)
    return Pose(exp_left(d[3:]) @ pose.R, np.asarray(pose.t_m, float) + d[:3])


def compose(a: PoseEstimate, b: PoseEstimate) -> PoseEstimate:
    """``a b`` (frame k -> j -> i for a = (i, j), b = (j, k)); covariances independent, first order."""
    Ra, ta = a.pose.R, np.asarray(a.pose.t_m, float)
    Rb, tb = b.pose.R, np.asarray(b.pose.t_m, float)
    pose = Pose(Ra @ Rb, Ra @ tb + ta)
    Ja = np.eye(6)
    Ja[:3, 3:] = -hat(Ra @ tb)
    Jb = np.zeros((6, 6))
    Jb[:3, :3] = Ra
    Jb[3:, 3:] = Ra
    cov = Ja @ a.cov_ros @ Ja.T + Jb @ b.cov_ros @ Jb.T
    return PoseEstimate(pose, 0.5 * (cov + cov.T), max(a.stamp_ns, b.stamp_ns))


def invert(a: PoseEstimate) -> PoseEstimate:
    """The inverse pose (frame i -> j) with its covariance, first order."""
    R, t = a.pose.R, np.asarray(a.pose.t_m, float)
    J = np.zeros((6, 6))
    J[:3, :3] = -R.T
    J[:3, 3:] = -R.T @ hat(t)
    J[3:, 3:] = -R.T
    cov = J @ a.cov_ros @ J.T
    return PoseEstimate(a.pose.inverse(), 0.5 * (cov + cov.T), a.stamp_ns)


def point_with_covariance(a: PoseEstimate, p_local_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A point of frame j mapped into frame i, ``R p + t``, with its 3 x 3 covariance (first order)."""
    rp = a.pose.R @ np.asarray(p_local_m, float)
    J = np.hstack([np.eye(3), -hat(rp)])
    c = J @ a.cov_ros @ J.T
    return rp + np.asarray(a.pose.t_m, float), 0.5 * (c + c.T)
