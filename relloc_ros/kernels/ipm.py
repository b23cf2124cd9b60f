"""Compiled (numba) twin of the iteration loop of :class:`relloc_ros.solvers.ipm.DenseSdp`.

The numpy loop spends much of an iteration of the 17 x 17 TOA SDP in call overhead (~25
small numpy / LAPACK calls). This kernel runs the same iteration in one compiled function:
the same HKM predictor-corrector, centering rule, stopping test, refinement and stall
handling (see the :mod:`relloc_ros.solvers.ipm` docstring), the same Schur complement products
(BLAS) and the same step-length eigenvalue (LAPACK ``dsyevr`` for the smallest eigenvalue
only, to the same absolute tolerance, called by symbol so that the kernel can be cached).
Its own small Cholesky / triangular routines differ from LAPACK's in rounding only, so the
iterates agree with the numpy loop's to the solver tolerance, not bit for bit
(``test/solvers/test_ipm.py::test_compiled_loop_matches_numpy_loop``).

numba is optional: ``DenseSdp`` runs this kernel when :func:`relloc_ros.kernels.use_compiled`
says so, else the numpy loop. :func:`warm_up` compiles it on a tiny SDP (called by
:func:`relloc_ros.kernels.warm_up`; the compiled code is cached per user).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from relloc_ros.kernels.cache import NUMBA, kernel
from relloc_ros.kernels.linalg import cho_solve, cholesky

if NUMBA:  # pragma: no branch
    import llvmlite.binding
    from numba import types
    from numba.extending import get_cython_function_address

__all__ = ["ipm_loop", "warm_up", "EXIT_MESSAGES", "SOLVED", "DIVERGED", "NO_PROGRESS", "LOST_PD", "SINGULAR",
           "MAX_ITER_REACHED"]

#: Exit codes of :func:`ipm_loop`.
SOLVED, DIVERGED, NO_PROGRESS, LOST_PD, SINGULAR, MAX_ITER_REACHED = range(6)
#: Messages of the exit codes other than SOLVED (as the numpy loop's).
EXIT_MESSAGES = {
    DIVERGED: "diverging iterates (infeasible or unbounded?)",
    NO_PROGRESS: "no progress on feasibility",
    LOST_PD: "lost positive definiteness",
    SINGULAR: "singular Schur complement",
    MAX_ITER_REACHED: "maximum iterations",
}


# LAPACK dsyevr (the routine the numpy loop calls through scipy.linalg.lapack), linked into compiled code by
# symbol name (an ExternalFunction, unlike a ctypes pointer, lets numba cache the kernel on disk)
if NUMBA:  # pragma: no branch
    llvmlite.binding.add_symbol(
        "relloc_ros_dsyevr", get_cython_function_address("scipy.linalg.cython_lapack", "dsyevr"))
    _dsyevr = types.ExternalFunction("relloc_ros_dsyevr", types.void(*([types.voidptr] * 21)))
_JOBZ_N, _RANGE_I, _UPLO_L = (np.array([ord(c)], dtype=np.uint8) for c in "NIL")


@kernel
def _lower_inverse(L):  # pragma: no cover - compiled
    """Inverse of a lower-triangular matrix (lower triangular)."""
    n = L.shape[0]
    Li = np.zeros((n, n))
    for j in range(n):
        Li[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, n):
            s = 0.0
            for k in range(j, i):
                s += L[i, k] * Li[k, j]
            Li[i, j] = -s / L[i, i]
    return Li


@kernel
def _step(lam_min, fraction):  # pragma: no cover - compiled
    """``min(1, fraction * a_max)`` with ``a_max = -1 / lam_min`` (as ``ipm._fraction``)."""
    return 1.0 if lam_min >= -fraction else -fraction / lam_min


@kernel
def _sym_neg_half_minus(T, X):  # pragma: no cover - compiled
    """``-(T + T^T) / 2 - X``."""
    return -0.5 * (T + T.T) - X


@kernel
def _schur(Q2, Qh, X, Zi):  # pragma: no cover - compiled
    """``M_ij = tr(Q_i X Q_j Z^-1) = <Q_i X, Z^-1 Q_j>``; Q2, Qh: the Q_i stacked vertically, horizontally."""
    n = X.shape[0]
    r = Q2.shape[0] // n
    P = np.dot(Q2, X).reshape(r, n * n)  # row i: vec(Q_i X)
    U = np.dot(Zi, Qh)  # (n, r n): block j = Z^-1 Q_j
    V = np.empty((n * n, r))
    for j in range(r):
        for i in range(n):
            for k in range(n):
                V[i * n + k, j] = U[i, j * n + k]
    return np.dot(P, V)


@kernel
def _min_eig(H, abstol, work, iwork):  # pragma: no cover - compiled
    """Smallest eigenvalue of the symmetric ``H`` (lower triangle read; overwritten) to ``abstol`` (LAPACK dsyevr)."""
    n = H.shape[0]
    ints = np.array([n, n, 1, 1, 0, 1, work.shape[0], iwork.shape[0], 0], dtype=np.int32)
    # n, lda, il, iu, m (out), ldz, lwork, liwork, info (out)
    dbl = np.array([0.0, 1.0, abstol])  # vl, vu (unused for range "I"), abstol
    w = np.empty(n)
    z = np.empty(1)
    isuppz = np.empty(2, dtype=np.int32)
    _dsyevr(_JOBZ_N.ctypes, _RANGE_I.ctypes, _UPLO_L.ctypes, ints[0:].ctypes, H.ctypes, ints[1:].ctypes,
            dbl[0:].ctypes, dbl[1:].ctypes, ints[2:].ctypes, ints[3:].ctypes, dbl[2:].ctypes, ints[4:].ctypes,
            w.ctypes, z.ctypes, ints[5:].ctypes, isuppz.ctypes, work.ctypes, ints[6:].ctypes, iwork.ctypes,
            ints[7:].ctypes, ints[8:].ctypes)
    return w[0] if ints[8] == 0 else np.nan


class ConstraintBasis(NamedTuple):
    """The orthonormalised constraints ``A(X) = b`` of a dense SDP: ``A`` (r, n^2) = vec rows, ``At`` its
    transpose, ``Q2`` (r n, n) the stacked ``Q_k``, ``Qh`` (n, r n) side by side, ``b`` (r,)."""

    A: np.ndarray
    At: np.ndarray
    Q2: np.ndarray
    Qh: np.ndarray
    b: np.ndarray


class IpmRule(NamedTuple):
    """The interior-point iteration's settings (:mod:`relloc_ros.solvers.ipm` names them) and LAPACK work sizes."""

    start: float
    fraction: float
    max_iter: int
    sigma_start: float
    sigma_min: float
    sigma_max: float
    diverged: float
    refine_gap: float
    refine_fraction: float
    stuck_iters: int
    abstol: float
    lwork: int
    liwork: int


