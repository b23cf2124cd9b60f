"""One window in, one published-ready answer out: estimate, covariance, certificate, health.

This is what the ROS estimator node and the offline bag evaluation call. It
never imports rclpy.

Steps of :func:`solve_window` (``refine=True``, the default):

1. the method's convex answer (kept in ``sdr``): for ``sdr_toa``/``sdr_toa_raw`` the
   paper's SDP; for ``sdr_toa_aoa`` the paper's CWLS, first by the fast certified path
   (:func:`relloc_ros.estimation.joint.certified_sdr`), the SDP only when the certificate fails;
   for ``joint_toa_aoa`` the joint CWLS (:func:`relloc_ros.estimation.joint.joint_cwls`);
2. maximum-likelihood refinement (:mod:`relloc_ros.solvers.lm`) from that answer;
   unless a method with bearings got a certified convex answer, also from extra
   starts (rotation-grid starts; joint: also the linear AOA start) and from the
   mirror images of the first two starts in the tracks' planes, all refined in one batch;
3. status: ``unobservable`` (length-scaled Fisher information rank < 6 or
   condition > ``COND_LIMIT``), ``ambiguous`` (a second distinct minimum within
   ``AMBIGUITY_NATS`` of the best, or valley evidence: a distinct point that close in NLL but
   far outside the best minimum's covariance, see :func:`relloc_ros.estimation.ambiguity.search_candidates`),
   else the Laplace check (:func:`relloc_ros.estimation.laplace.laplace_check`): the NLL is profile-probed
   at the 12 ``LAPLACE_K = 3`` sigma points of the CRLB along its eigenvectors, where the
   quadratic model predicts 4.5 nats, and for range-only likelihoods (TOA-only methods, or the
   bearings all gated out), if they pass, at the 12 ``LAPLACE_K_OUTER = 4`` sigma points (8 nats
   predicted; catches valleys whose profile is Gaussian at 3 sigma and collapses beyond, e.g.
   TOA-only N = 50 windows of a long s3 run); a probe that rises less than
   ``LAPLACE_RATIO = 0.5`` of its prediction (the likelihood much flatter than the Gaussian
   claims) makes the window ``ambiguous``
   too (the CRLB would be a dishonest covariance; message ``Laplace check failed ...``,
   candidates: the best minimum and the flat probe points), else ``ok``. It is ``ambiguous``
   and not a status of its own: the answer is as little determined as with two minima (poses
   3 sigma away explain the data about as well), and every consumer (the estimator node, the
   bag evaluation) already withholds ``ambiguous`` poses with a WARN.

``refine=False`` returns the SDR answer as before (``sdr.estimate``, the paper's
algorithm with the lead's polish) with the TOA statuses from the Fisher information only.

Covariance convention (ROS ``PoseWithCovariance``): row-major 6 x 6 over
``(x, y, z, rot X, rot Y, rot Z)``; the rotation perturbation is applied on the
left, ``R = exp([dtheta]x) R_hat``, so ``dtheta`` is about the axes of the
global frame (``frame_id``). ``ok``: the CRLB at the estimate, or, when the 3-sigma Laplace ratio is
below ``PROFILE_COV_GATE = 0.8`` (the profile clearly flatter than the Gaussian), the profile-likelihood
covariance (:func:`relloc_ros.estimation.laplace.profile_covariance`: never smaller than the CRLB, larger along the
curved flat valley; ``covariance_inflation`` is its largest variance factor). ``ambiguous``: the
covariance of the mixture of the candidates (weights ``exp(-NLL)``) about the
best one (after a failed Laplace check: of the best minimum and the flat probe
points). ``unobservable``: ``(F + I / UNINFORMATIVE_VAR)^-1``, i.e. the bound
with a vague prior, huge along the unobservable directions.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from relloc_ros import kernels
from relloc_ros.core.crlb import Crlb, left_jacobian
from relloc_ros.core.likelihood import Likelihood
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import log_of_rotation
from relloc_ros.core.types import Pose, Window, validate_window
from relloc_ros.estimation.ambiguity import (
    AMBIGUITY_NATS,
    Candidates,
    Certificate,
    Observability,
    grid_starts_toa,
    observability,
    search_candidates,
    with_swapped_side,
)
from relloc_ros.estimation.canonical import (
    GH_RULE,
    Frames,
    frames_of,
    left_cov_back,
    left_fisher_back,
    lever_bend_second_order,
    pose_back,
    ros_cov_back,
    ros_cov_back_exact,
    to_canonical,
)
from relloc_ros.estimation.joint import JOINT_METHOD, certified_sdr, joint_cwls, linear_aoa_start
from relloc_ros.estimation.laplace import (
    LAPLACE_K,
    LAPLACE_K_OUTER,
    PROFILE_COV_GATE,
    LaplaceCheck,
    laplace_check,
    profile_covariance,
)
from relloc_ros.estimation.lifting import length_scale_m
from relloc_ros.estimation.robust import (
    CLEANED_P,
    CONSISTENCY_P,
    INCONSISTENT_P,
    OUTLIER_SIGMA,
    Consistency,
    OutlierFit,
    consistency,
    remove_outliers,
)
from relloc_ros.estimation.sdr import METHODS, Estimate, estimate
from relloc_ros.kernels.publish import published_crlb
from relloc_ros.solvers.lm import Refined, refine_batch

__all__ = ["WindowResult", "solve_window", "ros_covariance", "PIPELINE_METHODS", "BEARING_METHODS", "UNINFORMATIVE_VAR"]

PIPELINE_METHODS = (*METHODS, JOINT_METHOD)
#: Methods that need bearings in every window (the node must subscribe to ``bearing`` for these).
BEARING_METHODS = ("sdr_toa_aoa", JOINT_METHOD)
#: Prior variance (m^2 and rad^2) added to the information when the pose is unobservable.
UNINFORMATIVE_VAR = 1e6
#: Rotation-grid starts refined for TOA-only methods and for the joint method.
GRID_STARTS_TOA = 12
GRID_STARTS_JOINT = 12
#: Largest bearing std (rad) for which a certified answer with bearings skips the candidate search.
QUICK_BEARING_STD_RAD = 0.1
_PERM = [3, 4, 5, 0, 1, 2]  # (dtheta, t) -> ROS (t, dtheta)


@dataclass(frozen=True, kw_only=True)
class WindowResult:
    """The answer for one window.

    Attributes:
        method: estimator name.
        pose: the estimate (UAV 2 local -> global); for ``ambiguous`` the best candidate.
        cov_ros: 6 x 6 covariance in ROS order (x, y, z, rot X, rot Y, rot Z), left perturbation.
        bound: the CRLB at the estimate.
        sdr: the raw convex (SDR / CWLS) estimate, before refinement.
        status: "ok", "unobservable", "ambiguous", "inconsistent" (the residuals are too large even without
            the outliers, or too many outliers) or "failed".
        message: human-readable reason for a status other than "ok".
        candidates: the distinct likelihood minima (and valley points) within the ambiguity threshold, best
            first (when ambiguous).
        solve_time_s: wall time of the whole call.
        certificate: tightness / optimality of the convex answer (dual certificate or SDP eigenvalue ratio).
        path: "certified" (no SDP needed) or "sdp".
        refined: the ML refinement ran.
        nll: negative log-likelihood of ``pose`` (nan without refinement).
        ambiguity_gap_nats: NLL of the second-best distinct minimum minus the best (inf if none).
        observability: rank / condition of the length-scaled Fisher information.
        laplace_ratio: smallest profile NLL rise at the 3-sigma probes over the Gaussian's 4.5 nats
            (:func:`relloc_ros.estimation.laplace.laplace_check`; nan when the check did not run).
        laplace_ratio_outer: the same at the 4-sigma probes over 8 nats (nan when that ring did not run:
            the check did not run or its 3-sigma ring failed).
        covariance_inflation: largest variance factor of the published covariance over the CRLB (``ok``
            only: 1 when ``cov_ros`` is the CRLB, > 1 when it is the profile-likelihood covariance of a window
            whose 3-sigma ratio is below :data:`relloc_ros.estimation.laplace.PROFILE_COV_GATE`; nan otherwise).
        consistency_chi2, consistency_dof: the residual chi-square of the answer and its dof
            (:func:`relloc_ros.estimation.robust.consistency`; nan / 0 when not tested).
        outliers_removed: ranges plus bearings left out by the robust pass (:mod:`relloc_ros.estimation.robust`).
        range_outliers, bearing_outliers: their sample indices in the window (a range outlier leaves out its
            sample, bearing included; ``bearing_outliers`` lists samples that lost only their bearing).
        outlier_stamps_ns: stamps of the samples with an outlier (from ``stamps_ns``, else ``stamps_s``).
    """

    method: str
    pose: Pose
    cov_ros: np.ndarray
    bound: Crlb
    sdr: Estimate
    status: str = "ok"
    message: str = ""
    candidates: tuple[Pose, ...] = field(default_factory=tuple)
    solve_time_s: float = 0.0
    certificate: Certificate = field(default_factory=lambda: Certificate("none", False))
    path: str = "sdp"
    refined: bool = False
    nll: float = float("nan")
    ambiguity_gap_nats: float = float("inf")
    observability: Observability | None = None
    laplace_ratio: float = float("nan")
    laplace_ratio_outer: float = float("nan")
    covariance_inflation: float = float("nan")
    consistency_chi2: float = float("nan")
    consistency_dof: int = 0
    outliers_removed: int = 0
    range_outliers: tuple[int, ...] = ()
    bearing_outliers: tuple[int, ...] = ()
    outlier_stamps_ns: tuple[int, ...] = ()

    @property
    def confident(self) -> bool:
        """True when the pose may be published as a confident estimate."""
        return self.status == "ok"


def _ros_order(cov_left: np.ndarray) -> np.ndarray:
    """A left-perturbation covariance over ``(dtheta, t)`` reordered to ROS ``(t, dtheta)``, symmetrised."""
    c = cov_left[np.ix_(_PERM, _PERM)]
    return 0.5 * (c + c.T)


def ros_covariance(bound: Crlb) -> np.ndarray:
    """Reorder the left-perturbation CRLB ``(dtheta, t)`` to ROS ``(t, dtheta)``."""
    return _ros_order(bound.cov_left)


def _bound_from_fisher(pose: Pose, fisher_left: np.ndarray, observable: bool) -> Crlb:
    """The :class:`Crlb` from the left-perturbation Fisher information at ``pose``.

    Whether the bound is finite is decided by ``observable`` (the length-scaled rank and
    condition of :func:`relloc_ros.estimation.ambiguity.observability`), not by the raw matrix: in
    metres and radians a far-away lever arm gives condition numbers above 1e10 for
    well-observed poses (s3, N = 50, windows late in the run), and a raw rank test made
    their status ``ok`` with an infinite covariance. ``rank`` / ``cond`` report the raw
    (phi-parametrised) matrix.
    """
    T = np.eye(6)
    T[:3, :3] = left_jacobian(pose.phi_rad)
    F = 0.5 * (T.T @ fisher_left @ T + (T.T @ fisher_left @ T).T)
    ev = np.linalg.eigvalsh(F)
    rank = int(np.sum(ev > 1e-10 * ev[-1])) if ev[-1] > 0 else 0
    cond = float(ev[-1] / ev[0]) if ev[0] > 0 else float("inf")
    if not observable:
        inf = np.full((6, 6), np.inf)
        return Crlb(F, inf, inf, rank, cond)
    return Crlb(F, np.linalg.inv(F), np.linalg.inv(fisher_left), 6, cond)


def _bound_back(pose: Pose, fisher_left_c: np.ndarray, cov_left_c: np.ndarray | None, rank_c: int,
                frames: Frames) -> Crlb:
    """The canonical-frame bound (left covariance ``cov_left_c``, None when unobservable; rank ``rank_c``) as a
    :class:`Crlb` in the original frames at ``pose`` (the original-frame estimate).

    The covariances are mapped directly (not re-inverted): far from the origin the original-frame information
    is badly conditioned while the canonical one is not.
    """
    T = np.eye(6)
    T[:3, :3] = left_jacobian(pose.phi_rad)
    F_left = left_fisher_back(fisher_left_c, pose.R, frames)
    F = T.T @ F_left @ T
    F = 0.5 * (F + F.T)
    ev = np.linalg.eigvalsh(F)
    cond = float(ev[-1] / ev[0]) if ev[0] > 0 else float("inf")
    if cov_left_c is None:
        inf = np.full((6, 6), np.inf)
        return Crlb(F, inf, inf, rank_c, cond)
    cov_left = left_cov_back(cov_left_c, pose.R, frames)
    Ti = np.linalg.inv(T)
    cov = Ti @ cov_left @ Ti.T
    return Crlb(F, 0.5 * (cov + cov.T), cov_left, 6, cond)


#: The exact map's covariance is published instead of the linearly mapped one when it is this much larger in
#: some direction (below, the CRLB is published unchanged: the map is linear to well within its precision).
UT_GATE = 1.1


def _bend_t(lin: np.ndarray, add_tt: np.ndarray) -> float:
    """:func:`_bend` of ``lin`` plus ``add_tt`` (PSD) in its translation block, ``1 + max eig(add_tt (lin^-1)_tt)``
    (the eigenvalues of ``L^T add_tt L``, ``L L^T = (lin^-1)_tt``); or its upper bound ``1 + tr(add_tt (lin^-1)_tt)``
    when that is already within :data:`UT_GATE` (no eigen-solve) or ``(lin^-1)_tt`` is not positive definite."""
    try:
        T = np.linalg.inv(lin)[:3, :3]
    except np.linalg.LinAlgError:
        return float("inf")
    bound = float(np.sum(add_tt * T))  # tr(add_tt T) >= its largest eigenvalue (both PSD)
    if bound <= UT_GATE - 1.0:
        return 1.0 + bound
    try:
        L = np.linalg.cholesky(0.5 * (T + T.T))
    except np.linalg.LinAlgError:
        return 1.0 + bound
    M = L.T @ add_tt @ L
    return 1.0 + float(np.linalg.eigvalsh(0.5 * (M + M.T))[-1])


def _bend(lin: np.ndarray, ut: np.ndarray) -> float:
    """Largest variance factor of the exact map's covariance over the linear map's (1 for a linear map)."""
    try:
        Li = np.linalg.inv(np.linalg.cholesky(lin))
    except np.linalg.LinAlgError:
        return float("inf")
    return float(np.linalg.eigvalsh(Li @ ut @ Li.T)[-1])


def _published(c_ok: np.ndarray, lin: np.ndarray, canonical_pose: Pose, pose: Pose,
               frames: Frames) -> tuple[np.ndarray, float]:
    """The published covariance of an ``ok`` window (ROS order, original frames) and the exact map's bend.

    ``c_ok``: the canonical covariance (ROS order), ``lin``: its linear map to the original frames at ``pose``.
    Through the exact map (:func:`relloc_ros.estimation.canonical.ros_cov_back_exact`) when a far origin bends it
    beyond :data:`UT_GATE`; its second-order part (:func:`relloc_ros.estimation.canonical.lever_bend_second_order`)
    decides first, without the Gauss-Hermite map, where it is negligible.
    """
    if _bend_t(lin, lever_bend_second_order(c_ok, pose.R, frames)) <= UT_GATE:
        return lin, 1.0
    ut = ros_cov_back_exact(c_ok, canonical_pose, frames)
    bend = _bend(lin, ut)
    return (lin if bend <= UT_GATE else ut), bend


def _published_crlb(canonical_pose: Pose, fisher_left_c: np.ndarray, cov_left_c: np.ndarray,
                    frames: Frames) -> tuple[Pose, Crlb, np.ndarray, float]:
    """The pose, bound and published covariance (:func:`_published`) in the original frames of an ``ok`` window
    whose covariance is the CRLB (canonical left covariance ``cov_left_c``); in one compiled call
    (:func:`relloc_ros.kernels.publish.published_crlb`) when the kernels are on."""
    if kernels.use_compiled():
        cc = np.ascontiguousarray
        R, t, _, F, cond, cov, cov_left, cov_ros, bend = published_crlb(
            cc(canonical_pose.R, dtype=float), cc(canonical_pose.t_m, dtype=float), cc(fisher_left_c, dtype=float),
            cc(frames.A1), cc(frames.m1_m), cc(frames.A2), cc(frames.m2_m), GH_RULE[0], GH_RULE[1], UT_GATE)
        return Pose(R, t), Crlb(F, cov, cov_left, 6, float(cond)), cov_ros, float(bend)
    pose = pose_back(canonical_pose, frames)
    bound = _bound_back(pose, fisher_left_c, cov_left_c, 6, frames)
    cov, bend = _published(_ros_order(cov_left_c), ros_covariance(bound), canonical_pose, pose, frames)
    return pose, bound, cov, bend


def _estimate_back(e: Estimate, frames: Frames) -> Estimate:
    """The convex estimate in the original frames."""
    p = pose_back(Pose(e.R, e.t_m), frames)
    return dataclasses.replace(e, R=p.R, t_m=p.t_m, phi_rad=log_of_rotation(p.R))


def _vague_left(fisher_left: np.ndarray) -> np.ndarray:
    """``(F + I / UNINFORMATIVE_VAR)^-1`` over ``(dtheta, t)`` of one Fisher information (6, 6) or a stack (k, 6, 6)."""
    return np.linalg.inv(fisher_left + np.eye(6) / UNINFORMATIVE_VAR)


def _vague_covariance(fisher_left: np.ndarray) -> np.ndarray:
    return _ros_order(_vague_left(fisher_left))


def _mixture_covariance(cands: Candidates, keep: int) -> np.ndarray:
    """Covariance (ROS order) of the mixture of the first ``keep`` minima, about the best one."""
    best, minima = cands.best, cands.minima[:keep]
    nll = np.array([m.nll for m in minima])
    wts = np.exp(-(nll - nll.min()))
    wts /= wts.sum()
    vague = _vague_left(np.stack([m.fisher_left for m in minima]))
    e = np.array([np.concatenate([m.t_m - best.t_m, log_of_rotation(m.R @ best.R.T)]) for m in minima])
    cov = _ros_order(np.tensordot(wts, vague, axes=1)) + (e.T * wts) @ e
    return 0.5 * (cov + cov.T)


def _quick(with_bearings: bool, path: str, w: Window, noise: NoiseModel) -> bool:
    """A single ML start suffices: certified convex answer and informative bearings.

    Informative: the bearing std at every measured range is at most
    :data:`QUICK_BEARING_STD_RAD`; weaker bearings do not break the TOA mirror or
    the TOA local minima, so the full candidate search runs.
    """
    if not with_bearings or path != "certified":
        return False
    return bool(np.max(noise.bearing_std_rad(w.d_m)) <= QUICK_BEARING_STD_RAD)


def _convex_answer(method: str, w: Window, noise: NoiseModel, constraints: str,
                   lik: Likelihood) -> tuple[Estimate, Certificate, str, list[Pose]]:
    """The method's convex answer, its certificate, the path taken and the extra ML starts.

    Extra starts: none when :func:`_quick` (certified convex answer, informative
    bearings that break the TOA mirror); otherwise rotation-grid starts (and for
    the joint method the linear AOA start).
    """
    if method == JOINT_METHOD and not np.any(lik.bw):
        # every bearing is gated out (too noisy): the likelihood is TOA-only's, so are the starts,
        # and the joint method gives exactly the TOA-only answer
        return _convex_answer("sdr_toa", Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s), noise, constraints, lik)
    if method == JOINT_METHOD:
        j = joint_cwls(w, noise)
        if _quick(True, j.path, w, noise):
            return j.estimate, j.certificate, j.path, []
        R0, t0 = linear_aoa_start(w)
        return j.estimate, j.certificate, j.path, [Pose(R0, t0), *grid_starts_toa(lik, top=GRID_STARTS_JOINT)]
    extra: list[Pose] = []
    fast = None
    if method == "sdr_toa_aoa" and constraints == "tight":
        fast = certified_sdr(method, w, noise)
    elif method != "sdr_toa_aoa":
        # TOA only: no fast attempt. The TOA relaxation of a 5 s window is rarely tight (certified in
        # 6-8 % of s3 windows), so polishing and certifying first cost 3.4 ms per window and saved an SDP
        # in few: measured 31.9 -> 28.0 ms median per s3 window without it.
        extra = grid_starts_toa(lik, top=GRID_STARTS_TOA)
    if fast is not None and fast.estimate is not None:
        if method == "sdr_toa_aoa" and not _quick(True, "certified", w, noise):
            extra = grid_starts_toa(lik, top=GRID_STARTS_JOINT)
        return fast.estimate, fast.certificate, "certified", extra
    e = estimate(method, w, noise, constraints)
    cert = Certificate("eig_ratio", bool(e.tight), float("nan"), e.eig_ratio, float("nan"))
    if method == "sdr_toa_aoa" and not extra:
        extra = grid_starts_toa(lik, top=GRID_STARTS_JOINT)
    return e, cert, "sdp", extra


#: The published minimum is refined on until its Newton decrement is below this (nats; the float64 floor of a
#: window's NLL is ~1e-20): the candidate search stops at 1e-6 (~1e-3 standard deviations), which is where
#: two frames of the same data could stop one step apart; at 1e-18 they agree to ~1e-9 of a standard deviation.
FLOOR_TOL = 1e-20
#: Below ~1e-14 nats a window's NLL changes less than its own float64 rounding, so the polish also accepts a step
#: that raises it by at most this much relative to ``|NLL|`` (a Fisher-scoring step there is a Newton step into
#: the minimum; the slack only keeps rounding from rejecting it).
FLOOR_SLACK = 1e-14
#: At most this many extra iterations (2-4 reach the floor: Fisher scoring converges about 1e-4 per step here).
FLOOR_ITER = 40


def _to_rounding_floor(lik: Likelihood, best: Refined) -> Refined:
    """``best`` refined to :data:`FLOOR_TOL`, so the published pose does not depend on where the search stopped."""
    slack = FLOOR_SLACK * max(1.0, abs(best.nll))
    r = refine_batch(lik, [best.pose], FLOOR_ITER, FLOOR_TOL, slack, on_so3=True)[0]
    if not (np.isfinite(r.nll) and r.nll <= best.nll + 1e-9):  # the NLLs of the two back ends differ in rounding
        return best
    return Refined(r.R, r.t_m, r.nll, best.iterations + r.iterations, best.converged or r.converged, r.decrement,
                   r.fisher_left)


def solve_window(
    method: str, w: Window, noise: NoiseModel, constraints: str = "tight", refine: bool = True,
    robust: bool = True, outlier_sigma: float = OUTLIER_SIGMA,
) -> WindowResult:
    """Estimate the pose of one window and attach a covariance, a certificate and a status.

    Args:
        method: one of :data:`PIPELINE_METHODS`.
        w: the window.
        noise: the noise model (ranges and bearings).
        constraints: SDP constraint set of the ``sdr_*`` methods ("tight" or "paper";
            the fast certified path is used with "tight" only).
        refine: run the ML refinement and the ambiguity search (the raw answer stays in ``sdr``).
        robust: test the refined answer's residuals and, when they are too large, solve again without the
            outliers (:mod:`relloc_ros.estimation.robust`; needs ``refine``).
        outlier_sigma: a sample this many standard deviations off is an outlier (the robust pass only).

    Raises:
        ValueError: unknown method or an invalid window (see ``validate_window``).
    """
    if method not in PIPELINE_METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {PIPELINE_METHODS}")
    t0 = time.perf_counter()
    with_bearings = method in BEARING_METHODS
    validate_window(w, 6, need_bearings=with_bearings)
    frames = frames_of(w)  # solve in the window's own frames: invariant to both odometry origins and axes
    w = to_canonical(w, frames)
    L_m = length_scale_m(w.p1_m, w.p2_m, w.d_m)
    lik = Likelihood(w, noise, with_bearings)
    if not refine:
        if method == JOINT_METHOD:
            j = joint_cwls(w, noise)
            e, cert, path = j.estimate, j.certificate, j.path
        else:
            e = estimate(method, w, noise, constraints)
            cert, path = Certificate("eig_ratio", bool(e.tight), float("nan"), e.eig_ratio, float("nan")), "sdp"
        pose = Pose(e.R, e.t_m)
        _, _, F = lik.evaluate(pose.R, pose.t_m)
        return _finish(method, pose, F, e, cert, path, None, L_m, t0, lik.nll(pose.R, pose.t_m), refined=False,
                       frames=frames)
    e, cert, path, extra = _convex_answer(method, w, noise, constraints, lik)
    quick = _quick(with_bearings, path, w, noise)
    cands = search_candidates(lik, [Pose(e.R, e.t_m), *extra], L_m, mirrors=not quick)
    best = cands.best
    check, fit, check_p = None, None, CONSISTENCY_P
    if robust:
        check = consistency(lik, best.pose)
        if not check.passed:
            # outliers: leave them out one at a time, then solve the inliers' window again from that estimate
            fit = remove_outliers(w, noise, with_bearings, best.pose, outlier_sigma)
            lik = fit.likelihood
            L_m = length_scale_m(fit.window.p1_m, fit.window.p2_m, fit.window.d_m)
            starts = [fit.pose, *(grid_starts_toa(lik, top=GRID_STARTS_TOA) if extra else [])]
            cands = search_candidates(lik, starts, L_m, mirrors=not quick)
            best = cands.best
            cleaned = bool(fit.range_outliers or fit.bearing_outliers)
            check_p = CLEANED_P if cleaned else INCONSISTENT_P
            check = consistency(lik, best.pose, check_p)
    range_only = not lik.with_bearings or not np.any(lik.bw)  # bearings absent or all gated out
    if not quick and not cands.ambiguous and range_only:  # searched from UAV 2's side too
        cands = with_swapped_side(lik, cands, L_m, GRID_STARTS_TOA, convex=Pose(e.R, e.t_m))
        if cands.best is not best:
            best = cands.best
            check = consistency(lik, best.pose, check_p) if robust else None
    best = _to_rounding_floor(lik, best)
    cands = Candidates((best, *cands.minima[1:]))
    obs = observability(best.fisher_left, L_m)
    laplace = None
    if obs.observable and not cands.ambiguous:
        # the outer (4-sigma) ring for range-only likelihoods only: with bearings it flags 80 % of the far s3
        # long-run windows whose NEES is 7.3 (docs/beyond.md)
        laplace = laplace_check(lik, best, k_outer=LAPLACE_K_OUTER if range_only else None)
    prof = None
    if laplace is not None and laplace.valid and laplace.ratio < PROFILE_COV_GATE:
        # the profile is clearly flatter than the Gaussian (a banana): publish the profile-likelihood covariance
        prof = profile_covariance(lik, best, laplace)
    return _finish(method, best.pose, best.fisher_left, e, cert, path, cands, L_m, t0, best.nll, refined=True,
                   obs=obs, laplace=laplace, prof=prof, frames=frames, check=check, fit=fit, stamps=_stamps_ns(w))


def _stamps_ns(w: Window) -> np.ndarray | None:
    """The window's integer stamps (ns) when it has them (a StampedWindow), else from ``stamps_s``."""
    s = getattr(w, "stamps_ns", None)
    if s is not None:
        return np.asarray(s, dtype=np.int64)
    return None if w.stamps_s is None else np.round(np.asarray(w.stamps_s) * 1e9).astype(np.int64)


