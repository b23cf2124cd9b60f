"""The measurement model's Jacobians over the left perturbation ``(dtheta, t)`` (one home for both).

With ``g = R p2 + t - p1``, ``r = |g|``, ``gh = g / r`` and ``R <- exp([dtheta]x) R``: ``d R p2 = -[R p2]x dtheta``.

* range ``r``: ``dr = gh^T dg`` -> ``[(R p2) x gh, gh]`` per sample (M, 6);
* bearing in global axes ``gh``: ``d gh = P (dg) / r`` with ``P = I - gh gh^T`` plus, for the bearing measured
  in UAV 2's axes (``u0 = R^T gh``), the rotation of the axes: ``R du0 = [gh]x dtheta + d gh`` ->
  ``[[gh]x - P [R p2]x / r, P / r]`` per sample (M, 3, 6).
"""

from __future__ import annotations

import numpy as np

from relloc_ros.core.so3 import hat_rows

__all__ = ["bearing_jacobian", "cross_rows", "range_jacobian"]


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of (M, 3) arrays (cheaper than ``np.cross`` for small M)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def range_jacobian(Rp2_m: np.ndarray, gh: np.ndarray) -> np.ndarray:
    """``dr / d(dtheta, t)`` (M, 6) from ``R p2`` (M, 3) m and the unit directions ``gh`` (M, 3)."""
    J = np.empty((gh.shape[0], 6))
    J[:, :3] = cross_rows(Rp2_m, gh)  # gh^T (-[R p2]x) = ((R p2) x gh)^T
    J[:, 3:] = gh
    return J


def bearing_jacobian(Rp2_m: np.ndarray, gh: np.ndarray, r_m: np.ndarray) -> np.ndarray:
    """``R du0 / d(dtheta, t)`` (M, 3, 6) of the bearing ``u0 = R^T gh`` in UAV 2's axes, in global axes."""
    J = np.empty((gh.shape[0], 3, 6))
    ri = (1.0 / r_m)[:, None, None]
    J[:, :, :3] = hat_rows(gh) - (hat_rows(Rp2_m) - gh[:, :, None] * cross_rows(gh, Rp2_m)[:, None, :]) * ri
    J[:, :, 3:] = (np.eye(3)[None] - gh[:, :, None] * gh[:, None, :]) * ri
    return J
