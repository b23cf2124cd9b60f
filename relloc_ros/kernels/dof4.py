"""Compiled (numba) twin of the 4-DoF Levenberg-Marquardt (:func:`relloc_ros.estimation.dof4.lm_4dof`).

:func:`lm4` runs the same iteration as the numpy :func:`relloc_ros.estimation.dof4.lm_4dof` (Fisher scoring, the
damping ``lam * (diag F + 1e-12 max(max diag F, 1))``, x10 on a rejected step, /10 (floor 1e-9) on an
accepted one, stop when the Newton decrement ``g^T (F + 1e-12 max diag F I)^-1 g`` falls below ``tol``,
when the damping exceeds 1e8, or after ``max_iter``) on the model of :class:`relloc_ros.estimation.dof4.Likelihood4`
(yaw, t, optional bias, optional odometry scale / drift parameters, Gaussian priors), in compiled loops
over the samples. The numpy code stays the reference; :func:`relloc_ros.kernels.use_compiled` decides which runs.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from relloc_ros.kernels.cache import NUMBA, kernel
from relloc_ros.kernels.inputs import lm_stop
from relloc_ros.kernels.linalg import cho_solve, cholesky

__all__ = ["Model4", "closed_form4", "lm4", "lm4_batch", "model4", "profile_starts4", "warm_up"]


class Model4(NamedTuple):
    """The 4-DoF range model of :class:`relloc_ros.estimation.dof4.Likelihood4`: antenna positions ``q1``, ``q2``
    (N, 3) m, the odometry correction directions ``D1``, ``E1``, ``D2``, ``E2`` (N, 3) (zeros without an odometry
    model), ranges ``d`` (N,) m, weights ``wv`` = 1 / variance (N,), ``bias`` (a range-bias parameter), ``nuis``
    (the odometry parameters), the Gaussian priors' parameter indices, means and informations."""

    q1: np.ndarray
    q2: np.ndarray
    D1: np.ndarray
    E1: np.ndarray
    D2: np.ndarray
    E2: np.ndarray
    d: np.ndarray
    wv: np.ndarray
    bias: bool
    nuis: bool
    pidx: np.ndarray
    pmean: np.ndarray
    pinfo: np.ndarray


@kernel
def _eval4(x, m):  # pragma: no cover - compiled
    """NLL, gradient and Fisher information of the 4-DoF range model ``m`` (:class:`Model4`; priors included)."""
    q1, q2, D1, E1, D2, E2, d, wv = m.q1, m.q2, m.D1, m.E1, m.D2, m.E2, m.d, m.wv
    bias, nuis, pidx, pmean, pinfo = m.bias, m.nuis, m.pidx, m.pmean, m.pinfo
    p = x.shape[0]
    c, s = np.cos(x[0]), np.sin(x[0])
    nb = 5 if bias else 4
    b = x[4] if bias else 0.0
    k1 = w1 = k2 = w2 = 0.0
    if nuis:
        k1, w1, k2, w2 = x[nb], x[nb + 1], x[nb + 2], x[nb + 3]
    f = 0.0
    g = np.zeros(p)
    F = np.zeros((p, p))
    J = np.zeros(p)
    for n in range(d.shape[0]):
        a1x = q1[n, 0] + k1 * D1[n, 0] + w1 * E1[n, 0]
        a1y = q1[n, 1] + k1 * D1[n, 1] + w1 * E1[n, 1]
        a1z = q1[n, 2] + k1 * D1[n, 2] + w1 * E1[n, 2]
        a2x = q2[n, 0] + k2 * D2[n, 0] + w2 * E2[n, 0]
        a2y = q2[n, 1] + k2 * D2[n, 1] + w2 * E2[n, 1]
        a2z = q2[n, 2] + k2 * D2[n, 2] + w2 * E2[n, 2]
        r0, r1 = c * a2x - s * a2y, s * a2x + c * a2y
        g0, g1, g2 = r0 + x[1] - a1x, r1 + x[2] - a1y, a2z + x[3] - a1z
        r = np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
        h0, h1, h2 = g0 / r, g1 / r, g2 / r
        J[0] = h1 * r0 - h0 * r1
        J[1], J[2], J[3] = h0, h1, h2
        if bias:
            J[4] = 1.0
        if nuis:
            J[nb] = -(h0 * D1[n, 0] + h1 * D1[n, 1] + h2 * D1[n, 2])
            J[nb + 1] = -(h0 * E1[n, 0] + h1 * E1[n, 1] + h2 * E1[n, 2])
            J[nb + 2] = (h0 * (c * D2[n, 0] - s * D2[n, 1]) + h1 * (s * D2[n, 0] + c * D2[n, 1])
                         + h2 * D2[n, 2])
            J[nb + 3] = (h0 * (c * E2[n, 0] - s * E2[n, 1]) + h1 * (s * E2[n, 0] + c * E2[n, 1])
                         + h2 * E2[n, 2])
        e = d[n] - r - b
        we = wv[n] * e
        f += 0.5 * e * we
        for i in range(p):
            g[i] -= J[i] * we
            wi = wv[n] * J[i]
            for j in range(i + 1):
                F[i, j] += wi * J[j]
    for i in range(p):
        for j in range(i):
            F[j, i] = F[i, j]
    for k in range(pidx.shape[0]):
        i = pidx[k]
        dz = x[i] - pmean[k]
        f += 0.5 * dz * dz * pinfo[k]
        g[i] += dz * pinfo[k]
        F[i, i] += pinfo[k]
    return f, g, F


