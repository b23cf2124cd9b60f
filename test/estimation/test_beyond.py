"""Seeded Monte Carlo tests (CI size) beyond the paper: CRLB efficiency, NEES, flags, joint method, certificates.

The full figures come from ``benchmarks/bench_beyond.py``; the bounds here are
looser by the Monte Carlo error of the small run counts.
"""

from __future__ import annotations

import numpy as np
import pytest

from relloc_ros.core.crlb import crlb
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import rotation_angle_rad, so3_exp, so3_log
from relloc_ros.core.types import Pose, Window
from relloc_ros.estimation.ambiguity import (
    dual_certificate,
    mirror_poses,
    observability,
    rotation_constraint_matrices,
    toa_lifting_constraint_matrices,
)
from relloc_ros.estimation.joint import JOINT_METHOD, certified_sdr, joint_cwls, lift
from relloc_ros.estimation.laplace import (
    LAPLACE_ITER,
    LAPLACE_K_OUTER,
    LAPLACE_RATIO,
    PROFILE_COV_GATE,
    _profile_compiled,
    _profile_numpy,
    laplace_check,
    profile_covariance,
    sigma_points,
)
from relloc_ros.estimation.pipeline import PIPELINE_METHODS, solve_window
from relloc_ros.estimation.sdr import estimate
from relloc_ros.kernels.laplace import _jacobi_eigh
from relloc_ros.kernels.lm import evaluate_full
from relloc_ros.sim.scenario import make_scenario, simulate, true_ranges

N = 25
NOISE = NoiseModel.from_db(-20, eta=0.3)


def _toa_only(w: Window) -> Window:
    return Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s)


def _nees(res, pose) -> float:
    e = np.concatenate([pose.t_m - res.pose.t_m, so3_log(pose.R @ res.pose.R.T)])
    return float(e @ np.linalg.solve(res.cov_ros, e))


# ------------------------------------------------------------ certificates
@pytest.mark.parametrize("name", ["s2", "s3", "s4"])
def test_joint_cwls_noise_free_is_certified_and_exact(name: str) -> None:
    sc = make_scenario(name, n_samples=N)
    j = joint_cwls(simulate(sc, None), NOISE)
    assert j.path == "certified" and j.certificate.certified
    assert rotation_angle_rad(j.estimate.R, sc.pose.R) < 1e-6
    assert np.linalg.norm(j.estimate.t_m - sc.pose.t_m) < 1e-4


def test_fast_path_equals_sdp_answer() -> None:
    sc = make_scenario("s3", n_samples=N)
    w = simulate(sc, NOISE, np.random.default_rng(1))
    fast = certified_sdr("sdr_toa_aoa", w, NOISE)
    assert fast.estimate is not None and fast.certificate.certified
    sdp = estimate("sdr_toa_aoa", w, NOISE)
    assert rotation_angle_rad(fast.estimate.R, sdp.R) < 1e-4
    assert np.linalg.norm(fast.estimate.t_m - sdp.t_m) < 1e-3


def test_certificate_rejects_a_wrong_feasible_point() -> None:
    sc = make_scenario("s3", n_samples=N)
    w = simulate(sc, None)
    # noise-free joint cost: the truth has zero cost, a rotated pose does not
    from relloc_ros.estimation.joint import _problem

    prob = _problem(w, NOISE)
    mats = rotation_constraint_matrices(17, 16)[0] + toa_lifting_constraint_matrices()[0]
    R = so3_exp(np.array([0.0, 0.0, 0.5])) @ sc.pose.R
    y_bad = lift(R, prob.scaled_t(R, sc.pose.t_m))
    assert not dual_certificate(prob.D, y_bad, mats).certified
    y_true = lift(sc.pose.R, prob.scaled_t(sc.pose.R, sc.pose.t_m))
    assert dual_certificate(prob.D, y_true, mats).certified


def test_constraint_matrices_hold_on_so3() -> None:
    R = so3_exp(np.array([0.4, -0.3, 1.1]))
    t = np.array([1.0, -2.0, 0.5])
    y = lift(R, t)
    rot, rhs = rotation_constraint_matrices(17, 16)
    lif, rhs2 = toa_lifting_constraint_matrices()
    for C, c in zip(rot + lif, rhs + rhs2, strict=True):
        assert y @ C @ y == pytest.approx(c, abs=1e-12)


