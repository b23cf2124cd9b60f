"""Compiled twin of the certified fast path of SDR-TOA-AOA (:func:`relloc_ros.estimation.joint.certified_sdr` for
``sdr_toa_aoa`` from the linear AOA start): the linear start, the centred and scaled window, and both CWLS passes
(``W = I``, then reweighted at the first answer), each with translation eliminated, polished
(:func:`relloc_ros.kernels.polish.polish_cwls`) and certified
(:func:`relloc_ros.kernels.certificate.certificate_spectrum`), step for step in one call. Equal to the numpy path
to rounding, not bit for bit."""

from __future__ import annotations

import numpy as np

from relloc_ros.kernels.cache import NUMBA, kernel
from relloc_ros.kernels.certificate import certificate_spectrum
from relloc_ros.kernels.linalg import cholesky
from relloc_ros.kernels.polish import _lift_cwls, polish_cwls

__all__ = ["certified_aoa"]


@kernel
def _mean_rows(x):  # pragma: no cover - compiled
    """Column means of ``x`` (N, 3)."""
    return x.sum(axis=0) / x.shape[0]


@kernel
def _det3(a):  # pragma: no cover - compiled
    return (a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]) - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
            + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]))


@kernel
def _project_so3(m):  # pragma: no cover - compiled
    """:func:`relloc_ros.core.so3.project_to_so3`: ``U diag(1, 1, det(U V^T)) V^T``."""
    u, _, vt = np.linalg.svd(m)
    if _det3(np.dot(u, vt)) < 0:
        u[:, 2] = -u[:, 2]
    return np.dot(u, vt)


@kernel
def _linear_start(p1, p2, d, u, c1, c2):  # pragma: no cover - compiled
    """:func:`relloc_ros.estimation.joint.linear_aoa_start` (``c1``, ``c2``: the tracks' centroids): ``(R, t_m)``."""
    n = d.shape[0]
    wv = np.empty((n, 3))
    for i in range(n):
        for j in range(3):
            wv[i, j] = d[i] * u[i, j] - (p2[i, j] - c2[j])
    q1 = p1 - c1
    wc = wv - _mean_rows(wv)
    rhs = -(q1 - _mean_rows(q1))
    Mt = np.linalg.lstsq(wc, rhs, 2.220446049250313e-16 * max(n, 3))[0]  # numpy's rcond=None
    R = _project_so3(np.ascontiguousarray(Mt.T))
    t = _mean_rows(q1 + np.dot(wv, R.T)) - np.dot(R, c2) + c1
    return R, t


@kernel
def _base_rows(p1s, p2s, ds, u):  # pragma: no cover - compiled
    """:func:`relloc_ros.estimation.joint._aoa_base_rows`: blocks (N, 3, 13) of ``[A, -b]``, scaled units."""
    n = ds.shape[0]
    M = np.zeros((n, 3, 13))
    for k in range(n):
        for j in range(3):
            wj = ds[k] * u[k, j] - p2s[k, j]
            for i in range(3):
                M[k, i, 3 * j + i] = wj
        for i in range(3):
            M[k, i, 9 + i] = -1.0
            M[k, i, 12] = p1s[k, i]
    return M


@kernel
def _weights(p1, p2, u, R, t, kappa, mu, d_ref, eta2):  # pragma: no cover - compiled
    """:func:`relloc_ros.estimation.lifting.aoa_weights` in metres (``length_m`` 1): ``W_n`` (N, 3, 3) / max."""
    n = p1.shape[0]
    W = np.empty((n, 3, 3))
    g = np.dot(p2, np.ascontiguousarray(R.T)) + t - p1
    for k in range(n):
        dist = max(np.sqrt(g[k, 0] ** 2 + g[k, 1] ** 2 + g[k, 2] ** 2), 1e-6)
        var_d = kappa * (dist / d_ref) ** mu
        var_q = max(eta2 * var_d, 1e-12)
        a, b = 1.0 / var_d, 1.0 / (dist * dist * var_q)
        local = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                uu = u[k, i] * u[k, j]
                local[i, j] = uu * a + ((1.0 if i == j else 0.0) - uu) * b
        W[k] = np.dot(np.dot(R, local), R.T)
    return W / np.max(np.abs(W))