def _outlier_fields(fit: OutlierFit | None, stamps: np.ndarray | None) -> dict:
    """The outlier attributes of :class:`WindowResult`."""
    if fit is None:
        return {}
    rng, brg = fit.range_outliers, fit.bearing_outliers
    idx = tuple(sorted(set(rng) | set(brg)))
    st = () if stamps is None else tuple(int(stamps[i]) for i in idx)
    return {"range_outliers": rng, "bearing_outliers": brg, "outliers_removed": len(rng) + len(brg),
            "outlier_stamps_ns": st}


def _outlier_note(fit: OutlierFit) -> str:
    return (f"{len(fit.range_outliers)} range and {len(fit.bearing_outliers)} bearing outliers removed"
            f" (samples {', '.join(str(i) for i in sorted(set(fit.range_outliers) | set(fit.bearing_outliers)))})")


def _laplace_message(check: LaplaceCheck) -> str:
    k = check.k_failed
    ratio = check.ratio if k == LAPLACE_K else check.ratio_outer
    pred = 0.5 * k**2
    return (f"Laplace check failed: a {k:g}-sigma profile probe rises {ratio * pred:.2f} nats where the"
            f" CRLB's Gaussian predicts {pred:g} (ratio {ratio:.2f}); {len(check.flat)} flat probe points")