# ------------------------------------------------------- CRLB efficiency
@pytest.mark.parametrize(("name", "mu"), [("s3", 0.0), ("s4", 2.0)])
def test_toa_aoa_refined_reaches_the_crlb(name: str, mu: float) -> None:
    noise = NoiseModel.from_db(-20, mu=mu, d_ref_m=30.0, eta=0.3)
    sc = make_scenario(name, n_samples=N)
    bound = crlb(sc.pose, sc.p1_m, sc.p2_m, noise, True)
    rng = np.random.default_rng(7)
    err_phi, err_t, nees = [], [], []
    for _ in range(30):
        r = solve_window("sdr_toa_aoa", simulate(sc, noise, rng), noise)
        assert r.status == "ok"
        err_phi.append(np.linalg.norm(r.pose.phi_rad - sc.pose.phi_rad))
        err_t.append(np.linalg.norm(r.pose.t_m - sc.pose.t_m))
        nees.append(_nees(r, sc.pose))
    # 30 runs: the RMSE ratio has a Monte Carlo std of ~8 %
    assert np.sqrt(np.mean(np.square(err_phi))) / bound.rmse_phi_rad < 1.3
    assert np.sqrt(np.mean(np.square(err_t))) / bound.rmse_t_m < 1.3
    assert 4.0 < np.mean(nees) < 8.5


def test_toa_only_refined_reaches_the_crlb_on_s3() -> None:
    sc = make_scenario("s3", n_samples=N)
    bound = crlb(sc.pose, sc.p1_m, sc.p2_m, NOISE, False)
    rng = np.random.default_rng(8)
    err = []
    for _ in range(15):
        r = solve_window("sdr_toa", _toa_only(simulate(sc, NOISE, rng)), NOISE)
        assert r.status == "ok"
        err.append(np.linalg.norm(r.pose.phi_rad - sc.pose.phi_rad))
    assert np.sqrt(np.mean(np.square(err))) / bound.rmse_phi_rad < 1.45


# ---------------------------------------------------- flags and candidates
@pytest.mark.parametrize("method", ["sdr_toa_aoa", JOINT_METHOD, "sdr_toa"])
def test_s1_is_flagged_unobservable(method: str) -> None:
    sc = make_scenario("s1", n_samples=N)
    rng = np.random.default_rng(9)
    for _ in range(6):
        w = simulate(sc, NOISE, rng)
        r = solve_window(method, w if method != "sdr_toa" else _toa_only(w), NOISE)
        assert r.status == "unobservable" and not r.confident
        assert "rank" in r.message
        assert np.all(np.isfinite(r.cov_ros)) and np.max(np.diag(r.cov_ros)) > 1e3


def test_s4_toa_mirror_is_flagged_ambiguous_with_both_candidates() -> None:
    sc = make_scenario("s4", n_samples=N)
    mirror = mirror_poses(sc.pose, sc.p1_m, sc.p2_m, 30.0)[0]
    assert np.allclose(true_ranges(mirror, sc.p1_m, sc.p2_m), true_ranges(sc.pose, sc.p1_m, sc.p2_m))
    rng = np.random.default_rng(10)
    for _ in range(6):
        r = solve_window("sdr_toa", _toa_only(simulate(sc, NOISE, rng)), NOISE)
        assert r.status == "ambiguous" and not r.confident
        assert len(r.candidates) >= 2
        near = [min(rotation_angle_rad(c.R, p.R) for c in r.candidates) for p in (sc.pose, mirror)]
        assert max(near) < 0.5  # the truth and its mirror are both among the candidates
        ev = np.linalg.eigvalsh(r.cov_ros)
        assert ev[0] > 0 and np.all(np.isfinite(ev))


def test_observability_separates_s1_from_s4() -> None:
    for name, expect in (("s1", False), ("s4", True)):
        sc = make_scenario(name, n_samples=N)
        F = crlb(sc.pose, sc.p1_m, sc.p2_m, NOISE, False).fisher
        # fisher over phi; observability is invariant to the left-Jacobian change for rank
        assert observability(F, 30.0).observable is expect


