"""The gravity-aligned 4-DoF estimator: exactness, Jacobians, CRLB efficiency, bias, lever arms, observability."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from relloc_ros import kernels
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import rot_z
from relloc_ros.core.types import Pose, Window
from relloc_ros.estimation import pipeline
from relloc_ros.estimation.dof4 import (
    ROLL_PITCH_VAR_RAD2,
    Dof4Config,
    Likelihood4,
    Solution4,
    antenna_positions,
    bearing_data,
    closed_form_4dof,
    cov4_to_ros,
    fisher_4dof,
    lm_4dof,
    profile_starts_nll,
    solve_window_4dof,
)
from relloc_ros.estimation.lifting import length_scale_m
from relloc_ros.io.odometry import OdomAssembler, OdomAssemblerConfig, OdomErrorModel
from relloc_ros.sim.ground import GroundConfig, feed, ground_run
from relloc_ros.sim.scenario import make_scenario, simulate

YAW = 0.7
EXACT = GroundConfig(duration_s=40.0, scale_error=(0.0, 0.0), heading_drift_rad_per_s=(0.0, 0.0), range_std_m=0.0)


def _yaw(res) -> float:
    return float(np.arctan2(res.pose.R[1, 0], res.pose.R[0, 0]))


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def _s3_yaw(n: int = 25):
    return make_scenario("s3", phi_rad=np.array([0.0, 0.0, YAW]), n_samples=50)


def _ground_windows(cfg: GroundConfig, n: int = 200) -> tuple:
    run = ground_run(cfg)
    return run, feed(run, OdomAssembler(OdomAssemblerConfig(window_size=n)))


def test_noise_free_exact_3d_tz_free():
    sc = _s3_yaw()
    w = simulate(sc, None).head(25)
    res = solve_window_4dof(w, NoiseModel(0.01), Dof4Config())
    assert res.status == "ok", res.message
    assert abs(_wrap(_yaw(res) - YAW)) <= 1e-6
    assert np.linalg.norm(res.pose.t_m - sc.pose.t_m) <= 1e-5
    # the closed form alone (the relaxation) is exact too, and tight
    x, gap = closed_form_4dof(w.p1_m, w.p2_m, w.d_m, np.full(25, 0.01), Dof4Config())
    assert abs(_wrap(x[0] - YAW)) <= 1e-6 and np.linalg.norm(x[1:4] - sc.pose.t_m) <= 1e-5
    assert gap < 1e-8 and res.certificate.certified


def test_noise_free_exact_level_ground_with_bias():
    run, ws = _ground_windows(GroundConfig(**{**EXACT.__dict__, "bias_m": 0.25}))
    cfg = Dof4Config(bias=True, tz_prior_m=0.0)
    for w in ws:
        res = solve_window_4dof(w, NoiseModel(0.01), cfg)
        i = int(np.searchsorted(run.stamps_ns, w.stamps_ns[0]))
        assert res.status == "ok", res.message
        assert abs(_wrap(_yaw(res) - run.truth_yaw_rad[i])) <= 1e-6
        assert np.linalg.norm(res.pose.t_m - run.truth_t_m[i]) <= 1e-5
        assert "bias +0.250 m" in res.message


def test_lever_arms_needed_and_used():
    levers = {"lever1_m": (0.12, -0.05, 0.1), "lever2_m": (-0.1, 0.08, 0.1)}
    run, ws = _ground_windows(GroundConfig(**{**EXACT.__dict__, **levers}))
    w = ws[0]
    i = int(np.searchsorted(run.stamps_ns, w.stamps_ns[0]))
    good = solve_window_4dof(w, NoiseModel(0.01), Dof4Config(tz_prior_m=0.0, **levers))
    bad = solve_window_4dof(w, NoiseModel(0.01), Dof4Config(tz_prior_m=0.0))
    err = lambda r: abs(_wrap(_yaw(r) - run.truth_yaw_rad[i])) + np.linalg.norm(r.pose.t_m - run.truth_t_m[i])  # noqa: E731
    assert err(good) <= 1e-5
    assert err(bad) > 1e3 * err(good) and err(bad) > 1e-3
    # the antenna sits at p + R l with the odometry attitude
    q1, _ = antenna_positions(w, Dof4Config(**levers))
    np.testing.assert_allclose(q1[5], w.p1_m[5] + w.R1[5] @ np.array(levers["lever1_m"]))
    with pytest.raises(ValueError, match="attitudes"):
        solve_window_4dof(Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s), NoiseModel(0.01), Dof4Config(**levers))


@pytest.mark.parametrize("bias,model", [(False, None), (True, OdomErrorModel(0.1, 0.01, 0.02))])
def test_jacobian_and_gradient_match_finite_differences(bias, model):
    run, ws = _ground_windows(GroundConfig(duration_s=25.0, seed=3), n=100)
    w = ws[0]
    cfg = Dof4Config(bias=bias, bias_prior_std_m=0.3, tz_prior_m=0.0, odom_model=model)
    lik = Likelihood4(w.p1_m, w.p2_m, w.d_m, np.full(w.n, 0.02), cfg, w.stamps_s)
    rng = np.random.default_rng(1)
    x = np.r_[1.1, 2.0, -1.0, 0.1, [0.05] if bias else [], lik.nuisance_start() + 0.01 * rng.standard_normal(
        4 if model else 0)]
    e, J, _ = lik.residuals(x)
    f, g, _ = lik.evaluate(x)
    h = 1e-6
    for k in range(x.size):
        dx = np.zeros_like(x)
        dx[k] = h
        num = -(lik.residuals(x + dx)[0] - lik.residuals(x - dx)[0]) / (2 * h)
        np.testing.assert_allclose(J[:, k], num, rtol=1e-5, atol=1e-7)
        num_g = (lik.evaluate(x + dx)[0] - lik.evaluate(x - dx)[0]) / (2 * h)
        assert abs(g[k] - num_g) <= 1e-5 * (1 + abs(num_g))


@pytest.mark.skipif(not kernels.NUMBA, reason="numba not installed or RELLOC_ROS_NO_NUMBA set")
def test_compiled_refinement_matches_numpy():
    run, ws = _ground_windows(GroundConfig(duration_s=25.0, seed=4), n=100)
    w = ws[0]
    cfg = Dof4Config(bias=True, bias_prior_std_m=0.3, tz_prior_m=0.0, odom_model=OdomErrorModel(0.1, 0.01, 0.02))
    lik = Likelihood4(w.p1_m, w.p2_m, w.d_m, np.full(w.n, 0.02), cfg, w.stamps_s)
    x0 = np.r_[0.3, 1.0, 1.0, 0.0, 0.0, lik.nuisance_start()]
    with kernels.use_backend("numba"):
        fast = [lm_4dof(lik, x0), lm_4dof(lik, x0, fixed_yaw=True)]
    with kernels.use_backend("numpy"):
        slow = [lm_4dof(lik, x0), lm_4dof(lik, x0, fixed_yaw=True)]
    for a, b in zip(fast, slow, strict=True):
        np.testing.assert_allclose(a[0], b[0], atol=1e-8)
        assert abs(a[1] - b[1]) <= 1e-9 * (1 + abs(b[1]))
        np.testing.assert_allclose(a[2], b[2], rtol=1e-7, atol=1e-9)
    with kernels.use_backend("numpy"):
        r_slow = solve_window_4dof(w, NoiseModel(0.01), cfg)
    with kernels.use_backend("numba"):
        r_fast = solve_window_4dof(w, NoiseModel(0.01), cfg)
    assert r_fast.status == r_slow.status
    np.testing.assert_allclose(r_fast.pose.t_m, r_slow.pose.t_m, atol=1e-6)
    np.testing.assert_allclose(r_fast.cov_ros, r_slow.cov_ros, rtol=1e-5, atol=1e-12)


@pytest.mark.skipif(not kernels.NUMBA, reason="numba not installed or RELLOC_ROS_NO_NUMBA set")
@pytest.mark.parametrize("tz,bias", [(0.0, False), (None, True), (0.2, True), (None, False)])
def test_compiled_profile_starts_match_numpy(tz, bias):
    """The yaw-profile starts and their NLLs, compiled and numpy (tz fixed or free, with and without a bias)."""
    rng = np.random.default_rng(7)
    q1, q2 = rng.normal(size=(25, 3)), rng.normal(size=(25, 3)) + 3.0
    d = np.linalg.norm(q2 - q1, axis=1) + 0.1
    cfg = Dof4Config(tz_prior_m=tz, bias=bias, bias_prior_std_m=0.2 if bias else None)
    lik = Likelihood4(q1, q2, d, np.full(25, 0.02), cfg)
    with kernels.use_backend("numba"):
        Xc, fc = profile_starts_nll(lik, lik.v)
    with kernels.use_backend("numpy"):
        Xn, fn = profile_starts_nll(lik, lik.v)
    assert Xc.shape == (24, cfg.n_pose)
    np.testing.assert_allclose(Xc, Xn, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(fc, fn, rtol=1e-9, atol=1e-9)
    assert np.all(np.diff(Xc[:, 0]) > 0)  # yaws round the circle


@pytest.mark.skipif(not kernels.NUMBA, reason="numba not installed or RELLOC_ROS_NO_NUMBA set")
@pytest.mark.parametrize("tz,bias", [(0.0, False), (None, True), (0.2, True), (None, False)])
def test_compiled_closed_form_matches_numpy(tz, bias):
    """The closed form (relaxation answer and tightness gap), compiled and numpy, on noisy and noise-free ranges."""
    rng = np.random.default_rng(9)
    q1, q2 = rng.normal(size=(25, 3)), rng.normal(size=(25, 3)) + 3.0
    yaw, t = 0.7, np.array([1.0, -2.0, 0.2 if tz is None else tz])
    d = np.linalg.norm(q2 @ rot_z(yaw).T + t - q1, axis=1) + (0.3 if bias else 0.0)
    cfg = Dof4Config(tz_prior_m=tz, bias=bias, bias_prior_std_m=0.2 if bias else None)
    L = length_scale_m(q1, q2, d)
    for noisy in (False, True):
        dd = d + (0.05 * rng.standard_normal(25) if noisy else 0.0)
        v = np.full(25, 0.02) * (1.0 + rng.random(25))
        with kernels.use_backend("numba"):
            xc, gc = closed_form_4dof(q1, q2, dd, v, cfg, L)
        with kernels.use_backend("numpy"):
            xn, gn = closed_form_4dof(q1, q2, dd, v, cfg, L)
        np.testing.assert_allclose(xc, xn, rtol=1e-9, atol=1e-9)
        assert abs(gc - gn) <= 1e-9 * (1.0 + gn)
        if not noisy:
            assert abs(np.angle(np.exp(1j * (xn[0] - yaw)))) < 1e-6 and gn < 1e-6


def test_profile_minima_keep_the_closed_form_every_local_minimum_and_the_lowest():
    from relloc_ros.estimation.dof4 import PROFILE_BEST, _profile_minima

    f = np.array([5.0, 4.0, 6.0, 7.0, 8.0, 9.0, 10.0, 3.0, 12.0, 13.0, 14.0, 15.0])  # minima at 1 and 7
    rows = _profile_minima(f)
    assert rows[0] == 0 and {2, 8} <= set(rows.tolist())  # rows are 1 + profile index
    assert len(rows) == 1 + len({1, 7} | set(np.argsort(f)[:PROFILE_BEST].tolist()))


def test_monte_carlo_rmse_at_the_crlb():
    """Seeded Monte Carlo, sigma 0.1 m, N = 25 on s3 with a yaw-only truth: RMSE / sqrt(CRLB) <= 1.10."""
    sc = _s3_yaw()
    noise = NoiseModel(0.01)
    w0 = simulate(sc, None).head(25)
    cfg = Dof4Config(profile_check=False)
    F = fisher_4dof(YAW, sc.pose.t_m, w0.p1_m, w0.p2_m, np.full(25, 0.01), cfg)
    crlb = np.linalg.inv(F)
    rng = np.random.default_rng(12)
    ey, et, ok = [], [], 0
    for _ in range(200):
        w = simulate(sc, noise, rng, with_bearings=False).head(25)
        res = solve_window_4dof(w, noise, cfg)
        ok += res.status == "ok"
        ey.append(_wrap(_yaw(res) - YAW))
        et.append(res.pose.t_m - sc.pose.t_m)
    ry = np.sqrt(np.mean(np.square(ey))) / np.sqrt(crlb[0, 0])
    rt = np.sqrt(np.mean(np.sum(np.square(et), axis=1))) / np.sqrt(np.trace(crlb[1:4, 1:4]))
    assert ok >= 190
    assert ry <= 1.10 and rt <= 1.10, (ry, rt)
    assert ry >= 0.85 and rt >= 0.85, (ry, rt)  # an estimator far below the bound would mean a wrong bound


def test_level_run_tz_unobservable_without_prior_and_6dof_withholds():
    _, exact = _ground_windows(EXACT)
    res = solve_window_4dof(exact[0], NoiseModel(0.0025), Dof4Config())
    assert res.status == "unobservable" and "tz" in res.message
    run, ws = _ground_windows(GroundConfig(duration_s=20.0, seed=1, range_std_m=0.05))
    w = ws[0]
    # with noise tz = +-|dz| (the mirror in the common plane) explain the ranges alike: withheld either way
    assert solve_window_4dof(w, NoiseModel(0.0025), Dof4Config()).status in ("unobservable", "ambiguous")
    assert solve_window_4dof(w, NoiseModel(0.0025), Dof4Config(tz_prior_m=0.0)).status == "ok"
    six = pipeline.solve_window("sdr_toa", w, NoiseModel(0.0025))
    assert six.status in ("unobservable", "ambiguous")


def test_collinear_tracks_are_ambiguous():
    """Both UAVs on straight lines at one height: the pose mirrored in UAV 1's line explains the ranges."""
    ts = np.arange(60) * 0.1
    p1 = np.column_stack([0.15 * ts, np.zeros_like(ts), np.zeros_like(ts)])
    p2 = np.column_stack([0.12 * ts, np.zeros_like(ts), np.zeros_like(ts)])
    truth = Pose(rot_z(0.9), np.array([1.0, 3.0, 0.0]))
    d = np.linalg.norm(truth.apply(p2) - p1, axis=1)
    res = solve_window_4dof(Window(p1, p2, d + 0.01 * np.random.default_rng(0).standard_normal(60), None, ts),
                            NoiseModel(1e-4), Dof4Config(tz_prior_m=0.0))
    assert res.status != "ok"


