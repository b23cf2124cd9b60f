"""Compiled twins of the published covariance's exact map (:func:`relloc_ros.estimation.canonical.ros_cov_back_exact`)
and of its second-order gate (:func:`relloc_ros.estimation.canonical.lever_bend_second_order`), operation for
operation. Equal to the numpy path to rounding, not bit for bit."""

from __future__ import annotations

import numpy as np

from relloc_ros.kernels.cache import NUMBA, kernel
from relloc_ros.kernels.linalg import _exp_left

__all__ = ["exact_map", "bend_second_order", "track_axes"]

#: A track whose largest distance from its chord is below this fraction of its extent counts as straight (the
#: canonical axes of both back ends: :mod:`relloc_ros.estimation.canonical` takes it from here).
STRAIGHT_REL = 1e-9


@kernel
def track_axes(x):  # pragma: no cover - compiled
    """:func:`relloc_ros.estimation.canonical._axes`: rows e1, e2, e3 of the canonical axes of the centred track
    ``x`` (N, 3)."""
    n_pts = x.shape[0]
    radius = np.empty(n_pts)
    for i in range(n_pts):
        radius[i] = np.sqrt(x[i, 0] * x[i, 0] + x[i, 1] * x[i, 1] + x[i, 2] * x[i, 2])
    extent = radius.max() if n_pts > 0 else 0.0
    chord = x[n_pts - 1] - x[0] if n_pts > 0 else np.zeros(3)
    n = np.sqrt(chord[0] * chord[0] + chord[1] * chord[1] + chord[2] * chord[2])
    if extent == 0.0 or n <= STRAIGHT_REL * extent:
        far = x[int(np.argmax(radius))].copy() if extent > 0 else np.array([1.0, 0.0, 0.0])
        chord = far
        n = np.sqrt(far[0] * far[0] + far[1] * far[1] + far[2] * far[2])
    e1 = chord / n
    best = -1.0
    off = np.empty(3)
    for i in range(n_pts):
        a = x[i, 0] * e1[0] + x[i, 1] * e1[1] + x[i, 2] * e1[2]
        o0, o1, o2 = x[i, 0] - a * e1[0], x[i, 1] - a * e1[1], x[i, 2] - a * e1[2]
        dist = np.sqrt(o0 * o0 + o1 * o1 + o2 * o2)
        if dist > best:
            best = dist
            off[0], off[1], off[2] = o0, o1, o2
    if best > STRAIGHT_REL * max(extent, 1.0):
        e2 = off / best
    else:
        axis = np.zeros(3)
        axis[int(np.argmin(np.abs(e1)))] = 1.0
        e2 = axis - (axis[0] * e1[0] + axis[1] * e1[1] + axis[2] * e1[2]) * e1
        e2 /= np.sqrt(e2[0] * e2[0] + e2[1] * e2[1] + e2[2] * e2[2])
    out = np.empty((3, 3))
    out[0], out[1] = e1, e2
    out[2, 0] = e1[1] * e2[2] - e1[2] * e2[1]
    out[2, 1] = e1[2] * e2[0] - e1[0] * e2[2]
    out[2, 2] = e1[0] * e2[1] - e1[1] * e2[0]
    return out


@kernel
def _regression(c):  # pragma: no cover - compiled
    """``K = C_t,theta C_theta,theta^-1`` of a symmetric ROS-order covariance (pseudo-inverse when singular)."""
    C_rr = np.ascontiguousarray(c[3:, 3:])
    try:
        return np.ascontiguousarray(np.linalg.solve(C_rr, np.ascontiguousarray(c[3:, :3])).T)
    except Exception:  # numpy's LinAlgError: exactly singular
        return np.dot(np.ascontiguousarray(c[:3, 3:]), np.linalg.pinv(C_rr, 1e-12))


@kernel
def _lever_of(K):  # pragma: no cover - compiled
    """``v`` with ``-[v]x`` the skew part of ``K``."""
    return -np.array([0.5 * (K[2, 1] - K[1, 2]), 0.5 * (K[0, 2] - K[2, 0]), 0.5 * (K[1, 0] - K[0, 1])])


