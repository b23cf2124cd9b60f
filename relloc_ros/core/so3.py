"""SO(3) maps: hat/vee, exp/log, projection onto SO(3), quaternions.

Rotation vectors ``phi_rad`` are axis * angle (rad). Quaternions are scalar-last
``(x, y, z, w)`` as in ROS ``geometry_msgs/Quaternion`` and scipy.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from relloc_ros.core.errors import RellocError

__all__ = [
    "GeometryError",
    "log_of_rotation",
    "rot_z",
    "yaw_of",
    "matrix_xyzw",
    "slerp_xyzw",
    "hat",
    "hat_batch",
    "vee",
    "so3_exp",
    "so3_log",
    "so3_log_batch",
    "is_so3",
    "project_to_so3",
    "to_so3_batch",
    "quat_from_matrix",
    "matrix_from_quat",
    "rotation_angle_rad",
]


class GeometryError(RellocError, ValueError):
    """Raised when an input is not a valid vector, skew matrix or rotation."""


def _as_vec3(v: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape != (3,):
        raise GeometryError(f"{name} must have shape (3,), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise GeometryError(f"{name} must be finite, got {a}")
    return a


def _as_mat3(m: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(m, dtype=float)
    if a.shape != (3, 3):
        raise GeometryError(f"{name} must have shape (3, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise GeometryError(f"{name} must be finite")
    return a


def hat(v: np.ndarray) -> np.ndarray:
    """Skew matrix ``[v]x`` with ``hat(a) @ b == cross(a, b)``."""
    x, y, z = _as_vec3(v, "v")
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def hat_batch(v: np.ndarray) -> np.ndarray:
    """Skew matrices of the rows of ``v`` (N, 3) -> (N, 3, 3); no validation (hot path)."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def exp_left(w_rad: np.ndarray) -> np.ndarray:
    """Rodrigues ``exp([w]x)`` of a 3-vector without input validation (inner loops of the polishes and LM)."""
    th = float(np.sqrt(w_rad @ w_rad))
    K = np.array([[0.0, -w_rad[2], w_rad[1]], [w_rad[2], 0.0, -w_rad[0]], [-w_rad[1], w_rad[0], 0.0]])
    if th < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + (np.sin(th) / th) * K + ((1.0 - np.cos(th)) / th**2) * (K @ K)