# ------------------------------------------------------------ joint method
def _paired_rot_rmse(name: str, noise: NoiseModel, seed: int, *solvers) -> list[float]:
    """Rotation RMSE (rad) of each ``solver(w) -> WindowResult`` over the same 8 seeded windows."""
    sc = make_scenario(name, n_samples=N)
    rng = np.random.default_rng(seed)
    errs = [[] for _ in solvers]
    for _ in range(8):
        w = simulate(sc, noise, rng)
        for e, solve in zip(errs, solvers, strict=True):
            e.append(np.linalg.norm(solve(w).pose.phi_rad - sc.pose.phi_rad))
    return [float(np.sqrt(np.mean(np.square(e)))) for e in errs]


def test_joint_is_not_worse_than_toa_only_at_large_eta() -> None:
    noise = NoiseModel.from_db(-20, eta=20.0)
    joint, toa = _paired_rot_rmse("s3", noise, 12, lambda w: solve_window(JOINT_METHOD, w, noise),
                                  lambda w: solve_window("sdr_toa", _toa_only(w), noise))
    assert joint <= 1.02 * toa


def test_joint_beats_paper_toa_aoa_at_moderate_eta() -> None:
    noise = NoiseModel.from_db(-20, eta=3.0)
    joint, paper = _paired_rot_rmse("s4", noise, 13, lambda w: solve_window(JOINT_METHOD, w, noise),
                                    lambda w: solve_window("sdr_toa_aoa", w, noise, refine=False))
    assert joint < paper


# --------------------------------------------------------------- pipeline API
def test_pipeline_result_fields_and_errors() -> None:
    assert JOINT_METHOD in PIPELINE_METHODS
    sc = make_scenario("s3", n_samples=N)
    w = simulate(sc, NOISE, np.random.default_rng(2))
    r = solve_window(JOINT_METHOD, w, NOISE)
    assert r.status == "ok" and r.confident and r.refined
    assert r.cov_ros.shape == (6, 6) and np.allclose(r.cov_ros, r.cov_ros.T)
    assert np.linalg.eigvalsh(r.cov_ros)[0] > 0
    assert r.certificate.kind in ("dual", "eig_ratio") and np.isfinite(r.nll)
    raw = solve_window("sdr_toa_aoa", w, NOISE, refine=False)
    assert not raw.refined and np.allclose(raw.pose.R, raw.sdr.R)
    with pytest.raises(ValueError, match="unknown method"):
        solve_window("nope", w, NOISE)
    with pytest.raises(ValueError, match="bearings"):
        solve_window(JOINT_METHOD, _toa_only(w), NOISE)


def test_unconverged_start_near_the_best_is_refined_to_its_minimum() -> None:
    """An unconverged point 3.2 nats above the best (s4, eta = 3) is refined on, not taken for a minimum.

    It descends to the best minimum; the point itself stays valley evidence (0.19 rad away yet
    only 3.2 nats worse: > 6 nats of Gaussian excess), so the window is not published as confident.
    """
    from relloc_ros.core.likelihood import Likelihood
    from relloc_ros.estimation.ambiguity import _refine_all, gaussian_excess_nats

    noise = NoiseModel.from_db(-20, eta=3.0)
    rng = np.random.default_rng(11)
    sc = make_scenario("s4", n_samples=N)
    simulate(sc, noise, rng)
    w = simulate(sc, noise, rng)
    r = solve_window(JOINT_METHOD, w, noise)
    assert r.status == "ambiguous" and len(r.candidates) == 2
    lik = Likelihood(w, noise, True)
    out, first = _refine_all(lik, list(r.candidates), 1)
    assert not first[1].converged and first[1].nll - first[0].nll < 6.0
    assert all(o.converged for o in out)
    assert abs(out[1].nll - out[0].nll) < 1e-6 and rotation_angle_rad(out[1].R, out[0].R) < 1e-4
    assert gaussian_excess_nats(first[1], out[0]) > 6.0


def test_diverse_grid_picks_are_apart() -> None:
    from relloc_ros.estimation.ambiguity import _diverse, _rotation_grid

    Rs = _rotation_grid(512)
    picked = _diverse(Rs, np.arange(512), 12, 0.5)
    assert len(picked) == 12 and picked[0] == 0
    for i, a in enumerate(picked):
        for b in picked[:i]:
            assert rotation_angle_rad(Rs[a], Rs[b]) > 0.5
    # greedy: every skipped rotation before the last pick is within 0.5 rad of an earlier pick
    for j in range(picked[-1]):
        if j not in picked:
            assert min(rotation_angle_rad(Rs[j], Rs[p]) for p in picked if p < j) <= 0.5


