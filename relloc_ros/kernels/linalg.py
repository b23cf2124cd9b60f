"""Compiled small dense linear algebra and SO(3) maps shared by the kernels: Cholesky, triangular and
general solves, the left exponential."""

from __future__ import annotations

import numpy as np

from relloc_ros.kernels.cache import kernel

__all__ = [
    "cholesky",
    "cho_solve",
    "hat",
]


@kernel
def hat(v):  # pragma: no cover - compiled
    """The skew matrix ``[v]x`` of a 3-vector (:func:`relloc_ros.core.so3.hat`)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@kernel
def _mirror_lower(F):  # pragma: no cover - compiled
    """Copy the lower triangle of the 6 x 6 ``F`` to the upper one."""
    for a in range(6):
        for b in range(a):
            F[b, a] = F[a, b]

@kernel
def cholesky(A):  # pragma: no cover - compiled
    """``(L, ok)``: lower Cholesky factor of a small symmetric matrix (its lower triangle ``A``); ok False if not PD."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:  # also NaN
            return L, False
        ljj = np.sqrt(s)
        L[j, j] = ljj
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / ljj
    return L, True

@kernel
def cho_solve(L, b):  # pragma: no cover - compiled
    """Solve ``L L^T x = b``."""
    n = L.shape[0]
    z = np.empty(n)
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * z[k]
        z[i] = s / L[i, i]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        s = z[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x

@kernel
def _solve(A, b):  # pragma: no cover - compiled
    """``A x = b`` for the 6 x 6 systems: Cholesky, LU when not positive definite; inf when singular."""
    L, ok = cholesky(A)
    if not ok:
        if np.linalg.matrix_rank(A) < A.shape[0]:
            return np.full(A.shape[0], np.inf)
        return np.linalg.solve(A, b)
    return cho_solve(L, b)

@kernel
def _exp_left(w):  # pragma: no cover - compiled
    """Rodrigues ``exp([w]x)`` (w in rad): the formula and branches of :func:`relloc_ros.core.so3.exp_left`.

    ``|w|^2`` is summed left to right like :func:`relloc_ros.core.so3.exp_left_batch` (the LM
    twin's reference); :func:`polish_toa_gn` takes ``|w|`` from a BLAS dot as ``exp_left`` does.
    """
    return _exp_left_th(w, np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]))

@kernel
def _all_finite(a):  # pragma: no cover - compiled
    """True when every entry of the array is finite."""
    for v in a.ravel():
        if not np.isfinite(v):
            return False
    return True

@kernel
def _exp_left_th(w, th):  # pragma: no cover - compiled
    """Rodrigues ``exp([w]x)`` given ``th = |w|`` (rad): the formula and branches of ``geometry.exp_left``."""
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-8:
        return np.eye(3) + K + np.dot(0.5 * K, K)
    return np.eye(3) + (np.sin(th) / th) * K + ((1.0 - np.cos(th)) / th**2) * np.dot(K, K)

@kernel
def _solve_n(A, b):  # pragma: no cover - compiled
    """``A x = b`` (small, possibly indefinite) by LU with partial pivoting (LAPACK gesv); inf when singular."""
    try:
        return np.linalg.solve(A, b)
    except Exception:  # numpy's LinAlgError: exactly singular
        return np.full(A.shape[0], np.inf)
