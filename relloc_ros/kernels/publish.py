"""Compiled twin of what :func:`relloc_ros.estimation.pipeline.solve_window` publishes for an ``ok`` window whose
covariance is the CRLB: the canonical estimate and its Fisher information mapped back to the window's original
frames (:func:`relloc_ros.estimation.pipeline._published_crlb`: ``pose_back``, ``_bound_back`` and the exact-map
gate of the published covariance), in one call. Operation for operation; equal to the numpy path to rounding,
not bit for bit."""

from __future__ import annotations

import numpy as np

from relloc_ros.kernels.cache import NUMBA, kernel
from relloc_ros.kernels.canonical import bend_second_order, exact_map
from relloc_ros.kernels.linalg import hat

__all__ = ["published_crlb"]


@kernel
def _sym(a):  # pragma: no cover - compiled
    return 0.5 * (a + np.ascontiguousarray(a.T))


@kernel
def _so3_log(R):  # pragma: no cover - compiled
    """:func:`relloc_ros.core.so3.so3_log` of a rotation matrix (no validation)."""
    w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    sin = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    cos = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    angle = np.arctan2(sin, cos)
    if sin > 1e-9:
        return w * (angle / sin)
    if cos > 0:
        return w
    B = 0.5 * (R + np.eye(3))
    k = int(np.argmax(np.diag(B)))
    axis = B[:, k] / np.sqrt(B[k, k])
    if axis[0] * w[0] + axis[1] * w[1] + axis[2] * w[2] < 0:
        axis = -axis
    return axis * angle


@kernel
def _left_jacobian(phi):  # pragma: no cover - compiled
    """:func:`relloc_ros.core.crlb.left_jacobian`."""
    th = np.sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
    K = hat(phi)
    KK = np.dot(K, K)
    if th < 1e-6:
        return np.eye(3) + 0.5 * K + KK / 6.0
    return np.eye(3) + (1 - np.cos(th)) / th**2 * K + (th - np.sin(th)) / th**3 * KK


@kernel
def _ros_order(c):  # pragma: no cover - compiled
    """A ``(dtheta, t)`` covariance in ROS order ``(t, dtheta)``, symmetrised (pipeline ``_ros_order``)."""
    out = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            out[i, j] = 0.5 * (c[(i + 3) % 6, (j + 3) % 6] + c[(j + 3) % 6, (i + 3) % 6])
    return out


@kernel
def _bend_t(lin, add_tt, gate):  # pragma: no cover - compiled
    """pipeline ``_bend_t``: ``1 + max eig(add_tt (lin^-1)_tt)``, or its trace bound when within ``gate``."""
    try:
        T = np.ascontiguousarray(np.linalg.inv(lin)[:3, :3])
    except Exception:  # numpy's LinAlgError: singular
        return np.inf
    bound = np.sum(add_tt * T)
    if bound <= gate - 1.0:
        return 1.0 + bound
    try:
        L = np.linalg.cholesky(_sym(T))
    except Exception:  # not positive definite: the trace bound (an upper bound of the eigenvalue)
        return 1.0 + bound
    return 1.0 + np.linalg.eigvalsh(_sym(np.dot(np.dot(np.ascontiguousarray(L.T), add_tt), L)))[-1]


@kernel
def _bend(lin, ut):  # pragma: no cover - compiled
    """pipeline ``_bend``: the largest variance factor of ``ut`` over ``lin``."""
    try:
        Li = np.linalg.inv(np.linalg.cholesky(lin))
    except Exception:  # numpy's LinAlgError: not positive definite
        return np.inf
    return np.linalg.eigvalsh(np.dot(np.dot(Li, ut), np.ascontiguousarray(Li.T)))[-1]


@kernel
def published_crlb(R_c, t_c, F_c, A1, m1, A2, m2, z, wts, gate):  # pragma: no cover - compiled
    """The original-frame pose, bound and published covariance of an ``ok`` window with the CRLB as covariance.

    Args: the canonical estimate ``R_c``, ``t_c`` (m) and its left Fisher information ``F_c`` ``(dtheta, t)``;
    the frames' axes ``A1``, ``A2`` (rows) and centroids ``m1``, ``m2`` (m); Gauss-Hermite nodes ``z`` and weights
    ``wts`` of the exact map; the exact map's gate ``gate`` (pipeline ``UT_GATE``).

    Returns ``(R, t_m, phi_rad, F, cond, cov, cov_left, cov_ros, bend)``: the pose, the bound's Fisher
    information over ``(phi, t)``, its condition, its covariances over ``(phi, t)`` and ``(dtheta, t)``, the
    published ROS-order covariance and the exact map's largest variance factor over the linear one (1 when the
    second-order gate kept the linear map).
    """
    cov_left_c = np.linalg.inv(F_c)
    A1T = np.ascontiguousarray(A1.T)
    R = np.dot(np.dot(A1T, R_c), A2)
    t = np.dot(A1T, t_c) + m1 - np.dot(R, m2)
    phi = _so3_log(R)
    T = np.eye(6)
    T[:3, :3] = _left_jacobian(phi)
    lever = np.dot(hat(np.dot(R, m2)), A1T)
    Ji = np.zeros((6, 6))  # canonical.left_fisher_back's exact inverse of the left Jacobian
    Ji[:3, :3] = A1
    Ji[3:, :3] = -np.dot(A1, hat(np.dot(R, m2)))
    Ji[3:, 3:] = A1
    F = _sym(np.dot(np.dot(np.ascontiguousarray(T.T), _sym(np.dot(np.dot(np.ascontiguousarray(Ji.T), F_c), Ji))), T))
    ev = np.linalg.eigvalsh(F)
    cond = ev[-1] / ev[0] if ev[0] > 0 else np.inf
    J = np.zeros((6, 6))  # canonical._jacobian_left
    J[:3, :3] = A1T
    J[3:, :3] = lever
    J[3:, 3:] = A1T
    cov_left = _sym(np.dot(np.dot(J, cov_left_c), np.ascontiguousarray(J.T)))
    Ti = np.linalg.inv(T)
    cov = _sym(np.dot(np.dot(Ti, cov_left), np.ascontiguousarray(Ti.T)))
    c_ok = _ros_order(cov_left_c)
    lin = _ros_order(cov_left)
    bend = 1.0
    cov_ros = lin
    if _bend_t(lin, bend_second_order(c_ok, A1, R, m2), gate) > gate:
        ut = exact_map(c_ok, A1, R, m2, z, wts)
        bend = _bend(lin, ut)
        if bend > gate:
            cov_ros = ut
    return R, t, phi, F, cond, cov, cov_left, cov_ros, bend


def warm_up() -> None:
    """Compile (or load from the cache) the kernel on a tiny problem; a no-op without numba."""
    if not NUMBA:
        return
    F = np.eye(6) * 4.0
    F[0, 4] = F[4, 0] = 1.0
    z, wts = np.zeros((1, 3)), np.ones(1)
    published_crlb(np.eye(3), np.ones(3), F, np.eye(3), np.zeros(3), np.eye(3), np.ones(3), z, wts, 1.1)
    published_crlb(np.eye(3), np.ones(3), F, np.eye(3), np.zeros(3), np.eye(3), np.ones(3) * 1e3, z, wts, 1.1)