def test_long_valley_is_flagged_ambiguous() -> None:
    """s2 TOA-only: the ML minimum is 0.31 rad off (NEES ~400 under its CRLB) and unimodal, but a far start
    stops in a valley 2.4 nats above it, ~25 sigma away: the window must not be published as confident."""
    from relloc_ros.core.likelihood import Likelihood
    from relloc_ros.core.types import Pose
    from relloc_ros.estimation.ambiguity import gaussian_excess_nats
    from relloc_ros.solvers.lm import refine_batch

    noise = NoiseModel.from_db(-20, eta=0.3)
    sc = make_scenario("s2", n_samples=N)
    rng = np.random.default_rng(100)
    for _ in range(7):
        simulate(sc, noise, rng)
    w = simulate(sc, noise, rng)
    wt = Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s)
    r = solve_window("sdr_toa", wt, noise)
    assert r.status == "ambiguous" and len(r.candidates) >= 2
    lik = Likelihood(wt, noise, False)
    best, other = refine_batch(lik, [r.candidates[0]], 0)[0], refine_batch(lik, [r.candidates[1]], 0)[0]
    assert other.nll - best.nll < 6.0 and gaussian_excess_nats(other, best) > 6.0
    assert isinstance(r.candidates[1], Pose)


def test_observable_far_lever_arm_gets_a_finite_covariance() -> None:
    """Late 50-sample windows of a long s3 run: raw Fisher condition > 1e10 (m vs rad), yet observable."""
    noise = NoiseModel.from_db(-20, eta=0.3)
    big = make_scenario("s3", n_samples=751)
    rng = np.random.default_rng(7)
    conds = []
    for k in (5, 8, 10, 13):
        sub = big.samples(50 * k, 50 * (k + 1))
        w = simulate(sub, noise, rng, with_bearings=False)
        r = solve_window("sdr_toa", w, noise)
        assert r.observability.observable
        assert np.all(np.isfinite(r.cov_ros)) and np.all(np.isfinite(r.bound.cov))
        conds.append(r.bound.cond)
    assert max(conds) > 1e10  # the case a raw rank test called rank 5


# ------------------------------------------------------- Laplace validity
def _toa_lik(name: str, noise: NoiseModel, rng: np.random.Generator | None = None):
    from relloc_ros.core.likelihood import Likelihood

    sc = make_scenario(name, n_samples=N)
    w = _toa_only(simulate(sc, noise if rng is not None else None, rng))
    return sc, w, Likelihood(w, noise, False)


def test_laplace_check_sees_the_s2_valley_and_vanishes_at_low_noise() -> None:
    """s2 TOA-only, noise-free ranges, probed at the truth: at -20 dB the likelihood is a curved valley
    (a 3-sigma profile probe rises ~1 nat, not 4.5); at -60 dB the Gaussian is exact (Laplace's limit)."""
    from relloc_ros.estimation.laplace import LAPLACE_RATIO, laplace_check, sigma_points
    from relloc_ros.solvers.lm import refine_batch

    sc, _, lik = _toa_lik("s2", NOISE)
    best = refine_batch(lik, [sc.pose], 0)[0]
    c = laplace_check(lik, best)
    assert not c.valid and c.ratio < 0.35 and len(c.flat) >= 1
    assert laplace_check(lik, best, max_iter=0).valid  # straight probes (no profile) do not see the valley
    # a flat point is a real pose 3 sigma out along its probe axis that fits within LAPLACE_RATIO * 4.5 nats
    W, _, _ = sigma_points(best.fisher_left, 3.0)
    for p in c.flat:
        a = np.linalg.solve(W, np.concatenate([so3_log(p.R @ best.R.T), p.t_m - best.t_m]))
        assert np.any(np.isclose(np.abs(a), 3.0, atol=1e-6))  # the held coordinate
        assert p.nll - best.nll < LAPLACE_RATIO * 4.5 and abs(p.nll - lik.nll(p.R, p.t_m)) < 1e-9
    quiet = NoiseModel.from_db(-60, eta=0.3)
    sc, _, lik = _toa_lik("s2", quiet)
    c = laplace_check(lik, refine_batch(lik, [sc.pose], 0)[0])
    assert c.valid and 0.97 < c.ratio < 1.03