def vee(m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat`; raises if ``m`` is not skew-symmetric (tol 1e-9)."""
    a = _as_mat3(m, "m")
    if not np.allclose(a, -a.T, atol=1e-9):
        raise GeometryError("m must be skew-symmetric")
    return np.array([a[2, 1], a[0, 2], a[1, 0]])


def so3_exp(phi_rad: np.ndarray) -> np.ndarray:
    """Rotation matrix ``exp([phi]x)`` of a rotation vector (rad)."""
    return Rotation.from_rotvec(_as_vec3(phi_rad, "phi_rad")).as_matrix()


_EYE3 = np.eye(3)


def _det3(a: np.ndarray) -> float:
    """Determinant of a 3 x 3 matrix (the rule of Sarrus: no LAPACK call for one small matrix)."""
    return float(a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]) - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
                 + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]))


def is_so3(r: np.ndarray, atol: float = 1e-6) -> bool:
    """True when ``r`` is orthonormal with determinant +1 within ``atol``."""
    a = np.asarray(r, dtype=float)
    if a.shape != (3, 3) or not np.isfinite(a).all():
        return False
    return bool(np.abs(a.T @ a - _EYE3).max() <= atol and abs(_det3(a) - 1.0) < atol)


def so3_log(r: np.ndarray) -> np.ndarray:
    """Rotation vector (rad, angle in [0, pi]) of a rotation matrix.

    ``atan2`` of the skew part and the trace (accurate at 0); at pi the axis comes
    from the symmetric part ``(R + I) / 2 = a a^T``.
    """
    a = _as_mat3(r, "r")
    if not is_so3(a, atol=1e-5):
        raise GeometryError("r is not a rotation matrix (R^T R != I or det != +1)")
    return log_of_rotation(a)


def log_of_rotation(a: np.ndarray) -> np.ndarray:
    """:func:`so3_log` of a float (3, 3) array known to be a rotation (a solver's output): no validation."""
    w = 0.5 * np.array([a[2, 1] - a[1, 2], a[0, 2] - a[2, 0], a[1, 0] - a[0, 1]])
    sin = float(np.sqrt(w @ w))
    cos = 0.5 * (a[0, 0] + a[1, 1] + a[2, 2] - 1.0)
    angle = float(np.arctan2(sin, cos))
    if sin > 1e-9:
        return w * (angle / sin)
    if cos > 0:  # angle ~ 0
        return w
    B = 0.5 * (a + np.eye(3))  # angle ~ pi: R = 2 a a^T - I
    k = int(np.argmax(np.diag(B)))
    axis = B[:, k] / np.sqrt(B[k, k])
    if axis @ w < 0:  # just below pi the skew part still tells the sign
        axis = -axis
    return axis * angle


def so3_log_batch(r: np.ndarray) -> np.ndarray:
    """Rotation vectors (K, 3, rad) of the rotations ``r`` (K, 3, 3): :func:`so3_log` without validation.

    For angles away from pi (the skew part gives the axis; the laplace probes' offsets): no
    special branch near pi, where :func:`so3_log` reads the axis from the symmetric part.
    """
    w = 0.5 * np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], axis=1)
    sin = np.linalg.norm(w, axis=1)
    cos = 0.5 * (np.trace(r, axis1=1, axis2=2) - 1.0)
    ang = np.arctan2(sin, cos)
    scale = np.where(sin > 1e-12, ang / np.where(sin > 1e-12, sin, 1.0), 1.0)
    return w * scale[:, None]


def project_to_so3(m: np.ndarray) -> np.ndarray:
    """Nearest rotation in Frobenius norm: ``U diag(1, 1, det(U V^T)) V^T``."""
    a = _as_mat3(m, "m")
    u, _, vt = np.linalg.svd(a)
    if _det3(u @ vt) < 0:
        u = u.copy()
        u[:, 2] = -u[:, 2]
    return u @ vt


def project_to_so3_batch(m: np.ndarray) -> np.ndarray:
    """:func:`project_to_so3` of a stack (K, 3, 3), one batched SVD, no validation (hot path)."""
    u, _, vt = np.linalg.svd(m)
    d = np.where(np.linalg.det(u @ vt) < 0, -1.0, 1.0)
    u = u.copy()
    u[:, :, 2] *= d[:, None]
    return u @ vt


def to_so3_batch(m: np.ndarray, atol: float = 1e-12) -> np.ndarray:
    """The stack (K, 3, 3) with every matrix not already a rotation within ``atol`` (``|M^T M - I|``, det > 0)
    replaced by :func:`project_to_so3_batch` of it (rotations pass through: their projection only rounds them)."""
    err = np.abs(np.einsum("kji,kjl->kil", m, m) - _EYE3).max(axis=(1, 2))
    bad = ~(err <= atol) | ~(np.linalg.det(m) > 0)  # NaN counts as bad
    if not bad.any():
        return m
    out = m.copy()
    out[bad] = project_to_so3_batch(m[bad])
    return out


def quat_from_matrix(r: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` with ``w >= 0`` of a rotation matrix."""
    a = _as_mat3(r, "r")
    if not is_so3(a, atol=1e-5):
        raise GeometryError("r is not a rotation matrix")
    return _markley_quat(a.tolist())


def _markley_quat(m: list[list[float]]) -> np.ndarray:
    """Markley's quaternion of a rotation matrix (rows as lists): from the largest of the diagonal and the trace,
    normalised, ``w >= 0``; scalar arithmetic (a message's quaternion, many times a second)."""
    tr = m[0][0] + m[1][1] + m[2][2]
    i = max(range(3), key=lambda k: m[k][k])
    q = [0.0, 0.0, 0.0, 0.0]
    if tr > m[i][i]:
        q = [m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1], 1.0 + tr]
    else:
        j, k = (i + 1) % 3, (i + 2) % 3
        q[i] = 1.0 - tr + 2.0 * m[i][i]
        q[j] = m[j][i] + m[i][j]
        q[k] = m[k][i] + m[i][k]
        q[3] = m[k][j] - m[j][k]
    s = (-1.0 if q[3] < 0 else 1.0) / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return np.array([q[0] * s, q[1] * s, q[2] * s, q[3] * s])


def matrix_from_quat(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion ``(x, y, z, w)``; it must be unit within 1e-3."""
    q = np.asarray(q_xyzw, dtype=float)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise GeometryError(f"quaternion must be 4 finite numbers, got {q}")
    if abs(np.linalg.norm(q) - 1.0) > 1e-3:
        raise GeometryError(f"quaternion must be unit length, |q| = {np.linalg.norm(q):.6f}")
    return Rotation.from_quat(q).as_matrix()


def rotation_angle_rad(r_a: np.ndarray, r_b: np.ndarray) -> float:
    """Geodesic angle (rad) between two rotations, ``|log(R_a^T R_b)|``.

    ``atan2(sin, cos)`` from the skew part and the trace: accurate near 0 and near pi.
    """
    m = _as_mat3(r_a, "r_a").T @ _as_mat3(r_b, "r_b")
    sin = 0.5 * np.sqrt((m[2, 1] - m[1, 2]) ** 2 + (m[0, 2] - m[2, 0]) ** 2 + (m[1, 0] - m[0, 1]) ** 2)
    cos = 0.5 * (m[0, 0] + m[1, 1] + m[2, 2] - 1.0)
    return float(np.arctan2(sin, cos))


hat_rows = hat_batch  # skew matrices of the rows of (N, 3): one implementation, in geometry

def exp_left_batch(w_rad: np.ndarray) -> np.ndarray:
    """Rodrigues ``exp([w_k]x)`` of the rows of (K, 3) -> (K, 3, 3), no validation."""
    th = np.sqrt(np.einsum("ki,ki->k", w_rad, w_rad))
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0, np.sin(ths) / ths)
    b = np.where(small, 0.5, (1.0 - np.cos(ths)) / ths**2)
    K = hat_batch(w_rad)
    return np.eye(3)[None] + a[:, None, None] * K + b[:, None, None] * (K @ K)


def rot_z(yaw_rad: float) -> np.ndarray:
    """Rotation about z by ``yaw_rad``."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of(R: np.ndarray) -> np.ndarray | float:
    """Yaw (rad) of a rotation or a stack of rotations: ``atan2(R[1, 0], R[0, 0])``."""
    R = np.asarray(R, float)
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])


def matrix_xyzw(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``(x, y, z, w)`` (no validation: the assembler checked it)."""
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def slerp_xyzw(qa: np.ndarray, qb: np.ndarray, f: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions ``(x, y, z, w)`` at fraction ``f`` in [0, 1]."""
    qa, qb = np.asarray(qa, float), np.asarray(qb, float)
    dot = float(qa @ qb)
    if dot < 0:
        qb, dot = -qb, -dot
    if dot > 0.9995:
        q = qa + f * (qb - qa)
        return q / np.linalg.norm(q)
    th = np.arccos(min(dot, 1.0))
    return (np.sin((1 - f) * th) * qa + np.sin(f * th) * qb) / np.sin(th)