def test_published_covariance_layout():
    C = np.diag([0.01, 0.04, 0.09, 0.16])
    C[0, 1] = C[1, 0] = 0.001
    R = cov4_to_ros(C)
    assert R[5, 5] == 0.01 and R[0, 0] == 0.04 and R[2, 2] == 0.16 and R[0, 5] == 0.001
    assert R[3, 3] == R[4, 4] == ROLL_PITCH_VAR_RAD2
    sc = _s3_yaw()
    res = solve_window_4dof(simulate(sc, NoiseModel(0.01), np.random.default_rng(0)).head(25), NoiseModel(0.01))
    sol = Solution4.of(res)
    assert np.all(np.linalg.eigvalsh(res.cov_ros) > 0) and sol.cov.shape == (4, 4)
    np.testing.assert_allclose(res.pose.R, rot_z(sol.yaw_rad), atol=1e-12)


def _observer_window(run, w):
    """Bearings UAV 1 -> UAV 2 in UAV 1's body axes (what an AoA array on UAV 1 measures), noise-free."""
    i0 = int(np.searchsorted(run.stamps_ns, w.stamps_ns[0]))
    sl = slice(i0, i0 + w.n)
    rel = run.world_p_m[1][sl] - run.world_p_m[0][sl]
    u = np.einsum("nji,nj->ni", np.array([rot_z(a) for a in run.world_yaw_rad[0][sl]]), rel)
    return replace(w, u=u / np.linalg.norm(u, axis=1, keepdims=True))