@pytest.mark.parametrize(("name", "method"), [("s3", "sdr_toa"), ("s2", "sdr_toa_aoa"), ("s4", JOINT_METHOD)])
def test_laplace_check_is_a_no_op_on_well_observed_noise_free_windows(name: str, method: str) -> None:
    sc = make_scenario(name, n_samples=N)
    w = simulate(sc, None)
    r = solve_window(method, _toa_only(w) if method == "sdr_toa" else w, NOISE)
    assert r.status == "ok" and 0.8 < r.laplace_ratio < 1.05  # s3 TOA-only in its canonical frames: 0.845
    from relloc_ros.estimation.pipeline import ros_covariance

    # the published covariance is the CRLB, widened only by the lever arm's bend (s3 TOA-only: 1.54x along one
    # direction, the rotation-translation correlation of a 40 m pair), never the profile covariance or a mixture
    crlb = ros_covariance(r.bound)
    Li = np.linalg.inv(np.linalg.cholesky(crlb))
    factors = np.linalg.eigvalsh(Li @ r.cov_ros @ Li.T)
    # sin theta < theta: the exact map's first order is a little less than the linear one's in some direction
    assert factors[0] > 0.99 and factors[-1] < 2.0
    assert np.isclose(factors[-1], max(r.covariance_inflation, 1.0))


def test_confident_wrong_s2_mu2_window_is_flagged_by_the_laplace_check() -> None:
    """bench_beyond's one `ok` s2 mu = 2 TOA-only window of 200 (seed 102, run 156): 0.13 rad off, NEES 76
    under its CRLB, second minimum 6.7 nats up. The Laplace check makes it ambiguous; its mixture
    covariance is honest about the truth."""
    noise = NoiseModel.from_db(-20, mu=2.0, d_ref_m=30.0, eta=0.3)
    sc = make_scenario("s2", n_samples=N)
    rng = np.random.default_rng(102)
    for _ in range(156):
        simulate(sc, noise, rng)
    r = solve_window("sdr_toa", _toa_only(simulate(sc, noise, rng)), noise)
    # in the window's canonical frames the candidate search finds the second minimum (0.75 nats up) itself
    assert r.status == "ambiguous" and not r.confident and len(r.candidates) >= 2
    assert np.allclose(r.candidates[0].R, r.pose.R) and rotation_angle_rad(r.pose.R, sc.pose.R) > 0.1
    assert _nees(r, sc.pose) < 12.0


@pytest.mark.parametrize(("name", "mu", "bearings", "eta"), [("s3", 2.0, False, 0.3), ("s2", 0.0, False, 0.3),
                                                             ("s4", 0.0, True, 1.0), ("s2", 2.0, True, 3.0)])
def test_compiled_laplace_probes_equal_the_numpy_path(name: str, mu: float, bearings: bool, eta: float) -> None:
    from relloc_ros import kernels
    from relloc_ros.core.likelihood import Likelihood
    from relloc_ros.solvers.lm import kernel_inputs, refine_batch

    if not kernels.NUMBA:
        pytest.skip("numba not installed or RELLOC_ROS_NO_NUMBA set")
    noise = NoiseModel.from_db(-20, mu=mu, d_ref_m=30.0, eta=eta)
    sc = make_scenario(name, n_samples=N)
    w = simulate(sc, noise, np.random.default_rng(4))
    lik = Likelihood(w if bearings else _toa_only(w), noise, bearings)
    best = refine_batch(lik, [sc.pose], 40)[0]
    g, F = np.empty(6), np.empty((6, 6))
    f = evaluate_full(best.R, best.t_m, *kernel_inputs(lik), bearings, g, F, np.empty((3, 6)))
    f0, g0, F0 = lik.evaluate(best.R, best.t_m)
    assert abs(f - f0) < 1e-9 and np.allclose(g, g0, atol=1e-8) and np.allclose(F, F0, rtol=1e-10)
    ev, V = _jacobi_eigh(F0)
    assert np.allclose(ev, np.linalg.eigvalsh(F0), rtol=1e-10, atol=1e-12 * ev[-1])
    assert np.allclose(V @ np.diag(ev) @ V.T, F0, atol=1e-12 * ev[-1]) and np.allclose(V.T @ V, np.eye(6), atol=1e-12)
    for it in (0, 2, LAPLACE_ITER):
        a = _profile_compiled(lik, best, 3.0, it, 2.25)[2].reshape(6, 2)
        b = _profile_numpy(lik, best, 3.0, it, 2.25)[2].reshape(6, 2)
        assert np.allclose(np.sort(a, 1), np.sort(b, 1), atol=1e-8)  # eigenvector signs may differ: +-k pairs