def _finish(method: str, pose: Pose, fisher_left: np.ndarray, e: Estimate, cert: Certificate, path: str,
            cands: Candidates | None, L_m: float, t0: float, nll: float, refined: bool,
            obs: Observability | None = None, laplace: LaplaceCheck | None = None,
            prof: tuple[np.ndarray, float] | None = None, frames: Frames | None = None,
            check: Consistency | None = None, fit: OutlierFit | None = None,
            stamps: np.ndarray | None = None) -> WindowResult:
    obs = obs or observability(fisher_left, L_m)
    canonical_pose = pose
    if frames is None:
        bound = _bound_from_fisher(pose, fisher_left, obs.observable)
        cov_left_c = bound.cov_left
    else:  # only the canonical bound's left covariance is used (below: mapped to the original frames)
        cov_left_c = np.linalg.inv(fisher_left) if obs.observable else None
    gap = cands.gap_nats if cands is not None else float("inf")
    status, message, candidates, inflation = "ok", "", (), float("nan")
    if not obs.observable:
        status = "unobservable"
        message = f"Fisher information (length-scaled) rank {obs.rank}/6, condition {obs.cond:.2e}"
        cov = _vague_covariance(fisher_left)
    elif cands is not None and cands.ambiguous:
        keep = sum(1 for m in cands.minima if m.nll - cands.best.nll < AMBIGUITY_NATS)
        status = "ambiguous"
        message = (f"{keep} likelihood minima or valley points within {AMBIGUITY_NATS} nats"
                   f" (second-best gap {gap:.3g} nats)")
        candidates = tuple(m.pose for m in cands.minima[:keep])
        cov = _mixture_covariance(cands, keep)
    elif cands is not None and laplace is not None and not laplace.valid:
        status, message = "ambiguous", _laplace_message(laplace)
        points = Candidates((cands.best, *laplace.flat))
        candidates = tuple(m.pose for m in points.minima)
        cov = _mixture_covariance(points, len(points.minima))
    elif prof is not None:
        cov, inflation = _ros_order(prof[0]), prof[1]
    else:
        cov, inflation = None, 1.0  # the CRLB: ros_covariance(bound) below, in the original frames
    if fit is not None and status in ("ok", "ambiguous") and check is not None and (fit.capped or not check.passed):
        status, candidates, inflation = "inconsistent", (), float("nan")
        why = "more outliers than the caps allow" if fit.capped else "even"
        message = (f"residual chi-square {check.chi2:.1f} (threshold {check.threshold:.1f}, {check.dof} dof), {why}"
                   f" with " + _outlier_note(fit))
        cov = _vague_covariance(fisher_left)
    elif fit is not None and fit.range_outliers + fit.bearing_outliers:
        message = _outlier_note(fit) + (f"; {message}" if message else "")
    if frames is not None:  # back to the window's original frames
        if status == "ok" and cov is None:  # the CRLB (ok: observable, so the bound is finite)
            pose, bound, cov, bend = _published_crlb(canonical_pose, fisher_left, cov_left_c, frames)
        else:
            pose = pose_back(canonical_pose, frames)
            rank_c = 6 if obs.observable else _bound_from_fisher(canonical_pose, fisher_left, False).rank
            bound = _bound_back(pose, fisher_left, cov_left_c, rank_c, frames)
            if status == "ok":  # the profile-likelihood covariance
                cov, bend = _published(cov, ros_cov_back(cov, pose.R, frames), canonical_pose, pose, frames)
            else:
                cov, bend = (ros_covariance(bound) if cov is None else ros_cov_back(cov, pose.R, frames)), 1.0
        if status == "ok" and bend > UT_GATE:  # the exact map's covariance is published
            inflation = max(inflation, bend)
        candidates = tuple(pose_back(c, frames) for c in candidates)
        e = _estimate_back(e, frames)
    ratio = laplace.ratio if laplace is not None else float("nan")
    ratio_outer = laplace.ratio_outer if laplace is not None else float("nan")
    if cov is None:
        cov = ros_covariance(bound)
    chi2_fields = {} if check is None else {"consistency_chi2": check.chi2, "consistency_dof": check.dof}
    return WindowResult(
        method=method, pose=pose, cov_ros=cov, bound=bound, sdr=e, status=status, message=message,
        candidates=candidates, solve_time_s=time.perf_counter() - t0, certificate=cert, path=path, refined=refined,
        nll=nll, ambiguity_gap_nats=gap, observability=obs, laplace_ratio=ratio, laplace_ratio_outer=ratio_outer,
        covariance_inflation=inflation, **chi2_fields, **_outlier_fields(fit, stamps))
