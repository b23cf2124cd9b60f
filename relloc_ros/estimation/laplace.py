"""Laplace validity of a confident answer: is the NLL close to its quadratic model at k sigma?

The published covariance of an ``ok`` window is the CRLB at the ML estimate (or, when the 3-sigma ratio
is below :data:`PROFILE_COV_GATE`, the profile-likelihood covariance of :func:`profile_covariance`),
``C = F^-1`` over the left perturbation ``(dtheta, t)`` (rad, m; ``R = exp([dtheta]x) R_hat``,
global axes). It is honest where the NLL is close to its quadratic (Laplace) model
``NLL(best + delta) - NLL(best) = delta^T F delta / 2``. The check probes that model at
the 12 sigma points ``a_i = +-k e_i`` in the whitened coordinates ``delta = W a``,
``W = V Lambda^(1/2)`` (``C = V Lambda V^T``), where the model predicts ``k^2 / 2`` nats.

A straight probe misses the failure that matters here (a long *curved* valley: the
straight line along the valley's tangent climbs out of it, hundreds of times steeper
than predicted, while the probes across it look Gaussian). So each probe is a
*profile* probe: the probe's own coordinate ``a_i`` is held at ``+-k`` and the other
five are re-minimised by a few damped Gauss-Newton steps (:data:`LAPLACE_ITER`
evaluations). For a Gaussian NLL the profile minimum is the probe point itself and the
rise is exactly ``k^2 / 2``. The answer's ``ratio`` is the smallest rise over the 12
probes divided by ``k^2 / 2``: well below 1, a pose ``k`` standard deviations out along
that axis explains the data almost as well as the best one, the likelihood is much
flatter than the Gaussian claims and the CRLB is not an honest covariance. Every
accepted step lowers the NLL, so a probe point found with a small rise is a proof of
flatness whatever the iteration count; more iterations only find more of them.

A profile can be Gaussian at 3 sigma and collapse beyond (TOA-only N = 50 windows of a long s3
run: 3-sigma ratios 0.66-0.80, NEES 20-270; the 3-sigma profile minimum found was a local one).
So a second, outer ring at :data:`LAPLACE_K_OUTER` = 4 sigma (``k_outer``; same iteration and
ratio) runs when the first passes; the pipeline asks for it on range-only likelihoods only (with
bearings it flags far s3 windows whose NEES is in the target; data in docs/beyond.md).

Compiled (numba) for every likelihood when :func:`relloc_ros.kernels.use_compiled`
(s3, N = 25, inside the pipeline: ~50 us for ranges, ~56 us with bearings; 34 us warm);
otherwise the same iteration vectorised over the probes with
:meth:`relloc_ros.core.likelihood.Likelihood.evaluate_batch`."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from relloc_ros import kernels
from relloc_ros.core.likelihood import Likelihood
from relloc_ros.core.so3 import exp_left_batch, hat_rows, so3_log_batch
from relloc_ros.kernels.laplace import _profile_kernel, profile_rule, profile_start
from relloc_ros.solvers.lm import LmRule, Refined, kernel_inputs, levenberg_marquardt

__all__ = [
    "LAPLACE_K",
    "LAPLACE_K_OUTER",
    "LAPLACE_RATIO",
    "LAPLACE_ITER",
    "PROFILE_COV_GATE",
    "LaplaceCheck",
    "laplace_check",
    "profile_covariance",
    "sigma_points",
]


#: Probe distance in standard deviations: the quadratic model predicts ``k^2 / 2 = 4.5`` nats there.
LAPLACE_K = 3.0

#: Probe distance of the second (outer) ring, run when the first passes: the model predicts 8 nats there.
#: The first ring misses banana-shaped likelihoods whose 3-sigma profile is Gaussian and whose profile
#: then collapses (long s3 runs, N = 50 windows 80-170 m apart: 3-sigma ratio 0.66-0.80, 4-sigma
#: ratio 0.07-0.27, NEES 10-270); 4 is the largest k at which no window of the bench cells fails
#: (at 5: 4 of the s3 mu = 2 TOA-only windows; docs/beyond.md).
LAPLACE_K_OUTER = 4.0

#: Smallest admitted profile rise over the prediction ``k^2 / 2``, both rings (see docs/beyond.md for the data).
LAPLACE_RATIO = 0.5

#: Trial steps (NLL evaluations) per profile probe: the smallest count after which the bench cells' flags
#: no longer change (2 / 3 / 4 / 6 / 30: 20 / 136 / 139 / 140 / 140 of 141 windows to flag; docs/beyond.md).
LAPLACE_ITER = 6

#: A probe stops when its Newton decrement (nats) in the free coordinates falls below this.
_DEC_TOL = 0.05

#: Initial Levenberg-Marquardt damping: half the Gauss-Newton step (in whitened coordinates the quadratic
#: model's own scale is one standard deviation; undamped steps into a curved valley overshoot and are rejected).
_LAM0 = 1.0

#: The profile-likelihood covariance (:func:`profile_covariance`) replaces the CRLB of an ``ok`` window whose
#: 3-sigma ratio is below this (the profile clearly flatter than the Gaussian). Every bench cell with
#: bearings has ratio >= 0.94 and TOA-only s3 >= 0.85, so 0.8 leaves them (and their cost) untouched; the
#: long-run windows below it are the banana ones (s2, s3 windows 10-14; data in docs/beyond.md).
PROFILE_COV_GATE = 0.8

#: Smallest profile rise (nats) a probe point is credited with in :func:`profile_covariance` (its 1-sigma
#: equivalent point is at most ``|delta| / sqrt(2 * 0.5)``, i.e. no closer to the best than the probe itself).
_RISE_FLOOR = 0.5


@dataclass(frozen=True)
class LaplaceCheck:
    """Outcome of :func:`laplace_check`.

    Attributes:
        ratio: smallest profile rise over ``k^2 / 2`` among the probes of the first ring (1 for a Gaussian NLL).
        rises_nats: profile rise of each probe of the first ring (12,), order ``(+e_0, -e_0, +e_1, ...)``.
        flat: the probe points whose rise is below ``LAPLACE_RATIO k^2 / 2``, flattest first
            (NLL, pose and Fisher information at the point; not minima: ``converged`` is False),
            of the ring that failed.
        ratio_outer: the same ratio for the outer ring at ``k_outer`` (nan when it did not run:
            the first ring failed, or no outer ring was asked for).
        k_failed: probe distance of the ring that failed (nan when valid).
        probes: the rings that passed, ``(k, R (12, 3, 3), t (12, 3) m, rise (12,) nats)`` each: the final
            profile probe points (input of :func:`profile_covariance`).
    """

    ratio: float
    rises_nats: np.ndarray
    flat: tuple[Refined, ...]
    ratio_outer: float = float("nan")
    k_failed: float = float("nan")
    probes: tuple[tuple[float, np.ndarray, np.ndarray, np.ndarray], ...] = ()

    @property
    def valid(self) -> bool:
        """The NLL follows its quadratic model at the probes (no flat direction)."""
        return not self.flat

def sigma_points(fisher_left: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Whitening ``W`` (6, 6), start coordinates ``A0`` (12, 6) and held axis (12,) of the probes.

    ``delta = W a`` maps whitened coordinates to the left perturbation ``(dtheta rad, t m)``;
    ``W^T F W = I``. Probe ``2 i + s`` starts at ``a = (-1)^s k e_i``, ``e_i`` along the
    ``i``-th eigenvector of the covariance ``F^-1`` (ascending variance).
    """
    phi, V = np.linalg.eigh(0.5 * (fisher_left + fisher_left.T))
    W = V[:, ::-1] / np.sqrt(phi[::-1])  # largest information first = smallest variance first
    axis = np.repeat(np.arange(6), 2)
    A0 = np.zeros((12, 6))
    A0[np.arange(12), axis] = np.tile([k, -k], 6)
    return W, A0, axis