@kernel
def _sqrt_psd(c):  # pragma: no cover - compiled
    """``V sqrt(max(ev, 0))`` of the symmetric part of ``c``."""
    ev, V = np.linalg.eigh(0.5 * (c + c.T))
    out = np.empty_like(V)
    for j in range(ev.shape[0]):
        s = np.sqrt(max(ev[j], 0.0))
        for i in range(V.shape[0]):
            out[i, j] = V[i, j] * s
    return out


@kernel
def _map_lever(v, A1, R, m2):  # pragma: no cover - compiled
    """``b = A1^T v - R m2`` (m, original axes)."""
    return np.dot(np.ascontiguousarray(A1.T), v) - np.dot(R, m2)


@kernel
def exact_map(cov_c, A1, R, m2, z, wts):  # pragma: no cover - compiled
    """:func:`relloc_ros.estimation.canonical.ros_cov_back_exact` of a finite ``cov_c`` (6 x 6, ROS order) at the
    original-frame rotation ``R``, canonical axes ``A1``, UAV 2's centroid ``m2``; Gauss-Hermite nodes ``z``
    (k, 3) and weights ``wts`` (k)."""
    c = 0.5 * (cov_c + cov_c.T)
    K = _regression(c)
    rest = np.ascontiguousarray(c[:3, :3]) - np.dot(K, np.ascontiguousarray(c[:3, 3:].T))
    v = _lever_of(K)
    th_c = np.dot(z, np.ascontiguousarray(_sqrt_psd(np.ascontiguousarray(c[3:, 3:])).T))
    th = np.dot(th_c, A1)
    b = _map_lever(v, A1, R, m2)
    Kv = K + np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    lin = np.dot(np.dot(th_c, np.ascontiguousarray(Kv.T)), A1)
    n = z.shape[0]
    H = np.empty((n, 6))
    for k in range(n):
        Rb = np.dot(_exp_left(np.ascontiguousarray(th[k])), b)
        for i in range(3):
            H[k, i] = lin[k, i] + (Rb[i] - b[i])
            H[k, 3 + i] = th[k, i]
    Hw = H * wts.reshape(-1, 1)
    M = np.dot(np.ascontiguousarray(Hw.T), H)
    S = _sqrt_psd(rest)
    M[:3, :3] += np.dot(np.dot(np.ascontiguousarray(A1.T), np.dot(S, np.ascontiguousarray(S.T))), A1)
    return 0.5 * (M + M.T)


@kernel
def bend_second_order(cov_c, A1, R, m2):  # pragma: no cover - compiled
    """:func:`relloc_ros.estimation.canonical.lever_bend_second_order`: (3, 3) m^2, original axes."""
    c = 0.5 * (cov_c + cov_c.T)
    P = np.dot(np.dot(np.ascontiguousarray(A1.T), np.ascontiguousarray(c[3:, 3:])), A1)
    b = _map_lever(_lever_of(_regression(c)), A1, R, m2)
    MP = np.empty((3, 3, 3))
    for i in range(3):
        Mi = np.zeros((3, 3))
        for a in range(3):
            Mi[i, a] += 0.25 * b[a]
            Mi[a, i] += 0.25 * b[a]
            Mi[a, a] -= 0.5 * b[i]
        MP[i] = np.dot(Mi, P)
    mean = np.empty(3)
    for i in range(3):
        mean[i] = MP[i, 0, 0] + MP[i, 1, 1] + MP[i, 2, 2]
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            s = 0.0
            for a in range(3):
                for bb in range(3):
                    s += MP[i, a, bb] * MP[j, bb, a]
            out[i, j] = 2.0 * s + mean[i] * mean[j]
    return out


def warm_up() -> None:
    """Compile (or load from the cache) the two kernels on a tiny problem; a no-op without numba."""
    if not NUMBA:
        return
    c = np.eye(6)
    c[0, 4] = c[4, 0] = 0.1
    z, wts = np.zeros((1, 3)), np.ones(1)
    exact_map(c, np.eye(3), np.eye(3), np.ones(3), z, wts)
    bend_second_order(c, np.eye(3), np.eye(3), np.ones(3))
    track_axes(np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.0], [2.0, 0.0, 0.1]]))