def test_bearings_peer_and_observer_exact_and_field_of_view():
    sc = _s3_yaw()
    noise = NoiseModel(0.01, eta=0.3)
    res = solve_window_4dof(simulate(sc, None).head(25), noise, Dof4Config(bearings=True))
    assert res.status == "ok" and abs(_wrap(_yaw(res) - YAW)) <= 1e-6
    assert np.linalg.norm(res.pose.t_m - sc.pose.t_m) <= 1e-5
    run, ws = _ground_windows(EXACT)
    w = _observer_window(run, ws[0])
    i = int(np.searchsorted(run.stamps_ns, w.stamps_ns[0]))
    for fov in (2 * np.pi, np.pi):
        cfg = Dof4Config(tz_prior_m=0.0, bearings=True, bearing_frame_mode="observer", aoa_fov_rad=fov)
        r = solve_window_4dof(w, noise, cfg)
        assert r.status == "ok", r.message
        assert abs(_wrap(_yaw(r) - run.truth_yaw_rad[i])) <= 1e-6
        assert np.linalg.norm(r.pose.t_m - run.truth_t_m[i]) <= 1e-5
    behind = int(np.sum(w.u[:, 0] < 0))
    assert behind > 0 and f"{behind} bearings outside the AoA field of view dropped" in r.message
    with pytest.raises(ValueError, match="observer"):
        solve_window_4dof(Window(w.p1_m, w.p2_m, w.d_m, w.u, w.stamps_s), noise,
                          Dof4Config(tz_prior_m=0.0, bearings=True, bearing_frame_mode="observer"))


