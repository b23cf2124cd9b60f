"""Maximum-likelihood refinement of the relative pose on SO(3) x R^3.

The exact negative log-likelihood (NLL) of one window, up to constants, with
``g_n = R p2_n + t - p1_n``, the true distance ``r_n = |g_n|`` and the true
bearing ``u0_n = R^T g_n / r_n``:

* ranges: ``sum (d_n - r_n)^2 / (2 v(r_n)) + 1/2 log v(r_n)`` with the
  distance-dependent variance ``v(r) = kappa (r / d_ref)^mu`` of the *true*
  distance, i.e. the exact Gaussian NLL including its log-variance term (no
  IRLS): with ``mu != 0`` the minimiser is the exact ML estimate;
* bearings (``u = exp([dq]x) u0``, ``dq ~ N(0, s_q^2 I)``): the residual on the
  tangent plane of the sphere at ``u0``, ``c_n = u0_n x u_n`` (``|c| = sin`` of
  the angle between them, ``c = P(u0) dq`` to first order), Gaussian with
  covariance ``s_q^2 (I - u0 u0^T)`` (rank 2): ``sum |c_n|^2 / (2 s_q^2(r_n)) + log s_q^2(r_n)``.

Bearings with ``s_q`` above :data:`BEARING_STD_LIMIT_RAD` (at the measured
range) are left out: at such noise the rotation ``exp([dq]x)`` wraps round the
sphere, ``sin`` of the angle no longer grows with it and the tangent-plane
Gaussian would mislead the estimate; they carry little information anyway.

The minimiser is found by Levenberg-Marquardt with the Fisher information as
the (expected) Hessian (Fisher scoring), on the left perturbation
``R <- exp([dtheta]x) R``, ``t <- t + dt``: every step is accepted only if it
lowers the exact NLL, so the iteration cannot diverge."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relloc_ros import kernels
from relloc_ros.core.likelihood import Likelihood, RefineError
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import exp_left, exp_left_batch, project_to_so3, project_to_so3_batch
from relloc_ros.core.types import Pose, Window
from relloc_ros.kernels.lm import lm_batch, lm_toa_batch

__all__ = [
    "Refined",
    "refine",
    "refine_batch",
]


#: LM stops when the Newton decrement ``g^T F^-1 g`` falls below this (nats): the remaining step is
#: then ~1e-3 standard deviations (measured: NLL within 1e-9 nats of the 1e-10 setting, one LM
#: iteration less, 0.2 ms less per window).
DECREMENT_TOL = 1e-6

MAX_ITER = 40

@dataclass(frozen=True)
class Refined:
    """Result of one refinement.

    Attributes:
        R: rotation UAV 2 local -> global.
        t_m: translation (m).
        nll: negative log-likelihood at the answer (nats, constants dropped).
        iterations: accepted LM steps.
        converged: the Newton decrement fell below :data:`DECREMENT_TOL`.
        decrement: final Newton decrement ``g^T F^-1 g``.
        fisher_left: Fisher information at the answer over ``(dtheta left, t)``.
    """

    R: np.ndarray
    t_m: np.ndarray
    nll: float
    iterations: int
    converged: bool
    decrement: float
    fisher_left: np.ndarray

    @property
    def pose(self) -> Pose:
        """The answer as a :class:`Pose`."""
        return Pose(self.R, self.t_m)

def refine(
    w: Window,
    noise: NoiseModel,
    R0: np.ndarray,
    t0_m: np.ndarray,
    with_bearings: bool,
    max_iter: int = MAX_ITER,
    likelihood: Likelihood | None = None,
) -> Refined:
    """Levenberg-Marquardt (Fisher scoring) on the exact NLL, started at ``(R0, t0_m)``.

    Args:
        w: the window.
        noise: the noise model.
        R0: start rotation (projected onto SO(3) if slightly off).
        t0_m: start translation (m).
        with_bearings: use the bearings too (TOA-AOA likelihood).
        max_iter: LM iterations (accepted or rejected steps).
        likelihood: a prebuilt :class:`Likelihood` of the same window (saves set-up).

    Raises:
        RefineError: non-finite start or bearings missing.
    """
    R, t = np.asarray(R0, float), np.asarray(t0_m, float)
    if R.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise RefineError(f"start pose must be a finite 3x3 R and 3-vector t, got shapes {R.shape}, {t.shape}")
    R = project_to_so3(R)
    t = t.copy()
    lik = likelihood or Likelihood(w, noise, with_bearings)
    f, g, F = lik.evaluate(R, t)
    lam = 1e-6
    accepted = 0
    dec = float("inf")
    # the scalar twin of refine_batch (same steps; ~0.15 ms faster for one start)
    for _ in range(max_iter):
        diag = np.diag(F).copy()
        try:
            dec = float(g @ np.linalg.solve(F + 1e-12 * np.max(diag) * np.eye(6), g))
        except np.linalg.LinAlgError:
            dec = float("inf")
        if dec < DECREMENT_TOL:
            break
        step = -np.linalg.solve(F + lam * np.diag(diag + 1e-12 * max(np.max(diag), 1.0)), g)
        R_new = exp_left(step[:3]) @ R
        t_new = t + step[3:]
        f_new, g_new, F_new = lik.evaluate(R_new, t_new)  # near a minimum almost every step is accepted
        if f_new <= f:
            R, t, f, g, F = R_new, t_new, f_new, g_new, F_new
            accepted += 1
            lam = max(lam * 0.1, 1e-9)
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    return Refined(R, t, f, accepted, dec < DECREMENT_TOL, dec, F)

def _solve_each(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched ``A_k x_k = b_k``; rows whose matrix is singular get ``inf``."""
    try:
        return np.linalg.solve(A, b[..., None])[..., 0]
    except np.linalg.LinAlgError:
        out = np.full(b.shape, np.inf)
        for k in range(A.shape[0]):
            try:
                out[k] = np.linalg.solve(A[k], b[k])
            except np.linalg.LinAlgError:
                pass
        return out