def laplace_check(lik: Likelihood, best: Refined, k: float = LAPLACE_K, ratio: float = LAPLACE_RATIO,
                  max_iter: int = LAPLACE_ITER, k_outer: float | None = LAPLACE_K_OUTER) -> LaplaceCheck:
    """Profile-probe the NLL of ``lik`` at the 12 ``k``-sigma points of ``best``'s Gaussian, then at ``k_outer``.

    ``best`` must have a positive definite ``fisher_left`` (an observable window). A probe
    stops early once its rise is below ``ratio k^2 / 2`` (it is flat: nothing more to learn).
    When every ``k`` probe passes, the 12 probes at ``k_outer`` (``None``: no outer ring) are
    run the same way, from their own straight starts, with the same ``ratio``: a profile can be
    Gaussian at 3 sigma and collapse beyond (a banana whose 3-sigma profile minima are local
    ones; the probe at 4 sigma no longer has that local minimum and slides into the valley).
    """
    profile = _profile_compiled if kernels.use_compiled() else _profile_numpy
    stop = ratio * 0.5 * k * k
    R, t, f = profile(lik, best, k, max_iter, stop)
    rises = f - best.nll
    low = float(rises.min())
    if low < stop:
        return LaplaceCheck(low / (0.5 * k * k), rises, _flat_points(lik, R, t, rises, stop), k_failed=float(k))
    ring = ((float(k), R, t, rises),)
    if k_outer is None:
        return LaplaceCheck(low / (0.5 * k * k), rises, (), probes=ring)
    stop_o = ratio * 0.5 * k_outer * k_outer
    Ro, to, fo = profile(lik, best, k_outer, max_iter, stop_o)
    rises_o = fo - best.nll
    low_o = float(rises_o.min())
    flat = _flat_points(lik, Ro, to, rises_o, stop_o) if low_o < stop_o else ()
    return LaplaceCheck(low / (0.5 * k * k), rises, flat, low_o / (0.5 * k_outer * k_outer),
                        float(k_outer) if flat else float("nan"),
                        ring if flat else (*ring, (float(k_outer), Ro, to, rises_o)))

