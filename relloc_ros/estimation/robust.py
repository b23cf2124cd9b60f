"""Outliers in a window: a residual chi-square test, and the samples to leave out when it fails.

NLOS ranges (a positive bias of metres on a UWB range) and wild bearings (a reflection, a wrong peak)
are not Gaussian noise; the ML estimate bends to explain them and its CRLB then claims an accuracy it
does not have. :func:`relloc_ros.estimation.pipeline.solve_window` therefore tests every refined answer:

1. **Consistency test** (:func:`consistency`): at the ML estimate the squared normalised residuals, ranges
   ``(d - r)^2 / v(r)`` (1 dof each) and bearings ``angle^2 / s_q^2`` (2 dof each), sum to a chi-square
   with ``N_r + 2 N_b - 6`` dof. It passes at ``CONSISTENCY_P = 0.999`` (a clean window fails it once in a
   thousand). Clean windows stop here: the test costs one residual evaluation.
2. **Outlier removal** (:func:`remove_outliers`, only when the test fails): backward elimination with a
   redescending (skipped, zero weight beyond the threshold) loss. Repeatedly the single least likely
   sample is given weight 0 and the ML estimate is refined again from the last one on the rest, until no
   remaining sample lies beyond ``outlier_sigma`` (default :data:`OUTLIER_SIGMA` = 4) standard deviations
   (a bearing: the same tail probability for its 2 dof) and, once a sample was left out, the test passes on
   the rest (a TOA-only fit absorbs part of a 0.5-1 m bias: its residual falls below 4 sigma while the
   window's chi-square stays high). Samples left out are then re-admitted, most plausible first, when they
   fit the final estimate within the threshold (a range also passes the NLOS test, by its predictive residual
   ``z / sqrt(1 + h)``) and the window stays consistent with them (the contaminated first fit can push a good
   sample out). A range outlier leaves out its whole sample (its bearing too: the refinement
   kernels weight bearings per sample, ranges not); a bearing outlier only its bearing.
   One at a time, because a least-squares fit spreads a large outlier over the good samples: 2-3 NLOS
   ranges of 1-3 m at 0.1 m noise put several good ranges above 4 sigma in the first fit.
   **NLOS test** (once the window had an outlier and the rest fits at :data:`CLEANED_P`): a range at the end of
   a track has a leverage ``h`` of 0.65-0.9 in a TOA-only window (:meth:`relloc_ros.core.likelihood.Likelihood
   .range_leverages`): the fit absorbs that share of its bias, and a 0.5-0.9 m NLOS bias leaves a residual of 1-2
   sigma that no 4-sigma test sees while it moves the pose by 5-8 sigma. So each range left is also tested by
   its studentised residual ``z / sqrt(1 - h)``, one-sided (an NLOS range is only ever too long; a range the fit
   bends towards an absorbed neighbour comes out too short), at the family-wise level ``1 - CLEANED_P`` over the
   ranges left (Bonferroni: 2.9 sigma for 24 ranges); the most significant is left out and the elimination goes
   on. A window whose rest does not fit at :data:`CLEANED_P` is not cleaned further (it is ``inconsistent``: more
   removals could always make it look consistent).
3. The window is then solved on its inliers (candidate search, Laplace check: the covariance is the
   inliers' CRLB), and tested again: at :data:`CLEANED_P` = 0.95 when outliers were left out (the rest must
   fit well), at :data:`INCONSISTENT_P` = 1 - 1e-6 when none was (a clean window whose residuals are merely in
   the 0.1 % tail has no sample beyond the threshold, loses nothing and passes). A window that
   fails it even on its inliers, or needs more than :data:`MAX_OUTLIER_FRACTION` of its ranges or bearings
   removed, is ``inconsistent`` (not published).

Why 4 sigma: a clean sample exceeds it with probability 6e-5 (0.2 % of the clean windows of 25 samples
with bearings would lose one, if they reached step 2 at all, which only 0.1 % do); an NLOS bias of 0.5 m
at 0.1 m noise is 5 sigma, so every bias of at least 1 m is far beyond it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.special import log_ndtr
from scipy.stats import chi2

from relloc_ros import kernels
from relloc_ros.core.likelihood import Likelihood
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.types import Pose, Window
from relloc_ros.kernels.lm import residual_sums
from relloc_ros.solvers.lm import kernel_inputs, refine_batch

__all__ = [
    "CONSISTENCY_P",
    "INCONSISTENT_P",
    "CLEANED_P",
    "OUTLIER_SIGMA",
    "MAX_OUTLIER_FRACTION",
    "Consistency",
    "OutlierFit",
    "consistency",
    "remove_outliers",
    "inlier_likelihood",
]

#: Probability of the chi-square consistency test: a clean window fails it with probability 1 - this.
CONSISTENCY_P = 0.999
#: Probability of the final test when nothing was left out (a clean window in the test's 0.1 % tail).
INCONSISTENT_P = 1.0 - 1e-6
#: Probability of the final test on the inliers when outliers were left out: a window that had outliers is
#: published only if the rest fits well (a bias the fit absorbed, or a good sample left out in its place, leaves
#: the inliers' chi-square in its upper tail: TOA-only windows with two NLOS ranges, bench_robust).
CLEANED_P = 0.95
#: A sample more than this many standard deviations off (bearings: at the same tail probability) is an outlier.
OUTLIER_SIGMA = 4.0
#: A window needing more than this fraction of its ranges (or bearings) removed is ``inconsistent``.
MAX_OUTLIER_FRACTION = 0.3
#: Refinement iterations per elimination step (a warm start: a few are enough).
STEP_ITER = 20


@dataclass(frozen=True)
class Consistency:
    """The residual chi-square test at one estimate."""

    chi2: float
    dof: int
    threshold: float

    @property
    def passed(self) -> bool:
        """The residuals are as small as Gaussian noise makes them (at :data:`CONSISTENCY_P`)."""
        return self.dof > 0 and self.chi2 <= self.threshold


@dataclass(frozen=True)
class OutlierFit:
    """The result of :func:`remove_outliers` (masks over the window's samples)."""

    range_inlier: np.ndarray
    bearing_inlier: np.ndarray | None
    pose: Pose
    window: Window
    likelihood: Likelihood
    capped: bool = False

    @property
    def range_outliers(self) -> tuple[int, ...]:
        """Indices of the samples left out for their range."""
        return tuple(int(i) for i in np.flatnonzero(~self.range_inlier))

    @property
    def bearing_outliers(self) -> tuple[int, ...]:
        """Indices of the samples whose bearing alone was left out."""
        if self.bearing_inlier is None:
            return ()
        return tuple(int(i) for i in np.flatnonzero(~self.bearing_inlier & self.range_inlier))


@lru_cache(maxsize=1024)
def _threshold(dof: int, p: float) -> float:
    return float(chi2.isf(1.0 - p, dof)) if dof > 0 else 0.0


def _logsf(z2: np.ndarray, q: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """Log tail probabilities of the range (1 dof) and bearing (2 dof) residuals."""
    lr = np.log(2.0) + log_ndtr(-np.sqrt(z2))
    return lr, None if q is None else -0.5 * q


def consistency(lik: Likelihood, pose: Pose, p: float = CONSISTENCY_P) -> Consistency:
    """The chi-square test at probability ``p`` of ``lik``'s window at ``pose`` (bearings of weight 0 do not count;
    the sums through the compiled twin :func:`relloc_ros.kernels.lm.residual_sums` when the kernels are on)."""
    dof = lik.d.shape[0] - 6 + (2 * int(np.count_nonzero(lik.bw)) if lik.with_bearings else 0)
    if kernels.use_compiled():
        c = np.ascontiguousarray
        sz, sq = residual_sums(c(pose.R, dtype=float), c(pose.t_m, dtype=float), *kernel_inputs(lik),
                               bool(lik.with_bearings))
        return Consistency(float(sz + sq), dof, _threshold(dof, p))
    z2, q = lik.residuals(pose.R, pose.t_m)
    total = float(np.sum(z2)) + (float(np.sum(q)) if q is not None else 0.0)
    return Consistency(total, dof, _threshold(dof, p))


def inlier_likelihood(w: Window, noise: NoiseModel, with_bearings: bool, range_inlier: np.ndarray,
                      bearing_inlier: np.ndarray | None) -> tuple[Window, Likelihood]:
    """The window of the range inliers and its likelihood with the bearing outliers at weight 0."""
    k = np.flatnonzero(range_inlier)
    sub = Window(w.p1_m[k], w.p2_m[k], w.d_m[k], None if w.u is None else w.u[k],
                 None if w.stamps_s is None else w.stamps_s[k])
    lik = Likelihood(sub, noise, with_bearings)
    if with_bearings and bearing_inlier is not None:
        lik.bw = lik.bw * bearing_inlier[k]
    return sub, lik


def _nlos_logsf(w: Window, full: Likelihood, lik: Likelihood, pose: Pose, r_in: np.ndarray) -> np.ndarray:
    """One-sided log tail probabilities of the ranges' studentised residuals at ``pose`` (the fit of ``lik``, the
    inliers), towards too long: an NLOS range is only ever longer than the true distance.

    Each residual is standardised by its leverage (:meth:`~relloc_ros.core.likelihood.Likelihood.range_leverages`):
    an inlier's by its variance ``1 - h`` (studentised: the fit absorbs ``h`` of a bias on it, most at the ends of
    a track, where ``h`` reaches 0.7-0.9 in TOA-only windows), a left-out range's by its predictive variance
    ``1 + h``. A range the fit bends towards an absorbed NLOS neighbour comes out too short, not too long."""
    r = np.linalg.norm(w.p2_m @ pose.R.T + pose.t_m - w.p1_m, axis=1)
    z2, _ = full.residuals(pose.R, pose.t_m)
    z = np.sign(np.asarray(w.d_m) - r) * np.sqrt(z2)
    h = full.range_leverages(pose.R, pose.t_m, fisher=lik.evaluate(pose.R, pose.t_m)[2])
    t = np.where(r_in, z / np.sqrt(np.maximum(1.0 - h, 1e-3)), z / np.sqrt(1.0 + h))
    return log_ndtr(-t)


def _family_logsf(removed: int, tested: int) -> float:
    """The family-wise threshold (log tail probability) of the NLOS test once a window had an outlier: level
    ``1 - CLEANED_P`` over the ``tested`` ranges left (Bonferroni: 2.9 sigma one-sided for 24 ranges)."""
    return float(np.log((1.0 - CLEANED_P) / tested)) if removed and tested else -np.inf


def remove_outliers(w: Window, noise: NoiseModel, with_bearings: bool, start: Pose,
                    outlier_sigma: float = OUTLIER_SIGMA) -> OutlierFit:
    """Backward elimination from ``start`` (see the module docstring); never removes beyond the caps."""
    n = w.n
    full = Likelihood(w, noise, with_bearings)
    r_in = np.ones(n, dtype=bool)
    b_in = (full.bw > 0) if with_bearings else None
    nb0 = int(np.count_nonzero(b_in)) if b_in is not None else 0
    limit_lr = float(np.log(2.0) + log_ndtr(-outlier_sigma))  # log tail probability of the threshold
    max_r = max(int(MAX_OUTLIER_FRACTION * n), 0)
    max_b = int(MAX_OUTLIER_FRACTION * nb0)
    pose = start
    capped = False
    _, lik = inlier_likelihood(w, noise, with_bearings, r_in, b_in)
    for _ in range(max_r + max_b + 1):
        pose = refine_batch(lik, [pose], max_iter=STEP_ITER)[0].pose
        lr, lb = _logsf(*full.residuals(pose.R, pose.t_m))
        lr = np.where(r_in, lr, 0.0)
        lb = None if lb is None else np.where(b_in & r_in, lb, 0.0)
        worst_r = int(np.argmin(lr))
        worst_b = int(np.argmin(lb)) if lb is not None else -1
        take_bearing = lb is not None and lb[worst_b] < lr[worst_r]
        worst = lb[worst_b] if take_bearing else lr[worst_r]
        n_b = int(np.count_nonzero(b_in & r_in)) if b_in is not None else 0
        removed = n - int(np.count_nonzero(r_in)) + nb0 - n_b
        if worst >= limit_lr and removed > 0 and consistency(lik, pose).passed:
            if not consistency(lik, pose, CLEANED_P).passed:
                break  # the inliers do not fit well: the window will be inconsistent, nothing more to clean
            # the window had outliers and the rest fits: no range left may be too long for the rest (NLOS test)
            family = _family_logsf(removed, int(np.count_nonzero(r_in)))
            ls = np.where(r_in, _nlos_logsf(w, full, lik, pose, r_in), 0.0)
            worst_r, take_bearing = int(np.argmin(ls)), False
            if ls[worst_r] >= family:
                break
        elif worst >= limit_lr and removed == 0:
            break  # nothing beyond the threshold: the window keeps every sample
        if take_bearing and nb0 - int(np.count_nonzero(b_in & r_in)) < max_b:
            b_in[worst_b] = False
        elif not take_bearing and n - int(np.count_nonzero(r_in)) < max_r:
            r_in[worst_r] = False
        else:
            capped = True  # outliers left that the caps keep: the window is inconsistent
            break
        _, lik = inlier_likelihood(w, noise, with_bearings, r_in, b_in)
    # re-admit, most plausible first, what fits the final estimate and keeps the window consistent
    lr, lb = _logsf(*full.residuals(pose.R, pose.t_m))
    removed = n - int(np.count_nonzero(r_in)) + (nb0 - int(np.count_nonzero(b_in & r_in)) if b_in is not None else 0)
    ln = _nlos_logsf(w, full, lik, pose, r_in)
    family = _family_logsf(removed, int(np.count_nonzero(r_in)) + 1)
    cands = [(lr[i], "r", i) for i in np.flatnonzero(~r_in & (lr >= limit_lr) & (ln >= family))]
    if b_in is not None:
        cands += [(lb[i], "b", i) for i in np.flatnonzero(~b_in & r_in & (full.bw > 0) & (lb >= limit_lr))]
    changed = False
    for _, kind, i in sorted(cands, reverse=True):
        r_try, b_try = r_in.copy(), None if b_in is None else b_in.copy()
        if kind == "r":
            r_try[i] = True
            if b_try is not None and full.bw[i] > 0 and lb[i] >= limit_lr:
                b_try[i] = True
        else:
            b_try[i] = True
        _, lik_try = inlier_likelihood(w, noise, with_bearings, r_try, b_try)
        if consistency(lik_try, pose).passed:
            r_in, b_in, changed = r_try, b_try, True
    if changed:
        _, lik = inlier_likelihood(w, noise, with_bearings, r_in, b_in)
        pose = refine_batch(lik, [pose], max_iter=STEP_ITER)[0].pose
    sub, lik = inlier_likelihood(w, noise, with_bearings, r_in, b_in)
    return OutlierFit(r_in, b_in, pose, sub, lik, capped)
