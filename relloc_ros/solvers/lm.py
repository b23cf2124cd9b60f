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
lowers the exact NLL, so the iteration cannot diverge.

:func:`levenberg_marquardt` is the package's one LM loop (vectorised over starts; its
:class:`LmRule` says how it damps, accepts and stops): the 4-DoF refinement and the
Laplace check's profile probes run on it too."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from relloc_ros import kernels
from relloc_ros.core.likelihood import Likelihood, RefineError
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import exp_left_batch, to_so3_batch
from relloc_ros.core.types import Pose, Window
from relloc_ros.kernels.inputs import NoiseParams, RangeSamples, lm_stop, noise_params, samples
from relloc_ros.kernels.lm import lm_batch, lm_toa_batch

__all__ = [
    "LmRule",
    "LmRun",
    "Refined",
    "levenberg_marquardt",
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
        converged: the Newton decrement fell below the stop tolerance (:data:`DECREMENT_TOL` unless asked).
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
    w: Window | None,
    noise: NoiseModel,
    R0: np.ndarray,
    t0_m: np.ndarray,
    with_bearings: bool,
    max_iter: int = MAX_ITER,
    likelihood: Likelihood | None = None,
) -> Refined:
    """Levenberg-Marquardt (Fisher scoring) on the exact NLL, started at ``(R0, t0_m)``: :func:`refine_batch` of one.

    Args:
        w: the window (may be None when ``likelihood`` is given).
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
    if likelihood is None:
        if w is None:
            raise RefineError("refine needs a window or a likelihood")
        likelihood = Likelihood(w, noise, with_bearings)
    return refine_batch(likelihood, [Pose(R, t)], max_iter)[0]


@dataclass(frozen=True)
class LmRule:
    """How :func:`levenberg_marquardt` damps, accepts and stops.

    Attributes:
        max_iter: iterations (accepted or rejected steps).
        tol: a row stops when its Newton decrement ``g^T (H + ridge max(diag H) I)^-1 g`` (nats) is below this.
        lam0: initial damping.
        ridge: relative ridge of the decrement's system.
        floor: the damped system is ``H + lam (diag H + floor max(max diag H, 1)) I``.
        strict: accept a step only if it lowers the cost strictly (else: no higher).
        slack: accept a step that raises the cost by at most this (nats): the cost's own rounding, for a polish
            to the floor whose true decreases are smaller than the rounding of the cost (0: never).
        lam_max: a row stops when a rejected step raises its damping above this.
    """

    max_iter: int = MAX_ITER
    tol: float = DECREMENT_TOL
    lam0: float = 1e-6
    ridge: float = 1e-12
    floor: float = 1e-12
    strict: bool = False
    lam_max: float = 1e8
    slack: float = 0.0


@dataclass(frozen=True)
class LmRun:
    """Final state of :func:`levenberg_marquardt` per row: the state arrays, cost, gradient, Hessian model,
    Newton decrement (nats) and accepted steps."""

    state: tuple[np.ndarray, ...]
    f: np.ndarray
    g: np.ndarray
    H: np.ndarray
    decrement: np.ndarray
    accepted: np.ndarray


State = tuple[np.ndarray, ...]
Model = Callable[[State], tuple[np.ndarray, np.ndarray, np.ndarray]]


def levenberg_marquardt(state: State, model: Model, retract: Callable[[State, np.ndarray], State], rule: LmRule,
                        held: np.ndarray | None = None,
                        keep: Callable[[np.ndarray], np.ndarray] | None = None) -> LmRun:
    """The package's one Levenberg-Marquardt loop, vectorised over K rows (a single start is a batch of one).

    ``state`` is a tuple of arrays with a leading axis K; ``model(state)`` returns the cost (K,), gradient
    (K, p) and Hessian model (K, p, p) (Fisher scoring: the Fisher information); ``retract(state, step)`` moves
    each row by its step (K, p) (on a manifold: the left perturbation). Every row keeps its own damping
    (x10 on a rejected step, /10 with floor 1e-9 on an accepted one) and accepts a step only if it does not
    raise (``rule.strict``: lowers) its cost, so no row can diverge; non-finite steps are rejected. A row
    stops when its decrement falls below ``rule.tol``, its damping exceeds ``rule.lam_max`` or ``keep(f)`` is
    False for it. ``held`` (K, p) marks coordinates a row keeps fixed (a profile: their gradient is zeroed and
    their Hessian rows made inert). All rows are computed every iteration; finished ones stay unchanged.
    """
    f, g, H = _inert(model(state), held)
    k, p = g.shape
    lam = np.full(k, rule.lam0)
    accepted = np.zeros(k, dtype=int)
    dec = np.full(k, np.inf)
    active = np.ones(k, dtype=bool)
    eye = np.eye(p)
    for _ in range(rule.max_iter):
        diag = np.diagonal(H, axis1=1, axis2=2)
        dmax = np.max(diag, axis=1)
        ridge = H + (rule.ridge * dmax)[:, None, None] * eye
        damped = H + (lam[:, None] * (diag + rule.floor * np.maximum(dmax, 1.0)[:, None]))[:, :, None] * eye
        sol = _solve_each(np.concatenate([ridge, damped]), np.concatenate([g, g]))
        dec_now = np.einsum("ki,ki->k", g, sol[:k])
        dec = np.where(active, np.where(np.isfinite(dec_now), dec_now, np.inf), dec)
        active &= dec >= rule.tol
        if keep is not None:
            active &= keep(f)
        if not active.any():
            break
        step = -sol[k:]
        finite = np.all(np.isfinite(step), axis=1)
        new = retract(state, np.where(finite[:, None], step, 0.0))
        f_new, g_new, H_new = _inert(model(new), held)
        ok = active & finite & ((f_new < f) if rule.strict else (f_new <= f + rule.slack))  # nan: rejected
        state = tuple(_pick(ok, a, b) for a, b in zip(new, state, strict=True))
        f, g, H = _pick(ok, f_new, f), _pick(ok, g_new, g), _pick(ok, H_new, H)
        accepted += ok
        rejected = active & ~ok
        lam = np.where(ok, np.maximum(lam * 0.1, 1e-9), np.where(rejected, lam * 10.0, lam))
        active &= ~(rejected & (lam > rule.lam_max))
    return LmRun(state, f, g, H, dec, accepted)


def _pick(mask: np.ndarray, new: np.ndarray, old: np.ndarray) -> np.ndarray:
    """Rows of ``new`` where ``mask`` (K,), else of ``old``."""
    return np.where(mask.reshape(mask.shape + (1,) * (new.ndim - 1)), new, old)


def _inert(fgh: tuple[np.ndarray, np.ndarray, np.ndarray], held: np.ndarray | None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zero the held coordinates' gradient and Hessian rows / columns (unit diagonal): their step is 0."""
    f, g, H = fgh
    if held is None:
        return f, g, H
    g = np.where(held, 0.0, g)
    both = held[:, :, None] | held[:, None, :]
    H = np.where(both, 0.0, H)
    rows, cols = np.nonzero(held)
    H[rows, cols, cols] = 1.0
    return f, g, H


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