def _long_window(name: str, k: int, draw: int, seed: int, with_bearings: bool = True):
    """``(sub, w)``: draw ``draw`` of window ``k`` (samples [50 k, 50 k + 50)) of a 150 s run of ``name``."""
    sub = make_scenario(name, n_samples=751).samples(50 * k, 50 * k + 50)
    rng = np.random.default_rng(seed)
    for _ in range(draw):
        simulate(sub, NOISE, rng, with_bearings=with_bearings)
    return sub, simulate(sub, NOISE, rng, with_bearings=with_bearings)


def _long_s3_window(k: int, draw: int):
    """TOA-only draw ``draw`` of window ``k`` of a 150 s s3 run, generator seed ``k``."""
    return _long_window("s3", k, draw, k, with_bearings=False)


def test_outer_laplace_ring_flags_the_confident_wrong_long_run_window() -> None:
    """Long s3 run, window 10 (~120 m apart), draw 9: the ML estimate is the truth basin's minimum, no second
    minimum, the 3-sigma ring is Gaussian (ratio ~0.82), yet NEES 55 under the CRLB. The 4-sigma profile ring
    sees the valley (ratio ~0.20)."""
    from relloc_ros.core.likelihood import Likelihood
    from relloc_ros.estimation.canonical import frames_of, to_canonical
    from relloc_ros.solvers.lm import refine_batch

    sub, w = _long_s3_window(10, 9)
    r = solve_window("sdr_toa", w, NOISE)
    assert r.ambiguity_gap_nats > 6.0
    assert r.laplace_ratio >= LAPLACE_RATIO > r.laplace_ratio_outer  # only the outer ring fails
    assert r.status == "ambiguous" and r.message.startswith("Laplace check failed: a 4-sigma profile probe")
    assert np.allclose(r.candidates[0].R, r.pose.R) and len(r.candidates) >= 2
    f = frames_of(w)  # the check runs in the window's own frames
    lik = Likelihood(to_canonical(w, f), NOISE, False)
    Rc = f.A1 @ r.pose.R @ f.A2.T
    best = refine_batch(lik, [Pose(Rc, f.A1 @ (r.pose.R @ f.m2_m + r.pose.t_m - f.m1_m))], 0)[0]
    assert laplace_check(lik, best, k_outer=None).valid  # without the outer ring: `ok`, NEES 55
    from relloc_ros.estimation.pipeline import ros_covariance

    e = np.concatenate([sub.pose.t_m - r.pose.t_m, so3_log(sub.pose.R @ r.pose.R.T)])
    assert e @ np.linalg.solve(ros_covariance(r.bound), e) > 25.0  # the CRLB it would have published
    c = laplace_check(lik, best)
    W, _, _ = sigma_points(best.fisher_left, LAPLACE_K_OUTER)
    for p in c.flat:  # real poses 4 sigma out along their probe axis, within 0.5 * 8 nats of the best
        a = np.linalg.solve(W, np.concatenate([so3_log(p.R @ best.R.T), p.t_m - best.t_m]))
        assert np.any(np.isclose(np.abs(a), LAPLACE_K_OUTER, atol=1e-6))
        assert p.nll - best.nll < LAPLACE_RATIO * 8.0


def test_outer_laplace_ring_keeps_a_well_posed_long_run_window_and_skips_bearings() -> None:
    """Window 1 (~38 m apart) of the same run: both rings Gaussian. With bearings the outer ring does not run."""
    from relloc_ros.estimation.laplace import LAPLACE_RATIO

    _, w = _long_s3_window(1, 0)
    r = solve_window("sdr_toa", w, NOISE)
    assert r.status == "ok" and r.laplace_ratio_outer > LAPLACE_RATIO and r.laplace_ratio > LAPLACE_RATIO
    sc = make_scenario("s3", n_samples=N)
    wb = simulate(sc, NOISE, np.random.default_rng(5))
    rb = solve_window("sdr_toa_aoa", wb, NOISE)
    assert rb.status == "ok" and np.isfinite(rb.laplace_ratio) and np.isnan(rb.laplace_ratio_outer)