def test_bearings_shrink_the_error_and_their_jacobian_matches():
    sc = _s3_yaw()
    noise = NoiseModel(0.01, eta=0.3)
    rng = np.random.default_rng(5)
    err = {False: [], True: []}
    for _ in range(40):
        w = simulate(sc, noise, rng).head(25)
        for b in (False, True):
            r = solve_window_4dof(w, noise, Dof4Config(bearings=b, profile_check=False))
            err[b].append(np.linalg.norm(r.pose.t_m - sc.pose.t_m))
    assert np.sqrt(np.mean(np.square(err[True]))) < 0.6 * np.sqrt(np.mean(np.square(err[False])))
    run, ws = _ground_windows(GroundConfig(duration_s=25.0, seed=3), n=100)
    w = _observer_window(run, ws[0])
    for mode in ("peer", "observer"):
        cfg = Dof4Config(tz_prior_m=0.0, bearings=True, bearing_frame_mode=mode, odom_model=OdomErrorModel())
        lik = Likelihood4(w.p1_m, w.p2_m, w.d_m, np.full(w.n, 0.02), cfg, w.stamps_s, bearing_data(w, noise, cfg))
        x = np.r_[0.4, 1.0, -2.0, 0.0, 0.01, 0.001, -0.02, 0.002]
        _, J = lik.bearing_residuals(x)
        for k in range(x.size):
            dx = np.zeros_like(x)
            dx[k] = 1e-6
            num = (lik.bearing_residuals(x + dx)[0] - lik.bearing_residuals(x - dx)[0]) / 2e-6
            np.testing.assert_allclose(J[:, :, k], num, atol=1e-6)


def test_ranges_the_noise_model_cannot_explain_make_the_window_inconsistent():
    """The same level run with range noise at its stated 0.1 m std is published; with 0.4 m noise, the model
    still claiming 0.1 m, the residual chi-square test withholds it (``inconsistent``)."""
    from dataclasses import replace as dc_replace

    run, ws = _ground_windows(GroundConfig(duration_s=40.0, seed=3, scale_error=(0.0, 0.0),
                                           heading_drift_rad_per_s=(0.0, 0.0), range_std_m=0.1))
    w = ws[0]
    cfg = Dof4Config(tz_prior_m=0.0)
    ok = solve_window_4dof(w, NoiseModel(0.01), cfg)
    assert ok.status == "ok", ok.message
    rng = np.random.default_rng(0)
    loud = dc_replace(w, d_m=np.abs(w.d_m + 0.4 * rng.standard_normal(w.n)))
    bad = solve_window_4dof(loud, NoiseModel(0.01), cfg)
    assert bad.status == "inconsistent", (bad.status, bad.message)
    assert "residual chi-square" in bad.message and not bad.confident