def profile_covariance(lik: Likelihood, best: Refined, check: LaplaceCheck, k_outer: float = LAPLACE_K_OUTER,
                       max_iter: int = LAPLACE_ITER) -> tuple[np.ndarray, float]:
    """Profile-likelihood covariance ``(dtheta, t)`` (left perturbation) of a valid check, and its largest factor.

    Each final profile probe point ``delta_s`` (left perturbation from ``best``, rise ``r_s`` nats) of the
    passing ``k`` ring and of the ``k_outer`` ring (run here, to the end, if the check did not run it) is
    mapped to its *1-sigma equivalent point* ``b_s = delta_s / sqrt(2 r_s)``: where a Gaussian with that
    profile rise along the ray would be 1 sigma out. The covariance is their unscented second moment
    ``S = (6 / n) sum_s b_s b_s^T`` (n = 24 points), floored at the CRLB ``C = W W^T``:
    ``C' = W max(W^-1 S W^-T, I) W^T`` (eigenvalues of the whitened moment clipped at 1, so ``C' >= C``).
    For a Gaussian NLL ``b_s = +-e_i`` in the whitened axes and ``C' = C`` exactly. Unlike a per-axis
    variance scale it follows a curved valley: the profile points along a flat axis bend into the stiff
    axes (s2 far windows: the truth 12 CRLB sigmas out along the stiffest axis, only 3.7 nats up), and so
    does ``C'``. Returns ``(C', f)`` with ``f`` the largest eigenvalue of the clipped whitened moment
    (the largest variance factor over the CRLB, >= 1).
    """
    rings = list(check.probes)
    if not any(kk == float(k_outer) for kk, *_ in rings):
        profile = _profile_compiled if kernels.use_compiled() else _profile_numpy
        Ro, to, fo = profile(lik, best, k_outer, max_iter, -np.inf)
        rings.append((float(k_outer), Ro, to, fo - best.nll))
    S = np.zeros((6, 6))
    n = 0
    for _, R, t, rises in rings:
        d = np.concatenate([so3_log_batch(R @ best.R.T), t - best.t_m], axis=1)
        b = d / np.sqrt(2.0 * np.maximum(rises, _RISE_FLOOR))[:, None]
        S += b.T @ b
        n += b.shape[0]
    S *= 6.0 / n
    W, _, _ = sigma_points(best.fisher_left, 1.0)
    Wi = np.linalg.inv(W)
    lam, U = np.linalg.eigh(0.5 * (Wi @ S @ Wi.T + (Wi @ S @ Wi.T).T))
    lam = np.maximum(lam, 1.0)
    WU = W @ U
    C = (WU * lam) @ WU.T
    return 0.5 * (C + C.T), float(lam.max())