@kernel
def ipm_loop(Dn, cons, tol, rule):  # pragma: no cover - compiled
    """The iterations of ``DenseSdp._ipm`` from ``X = Z = start I``, ``y = 0``.

    ``cons``: :class:`ConstraintBasis` of the problem, ``tol`` its tolerance, ``rule``: :class:`IpmRule`.
    Returns ``(code, X, y, it, gX, gZ, gy, g_it)``: the exit code (:data:`SOLVED` ...), the
    final iterate when solved, and the last iterate verified positive definite (for the
    caller's "AlmostSolved" test when the iterates stall).
    """
    A, At, Q2, Qh, b = cons.A, cons.At, cons.Q2, cons.Qh, cons.b
    start, fraction, max_iter, abstol = rule.start, rule.fraction, rule.max_iter, rule.abstol
    sigma_start, sigma_min, sigma_max = rule.sigma_start, rule.sigma_min, rule.sigma_max
    diverged, refine_gap, refine_fraction = rule.diverged, rule.refine_gap, rule.refine_fraction
    stuck_iters = rule.stuck_iters
    lwork, liwork = rule.lwork, rule.liwork
    n = Dn.shape[0]
    r = b.shape[0]
    work = np.empty(lwork)
    iwork = np.empty(liwork, dtype=np.int32)
    eye = np.eye(n)
    X = start * eye
    Z = start * eye
    y = np.zeros(r)
    S = Dn.copy()
    Rd = np.zeros((n, n))
    dual_feasible = False
    gX, gZ, gy, g_it = X, Z, y, 0
    tol_p = (tol * (1.0 + np.sqrt(np.dot(b, b)))) ** 2
    tol_d = (tol * (1.0 + np.sqrt(np.sum(Dn * Dn)))) ** 2
    ap = 0.0
    ad = 0.0
    stuck = 0
    for it in range(max_iter + 1):
        pobj = np.sum(Dn * X)
        dobj = np.dot(b, y)
        xz = np.sum(X * Z)
        if not dual_feasible:
            Rd = S - Z
        if not abs(pobj) + abs(dobj) + xz < diverged:
            return DIVERGED, X, y, it, gX, gZ, gy, g_it
        gap_tol = tol * (1.0 + abs(pobj) + abs(dobj))
        if xz <= gap_tol:
            rp = b - np.dot(A, X.ravel())
            if abs(pobj - dobj) <= gap_tol and np.dot(rp, rp) <= tol_p and (
                    dual_feasible or np.sum(Rd * Rd) <= tol_d):
                return SOLVED, X, y, it, gX, gZ, gy, g_it
            stuck += 1
            if stuck == stuck_iters:
                return NO_PROGRESS, X, y, it, gX, gZ, gy, g_it
        near_end = xz <= refine_gap * gap_tol
        if it == max_iter:
            break
        Lx, okx = cholesky(X)
        Lz, okz = cholesky(Z)
        if not (okx and okz):
            return LOST_PD, X, y, it, gX, gZ, gy, g_it
        gX, gZ, gy, g_it = X, Z, y, it
        Lxi = _lower_inverse(Lx)
        Lzi = _lower_inverse(Lz)
        Zi = np.dot(Lzi.T.copy(), Lzi)
        M = _schur(Q2, Qh, X, Zi)
        Mc, ok = cholesky(M)
        if not ok:  # numerically singular near the end: regularise once
            Mc, ok = cholesky(M + (1e-14 * np.trace(M) + 1e-300) * np.eye(r))
            if not ok:
                return SINGULAR, X, y, it, gX, gZ, gy, g_it
        rhs = b.copy() if dual_feasible else b + np.dot(A, np.dot(np.dot(X, Rd), Zi).ravel())
        # predictor (sigma = 0, E = 0)
        dy = cho_solve(Mc, rhs)
        Atdy = np.dot(At, dy).reshape(n, n)
        dZ = -Atdy if dual_feasible else Rd - Atdy
        W = np.dot(dZ, Zi)
        dX = _sym_neg_half_minus(np.dot(X, W), X)
        # corrector: E = (dX_aff dZ_aff - sigma mu I) Z^-1
        mu = xz / n
        sigma = sigma_start if it == 0 else min(sigma_max, max(sigma_min, (1.0 - min(ap, ad)) ** 2))
        E = np.dot(dX, W) - (sigma * mu) * Zi
        dy = cho_solve(Mc, rhs + np.dot(A, E.ravel()))
        Atdy = np.dot(At, dy).reshape(n, n)
        dZ = -Atdy if dual_feasible else Rd - Atdy
        dX = _sym_neg_half_minus(np.dot(np.dot(X, dZ), Zi) + E, X)
        if near_end:  # one refinement of A(dX) = rp against the Schur solve's error
            res = b - np.dot(A, (X + dX).ravel())
            if np.dot(res, res) > refine_fraction * tol_p:
                ddy = cho_solve(Mc, res)
                dAt = np.dot(At, ddy).reshape(n, n)
                dy = dy + ddy
                Atdy = Atdy + dAt
                dZ = dZ - dAt
                T = np.dot(np.dot(X, dAt), Zi)
                dX = dX + 0.5 * (T + T.T)
        # step lengths from the smallest eigenvalues of L^-1 dX L^-T and L_z^-1 dZ L_z^-T
        Hx = np.dot(np.dot(Lxi, dX), Lxi.T.copy())
        Hz = np.dot(np.dot(Lzi, dZ), Lzi.T.copy())
        ap = _step(_min_eig(Hx, abstol, work, iwork), fraction)
        ad = _step(_min_eig(Hz, abstol, work, iwork), fraction)
        if not (ap > 0.0 and ad > 0.0):  # dsyevr failed (NaN)
            return LOST_PD, X, y, it, gX, gZ, gy, g_it
        X = X + ap * dX
        y = y + ad * dy
        if dual_feasible:
            Z = Z - ad * Atdy
        else:
            S = S - ad * Atdy
            dual_feasible = ad == 1.0  # then A^T y + Z = Dn holds: keep it exactly from here on
            Z = S if dual_feasible else Z + ad * dZ
    return MAX_ITER_REACHED, X, y, max_iter, gX, gZ, gy, g_it


def warm_up() -> None:
    """Compile (or load from the cache) the kernel on a tiny SDP; a no-op without numba."""
    if not NUMBA:
        return
    from scipy.linalg import lapack

    n = 2
    Q = (np.eye(n) / np.sqrt(2.0))[None]  # one orthonormalised constraint: trace(X) = 1
    A = np.ascontiguousarray(Q.reshape(1, n * n))
    lwork, liwork, _ = lapack.dsyevr_lwork(n)
    # the argument types of solvers.ipm.DenseSdp._ipm_compiled
    cons = ConstraintBasis(A, np.ascontiguousarray(A.T), np.ascontiguousarray(Q.reshape(n, n)),
                           np.ascontiguousarray(Q.transpose(1, 0, 2).reshape(n, n)), np.array([1.0 / np.sqrt(2.0)]))
    ipm_loop(np.diag([1.0, 0.5]), cons, 1e-9,
             IpmRule(0.5, 0.95, 60, 0.1, 0.03, 0.5, 1e12, 1e3, 0.01, 5, 0.0047, int(lwork), int(liwork)))