def _retract_left(state: State, step: np.ndarray) -> State:
    """``R <- exp([dtheta]x) R``, ``t <- t + dt`` row by row (step (K, 6): dtheta rad, dt m)."""
    Rs, ts = state
    return exp_left_batch(step[:, :3]) @ Rs, ts + step[:, 3:]


def kernel_inputs(lik: Likelihood) -> tuple[RangeSamples, NoiseParams]:
    """The likelihood's samples and noise as the compiled kernels take them (bearings only when it uses them)."""
    nz = lik.noise
    if lik.with_bearings:
        return (samples(lik.p1, lik.p2, lik.d, lik.u, lik.bw),
                noise_params(nz.kappa_m2, nz.mu, nz.d_ref_m, lik.eta2))
    return samples(lik.p1, lik.p2, lik.d), noise_params(nz.kappa_m2, nz.mu, nz.d_ref_m)


def _refine_batch_compiled(lik: Likelihood, Rs: np.ndarray, ts: np.ndarray, max_iter: int,
                           tol: float = DECREMENT_TOL, slack: float = 0.0) -> list[Refined]:
    """:func:`refine_batch` through the compiled kernel :func:`relloc_ros.kernels.lm.lm_batch`.

    TOA-only likelihoods use its ranges-only evaluation,
    likelihoods with bearings :func:`relloc_ros.kernels.lm.evaluate_full`.
    """
    smp, nz = kernel_inputs(lik)
    stop = lm_stop(max_iter, tol, slack)
    c = np.ascontiguousarray
    if lik.with_bearings:
        R, t, f, dec, acc, F = lm_batch(c(Rs), c(ts), smp, nz, True, True, stop)
    else:
        R, t, f, dec, acc, F = lm_toa_batch(c(Rs), c(ts), smp, nz, stop)
    return [Refined(R[i], t[i], float(f[i]), int(acc[i]), bool(dec[i] < tol), float(dec[i]), F[i])
            for i in range(R.shape[0])]

def refine_batch(lik: Likelihood, starts: list[Pose], max_iter: int = MAX_ITER,
                 tol: float = DECREMENT_TOL, slack: float = 0.0, on_so3: bool = False) -> list[Refined]:
    """Levenberg-Marquardt (Fisher scoring) on the exact NLL from several starts at once.

    The iteration is :func:`levenberg_marquardt` with :class:`LmRule` defaults on the left
    perturbation ``R <- exp([dtheta]x) R``, ``t <- t + dt``: every start has its own damping
    and stops when its Newton decrement falls below ``tol`` (nats; default :data:`DECREMENT_TOL`), its damping
    exceeds 1e8, or after ``max_iter``; ``slack`` (nats) as in :class:`LmRule`. With the compiled kernels on,
    every likelihood runs through the twin :func:`relloc_ros.kernels.lm.lm_batch` (the same iteration; TOA-only
    ~9x faster).

    The optimiser is part of the ambiguity test: which minimum a far start reaches depends on
    it, and the ambiguity threshold was calibrated with this one (steps about UAV 2's centroid
    with Nielsen's damping converge faster but slide past shallow minima 0.2-2 nats from the
    best on s2 TOA-only, turning ambiguous windows into confident wrong ones, NEES ~400).

    Starts off SO(3) (beyond 1e-12) are projected onto it first; ``on_so3=True`` skips that test for starts that
    are this function's own outputs (rotations to rounding, which the test passes through unchanged).
    """
    Rs = np.stack([np.asarray(p.R, float) for p in starts])
    if not on_so3:
        Rs = to_so3_batch(Rs)
    ts = np.stack([np.array(p.t_m, float) for p in starts])
    if kernels.use_compiled():
        return _refine_batch_compiled(lik, Rs, ts, max_iter, tol, slack)
    run = levenberg_marquardt((Rs, ts), lambda st: lik.evaluate_batch(*st), _retract_left,
                              LmRule(max_iter=max_iter, tol=tol, slack=slack))
    (Rs, ts), f, F, dec, accepted = run.state, run.f, run.H, run.decrement, run.accepted
    k = Rs.shape[0]
    return [
        Refined(Rs[i], ts[i], float(f[i]), int(accepted[i]), bool(dec[i] < tol), float(dec[i]), F[i])
        for i in range(k)
    ]