def test_mirror_of_the_best_minimum_is_searched() -> None:
    """Long s4 run, window 0 (N = 50), draw 3: the relaxation is not tight (it mixes the two mirror images:
    its optimal face holds both, and where on that face the interior point stops depends on the back end's
    rounding; the numpy IPM stops in UAV 1's track plane, where the SDR's own mirror start is the same
    point), so the other image is only sure to be found by mirroring the best minimum. Both images explain
    the ranges exactly: ambiguous, not `ok`.

    Which image the starts reach first depends on rounding (back end, CPU); the outcome must not:
    ``test_long_run_s4_toa_only_windows_are_never_confident`` fails without the mirror search."""
    from relloc_ros.estimation import ambiguity

    _, wb = _long_window("s4", 0, 3, 600)
    w = Window(wb.p1_m, wb.p2_m, wb.d_m, None, wb.stamps_s)
    r = solve_window("sdr_toa", w, NOISE)
    n1, c1, rms1 = ambiguity.fit_plane(w.p1_m)
    assert rms1 < 1e-9 and r.sdr.eig_ratio > 0.05  # a planar track (an exact mirror), a relaxation of rank > 1
    assert r.status == "ambiguous" and r.ambiguity_gap_nats < 1e-3
    z = sorted(float(n1 @ (c.t_m - c1)) for c in r.candidates[:2])
    assert z[0] < -5.0 and z[1] > 5.0  # one image on each side of the plane (truth: +10 m)


def test_long_run_s4_toa_only_windows_are_never_confident() -> None:
    """Consecutive N = 50 windows of a 150 s s4 run (planar tracks: an exact mirror): never `ok` in TOA-only.

    Before the mirror of the best minimum was searched, 5-6 % of these were `ok` in the wrong image
    (NEES ~6e5; ``bench_beyond --only longrun``)."""
    big = make_scenario("s4", n_samples=751)
    statuses = []
    for k in (0, 3, 7, 10, 14):
        sub = big.samples(50 * k, 50 * k + 50)
        rng = np.random.default_rng(600 + k)
        for _ in range(4):
            w = simulate(sub, NOISE, rng, with_bearings=False)
            statuses.append(solve_window("sdr_toa", w, NOISE).status)
    assert statuses.count("ok") == 0 and statuses.count("ambiguous") == len(statuses), statuses


def test_gaussian_window_publishes_exactly_the_crlb() -> None:
    """s3, N = 25, TOA-AOA (3-sigma ratio ~0.95, above the gate): the profile covariance does not run and
    ``cov_ros`` is the CRLB bit for bit. Called anyway, it stays within a few % of the CRLB (the profile is
    Gaussian: every 1-sigma equivalent point is ~ +-e_i in the whitened axes)."""
    from relloc_ros.core.likelihood import Likelihood
    from relloc_ros.estimation.pipeline import ros_covariance
    from relloc_ros.solvers.lm import refine_batch

    sc = make_scenario("s3", n_samples=N)
    w = simulate(sc, NOISE, np.random.default_rng(5))
    r = solve_window("sdr_toa_aoa", w, NOISE)
    assert r.status == "ok" and r.laplace_ratio >= PROFILE_COV_GATE
    assert r.covariance_inflation == 1.0 and np.array_equal(r.cov_ros, ros_covariance(r.bound))
    lik = Likelihood(w, NOISE, True)
    best = refine_batch(lik, [r.pose], 0)[0]
    C, f = profile_covariance(lik, best, laplace_check(lik, best, k_outer=None))
    assert 1.0 <= f < 1.1
    W, _, _ = sigma_points(best.fisher_left, 1.0)
    assert np.all(np.linalg.eigvalsh(np.linalg.solve(W, np.linalg.solve(W, C).T)) >= 1.0 - 1e-9)  # C >= CRLB