def _flat_points(lik: Likelihood, R: np.ndarray, t: np.ndarray, rises: np.ndarray, stop: float) -> tuple[Refined, ...]:
    """The probe points with a rise below ``stop`` (nats), flattest first, with their NLL and Fisher information."""
    flat = np.flatnonzero(rises < stop)
    if flat.size == 0:
        return ()
    flat = flat[np.argsort(rises[flat])]
    f, _, F = lik.evaluate_batch(R[flat], t[flat])
    return tuple(Refined(R[i], t[i], float(fi), 0, False, float("nan"), Fi)
                 for i, fi, Fi in zip(flat, f, F, strict=True))

# ------------------------------------------------------------------ numpy
def _left_jacobian_batch(w: np.ndarray) -> np.ndarray:
    """Left Jacobians of SO(3) at the rows of ``w`` (K, 3) rad -> (K, 3, 3)."""
    th = np.sqrt(np.einsum("ki,ki->k", w, w))
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5, (1.0 - np.cos(ths)) / ths**2)
    b = np.where(small, 1.0 / 6.0, (ths - np.sin(ths)) / ths**3)
    K = hat_rows(w)
    return np.eye(3)[None] + a[:, None, None] * K + b[:, None, None] * (K @ K)

def _whitened_model(W: np.ndarray, A: np.ndarray, g: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gradient (K, 6) and Gauss-Newton Hessian (K, 6, 6) in ``a``.

    ``d NLL / d delta = M^T g`` with ``M = diag(J_l(dtheta), I)`` (``exp(dtheta + h) =
    exp([J_l h]x) exp(dtheta)``, ``g`` the left gradient at the current pose); ``delta = W a``.
    """
    delta = A @ W.T
    M = np.zeros((A.shape[0], 6, 6))
    M[:, :3, :3] = _left_jacobian_batch(delta[:, :3])
    M[:, 3:, 3:] = np.eye(3)
    B = M @ W  # d delta_left / d a
    return np.einsum("kji,kj->ki", B, g), np.transpose(B, (0, 2, 1)) @ F @ B


def _poses(best: Refined, W: np.ndarray, A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    delta = A @ W.T
    return exp_left_batch(delta[:, :3]) @ best.R, best.t_m + delta[:, 3:]


#: The profile probes' iteration: damping ``lam diag H`` from :data:`_LAM0`, steps accepted when the NLL drops.
_PROFILE_RULE = LmRule(max_iter=LAPLACE_ITER, tol=_DEC_TOL, lam0=_LAM0, ridge=0.0, floor=0.0, strict=True,
                       lam_max=np.inf)


def _profile_numpy(lik: Likelihood, best: Refined, k: float, max_iter: int,
                   stop: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The profile probes, one row each of :func:`relloc_ros.solvers.lm.levenberg_marquardt` in the whitened
    coordinates ``a`` (the probe's own axis held): final ``R`` (12, 3, 3), ``t`` (12, 3) m and NLL (12,)."""
    W, A0, axis = sigma_points(best.fisher_left, k)
    held = np.zeros(A0.shape, dtype=bool)
    held[np.arange(A0.shape[0]), axis] = True

    def model(state: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        A, R, t = state
        f, g, F = lik.evaluate_batch(R, t)
        return (f, *_whitened_model(W, A, g, F))

    def retract(state: tuple[np.ndarray, ...], step: np.ndarray) -> tuple[np.ndarray, ...]:
        A = state[0] + step
        return (A, *_poses(best, W, A))

    run = levenberg_marquardt((A0, *_poses(best, W, A0)), model, retract, replace(_PROFILE_RULE, max_iter=max_iter),
                              held=held, keep=lambda f: f - best.nll >= stop)
    _, R, t = run.state
    return R, t, run.f


# --------------------------------------------------------------- compiled
def _profile_compiled(lik: Likelihood, best: Refined, k: float, max_iter: int,
                      stop: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_profile_numpy` through the compiled kernel (same probes and iteration, probe by probe)."""
    smp, nz = kernel_inputs(lik)
    return _profile_kernel(profile_start(best.R, best.t_m, best.nll, best.fisher_left), float(k), smp, nz,
                           bool(lik.with_bearings), profile_rule(max_iter, stop, _DEC_TOL, _LAM0))
