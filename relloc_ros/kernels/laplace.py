"""Compiled probe kernel of the Laplace check (:func:`relloc_ros.estimation.laplace.laplace_check`):
the same probes and profile iteration as the numpy path, probe by probe."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from relloc_ros.kernels.cache import NUMBA, kernel
from relloc_ros.kernels.inputs import noise_params, samples
from relloc_ros.kernels.linalg import cho_solve, cholesky
from relloc_ros.kernels.lm import evaluate_full


class ProfileStart(NamedTuple):
    """The answer a profile probes: rotation, translation (m), NLL (nats) and left Fisher information (6, 6)."""

    R: np.ndarray
    t_m: np.ndarray
    nll: float
    fisher_left: np.ndarray


class ProfileRule(NamedTuple):
    """The probes' iteration: trial steps, the rise (nats) below which a probe stops (flat), the Newton
    decrement (nats) below which it stops (converged), the initial damping."""

    max_iter: int
    stop_nats: float
    dec_tol: float
    lam0: float


def profile_start(R: np.ndarray, t_m: np.ndarray, nll: float, fisher_left: np.ndarray) -> ProfileStart:
    """:class:`ProfileStart` with C-ordered float64 arrays and a Python float."""
    c = np.ascontiguousarray
    return ProfileStart(c(R, dtype=float), c(t_m, dtype=float), float(nll), c(fisher_left, dtype=float))


def profile_rule(max_iter: int, stop_nats: float, dec_tol: float, lam0: float) -> ProfileRule:
    """:class:`ProfileRule` of a Python int and floats."""
    return ProfileRule(int(max_iter), float(stop_nats), float(dec_tol), float(lam0))

__all__ = [
    "warm_up",
]


@kernel
def _jacobi_eigh(S):  # pragma: no cover - compiled
    """Eigenvalues (ascending) and eigenvectors (columns) of a symmetric 6 x 6 ``S`` by cyclic Jacobi rotations.

    No LAPACK call: in the pipeline ``np.linalg.eigh`` runs cold (after the SDP and the search)
    and made the whole check 61-77 us instead of 50 us (4.6 us warm for this one, 3.6 for eigh).
    """
    A = S.copy()
    V = np.eye(6)
    for _ in range(30):
        off = 0.0
        for p in range(6):
            for q in range(p + 1, 6):
                off += A[p, q] * A[p, q]
        scale = 0.0
        for p in range(6):
            scale += A[p, p] * A[p, p]
        if off <= 1e-30 * scale:
            break
        for p in range(5):
            for q in range(p + 1, 6):
                apq = A[p, q]
                if apq == 0.0:
                    continue
                theta = (A[q, q] - A[p, p]) / (2.0 * apq)
                tt = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + np.sqrt(theta * theta + 1.0))
                c = 1.0 / np.sqrt(tt * tt + 1.0)
                sn = tt * c
                for m in range(6):  # A <- A G (columns p, q)
                    amp, amq = A[m, p], A[m, q]
                    A[m, p], A[m, q] = c * amp - sn * amq, sn * amp + c * amq
                for m in range(6):  # A <- G^T A (rows p, q)
                    apm, aqm = A[p, m], A[q, m]
                    A[p, m], A[q, m] = c * apm - sn * aqm, sn * apm + c * aqm
                for m in range(6):
                    vmp, vmq = V[m, p], V[m, q]
                    V[m, p], V[m, q] = c * vmp - sn * vmq, sn * vmp + c * vmq
    ev = np.empty(6)
    for i in range(6):
        ev[i] = A[i, i]
    order = np.argsort(ev)
    return ev[order], V[:, order]

@kernel
def _pose_at(R_b, t_b, W, a, R, t, Jl):  # pragma: no cover - compiled
    """Pose at whitened coordinates ``a`` into ``R``, ``t``; the left Jacobian of its rotation offset into ``Jl``."""
    w = np.zeros(6)
    for i in range(6):
        for j in range(6):
            w[i] += W[i, j] * a[j]
    th = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if th < 1e-6:
        ca, cb, cc = 1.0, 0.5, 1.0 / 6.0
    else:
        ca, cb, cc = np.sin(th) / th, (1.0 - np.cos(th)) / th**2, (th - np.sin(th)) / th**3
    K = ((0.0, -w[2], w[1]), (w[2], 0.0, -w[0]), (-w[1], w[0], 0.0))
    E = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            k2 = K[i][0] * K[0][j] + K[i][1] * K[1][j] + K[i][2] * K[2][j]
            one = 1.0 if i == j else 0.0
            E[i, j] = one + ca * K[i][j] + cb * k2  # Rodrigues exp([w]x)
            Jl[i, j] = one + cb * K[i][j] + cc * k2  # left Jacobian of SO(3)
    for i in range(3):
        t[i] = t_b[i] + w[3 + i]
        for j in range(3):
            R[i, j] = E[i, 0] * R_b[0, j] + E[i, 1] * R_b[1, j] + E[i, 2] * R_b[2, j]

@kernel
def _chol_solve(A, b, x):  # pragma: no cover - compiled
    """``x = A^-1 b`` for a symmetric positive definite 6 x 6 ``A`` (:func:`relloc_ros.kernels.linalg.cholesky`); False
    when not definite."""
    L, ok = cholesky(A)
    if not ok:
        return False
    x[:] = cho_solve(L, b)
    return True

@kernel
def _whitened(W, Jl, g, F, j, B, FB, ga, Ha):  # pragma: no cover - compiled
    """Gradient ``ga`` and Gauss-Newton Hessian ``Ha`` in the whitened coordinates, axis ``j`` held (inert)."""
    for r in range(6):
        for c in range(6):
            B[r, c] = (Jl[r, 0] * W[0, c] + Jl[r, 1] * W[1, c] + Jl[r, 2] * W[2, c]) if r < 3 else W[r, c]
    for r in range(6):
        for c in range(6):
            s = 0.0
            for m in range(6):
                s += F[r, m] * B[m, c]
            FB[r, c] = s
    for r in range(6):
        s = 0.0
        for m in range(6):
            s += B[m, r] * g[m]
        ga[r] = s
        for c in range(r + 1):
            s = 0.0
            for m in range(6):
                s += B[m, r] * FB[m, c]
            Ha[r, c] = s
            Ha[c, r] = s
    ga[j] = 0.0
    for m in range(6):
        Ha[j, m] = 0.0
        Ha[m, j] = 0.0
    Ha[j, j] = 1.0

@kernel
def _profile_kernel(best, k, smp, nz, bearings, rule):  # pragma: no cover - compiled
    """Every profile probe in turn: the probes of :func:`sigma_points`, the iteration of :func:`_profile_numpy`.

    ``best``: :class:`ProfileStart` (the answer probed), ``smp`` / ``nz``: the likelihood's samples and noise
    (:mod:`relloc_ros.kernels.inputs`), ``rule``: :class:`ProfileRule`.

    Work arrays are allocated once per call (the probes run ~30 small iterations in all).
    """
    R_b, t_b, f_b, fisher = best.R, best.t_m, best.nll, best.fisher_left
    max_iter, stop, dec_tol, lam0 = rule.max_iter, rule.stop_nats, rule.dec_tol, rule.lam0
    phi, V = _jacobi_eigh(0.5 * (fisher + fisher.T))
    W = np.empty((6, 6))
    for j in range(6):
        W[:, j] = V[:, 5 - j] / np.sqrt(phi[5 - j])
    R_out, t_out, f_out = np.empty((12, 3, 3)), np.empty((12, 3)), np.empty(12)
    R, R_new, t, t_new = np.empty((3, 3)), np.empty((3, 3)), np.empty(3), np.empty(3)
    Jl, Jl_new, Jb = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 6))
    g, g_new, F, F_new = np.empty(6), np.empty(6), np.empty((6, 6)), np.empty((6, 6))
    B, FB, Ha, Ad = np.empty((6, 6)), np.empty((6, 6)), np.empty((6, 6)), np.empty((6, 6))
    ga, x, a, a_new = np.empty(6), np.empty(6), np.empty(6), np.empty(6)
    for s in range(12):
        a[:] = 0.0
        a[s // 2] = k if s % 2 == 0 else -k
        _pose_at(R_b, t_b, W, a, R, t, Jl)
        f = evaluate_full(R, t, smp, nz, bearings, g, F, Jb)
        lam = lam0
        for _ in range(max_iter):
            if f - f_b < stop:
                break
            _whitened(W, Jl, g, F, s // 2, B, FB, ga, Ha)
            if not _chol_solve(Ha, ga, x) or ga @ x < dec_tol:
                break
            Ad[:] = Ha
            for m in range(6):
                Ad[m, m] += lam * Ha[m, m]
            if not _chol_solve(Ad, ga, x):
                break
            for m in range(6):
                a_new[m] = a[m] - x[m]
            _pose_at(R_b, t_b, W, a_new, R_new, t_new, Jl_new)
            f_new = evaluate_full(R_new, t_new, smp, nz, bearings, g_new, F_new, Jb)
            if f_new < f:
                f = f_new
                a, a_new, R, R_new, t, t_new = a_new, a, R_new, R, t_new, t
                Jl, Jl_new, g, g_new, F, F_new = Jl_new, Jl, g_new, g, F_new, F
                lam = max(lam * 0.1, 1e-9)
            else:
                lam *= 10.0
        R_out[s], t_out[s], f_out[s] = R, t, f
    return R_out, t_out, f_out

def warm_up() -> None:
    """Compile (or load from the cache) the probe kernel on a tiny problem; a no-op without numba."""
    if not NUMBA:
        return
    p = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    # the argument types of estimation.laplace._profile_compiled
    _profile_kernel(profile_start(np.eye(3), np.ones(3), 0.0, np.eye(6)), 3.0, samples(p, p, np.full(4, 2.0), p,
                    np.ones(4)), noise_params(0.01, 0.0, 1.0, 0.09), True, profile_rule(1, 0.0, 1e-9, 1e-3))
