"""Compiled (numba) twins of the likelihood and of the Levenberg-Marquardt refinement; numpy stays the reference.

* :func:`lm_batch` / :func:`lm_toa_batch`: :func:`relloc_ros.solvers.lm.levenberg_marquardt` with the default
  :class:`relloc_ros.solvers.lm.LmRule`, as :func:`relloc_ros.solvers.lm.refine_batch` runs it (Fisher scoring,
  the damping ``lam * (diag F + 1e-12 max(max diag F, 1))``, x10 on a rejected step, /10 (floor 1e-9) on an
  accepted one, stop when the Newton decrement ``g^T (F + 1e-12 max diag F I)^-1 g`` falls below ``tol``,
  when the damping exceeds 1e8, or after ``max_iter``), start by start in compiled loops. The candidate
  search refines 17 starts for up to 25 iterations; vectorised numpy spends that time in call overhead.
* :func:`evaluate_full`: the NLL, gradient and Fisher information of
  :class:`relloc_ros.core.likelihood.Likelihood` (ranges and bearings); :func:`_evaluate` the TOA-only one.
* :func:`residual_sums`: the sums of its squared normalised residuals (the residual chi-square test).

Inputs are the structured tuples of :mod:`relloc_ros.kernels.inputs`. Every twin agrees with its numpy
reference to rounding-level tolerances, not bit for bit (loops sum in another order than BLAS, and that order
differs between CPUs and BLAS builds); ``benchmarks/bench_backends.py`` and the tests compare the back ends.
Whether a caller runs a twin is decided by :func:`relloc_ros.kernels.use_compiled` alone; the compiled code is
cached per user (:mod:`relloc_ros.kernels.cache`).
"""

from __future__ import annotations

import numpy as np

from relloc_ros.kernels.cache import NUMBA, kernel
from relloc_ros.kernels.inputs import LmStop, NoiseParams, RangeSamples, lm_stop, noise_params, samples
from relloc_ros.kernels.linalg import _exp_left, _mirror_lower, _solve

__all__ = [
    "lm_toa_batch",
    "lm_batch",
    "evaluate_full",
    "residual_sums",
    "warm_up",
]


@kernel
def _add_range_term(g, F, J, dn, wd):  # pragma: no cover - compiled
    """One range sample: ``g += J dnll/dr``, lower triangle of ``F += wd J J^T`` (J over (dtheta, t))."""
    for a in range(6):
        g[a] += J[a] * dn
        wa = wd * J[a]
        for b in range(a + 1):
            F[a, b] += wa * J[b]

@kernel
def _evaluate(R, t, smp, nz):  # pragma: no cover - compiled
    """NLL, gradient (6) and Fisher information (6 x 6) of the ranges of ``smp``, over (dtheta left, t)."""
    p1, p2, d = smp.p1, smp.p2, smp.d
    kappa, mu, d_ref = nz.kappa_m2, nz.mu, nz.d_ref_m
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
def evaluate_full(R, t, smp, nz, bearings, g, F, Jb):  # pragma: no cover - compiled
    """NLL of :class:`relloc_ros.core.likelihood.Likelihood`; left gradient into ``g`` (6), Fisher information ``F``.

    ``smp`` the samples (:class:`relloc_ros.kernels.inputs.RangeSamples`), ``nz`` the noise
    (:class:`relloc_ros.kernels.inputs.NoiseParams`), ``bearings``: use ``smp.u`` with weights ``smp.bw``.
    ``Jb`` (3, 6) is scratch space.
    The variance through its logarithm, ``log v = log kappa + mu log(r / d_ref)`` (one ``log``
    and one ``exp`` per sample, none when ``mu = 0``).
    """
    p1, p2, d, u, bw = smp.p1, smp.p2, smp.d, smp.u, smp.bw
    kappa, mu, d_ref, eta2 = nz.kappa_m2, nz.mu, nz.d_ref_m, nz.eta2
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
def _evaluate_any(full, R, t, smp, nz, bearings):  # pragma: no cover - compiled
    """``(nll, g, F)`` of the TOA-only kernel (``full`` False) or of :func:`evaluate_full`."""
    if not full:
        return _evaluate(R, t, smp, nz)
    g, F, Jb = np.empty(6), np.empty((6, 6)), np.empty((3, 6))
    f = evaluate_full(R, t, smp, nz, bearings, g, F, Jb)
    return f, g, F

