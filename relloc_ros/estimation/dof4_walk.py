"""Covariance of a 4-DoF window estimate under odometry errors that are correlated along the window.

The scale / heading-drift model of :class:`relloc_ros.io.odometry.OdomErrorModel` removes the odometry's
systematic error to first order; what remains (a heading that wanders rather than drifts at a constant
rate, wheel slip, short glitches) is correlated from sample to sample. Independent per-sample noise cannot
describe it: averaged over N samples it shrinks as 1/N, and the CRLB of a 20 s window then claims a few
degrees where the estimate is 20 deg off. Each UAV's residual position error is modelled here as a
horizontal random walk pinned at the window's anchor (the middle sample):
``Cov(delta_n, delta_m) = walk^2 k(tau_n, tau_m) I_2`` with ``k = min(|tau_n|, |tau_m|)`` on the same side of
the anchor, 0 across it. Its effect on the range residuals is ``Sigma_nm = 2 walk^2 k(tau_n, tau_m) (h_n . h_m)``
(``h`` the horizontal part of the unit range direction; the yaw rotation keeps horizontal dot products, so
both UAVs contribute the same). The estimator keeps its weights (the estimate is unchanged) and its
covariance is the sandwich ``F^-1 + F^-1 J^T W Sigma W J F^-1`` over all parameters, then the pose block.
"""

from __future__ import annotations

import numpy as np

__all__ = ["walk_kernel", "walk_covariance"]


def walk_kernel(tau_s: np.ndarray) -> np.ndarray:
    """``k(tau_n, tau_m)`` (N, N) of a random walk pinned at ``tau = 0`` (s)."""
    t = np.asarray(tau_s, float)
    same = np.outer(t, t) > 0
    return np.where(same, np.minimum(np.abs(t)[:, None], np.abs(t)[None, :]), 0.0)


def walk_covariance(F: np.ndarray, J: np.ndarray, w: np.ndarray, h_dir: np.ndarray, tau_s: np.ndarray,
                    walk_std_m_per_sqrt_s: float) -> np.ndarray:
    """Sandwich covariance over all parameters (p, p).

    Args:
        F: (p, p) Fisher information of the estimator (priors included).
        J: (N, p) Jacobian of the modelled ranges.
        w: (N,) the estimator's range weights ``1 / v``.
        h_dir: (N, 3) unit range directions in UAV 1's odometry frame.
        tau_s: (N,) sample times relative to the anchor (s).
        walk_std_m_per_sqrt_s: the random walk's rate per UAV and horizontal axis (m / sqrt(s)).
    """
    Finv = np.linalg.inv(F)
    if walk_std_m_per_sqrt_s <= 0:
        return Finv
    h = np.asarray(h_dir, float)[:, :2]
    S = 2.0 * walk_std_m_per_sqrt_s**2 * walk_kernel(tau_s) * (h @ h.T)
    A = J * np.asarray(w, float)[:, None]  # W J
    B = A.T @ S @ A
    C = Finv + Finv @ B @ Finv
    return 0.5 * (C + C.T)