@kernel
def _reduced_cost(base, W, weighted):  # pragma: no cover - compiled
    """:func:`relloc_ros.estimation.joint._aoa_problem`: the 10 x 10 cost and ``G`` (3 x 10, ``t = G [vec R; 1]``)."""
    n = base.shape[0]
    rows = np.empty((3 * n, 13))
    for k in range(n):
        if weighted:
            Lc, ok = cholesky(W[k])
            if not ok:  # W_n is positive definite by construction; numpy would raise here
                return np.full((10, 10), np.nan), np.full((3, 10), np.nan)
            rows[3 * k:3 * k + 3] = np.dot(np.ascontiguousarray(Lc.T), base[k])
        else:
            rows[3 * k:3 * k + 3] = base[k]
    top = np.max(np.abs(rows))
    rows = rows / (top if top != 0.0 else 1.0)
    D = np.dot(rows.T.copy(), rows)
    keep = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 12])
    Dtz = np.empty((3, 10))
    Dzz = np.empty((10, 10))
    for a in range(10):
        for b in range(3):
            Dtz[b, a] = D[9 + b, keep[a]]
        for b in range(10):
            Dzz[a, b] = D[keep[a], keep[b]]
    G = -np.linalg.solve(np.ascontiguousarray(D[9:12, 9:12]), Dtz)
    return Dzz + np.dot(Dtz.T.copy(), G), np.ascontiguousarray(G)


@kernel
def certified_aoa(p1, p2, d, u, kappa, mu, d_ref, eta2, Cs, cert_tol, res_tol, cert_iter, polish_iters
                  ):  # pragma: no cover - compiled
    """Both certified passes of SDR-TOA-AOA from the linear AOA start: ``(R, t_m, certified, min_rel, res)``, the
    last pass's certificate (the first failing one's when a pass is not certified: ``R``, ``t_m`` then meaningless).
    """
    c1, c2 = _mean_rows(p1), _mean_rows(p2)
    R_m, t_m = _linear_start(p1, p2, d, u, c1, c2)
    q1, q2 = p1 - c1, p2 - c2
    n = d.shape[0]
    L = max(np.sqrt(np.sum(d * d) / n), np.sqrt(np.sum(q1 * q1) / n), np.sqrt(np.sum(q2 * q2) / n))
    base = _base_rows(q1 / L, q2 / L, d / L, u)
    W = np.zeros((1, 3, 3))
    min_rel, res = 0.0, 0.0
    for k in range(2):
        if k == 1:
            W = _weights(p1, p2, u, R_m, t_m, kappa, mu, d_ref, eta2)
        D, G = _reduced_cost(base, W, k == 1)
        if not np.all(np.isfinite(D)):
            return R_m, t_m, False, -np.inf, np.inf
        t_s = (t_m + np.dot(R_m, c2) - c1) / L
        R, _, _ = polish_cwls(D, R_m, t_s, 10, polish_iters)
        y, _ = _lift_cwls(R, t_s, 10)  # [vec R; 1]
        min_rel, res = certificate_spectrum(D, y, Cs, cert_tol, cert_iter)
        if not (min_rel > -cert_tol and res < res_tol):
            return R_m, t_m, False, min_rel, res
        R_m = R
        t_m = L * np.dot(G, y) - np.dot(R, c2) + c1
    return R_m, t_m, True, min_rel, res


def warm_up() -> None:
    """Compile (or load from the cache) the kernel on a tiny problem; a no-op without numba."""
    if not NUMBA:
        return
    p1 = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 0.0],
                   [0.0, 1.0, 1.0]])
    p2 = p1[::-1].copy()
    g = p2 + np.array([3.0, 1.0, 2.0]) - p1
    d = np.sqrt((g * g).sum(axis=1))
    u = g / d[:, None]
    Cs = np.zeros((2, 10, 10))
    Cs[0, 0, 0], Cs[1, 9, 9] = 1.0, 1.0
    certified_aoa(p1, p2, d, u, 0.01, 0.0, 1.0, 0.09, Cs, 1e-7, 1e-6, 2, 2)
