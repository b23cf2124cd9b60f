"""Compiled twin of the swarm's route test (:meth:`relloc_ros.swarm.consistency.DenseBook.route_test`): an
estimate of the pair (i, j) against the information-weighted mean of every other route the swarm's estimates
give from i to j (the reverse direction inverted, and ``T_ik T_kj`` through every UAV k), in one call. The same
first-order propagation, operation for operation; equal to the numpy path to rounding, not bit for bit."""

from __future__ import annotations

import numpy as np

from relloc_ros.kernels.cache import NUMBA, kernel
from relloc_ros.kernels.linalg import hat

__all__ = ["route_chi2"]


@kernel
def _log_skew(R):  # pragma: no cover - compiled
    """:func:`relloc_ros.core.so3.so3_log_batch` of one rotation (the skew part's axis, no branch near pi)."""
    w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    sin = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    cos = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    if sin > 1e-12:
        return w * (np.arctan2(sin, cos) / sin)
    return w


@kernel
def _sandwich(J, C):  # pragma: no cover - compiled
    """``J C J^T``, symmetrised."""
    out = np.dot(np.dot(J, C), np.ascontiguousarray(J.T))
    return 0.5 * (out + np.ascontiguousarray(out.T))


@kernel
def _inverse(R, t, C):  # pragma: no cover - compiled
    """The inverse of an estimate with its covariance (``consistency._invert_batch``)."""
    Ri = np.ascontiguousarray(R.T)
    J = np.zeros((6, 6))
    J[:3, :3] = -Ri
    J[3:, 3:] = -Ri
    J[:3, 3:] = -np.dot(Ri, hat(t))
    return Ri, -np.dot(Ri, t), _sandwich(J, C)


@kernel
def _edge(known, R, t, C, a, b):  # pragma: no cover - compiled
    """Edge (a, b): the direct estimate, or the inverse of (b, a) (``DenseBook.edges``)."""
    if known[a, b]:
        return R[a, b].copy(), t[a, b].copy(), C[a, b].copy()
    return _inverse(R[b, a], t[b, a], C[b, a])


@kernel
def route_chi2(known, R, t, C, i, j, R_e, t_e, C_e):  # pragma: no cover - compiled
    """``(chi2, routes)`` of the estimate ``(R_e, t_e, C_e)`` of (i, j) against the book ``(known, R, t, C)``
    ((K, K), (K, K, 3, 3), (K, K, 3), (K, K, 6, 6)); ``routes = 0`` (chi2 NaN) when no other route is known,
    chi2 inf when a covariance is singular or not finite."""
    K = known.shape[0]
    n_max = K - 1
    Rs = np.empty((n_max, 3, 3))
    ts = np.empty((n_max, 3))
    Cs = np.empty((n_max, 6, 6))
    n = 0
    if known[j, i]:  # the reverse direction, inverted (never the pair's own estimate)
        Rs[0], ts[0], Cs[0] = _inverse(R[j, i], t[j, i], C[j, i])
        n = 1
    for k in range(K):
        if k == i or k == j or not (known[i, k] or known[k, i]) or not (known[k, j] or known[j, k]):
            continue
        Ra, ta, Ca = _edge(known, R, t, C, i, k)
        Rb, tb, Cb = _edge(known, R, t, C, k, j)
        rtb = np.dot(Ra, tb)
        Ja = np.eye(6)
        Ja[:3, 3:] = -hat(rtb)
        Jb = np.zeros((6, 6))
        Jb[:3, :3] = Ra
        Jb[3:, 3:] = Ra
        c = np.dot(np.dot(Ja, Ca), np.ascontiguousarray(Ja.T)) + np.dot(np.dot(Jb, Cb), np.ascontiguousarray(Jb.T))
        Rs[n], ts[n], Cs[n] = np.dot(Ra, Rb), rtb + ta, 0.5 * (c + np.ascontiguousarray(c.T))
        n += 1
    if n == 0:
        return np.nan, 0
    Re_T = np.ascontiguousarray(R_e.T)
    S = np.zeros((6, 6))
    Wr = np.zeros(6)
    r = np.empty(6)
    try:
        for q in range(n):
            W = np.linalg.inv(Cs[q])
            r[:3] = ts[q] - t_e
            r[3:] = _log_skew(np.dot(Rs[q], Re_T))
            S += W
            Wr += np.dot(W, r)
        m_cov = np.linalg.inv(S)
        m = np.dot(m_cov, Wr)
        cov = m_cov + C_e
        for v in cov.ravel():
            if not np.isfinite(v):
                return np.inf, n
        stat = np.dot(m, np.linalg.solve(cov, m))
    except Exception:  # numpy's LinAlgError: a singular covariance
        return np.inf, n
    return (stat if np.isfinite(stat) else np.inf), n


def warm_up() -> None:
    """Compile (or load from the cache) the kernel on a tiny book; a no-op without numba."""
    if not NUMBA:
        return
    known = np.zeros((3, 3), dtype=np.bool_)
    known[0, 2] = known[2, 1] = known[1, 0] = True
    R = np.broadcast_to(np.eye(3), (3, 3, 3, 3)).copy()
    t = np.ones((3, 3, 3))
    C = np.broadcast_to(np.eye(6), (3, 3, 6, 6)).copy()
    route_chi2(known, R, t, C, 0, 1, np.eye(3), np.ones(3), np.eye(6))