@kernel
def lm_batch(Rs, ts, smp, nz, bearings, full, stop):  # pragma: no cover - compiled
    """Refine every start ``(Rs[k], ts[k])`` (rotations already on SO(3)) on the NLL of the samples ``smp``.

    ``full`` False: the TOA-only kernel :func:`_evaluate` (ranges; the bearings unused); True:
    :func:`evaluate_full` (ranges and, when ``bearings``, the bearings with weights ``smp.bw``).
    ``stop``: :class:`relloc_ros.kernels.inputs.LmStop`. Returns ``(Rs, ts, nll, decrement, accepted,
    fisher_left)``.
    """
    max_iter, tol, slack = stop.max_iter, stop.tol, stop.slack
    k = Rs.shape[0]
    R_out, t_out = Rs.copy(), ts.copy()
    f_out, dec_out = np.zeros(k), np.zeros(k)
    acc_out = np.zeros(k, np.int64)
    F_out = np.zeros((k, 6, 6))
    for s in range(k):
        R, t = Rs[s].copy(), ts[s].copy()
        f, g, F = _evaluate_any(full, R, t, smp, nz, bearings)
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
                f_new, g_new, F_new = _evaluate_any(full, R_new, t_new, smp, nz, bearings)
                ok = f_new <= f + slack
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

@kernel
def residual_sums(R, t, smp, nz, bearings):  # pragma: no cover - compiled
    """Sums of :meth:`relloc_ros.core.likelihood.Likelihood.residuals` at ``(R, t)``: the ranges'
    ``(d - r)^2 / v(r)`` and (``bearings``) the weighted bearings' ``angle(u0, R u)^2 / (eta2 v(r))``."""
    p1, p2, d, u, bw = smp.p1, smp.p2, smp.d, smp.u, smp.bw
    kappa, mu, d_ref = nz.kappa_m2, nz.mu, nz.d_ref_m
    sz, sq = 0.0, 0.0
    for i in range(d.shape[0]):
        x, y, z = p2[i, 0], p2[i, 1], p2[i, 2]
        g0 = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0] - p1[i, 0]
        g1 = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1] - p1[i, 1]
        g2 = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2] - p1[i, 2]
        r = np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
        v = kappa * (r / d_ref) ** mu if mu != 0.0 else kappa
        e = d[i] - r
        sz += e * e / v
        if bearings and bw[i] > 0:
            a, b, c = u[i, 0], u[i, 1], u[i, 2]
            q0 = R[0, 0] * a + R[0, 1] * b + R[0, 2] * c
            q1 = R[1, 0] * a + R[1, 1] * b + R[1, 2] * c
            q2 = R[2, 0] * a + R[2, 1] * b + R[2, 2] * c
            h0, h1, h2 = g0 / r, g1 / r, g2 / r
            c0, c1, c2 = h1 * q2 - h2 * q1, h2 * q0 - h0 * q2, h0 * q1 - h1 * q0
            ang = np.arctan2(np.sqrt(c0 * c0 + c1 * c1 + c2 * c2), h0 * q0 + h1 * q1 + h2 * q2)
            sq += ang * ang / (nz.eta2 * v)
    return sz, sq


def lm_toa_batch(Rs: np.ndarray, ts: np.ndarray, smp: RangeSamples, nz: NoiseParams, stop: LmStop
                 ) -> tuple[np.ndarray, ...]:
    """:func:`lm_batch` on the TOA-only NLL."""
    return lm_batch(Rs, ts, smp, nz, False, False, stop)


def warm_up() -> None:
    """Compile (or load from the cache) the LM kernels on a tiny problem; a no-op without numba."""
    if not NUMBA:
        return
    p, d, Rs, ts = tiny_problem()
    lm_toa_batch(Rs, ts, samples(p, p, d), noise_params(0.01, 0.0, 1.0), lm_stop(2, 1e-6))
    u = np.tile([[0.0, 0.0, 1.0]], (4, 1))
    lm_batch(Rs, ts, samples(p, p, d, u, np.ones(4)), noise_params(0.01, 0.0, 1.0, 0.09), True, True,
             lm_stop(2, 1e-6))  # with bearings
    residual_sums(Rs[0], ts[0], samples(p, p, d), noise_params(0.01, 0.0, 1.0), False)
    residual_sums(Rs[0], ts[0], samples(p, p, d, u, np.ones(4)), noise_params(0.01, 0.0, 1.0, 0.09), True)


def tiny_problem() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Four tracks points, ranges 2 m, one identity start: the warm-up problem of the kernels."""
    p = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    return p, np.full(4, 2.0), np.eye(3)[None].copy(), np.ones((1, 3))