def test_far_s2_window_publishes_the_exact_map_of_its_covariance() -> None:
    """Long s2 run, window 5 (~264 m apart), TOA-AOA draw 4: `ok` in the window's own frames (3-sigma ratio 0.80).
    UAV 2's origin sits ~260 m from its track and the rotation sd is 0.116 rad, so the published ``t`` (that
    origin in UAV 1's frame) lies on a banana: the CRLB mapped linearly has NEES 170 at the truth, the exact map
    of the same Gaussian (Gauss-Hermite over the rotation) NEES ~16."""
    from relloc_ros.estimation.pipeline import ros_covariance

    sub, w = _long_window("s2", 5, 4, 605)
    r = solve_window("sdr_toa_aoa", w, NOISE)
    assert r.status == "ok" and r.laplace_ratio >= LAPLACE_RATIO
    crlb_ros = ros_covariance(r.bound)
    e = np.concatenate([sub.pose.t_m - r.pose.t_m, so3_log(sub.pose.R @ r.pose.R.T)])
    assert e @ np.linalg.solve(crlb_ros, e) > 100.0 and _nees(r, sub.pose) < 25.0
    assert r.covariance_inflation > 5.0  # along the lever arm: the L theta^2 / 2 the linear map puts at 0
    np.testing.assert_allclose(r.cov_ros[3:, 3:], crlb_ros[3:, 3:], rtol=1e-9)  # the rotation block is exact


def test_profile_covariance_numpy_path_equals_the_compiled_one() -> None:
    """The same far s2 window: the numpy path gives the same profile covariance as the compiled one."""
    from relloc_ros import kernels
    from relloc_ros.core.likelihood import Likelihood
    from relloc_ros.solvers.lm import refine_batch

    _, w = _long_window("s2", 5, 4, 605)
    r = solve_window("sdr_toa_aoa", w, NOISE)
    lik = Likelihood(w, NOISE, True)
    best = refine_batch(lik, [r.pose], 0)[0]
    with kernels.use_backend("numba"):
        C1, f1 = profile_covariance(lik, best, laplace_check(lik, best, k_outer=None))
    with kernels.use_backend("numpy"):
        C2, f2 = profile_covariance(lik, best, laplace_check(lik, best, k_outer=None))
    assert np.isclose(f1, f2, rtol=1e-6) and np.allclose(C1, C2, rtol=1e-6, atol=1e-12 * np.abs(C1).max())


@pytest.mark.parametrize("samples, a, b, start", [(60, 9, 4, 30), (100, 7, 5, 31)])
def test_range_only_window_is_searched_from_the_peers_side_too(
        monkeypatch: pytest.MonkeyPatch, samples: int, a: int, b: int, start: int) -> None:
    """K = 10 TOA-only swarm (seed 7). Pair (9, 4), samples 30-54 of a 60-sample run: from UAV 1's side the search
    finds no second minimum within 6 nats and both Laplace rings pass, yet the truth is 4.6 nats above the minimum
    and ~17 sigma away (NEES ~300); from UAV 2's side the search stops in the valley between them. Pair (7, 5),
    samples 31-55 of a 100-sample run: UAV 1's side misses the best minimum (1.6 nats lower, in the truth's basin)
    that UAV 2's side finds from the convex answer; alone it publishes NEES ~460. Ambiguous from both sides."""
    from dataclasses import replace

    from relloc_ros.core.likelihood import Likelihood
    from relloc_ros.estimation import pipeline
    from relloc_ros.swarm import make_swarm, pose_error, simulate_swarm

    sw = make_swarm(10, 7, max_range_m=1000.0)
    m = simulate_swarm(sw, NOISE, np.random.default_rng(8), 0, samples, with_bearings=False)

    def window(i: int, j: int) -> Window:
        w = m.window(i, j, start, 25)
        return replace(w, d_m=w.d_m.astype(np.float32).astype(float))  # as sensor_msgs/Range carries them

    for i, j in ((a, b), (b, a)):
        r = solve_window("sdr_toa", window(i, j), NOISE)
        assert r.status == "ambiguous", (i, j, r.message)
        truth = sw.relative_pose(i, j)
        lik = Likelihood(window(i, j), NOISE, False)
        assert lik.nll(truth.R, truth.t_m) - lik.nll(r.pose.R, r.pose.t_m) < 6.0
    with monkeypatch.context() as mp:  # one side only: published, confident and wrong
        mp.setattr(pipeline, "with_swapped_side", lambda lik, cands, *args, **kwargs: cands)
        r = solve_window("sdr_toa", window(a, b), NOISE)
        err = pose_error(sw.relative_pose(a, b), r.pose)
        assert r.status == "ok" and err @ np.linalg.solve(r.cov_ros, err) > 100.0
