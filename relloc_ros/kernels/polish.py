"""Compiled twins of the CWLS polishes: :func:`relloc_ros.estimation.sdr.polish_toa` (damped
Gauss-Newton on the lifted TOA rows) and :func:`relloc_ros.estimation.joint._polish` (Riemannian
Newton on the joint 17 x 17 and the reduced 10 x 10 TOA-AOA CWLS). Equal to the numpy path to
rounding (~1e-8 in the pose), not bit for bit."""

from __future__ import annotations

import numpy as np

from relloc_ros.kernels.cache import NUMBA, kernel
from relloc_ros.kernels.linalg import _all_finite, _exp_left, _exp_left_th, _solve, _solve_n
from relloc_ros.kernels.lm import tiny_problem

__all__ = [
    "polish_toa_gn",
    "polish_cwls",
]


@kernel
def _lifted_residual(R, t, A, b, sw):  # pragma: no cover - compiled
    """``r = sw (A y - b)`` (N), ``J = sw (A dy/d(dtheta, dt))`` (N x 6) and ``r . r``.

    ``y = [vec R, t, R^T t, |t|^2]`` (16, ``vec`` column-major), left perturbation
    ``R <- exp([dtheta]x) R``: :func:`relloc_ros.estimation.lifting.lift_jacobian` and the residual of
    :func:`relloc_ros.estimation.sdr.polish_toa`, operation for operation (products through BLAS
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

    The iteration of :func:`relloc_ros.estimation.sdr._gauss_newton` with the residual of
    :func:`relloc_ros.estimation.sdr.polish_toa` (scaled units): step ``-(H + lam diag(diag H + 1e-12))^-1 g``,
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
    size 10: ``[vec R; 1]``, Jacobian over ``dtheta`` only), left perturbation (``relloc_ros.estimation.joint``)."""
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
    """``sum_k z_k d^2 y_k`` over ``(dtheta, dt)`` (6 x 6; 3 x 3 for size 10).

    :func:`relloc_ros.estimation.joint._curvature` in compiled loops.
    """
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
    """:func:`relloc_ros.estimation.joint._polish` for the liftings of size 17 and 10: ``(R, t, cost)``.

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


def warm_up() -> None:
    """Compile (or load from the cache) this module's kernels on a tiny problem; a no-op without numba."""
    if not NUMBA:
        return
    p, d, Rs, ts = tiny_problem()
    A = np.hstack([p, p, p, p, p, d[:, None]])  # (4, 16) lifted rows
    polish_toa_gn(A, d, np.ones(4), Rs[0], ts[0], 2)
    polish_cwls(np.eye(17), Rs[0], ts[0], 17, 2)  # the TOA-AOA / joint CWLS polish (sizes 17 and 10)