def _refine_batch_compiled(lik: Likelihood, Rs: np.ndarray, ts: np.ndarray, max_iter: int) -> list[Refined]:
    """:func:`refine_batch` through the compiled kernel :func:`relloc_ros.kernels.lm.lm_batch`.

    TOA-only likelihoods use its ranges-only evaluation,
    likelihoods with bearings :func:`relloc_ros.kernels.lm.evaluate_full`.
    """
    nz = lik.noise
    c = np.ascontiguousarray
    if lik.with_bearings:
        u, bw, eta2 = c(lik.u), c(lik.bw, dtype=float), float(lik.eta2)
        R, t, f, dec, acc, F = lm_batch(
            c(Rs), c(ts), c(lik.p1), c(lik.p2), c(lik.d), u, bw, float(nz.kappa_m2), float(nz.mu),
            float(nz.d_ref_m), eta2, True, True, int(max_iter), DECREMENT_TOL)
    else:
        R, t, f, dec, acc, F = lm_toa_batch(
            c(Rs), c(ts), c(lik.p1), c(lik.p2), c(lik.d), float(nz.kappa_m2), float(nz.mu),
            float(nz.d_ref_m), int(max_iter), DECREMENT_TOL)
    return [Refined(R[i], t[i], float(f[i]), int(acc[i]), bool(dec[i] < DECREMENT_TOL), float(dec[i]), F[i])
            for i in range(R.shape[0])]

def refine_batch(lik: Likelihood, starts: list[Pose], max_iter: int = MAX_ITER) -> list[Refined]:
    """:func:`refine` from several starts at once, vectorised over the starts.

    Every start follows the iteration of :func:`refine` (its own damping, x10 on a
    rejected step, /10 on an accepted one): a step is accepted only if it lowers the
    NLL; a start stops when its Newton decrement falls below :data:`DECREMENT_TOL`, its
    damping exceeds 1e8, or after ``max_iter``. All starts are computed every iteration
    (masks keep finished ones unchanged), so the cost is that of the slowest start.

    With numba installed every likelihood runs through the compiled twin
    :func:`relloc_ros.kernels.lm.lm_batch` (same iteration; TOA-only ~9x faster).

    Kept identical to :func:`refine` on purpose: which minimum a far start reaches depends
    on the optimiser, and the ambiguity threshold was calibrated with this one (a variant
    with steps about UAV 2's centroid and Nielsen's damping converged faster but slid past
    shallow minima 0.2-2 nats from the best on s2 TOA-only, turning ambiguous windows into
    confident wrong ones, NEES ~400).
    """
    Rs = project_to_so3_batch(np.stack([np.asarray(p.R, float) for p in starts]))
    ts = np.stack([np.array(p.t_m, float) for p in starts])
    if kernels.use_compiled():
        return _refine_batch_compiled(lik, Rs, ts, max_iter)
    k = Rs.shape[0]
    f, g, F = lik.evaluate_batch(Rs, ts)
    lam = np.full(k, 1e-6)
    accepted = np.zeros(k, dtype=int)
    dec = np.full(k, np.inf)
    active = np.ones(k, dtype=bool)
    eye = np.eye(6)
    for _ in range(max_iter):
        diag = np.diagonal(F, axis1=1, axis2=2)
        dmax = np.max(diag, axis=1)
        ridge = F + (1e-12 * dmax)[:, None, None] * eye
        damped = F + (lam[:, None] * (diag + 1e-12 * np.maximum(dmax, 1.0)[:, None]))[:, :, None] * eye
        sol = _solve_each(np.concatenate([ridge, damped]), np.concatenate([g, g]))
        dec_now = np.einsum("ki,ki->k", g, sol[:k])
        dec = np.where(active, np.where(np.isfinite(dec_now), dec_now, np.inf), dec)
        active &= dec >= DECREMENT_TOL
        if not active.any():
            break
        step = -sol[k:]
        finite = np.all(np.isfinite(step), axis=1)
        step = np.where(finite[:, None], step, 0.0)
        R_new, t_new = exp_left_batch(step[:, :3]) @ Rs, ts + step[:, 3:]
        f_new, g_new, F_new = lik.evaluate_batch(R_new, t_new)
        ok = active & finite & (f_new <= f)  # nan / inf steps are rejected
        Rs = np.where(ok[:, None, None], R_new, Rs)
        ts = np.where(ok[:, None], t_new, ts)
        f, g = np.where(ok, f_new, f), np.where(ok[:, None], g_new, g)
        F = np.where(ok[:, None, None], F_new, F)
        accepted += ok
        rejected = active & ~ok
        lam = np.where(ok, np.maximum(lam * 0.1, 1e-9), np.where(rejected, lam * 10.0, lam))
        active &= ~(rejected & (lam > 1e8))
    return [
        Refined(Rs[i], ts[i], float(f[i]), int(accepted[i]), bool(dec[i] < DECREMENT_TOL), float(dec[i]), F[i])
        for i in range(k)
    ]