@kernel
def _spd_solve(A, b):  # pragma: no cover - compiled
    """``A x = b`` by Cholesky (the Fisher systems are positive definite), LAPACK when it is not."""
    L, ok = cholesky(A)
    if ok:
        return cho_solve(L, b)
    return np.linalg.solve(A, b)


@kernel
def lm4(x0, model, fixed_yaw, stop):  # pragma: no cover - compiled
    """Levenberg-Marquardt from ``x0`` on ``model`` (:class:`Model4`), ``stop``:
    :class:`relloc_ros.kernels.inputs.LmStop`: ``x``, NLL, Fisher information, converged (see the module docstring)."""
    max_iter, tol = stop.max_iter, stop.tol
    x = x0.copy()
    p = x.shape[0]
    f, g, F = _eval4(x, model)
    first = 1 if fixed_yaw else 0
    m = p - first
    lam = 1e-6
    conv = False
    for _ in range(max_iter):
        Ff = np.ascontiguousarray(F[first:, first:])
        gf = g[first:].copy()
        dmax = 0.0
        for i in range(m):
            dmax = max(dmax, Ff[i, i])
        ridge = Ff.copy()
        damped = Ff.copy()
        for i in range(m):
            ridge[i, i] += 1e-12 * dmax
            damped[i, i] += lam * (Ff[i, i] + 1e-12 * max(dmax, 1.0))
        sol = _spd_solve(ridge, gf)
        dec = 0.0
        for i in range(m):
            dec += gf[i] * sol[i]
        if not np.isfinite(dec):
            break
        if dec < tol:
            conv = True
            break
        step = -_spd_solve(damped, gf)
        xn = x.copy()
        for i in range(m):
            xn[first + i] += step[i]
        fn, gn, Fn = _eval4(xn, model)
        if fn <= f:
            x, f, g, F = xn, fn, gn, Fn
            lam = max(lam * 0.1, 1e-9)
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    x[0] = (x[0] + np.pi) % (2 * np.pi) - np.pi
    return x, f, F, conv


@kernel
def lm4_batch(X0, model, stop):  # pragma: no cover - compiled
    """:func:`lm4` from every row of ``X0`` (K, p): answers (K, p) and NLLs (K,)."""
    X = np.empty_like(X0)
    f = np.empty(X0.shape[0])
    for k in range(X0.shape[0]):
        x, fk, _, _ = lm4(X0[k].copy(), model, False, stop)
        X[k] = x
        f[k] = fk
    return X, f


@kernel
def profile_starts4(model, yaws, tz_free, tz0):  # pragma: no cover - compiled
    """Starts at each yaw of ``yaws`` from the weighted squared-range least squares, and their pose-only NLLs.

    The compiled twin of :func:`relloc_ros.estimation.dof4._profile_starts` followed by the NLL of
    :func:`relloc_ros.estimation.dof4._evaluate_batch`: unknowns ``(tx, ty[, tz], tau[, b])``, weights
    ``wv / (4 d^2)``, ridge 1e-9; ``model`` a pose-only :class:`Model4`. Returns ``X`` (K, 4 or 5) and NLLs (K,).
    """
    q1, q2, d, wv, bias = model.q1, model.q2, model.d, model.wv, model.bias
    K = yaws.shape[0]
    n = d.shape[0]
    m = 3 + (1 if tz_free else 0) + (1 if bias else 0)
    p = 5 if bias else 4
    X = np.empty((K, p))
    f = np.empty(K)
    row = np.zeros(m)
    for k in range(K):
        c, s = np.cos(yaws[k]), np.sin(yaws[k])
        N = np.zeros((m, m))
        rhs = np.zeros(m)
        for i in range(n):
            D0 = c * q2[i, 0] - s * q2[i, 1] - q1[i, 0]
            D1 = s * q2[i, 0] + c * q2[i, 1] - q1[i, 1]
            D2 = q2[i, 2] - q1[i, 2]
            h = d[i] * d[i] - (D0 * D0 + D1 * D1 + D2 * D2)
            j = 0
            row[j] = 2 * D0
            row[j + 1] = 2 * D1
            j = 2
            if tz_free:
                row[j] = 2 * D2
                j += 1
            else:
                h -= 2 * D2 * tz0 + tz0 * tz0
            row[j] = 1.0
            j += 1
            if bias:
                row[j] = 2 * d[i]
            wt = wv[i] / (4 * d[i] * d[i])
            for a in range(m):
                rhs[a] += row[a] * wt * h
                for b in range(m):
                    N[a, b] += row[a] * wt * row[b]
        for a in range(m):
            N[a, a] += 1e-9
        z = _spd_solve(N, rhs)
        X[k, 0] = yaws[k]
        X[k, 1] = z[0]
        X[k, 2] = z[1]
        X[k, 3] = z[2] if tz_free else tz0
        if bias:
            X[k, 4] = z[m - 1]
        f[k] = _eval4(X[k].copy(), model)[0]
    return X, f


