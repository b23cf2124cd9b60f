"""Compiled twin of the Lagrangian certificate :func:`relloc_ros.estimation.ambiguity.certify`: the least-squares
multipliers, the certificate matrix's spectrum off ``y`` and the linearised steps along the multiplier null space
(:func:`relloc_ros.estimation.ambiguity._push_psd`), operation for operation. Equal to the numpy path to rounding,
not bit for bit."""

from __future__ import annotations

import numpy as np

from relloc_ros.kernels.cache import NUMBA, kernel

__all__ = ["certificate_spectrum"]


@kernel
def _combine(z, Cs):  # pragma: no cover - compiled
    """``sum_k z_k Cs[k]`` (n x n), summed over ``k`` in order, entry by entry (no temporaries)."""
    n = Cs.shape[1]
    out = np.zeros((n, n))
    for k in range(Cs.shape[0]):
        zk = z[k]
        for i in range(n):
            for j in range(n):
                out[i, j] += zk * Cs[k, i, j]
    return out


@kernel
def _nonzeros(Cs):  # pragma: no cover - compiled
    """The nonzero entries of the stack ``Cs`` as ``(k, i, j, value)`` arrays, in ``k``-major order."""
    count = 0
    for v in Cs.ravel():
        if v != 0.0:
            count += 1
    ks, rows, cols = np.empty(count, np.int64), np.empty(count, np.int64), np.empty(count, np.int64)
    vals = np.empty(count)
    c = 0
    for k in range(Cs.shape[0]):
        for i in range(Cs.shape[1]):
            for j in range(Cs.shape[2]):
                if Cs[k, i, j] != 0.0:
                    ks[c], rows[c], cols[c], vals[c] = k, i, j, Cs[k, i, j]
                    c += 1
    return ks, rows, cols, vals


@kernel
def _combine_columns(N, Cs):  # pragma: no cover - compiled
    """``G[j] = sum_k N[k, j] Cs[k]`` for every column ``j`` of ``N`` over the stack's nonzero entries only:
    the sparse constraint matrices make this a few thousand products. Equal to :func:`_combine` of each column
    (the same order over ``k``; the skipped terms are exact zeros)."""
    ks, rows, cols, vals = _nonzeros(Cs)
    nz, n = N.shape[1], Cs.shape[1]
    G = np.zeros((nz, n, n))
    for j in range(nz):
        for c in range(ks.shape[0]):
            G[j, rows[c], cols[c]] += N[ks[c], j] * vals[c]
    return G


@kernel
def _off_y(S, yh):  # pragma: no cover - compiled
    """Eigenpairs of ``S`` without the one along the unit vector ``yh`` (ascending)."""
    ev, V = np.linalg.eigh(S)
    drop = int(np.argmax(np.abs(np.dot(yh, V))))
    keep = np.ones(ev.shape[0], dtype=np.bool_)
    keep[drop] = False
    return ev[keep], np.ascontiguousarray(V[:, keep])


@kernel
def _push_psd(S, y, Cs, N, norm, max_iter, cert_tol):  # pragma: no cover - compiled
    """The spectrum off ``y`` after moving ``S`` along the multiplier null space ``N`` (the numpy twin's steps)."""
    G = _combine_columns(N, Cs)
    nz = N.shape[1]
    yh = y / np.linalg.norm(y)
    goal = 1e-6 * norm
    ev, V = _off_y(S, yh)
    for _ in range(max_iter):
        if ev[0] > -cert_tol * norm:
            break
        low = ev < goal
        Vl = np.ascontiguousarray(V[:, low])
        nl = Vl.shape[1]
        M = np.empty((nl, nz))  # d eig_k / d z_j = -v_k^T G_j v_k
        for j in range(nz):
            GV = np.dot(G[j], Vl)
            for k in range(nl):
                acc = 0.0
                for a in range(Vl.shape[0]):
                    acc += Vl[a, k] * GV[a, k]
                M[k, j] = acc
        gram = np.dot(M, M.T)
        tr = np.trace(gram)
        for k in range(nl):
            gram[k, k] += 1e-12 * (tr if tr != 0.0 else 1.0)
        dz = np.dot(M.T, np.linalg.solve(gram, ev[low] - 2.0 * goal))
        S = S - _combine(dz, G)
        ev, V = _off_y(S, yh)
    return ev


@kernel
def certificate_spectrum(D, y, Cs, cert_tol, max_iter):  # pragma: no cover - compiled
    """``(min_rel, res)`` of :func:`relloc_ros.estimation.ambiguity.certify`: the smallest eigenvalue of the
    certificate matrix off ``y`` over its spectrum's scale, and the relative residual ``|S y| / (|D| |y|)``."""
    scale = np.max(np.abs(D))
    if scale == 0.0:
        scale = 1.0
    Dn = D / scale
    m = Cs.shape[0]
    At = np.empty((y.shape[0], m))  # (C_k y) as columns
    for k in range(m):
        At[:, k] = np.dot(Cs[k], y)
    target = np.dot(Dn, y)
    u, sv, vt = np.linalg.svd(At)
    rank = 0
    for s in sv:
        if s > 1e-10 * sv[0]:
            rank += 1
    lam = np.dot(np.ascontiguousarray(vt[:rank].T), np.dot(np.ascontiguousarray(u[:, :rank].T), target) / sv[:rank])
    S = Dn - _combine(lam, Cs)
    res = np.linalg.norm(np.dot(S, y)) / (np.sqrt(np.sum(Dn * Dn)) * np.linalg.norm(y))
    ev_all = np.linalg.eigvalsh(S)
    drop = int(np.argmin(np.abs(ev_all)))
    keep = np.ones(ev_all.shape[0], dtype=np.bool_)
    keep[drop] = False
    ev = ev_all[keep]
    norm = max(np.max(np.abs(ev)), 1e-300)
    if ev[0] <= -cert_tol * norm and rank < m:
        ev = _push_psd(S, y, Cs, np.ascontiguousarray(vt[rank:].T), norm, max_iter, cert_tol)
    return ev[0] / norm, res


def warm_up() -> None:
    """Compile (or load from the cache) the certificate kernel on a tiny problem; a no-op without numba."""
    if not NUMBA:
        return
    Cs = np.zeros((2, 3, 3))
    Cs[0, 0, 0], Cs[0, 1, 1], Cs[0, 0, 2], Cs[0, 2, 0] = 1.0, -1.0, 0.5, 0.5
    Cs[1, 2, 2] = 1.0
    certificate_spectrum(np.diag([-1.0, 2.0, 1.0]), np.array([0.0, 0.0, 1.0]), Cs, 1e-7, 2)
