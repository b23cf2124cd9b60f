"""Compiled (numba) twins of the TOA-only hot loops; the numpy code they mirror stays the reference.

* :func:`lm_toa_batch`: :func:`relloc_ros.refine.refine_batch` for the TOA-only likelihood.
  The candidate search refines 17 starts for up to 25 Levenberg-Marquardt iterations;
  vectorised numpy spends that time in call overhead (~0.2 ms per iteration of the
  batch). This kernel runs the same iteration start by start in compiled loops:
  measured 0.50 ms against 4.7 ms for 17 grid starts x 25 iterations on s3 (N = 25),
  NLLs equal to 1e-12. Same algorithm as :func:`relloc_ros.refine.refine`: Fisher scoring
  with the damping ``lam * (diag F + 1e-12 max(max diag F, 1))``, x10 on a rejected step,
  /10 (floor 1e-9) on an accepted one, stop when the Newton decrement
  ``g^T (F + 1e-12 max diag F I)^-1 g`` falls below ``tol``, when the damping exceeds 1e8,
  or after ``max_iter``. Ranges only (``with_bearings=False``).
* :func:`grid_range_cost`: the range NLL of every rotation-grid pose
  (:func:`relloc_ros.ambiguity._grid_cost` without bearings).
* :func:`polish_cwls`: :func:`relloc_ros.joint._polish` (Riemannian Newton on the joint 17 x 17
  and the reduced 10 x 10 TOA-AOA CWLS; equal to rounding, ~1e-8 in the pose).
* :func:`polish_toa_gn`: :func:`relloc_ros.sdr.polish_toa` (damped Gauss-Newton on the CWLS
  cost of the lifted TOA rows, same damping, acceptance and stop rules, same iterations;
  its products through BLAS like numpy's ``@``, the 6 x 6 step by :func:`_solve`). At the
  bottom of the basin the steps (~1e-8) change the cost by less than its rounding, so
  which of them are accepted is decided by rounding: the answer equals the numpy path's
  to ~1e-8 of the length scale (measured up to 5e-8), not bit for bit. 18 against 244 us
  per s3 window.
* :func:`diverse_picks`: the greedy diverse pick of :func:`relloc_ros.ambiguity.grid_starts_toa`
  (the same picks; 3 against 100 us).

Every twin agrees with its numpy reference to rounding-level tolerances, not bit for bit:
loops sum in another order than BLAS, and that order differs between CPUs and BLAS builds.
The rules downstream (statuses, path choices) are made robust to such differences; the
agreement of the two back ends is checked by ``scripts/check_backends.py`` and the tests.

A kernel that meets a non-finite input or a zero pivot reports failure and the caller
reruns the numpy path, which then behaves as it always did.

numba is optional, and whether a caller runs a twin is decided by
:func:`relloc_ros.kernels.use_compiled` alone (back end, compile state; :mod:`relloc_ros.kernels`).
The compiled code is cached per user (:mod:`relloc_ros.kernels.cache`).
This module imports numpy and the kernel cache only (sdr, ambiguity and refine import it).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "lm_toa_batch",
    "lm_batch",
    "evaluate_full",
    "grid_range_cost",
    "polish_toa_gn",
    "polish_cwls",
    "diverse_picks",
    "warm_up",
    "cholesky",
    "cho_solve",
]

from .kernels.cache import NUMBA, kernel


@kernel
def _add_range_term(g, F, J, dn, wd):  # pragma: no cover - compiled
    """One range sample: ``g += J dnll/dr``, lower triangle of ``F += wd J J^T`` (J over (dtheta, t))."""
    for a in range(6):
        g[a] += J[a] * dn
        wa = wd * J[a]
        for b in range(a + 1):
            F[a, b] += wa * J[b]


@kernel
def _mirror_lower(F):  # pragma: no cover - compiled
    """Copy the lower triangle of the 6 x 6 ``F`` to the upper one."""
    for a in range(6):
        for b in range(a):
            F[b, a] = F[a, b]


@kernel
def _evaluate(R, t, p1, p2, d, kappa, mu, d_ref):  # pragma: no cover - compiled
    """NLL, gradient (6) and Fisher information (6 x 6) of the ranges, over (dtheta left, t)."""
    f = 0.0
    g = np.zeros(6)
    F = np.zeros((6, 6))
    J = np.empty(6)
    for i in range(d.shape[0]):
        x, y, z = p2[i, 0], p2[i, 1], p2[i, 2]
        r0 = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z
        r1 = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z
        r2 = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z
        g0, g1, g2 = r0 + t[0] - p1[i, 0], r1 + t[1] - p1[i, 1], r2 + t[2] - p1[i, 2]
        r = np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
        h0, h1, h2 = g0 / r, g1 / r, g2 / r
        v = kappa * (r / d_ref) ** mu if mu != 0.0 else kappa
        rel = mu / r
        e = d[i] - r
        f += 0.5 * e * e / v + 0.5 * np.log(v)
        dn = -e / v - 0.5 * e * e / v * rel + 0.5 * rel
        wd = 1.0 / v + 0.5 * rel * rel
        J[0], J[1], J[2] = r1 * h2 - r2 * h1, r2 * h0 - r0 * h2, r0 * h1 - r1 * h0  # (R p2) x gh
        J[3], J[4], J[5] = h0, h1, h2
        _add_range_term(g, F, J, dn, wd)
    _mirror_lower(F)
    return f, g, F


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
    """Rodrigues ``exp([w]x)`` (w in rad): the formula and branches of :func:`relloc_ros.geometry.exp_left`.

    ``|w|^2`` is summed left to right like :func:`relloc_ros.refine.exp_left_batch` (the LM
    twin's reference); :func:`polish_toa_gn` takes ``|w|`` from a BLAS dot as ``exp_left`` does.
    """
    return _exp_left_th(w, np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]))


@kernel
def evaluate_full(R, t, p1, p2, d, u, bw, kappa, mu, d_ref, eta2, bearings, g, F, Jb):  # pragma: no cover
    """NLL of :class:`relloc_ros.refine.Likelihood`; its left gradient into ``g`` (6), Fisher information into ``F``.

    ``Jb`` (3, 6) is scratch space.
    The variance through its logarithm, ``log v = log kappa + mu log(r / d_ref)`` (one ``log``
    and one ``exp`` per sample, none when ``mu = 0``).
    """
    f = 0.0
    g[:] = 0.0
    F[:] = 0.0
    logk, log_dref, log_eta2 = np.log(kappa), np.log(d_ref), np.log(eta2) if bearings else 0.0
    for i in range(d.shape[0]):
        q0 = R[0, 0] * p2[i, 0] + R[0, 1] * p2[i, 1] + R[0, 2] * p2[i, 2]
        q1 = R[1, 0] * p2[i, 0] + R[1, 1] * p2[i, 1] + R[1, 2] * p2[i, 2]
        q2 = R[2, 0] * p2[i, 0] + R[2, 1] * p2[i, 1] + R[2, 2] * p2[i, 2]
        g0, g1, g2 = q0 + t[0] - p1[i, 0], q1 + t[1] - p1[i, 1], q2 + t[2] - p1[i, 2]
        r = np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
        ir = 1.0 / r
        h0, h1, h2 = g0 * ir, g1 * ir, g2 * ir
        if mu == 0.0:
            logv, iv, rel = logk, 1.0 / kappa, 0.0
        else:
            logv = logk + mu * (np.log(r) - log_dref)
            iv, rel = np.exp(-logv), mu * ir
        e = d[i] - r
        ee = e * e * iv
        f += 0.5 * (ee + logv)
        dn = -e * iv - 0.5 * ee * rel + 0.5 * rel
        wd = iv + 0.5 * rel * rel
        J = (q1 * h2 - q2 * h1, q2 * h0 - q0 * h2, q0 * h1 - q1 * h0, h0, h1, h2)  # ((R p2) x gh, gh)
        if bearings and bw[i] > 0.0:
            u0 = R[0, 0] * u[i, 0] + R[0, 1] * u[i, 1] + R[0, 2] * u[i, 2]
            u1 = R[1, 0] * u[i, 0] + R[1, 1] * u[i, 1] + R[1, 2] * u[i, 2]
            u2 = R[2, 0] * u[i, 0] + R[2, 1] * u[i, 1] + R[2, 2] * u[i, 2]
            c0, c1, c2 = h1 * u2 - h2 * u1, h2 * u0 - h0 * u2, h0 * u1 - h1 * u0  # gh x (R u)
            s = bw[i] * iv / eta2  # bw / vq
            cc = c0 * c0 + c1 * c1 + c2 * c2
            f += 0.5 * s * cc + bw[i] * (log_eta2 + logv)
            dn += bw[i] * (1.0 - 0.5 * cc * iv / eta2) * rel
            wd += bw[i] * rel * rel
            # R du0 = Jb dparam, Jb = [[gh]x - ([q]x - gh (gh x q)^T) / r, (I - gh gh^T) / r]
            hh = (h0, h1, h2)
            xx = (h1 * q2 - h2 * q1, h2 * q0 - h0 * q2, h0 * q1 - h1 * q0)
            Hh = ((0.0, -h2, h1), (h2, 0.0, -h0), (-h1, h0, 0.0))
            Hq = ((0.0, -q2, q1), (q2, 0.0, -q0), (-q1, q0, 0.0))
            for a in range(3):
                for b in range(3):
                    Jb[a, b] = Hh[a][b] - (Hq[a][b] - hh[a] * xx[b]) * ir
                    Jb[a, 3 + b] = ((1.0 if a == b else 0.0) - hh[a] * hh[b]) * ir
            w0, w1, w2 = c1 * u2 - c2 * u1, c2 * u0 - c0 * u2, c0 * u1 - c1 * u0  # c x (R u)
            for a in range(6):
                g[a] -= s * (w0 * Jb[0, a] + w1 * Jb[1, a] + w2 * Jb[2, a])
                for b in range(a + 1):
                    F[a, b] += s * (Jb[0, a] * Jb[0, b] + Jb[1, a] * Jb[1, b] + Jb[2, a] * Jb[2, b])
        _add_range_term(g, F, J, dn, wd)
    _mirror_lower(F)
    return f



@kernel
def _evaluate_any(full, R, t, p1, p2, d, u, bw, kappa, mu, d_ref, eta2, bearings):  # pragma: no cover - compiled
    """``(nll, g, F)`` of the TOA-only kernel (``full`` False) or of :func:`evaluate_full`."""
    if not full:
        return _evaluate(R, t, p1, p2, d, kappa, mu, d_ref)
    g, F, Jb = np.empty(6), np.empty((6, 6)), np.empty((3, 6))
    f = evaluate_full(R, t, p1, p2, d, u, bw, kappa, mu, d_ref, eta2, bearings, g, F, Jb)
    return f, g, F


@kernel
def lm_batch(Rs, ts, p1, p2, d, u, bw, kappa, mu, d_ref, eta2, bearings, full, max_iter, tol):  # pragma: no cover
    """Refine every start ``(Rs[k], ts[k])`` (rotations already on SO(3)) on the NLL.

    ``full`` False: the TOA-only kernel :func:`_evaluate` (ranges; ``u``, ``bw``, ``eta2``,
    ``bearings`` unused); True: :func:`evaluate_full` (ranges and, when ``bearings``, the
    bearings with weights ``bw``). Returns ``(Rs, ts, nll, decrement, accepted, fisher_left)``.
    """
    k = Rs.shape[0]
    R_out, t_out = Rs.copy(), ts.copy()
    f_out, dec_out = np.zeros(k), np.zeros(k)
    acc_out = np.zeros(k, np.int64)
    F_out = np.zeros((k, 6, 6))
    for s in range(k):
        R, t = Rs[s].copy(), ts[s].copy()
        f, g, F = _evaluate_any(full, R, t, p1, p2, d, u, bw, kappa, mu, d_ref, eta2, bearings)
        lam, accepted, dec = 1e-6, 0, np.inf
        for _ in range(max_iter):
            mx = -np.inf
            for a in range(6):
                mx = max(mx, F[a, a])
            A = F.copy()
            for a in range(6):
                A[a, a] += 1e-12 * mx
            dec = g @ _solve(A, g)
            if not np.isfinite(dec):
                dec = np.inf
            if dec < tol:
                break
            A = F.copy()
            for a in range(6):
                A[a, a] += lam * (F[a, a] + 1e-12 * max(mx, 1.0))
            step = -_solve(A, g)
            ok = np.all(np.isfinite(step))
            R_new, t_new, f_new, g_new, F_new = R, t, f, g, F
            if ok:
                R_new = _exp_left(step[:3]) @ R
                t_new = t + step[3:]
                f_new, g_new, F_new = _evaluate_any(full, R_new, t_new, p1, p2, d, u, bw, kappa, mu, d_ref, eta2,
                                                    bearings)
                ok = f_new <= f
            if ok:
                R, t, f, g, F = R_new, t_new, f_new, g_new, F_new
                accepted += 1
                lam = max(lam * 0.1, 1e-9)
            else:
                lam *= 10.0
                if lam > 1e8:
                    break
        R_out[s], t_out[s], f_out[s], dec_out[s], acc_out[s], F_out[s] = R, t, f, dec, accepted, F
    return R_out, t_out, f_out, dec_out, acc_out, F_out


_NO_U, _NO_BW = np.zeros((0, 3)), np.zeros(0)


def lm_toa_batch(Rs: np.ndarray, ts: np.ndarray, p1: np.ndarray, p2: np.ndarray, d: np.ndarray, kappa: float,
                 mu: float, d_ref: float, max_iter: int, tol: float) -> tuple[np.ndarray, ...]:
    """:func:`lm_batch` on the TOA-only NLL (positions in m)."""
    return lm_batch(Rs, ts, p1, p2, d, _NO_U, _NO_BW, kappa, mu, d_ref, 1.0, False, False, max_iter, tol)


@kernel
def grid_range_cost(Rs, T, p1, p2, d, var):  # pragma: no cover - compiled
    """``0.5 sum_n (d_n - |R_k p2_n + T_k - p1_n|)^2 / var_n`` for every grid rotation ``k`` (centred tracks)."""
    k = Rs.shape[0]
    out = np.zeros(k)
    for s in range(k):
        R = Rs[s]
        acc = 0.0
        for i in range(d.shape[0]):
            x, y, z = p2[i, 0], p2[i, 1], p2[i, 2]
            g0 = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + T[s, 0] - p1[i, 0]
            g1 = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + T[s, 1] - p1[i, 1]
            g2 = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + T[s, 2] - p1[i, 2]
            e = d[i] - np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
            acc += e * e / var[i]
        out[s] = 0.5 * acc
    return out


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
def _lifted_residual(R, t, A, b, sw):  # pragma: no cover - compiled
    """``r = sw (A y - b)`` (N), ``J = sw (A dy/d(dtheta, dt))`` (N x 6) and ``r . r``.

    ``y = [vec R, t, R^T t, |t|^2]`` (16, ``vec`` column-major), left perturbation
    ``R <- exp([dtheta]x) R``: :func:`relloc_ros.sdr.lift_jacobian` and the residual of
    :func:`relloc_ros.sdr.polish_toa`, operation for operation (products through BLAS
    like numpy's ``@``).
    """
    y = np.empty(16)
    Jy = np.zeros((16, 6))
    Rt = R.T
    for j in range(3):
        c0, c1, c2 = R[0, j], R[1, j], R[2, j]
        y[3 * j], y[3 * j + 1], y[3 * j + 2] = c0, c1, c2
        # column j of R moves by -[c_j]x dtheta
        Jy[3 * j, 1], Jy[3 * j, 2] = c2, -c1
        Jy[3 * j + 1, 0], Jy[3 * j + 1, 2] = -c2, c0
        Jy[3 * j + 2, 0], Jy[3 * j + 2, 1] = c1, -c0
        y[9 + j] = t[j]
        Jy[9 + j, 3 + j] = 1.0
        Jy[12 + j, 3], Jy[12 + j, 4], Jy[12 + j, 5] = c0, c1, c2  # R^T
        Jy[15, 3 + j] = 2.0 * t[j]
    y[12:15] = np.dot(Rt, t)
    y[15] = np.dot(t, t)
    Kt = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    Jy[12:15, :3] = np.dot(Rt, Kt)
    r = sw * (np.dot(A, y) - b)
    J = np.dot(A, Jy)
    for n in range(J.shape[0]):
        for c in range(6):
            J[n, c] *= sw[n]
    return r, J, np.dot(r, r)


@kernel
def polish_toa_gn(A, b, sw, R, t, iters):  # pragma: no cover - compiled
    """Damped Gauss-Newton on SO(3) x R^3 of ``|sw (A y(R, t) - b)|^2`` from ``(R, t)``: ``(R, t, ok)``.

    The iteration of :func:`relloc_ros.sdr._gauss_newton` with the residual of
    :func:`relloc_ros.sdr.polish_toa` (scaled units): step ``-(H + lam diag(diag H + 1e-12))^-1 g``,
    accepted when the cost does not rise (``lam / 10``, floor 1e-12; stop when the decrease is
    at most 1e-12 of the cost or ``|step| < 1e-9``), else ``lam * 100`` (stop above 1e6);
    at most ``iters`` steps. ``ok`` False on a non-finite input or a singular step system: the
    caller then reruns the numpy path (which raises ``LinAlgError`` on the latter, as it always
    did). Equal to the numpy path to rounding (see the module docstring).
    """
    if not (_all_finite(A) and _all_finite(b) and _all_finite(sw) and _all_finite(R) and _all_finite(t)):
        return R, t, False
    r, J, cost = _lifted_residual(R, t, A, b, sw)
    lam = 1e-9
    for _ in range(iters):
        H = np.dot(J.T, J)
        g = np.dot(J.T, r)
        M = H.copy()
        for a in range(6):
            M[a, a] = H[a, a] + lam * (H[a, a] + 1e-12)
        step = -_solve(M, g)
        if not _all_finite(step):  # singular system: the numpy path raises LinAlgError
            return R, t, False
        w = step[:3]
        R_new = np.dot(_exp_left_th(w, np.sqrt(np.dot(w, w))), R)
        t_new = t + step[3:]
        r_new, J_new, cost_new = _lifted_residual(R_new, t_new, A, b, sw)
        if cost_new <= cost:
            converged = cost - cost_new <= 1e-12 * cost or np.sqrt(np.dot(step, step)) < 1e-9
            R, t, r, J, cost = R_new, t_new, r_new, J_new, cost_new
            lam = max(lam / 10.0, 1e-12)
            if converged:
                break
        else:
            lam *= 100.0
            if lam > 1e6:
                break
    return R, t, True


@kernel
def _lift_cwls(R, t, size):  # pragma: no cover - compiled
    """``y`` and ``dy / d(dtheta, dt)`` of the CWLS liftings (size 17: ``[vec R; t; R^T t; |t|^2; 1]``,
    size 10: ``[vec R; 1]``, Jacobian over ``dtheta`` only), left perturbation (``relloc_ros.joint``)."""
    y = np.zeros(size)
    J = np.zeros((size, 6 if size == 17 else 3))
    for j in range(3):
        c0, c1, c2 = R[0, j], R[1, j], R[2, j]
        y[3 * j], y[3 * j + 1], y[3 * j + 2] = c0, c1, c2
        J[3 * j, 1], J[3 * j, 2] = c2, -c1  # column j of R moves by -[c_j]x dtheta
        J[3 * j + 1, 0], J[3 * j + 1, 2] = -c2, c0
        J[3 * j + 2, 0], J[3 * j + 2, 1] = c1, -c0
    y[size - 1] = 1.0
    if size == 17:
        for j in range(3):
            y[9 + j] = t[j]
            J[9 + j, 3 + j] = 1.0
            y[12 + j] = R[0, j] * t[0] + R[1, j] * t[1] + R[2, j] * t[2]  # (R^T t)_j
            J[12 + j, 3], J[12 + j, 4], J[12 + j, 5] = R[0, j], R[1, j], R[2, j]
            J[15, 3 + j] = 2.0 * t[j]
        y[15] = t[0] * t[0] + t[1] * t[1] + t[2] * t[2]
        Kt = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
        J[12:15, :3] = np.dot(R.T.copy(), Kt)  # R^T [t]x
    return y, J


@kernel
def _cwls_curvature(R, t, z, size):  # pragma: no cover - compiled
    """``sum_k z_k d^2 y_k`` over ``(dtheta, dt)`` (6 x 6; 3 x 3 for size 10): ``relloc_ros.joint._curvature``."""
    m = 6 if size == 17 else 3
    H = np.zeros((m, m))
    A = np.zeros((3, 3))  # sum_j g_j c_j^T, g_j = z[3j:3j+3], c_j = R[:, j]
    for j in range(3):
        for a in range(3):
            for b in range(3):
                A[a, b] += z[3 * j + a] * R[b, j]
    tr = A[0, 0] + A[1, 1] + A[2, 2]
    for a in range(3):
        for b in range(3):
            H[a, b] = 0.5 * (A[a, b] + A[b, a]) - (tr if a == b else 0.0)
    if size == 17:
        h = np.dot(R, z[12:15].copy())
        ht = h[0] * t[0] + h[1] * t[1] + h[2] * t[2]
        K = np.array([[0.0, -h[2], h[1]], [h[2], 0.0, -h[0]], [-h[1], h[0], 0.0]])
        for a in range(3):
            for b in range(3):
                H[a, b] += 0.5 * (h[a] * t[b] + h[b] * t[a]) - (ht if a == b else 0.0)
                H[3 + a, b] -= K[a, b]
                H[a, 3 + b] += K[a, b]
            H[3 + a, 3 + a] += 2.0 * z[15]
    return H


@kernel
def polish_cwls(D, R, t, size, iters):  # pragma: no cover - compiled
    """:func:`relloc_ros.joint._polish` for the liftings of size 17 and 10: ``(R, t, cost)``.

    Riemannian Newton (Gauss-Newton + Levenberg-Marquardt fallback) on ``y(R, t)^T D y(R, t)``
    over SO(3) x R^3 (size 10: SO(3), ``t`` untouched), the same steps and stop rules; the
    (possibly indefinite) Newton system by :func:`_solve`, a singular one as numpy's
    ``LinAlgError`` there (switch to damping). Equal to the numpy polish to rounding.
    """
    y, _ = _lift_cwls(R, t, size)
    cost = y @ np.dot(D, y)
    lam = 0.0
    m = 6 if size == 17 else 3
    for _ in range(iters):
        _, J = _lift_cwls(R, t, size)
        z = np.dot(D, y)
        g = np.dot(J.T.copy(), z)
        Hgn = np.dot(J.T.copy(), np.dot(D, J))
        base = Hgn + _cwls_curvature(R, t, z, size)
        if lam != 0.0:
            base = Hgn.copy()
            for a in range(m):
                base[a, a] += lam * (Hgn[a, a] + 1e-15)
        step = -_solve_n(base, g)
        if not np.all(np.isfinite(step)):
            lam = 1e-9
            continue
        size_step = np.sqrt(step @ step)
        if size_step < 1e-10:
            break
        R_new = np.dot(_exp_left(step[:3]), R)
        t_new = t + step[3:] if m == 6 else t.copy()
        y_new, _ = _lift_cwls(R_new, t_new, size)
        cost_new = y_new @ np.dot(D, y_new)
        if cost_new <= cost * (1.0 + 1e-12):
            R, t, y, cost = R_new, t_new, y_new, cost_new
            if lam == 0.0 and size_step < 1e-7:
                break
            lam = 0.0 if lam < 1e-6 else lam / 10.0
        else:
            lam = max(lam * 100.0, 1e-9)
            if lam > 1e6:
                break
    return R, t, cost


@kernel
def _solve_n(A, b):  # pragma: no cover - compiled
    """``A x = b`` (small, possibly indefinite) by LU with partial pivoting (LAPACK gesv); inf when singular."""
    try:
        return np.linalg.solve(A, b)
    except Exception:  # numpy's LinAlgError: exactly singular
        return np.full(A.shape[0], np.inf)


@kernel
def diverse_picks(Rs, order, top, cos_limit):  # pragma: no cover - compiled
    """Indices along ``order`` of up to ``top`` rotations with pairwise ``trace(Ra^T Rb) < cos_limit``, greedily.

    :func:`relloc_ros.ambiguity._diverse`: a rotation is kept when it is apart from every one kept before.
    """
    picked = np.empty(top, np.int64)
    flat = Rs.reshape(Rs.shape[0], 9)
    m = 0
    for idx in range(order.shape[0]):
        if m == top:
            break
        ri = flat[order[idx]]
        apart = True
        for q in range(m):
            rq = flat[picked[q]]
            tr = 0.0
            for j in range(9):
                tr += ri[j] * rq[j]
            if not tr < cos_limit:  # trace(R_q^T R_i)
                apart = False
                break
        if apart:
            picked[m] = order[idx]
            m += 1
    return picked[:m]


def warm_up() -> None:
    """Compile (or load from the cache) every kernel of this module on a tiny problem; a no-op without numba.

    Called by :func:`relloc_ros.kernels.warm_up`.
    """
    if not NUMBA:
        return
    p = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    d = np.full(4, 2.0)
    Rs, ts = np.eye(3)[None].copy(), np.ones((1, 3))
    lm_toa_batch(Rs, ts, p, p, d, 0.01, 0.0, 1.0, 2, 1e-6)
    u = np.tile([[0.0, 0.0, 1.0]], (4, 1))
    lm_batch(Rs, ts, p, p, d, u, np.ones(4), 0.01, 0.0, 1.0, 0.09, True, True, 2, 1e-6)  # with bearings
    grid_range_cost(Rs, ts, p, p, d, np.full(4, 0.01))
    A = np.hstack([p, p, p, p, p, d[:, None]])  # (4, 16) lifted rows
    polish_toa_gn(A, d, np.ones(4), Rs[0], ts[0], 2)
    polish_cwls(np.eye(17), Rs[0], ts[0], 17, 2)  # the TOA-AOA / joint CWLS polish (sizes 17 and 10)
    diverse_picks(Rs, np.zeros(1, np.int64), 1, 2.0)