def model4(q1: np.ndarray, q2: np.ndarray, D1: np.ndarray, E1: np.ndarray, D2: np.ndarray, E2: np.ndarray,
           d: np.ndarray, wv: np.ndarray, bias: bool, nuis: bool, pidx: np.ndarray, pmean: np.ndarray,
           pinfo: np.ndarray) -> Model4:
    """:class:`Model4` with C-ordered float64 arrays, int64 prior indices and Python bools."""
    c = np.ascontiguousarray
    return Model4(c(q1, dtype=float), c(q2, dtype=float), c(D1, dtype=float), c(E1, dtype=float), c(D2, dtype=float),
                  c(E2, dtype=float), c(d, dtype=float), c(wv, dtype=float), bool(bias), bool(nuis),
                  c(pidx, dtype=np.int64), c(pmean, dtype=float), c(pinfo, dtype=float))



@kernel
def _circle_min(H, g, grid_cs):  # pragma: no cover - compiled
    """:func:`relloc_ros.estimation.dof4._circle_min`: the global minimiser of ``x^T H x - 2 g^T x`` on ``|x| = 1``
    among the secular quartic's real roots and the fallback grid ``grid_cs`` (k, 2)."""
    ev, V = np.linalg.eigh(0.5 * (H + H.T))
    h1, h2 = ev[0], ev[1]
    a1 = V[0, 0] * g[0] + V[1, 0] * g[1]
    a2 = V[0, 1] * g[0] + V[1, 1] * g[1]
    A1, A2 = a1 * a1, a2 * a2
    c3 = 2.0 * (h1 + h2)
    c2 = A1 + A2 - h1 * h1 - h2 * h2 - 4.0 * h1 * h2
    c1 = -2.0 * (A1 * h2 + A2 * h1) + 2.0 * h1 * h2 * (h1 + h2)
    c0 = A1 * h2 * h2 + A2 * h1 * h1 - h1 * h1 * h2 * h2
    X = np.empty((grid_cs.shape[0] + 4, 2))
    X[:grid_cs.shape[0]] = grid_cs
    k = grid_cs.shape[0]
    if np.isfinite(c0 + c1 + c2 + c3):
        comp = np.array([[c3, c2, c1, c0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
        roots = np.linalg.eigvals(comp.astype(np.complex128))
        for lam in roots:
            lr = lam.real
            if abs(lam.imag) > 1e-9 * (1 + abs(lr)):
                continue
            y1 = a1 / (h1 - lr) if h1 != lr else 0.0
            y2 = a2 / (h2 - lr) if h2 != lr else 0.0
            ny = np.hypot(y1, y2)
            if ny > 0 and np.isfinite(ny):
                X[k, 0] = V[0, 0] * (y1 / ny) + V[0, 1] * (y2 / ny)
                X[k, 1] = V[1, 0] * (y1 / ny) + V[1, 1] * (y2 / ny)
                k += 1
    best, arg = np.inf, 0
    for i in range(k):
        x0, x1 = X[i, 0], X[i, 1]
        cost = (x0 * H[0, 0] + x1 * H[1, 0]) * x0 + (x0 * H[0, 1] + x1 * H[1, 1]) * x1 - 2 * (x0 * g[0] + x1 * g[1])
        if cost < best:  # the first of equal costs, as numpy's argmin
            best, arg = cost, i
    return X[arg].copy()


@kernel
def closed_form4(q1, q2, d, var_m2, tz_free, tz_prior, bias, length_m, grid_cs):  # pragma: no cover - compiled
    """:func:`relloc_ros.estimation.dof4.closed_form_4dof`: ``(x, gap)``, ``x = (yaw, t[, b])``; ``tz_prior``
    is used when ``not tz_free``."""
    n = d.shape[0]
    ncol = 5 + (1 if tz_free else 0) + (1 if bias else 0)
    A = np.empty((n, ncol))
    B = np.empty((n, 2))
    h = np.empty(n)
    for i in range(n):
        sw = 1.0 / np.sqrt(4 * d[i] * d[i] * var_m2[i])
        hi = d[i] * d[i] - (q1[i, 0] ** 2 + q1[i, 1] ** 2 + q1[i, 2] ** 2) - (q2[i, 0] ** 2 + q2[i, 1] ** 2
                                                                            + q2[i, 2] ** 2) + 2 * q1[i, 2] * q2[i, 2]
        dz = 2 * (q2[i, 2] - q1[i, 2])
        A[i, 0], A[i, 1], A[i, 2] = 1.0, 2 * q2[i, 0], 2 * q2[i, 1]
        c = 3
        if tz_free:
            A[i, c] = dz
            c += 1
        else:
            hi = hi - dz * tz_prior
        A[i, c], A[i, c + 1] = -2 * q1[i, 0], -2 * q1[i, 1]
        if bias:
            A[i, c + 2] = 2 * d[i]
        m = q1[i, 0] * q2[i, 0] + q1[i, 1] * q2[i, 1]
        kk = q1[i, 1] * q2[i, 0] - q1[i, 0] * q2[i, 1]
        B[i, 0], B[i, 1] = -2 * m * sw, -2 * kk * sw
        for j in range(ncol):
            A[i, j] *= sw
        h[i] = hi * sw
    scale = np.sqrt((A * A).sum(axis=0))
    for j in range(ncol):
        if scale[j] == 0:
            scale[j] = 1.0
    An = A / scale
    U, sv, Vt = np.linalg.svd(An, full_matrices=False)
    keep = sv > 1e-10 * sv[0]
    U, sv, Vt = np.ascontiguousarray(U[:, keep]), sv[keep], np.ascontiguousarray(Vt[keep])
    Ut = np.ascontiguousarray(U.T)
    M = B - np.dot(U, np.dot(Ut, B))
    f = h - np.dot(U, np.dot(Ut, h))
    Mt = np.ascontiguousarray(M.T)
    cs = _circle_min(np.dot(Mt, M), np.dot(Mt, f), grid_cs)
    z = np.dot(np.ascontiguousarray(Vt.T), np.dot(Ut, h - np.dot(B, cs)) / sv) / scale
    itx = 4 if tz_free else 3
    tz = z[3] if tz_free else tz_prior
    x = np.empty(5 if bias else 4)
    x[0], x[1], x[2], x[3] = np.arctan2(cs[1], cs[0]), z[itx], z[itx + 1], tz
    if bias:
        x[4] = z[itx + 2]
    L = max(length_m, 1e-9)
    gap = abs(np.hypot(z[1], z[2]) - np.hypot(z[itx], z[itx + 1])) / L
    return x, gap


def warm_up() -> None:
    """Compile (or load from the cache) the kernel on a tiny problem; a no-op without numba."""
    if not NUMBA:
        return
    q = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.5]])
    z = np.zeros_like(q)
    one = (np.array([3]), np.array([0.0]), np.array([1.0]))
    for bias, nuis, p in ((False, False, 4), (True, True, 9)):
        lm4(np.r_[0.1, 2.0, 1.0, 0.0, np.zeros(p - 4)], model4(q, q, z, z, z, z, np.full(4, 2.0), np.ones(4), bias,
            nuis, *one), False, lm_stop(2, 1e-9))
    m = model4(q, q, z, z, z, z, np.full(4, 2.0), np.ones(4), False, False, *one)
    lm4_batch(np.array([[0.1, 2.0, 1.0, 0.0]]), m, lm_stop(2, 1e-9))
    for tz_free, bias in ((False, False), (True, True), (False, True), (True, False)):
        profile_starts4(model4(q, q + np.array([3.0, 0.0, 0.0]), z, z, z, z, np.full(4, 3.0), np.ones(4), bias, False,
                               *one), np.array([0.0, 1.0]), tz_free, 0.0)
        closed_form4(q, q + np.array([3.0, 0.0, 0.0]), np.full(4, 3.0), np.ones(4), tz_free, 0.0, bias, 1.0,
                     np.array([[1.0, 0.0], [0.0, 1.0]]))
