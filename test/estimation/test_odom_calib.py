"""The odometry calibration learnt across windows: a window's scale posterior, the persistent scale, its effect."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from relloc_ros.core.noise import NoiseModel
from relloc_ros.estimation.dof4 import Dof4Config, OdomPosterior, OdomPrior, Solution4, solve_window_4dof_odom
from relloc_ros.estimation.odom_calib import OdomCalibConfig, OdomCalibration, solve_window_calibrated
from relloc_ros.io.odometry import OdomAssembler, OdomAssemblerConfig, OdomErrorModel
from relloc_ros.sim.ground import GroundConfig, feed, ground_run

SCALES = (0.10, 0.08)  # the odometry over-reads distance by 10 % / 8 %: the correction is -s / (1 + s)
TRUE_K = np.array([-s / (1 + s) for s in SCALES])


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _noise_free_windows():
    run = ground_run(GroundConfig(duration_s=80.0, seed=2, scale_error=SCALES, heading_drift_rad_per_s=(0.0, 0.0),
                                  range_std_m=0.0))
    return run, feed(run, OdomAssembler(OdomAssemblerConfig(window_size=200, window_stride=100)))


EXACT_MODEL = OdomErrorModel(scale_error=0.1, heading_drift_rad_per_s=0.007, floor_std_m=1e-4)
EXACT = Dof4Config(tz_prior_m=0.0, odom_model=EXACT_MODEL)


def test_a_window_recovers_both_odometry_scales_noise_free():
    run, ws = _noise_free_windows()
    w = ws[0]
    res, post = solve_window_4dof_odom(w, NoiseModel(1e-6), EXACT)
    assert res.status == "ok"
    np.testing.assert_allclose(post.mean[[0, 2]], TRUE_K, atol=1e-4)
    np.testing.assert_allclose(post.mean[[1, 3]], 0.0, atol=1e-5)
    i = int(np.searchsorted(run.stamps_ns, int(w.stamps_ns[w.n // 2])))
    sol = Solution4.of(res)
    assert abs(_wrap(sol.yaw_rad - run.truth_yaw_rad[i])) < 1e-3  # the drift-rate prior leaves ~1e-4
    np.testing.assert_allclose(sol.t_m[:2], run.truth_t_m[i, :2], atol=2e-3)
    # without the scale terms the same exact data leave a pose error
    res0, post0 = solve_window_4dof_odom(w, NoiseModel(1e-6), replace(EXACT, odom_model=None))
    assert post0 is None
    assert np.linalg.norm(res0.pose.t_m[:2] - run.truth_t_m[i, :2]) > 1e-2


def test_the_calibration_learns_the_persistent_scale_noise_free():
    _, ws = _noise_free_windows()
    cal = OdomCalibration(EXACT_MODEL, OdomCalibConfig(scale_window_std=0.01, information_scale=0.5))
    first = cal.prior()
    np.testing.assert_allclose(first.std, [0.1, 0.007, 0.1, 0.007])  # the first window is solved as without
    np.testing.assert_allclose(first.mean, 0.0)
    for w in ws:
        solve_window_calibrated(w, NoiseModel(1e-6), EXACT, cal)
    assert cal.updates == len(ws) and cal.gated == 0
    np.testing.assert_allclose(cal.K[[0, 2]], TRUE_K, atol=1e-3)
    assert np.all(np.sqrt(np.diag(cal.P))[[0, 2]] < 0.01)
    np.testing.assert_allclose(cal.K[[1, 3]], 0.0)  # the drift rates are not calibrated by default


def test_a_posterior_far_from_the_calibration_is_gated_and_glitches_are_refused():
    cal = OdomCalibration(OdomErrorModel(0.1, 0.007, 0.02), OdomCalibConfig(0.05))
    pr = cal.prior()
    var = np.square(pr.std)
    far = OdomPosterior(np.array([0.9, 0.0, 0.0, 0.0]), np.diag([1e-4, 1e-6, 1e-4, 1e-6]), np.array(pr.mean), var)
    assert not cal.update(far) and cal.gated == 1 and cal.updates == 0
    uninformed = OdomPosterior(np.array(pr.mean), np.diag(var), np.array(pr.mean), var)
    assert not cal.update(uninformed) and cal.gated == 1
    st = np.arange(50) * 0.1
    slow = np.column_stack([0.02 * np.arange(50), np.zeros(50), np.zeros(50)])
    jump = slow.copy()
    jump[30:, 0] += 1.0
    fast = OdomCalibration(OdomErrorModel(0.1, 0.007, 0.02, max_speed_mps=0.35), OdomCalibConfig(0.05))
    assert fast.accepts(st, slow, slow) and not fast.accepts(st, slow, jump)
    with pytest.raises(ValueError):
        OdomCalibration(OdomErrorModel(0.1, 0.007, 0.02), OdomCalibConfig(0.2))
    with pytest.raises(ValueError):
        OdomPrior((0.0, 0.0, 0.0, 0.0), (0.1, 0.0, 0.1, 0.007))


def _errors(calibrate: bool):
    errs, nees, ks = [], [], []
    for seed in range(4):
        run = ground_run(GroundConfig(duration_s=150.0, seed=seed, scale_error=SCALES))
        ws = feed(run, OdomAssembler(OdomAssemblerConfig(window_size=200, window_stride=100)))
        model = OdomErrorModel(0.1, 0.007, 0.02)
        cfg = Dof4Config(tz_prior_m=0.0, odom_model=model)
        cal = OdomCalibration(model, OdomCalibConfig(0.05, None, 0.5)) if calibrate else None
        for w in ws:
            res = solve_window_calibrated(w, NoiseModel(0.01), cfg, cal)
            if res.status != "ok":
                continue
            s = Solution4.of(res)
            i = int(np.searchsorted(run.stamps_ns, int(w.stamps_ns[w.n // 2])))
            e = np.r_[_wrap(s.yaw_rad - run.truth_yaw_rad[i]), s.t_m[:2] - run.truth_t_m[i, :2]]
            errs.append(e)
            nees.append(float(e @ np.linalg.solve(s.cov[:3, :3], e)))
        if cal is not None:
            ks.append((cal.K[[0, 2]], np.sqrt(np.diag(cal.P))[[0, 2]]))
    return np.array(errs), np.array(nees), ks


def test_calibration_removes_the_scale_bias_on_the_synthetic_ground_run():
    """Odometry over-reading by 10 % / 8 % with a window prior centred at 0 (4 seeded 150 s runs, range std 0.1 m,
    20 s windows every 10 s): the calibration finds both scales, and the windows solved under it are more accurate
    and honest where the uncalibrated ones are overconfident."""
    e1, n1, ks = _errors(True)
    e0, n0, _ = _errors(False)
    for k, sd in ks:
        assert np.all(np.abs(k - TRUE_K) < 3 * sd), (k, sd)
    rms = lambda e: float(np.sqrt(np.mean(np.sum(e[:, 1:] ** 2, axis=1))))  # noqa: E731
    assert len(e1) >= 40 and len(e0) >= 40
    assert rms(e1) < 0.9 * rms(e0), (rms(e1), rms(e0))
    assert 1.0 <= np.mean(n1) <= 6.5, np.round(n1, 1)
    assert np.mean(n0) > 1.5 * np.mean(n1), (np.mean(n0), np.mean(n1))


def test_a_calibrated_prior_a_sigma_off_keeps_the_right_basin():
    """A window whose odometry prior mean is about one sigma off its true scales (k1 -0.135, k2 -0.002 against
    -0.09 / -0.07): the yaw profile of the corrected odometry alone leads to a minimum 7 m off that the ambiguity
    check cannot see, the uncorrected odometry's basins keep the right one."""
    run = ground_run(GroundConfig(duration_s=150.0, seed=0, odom_walk_std_m_per_sqrt_s=0.02))
    ws = feed(run, OdomAssembler(OdomAssemblerConfig(window_size=200, window_stride=100)))
    w = next(w for w in ws if int(np.searchsorted(run.stamps_ns, int(w.stamps_ns[w.n // 2]))) == 1000)
    cfg = Dof4Config(tz_prior_m=0.0, odom_model=OdomErrorModel(0.1, 0.007, 0.02, 0.0, 0.02),
                     odom_prior=OdomPrior((-0.135, 0.0, -0.002, 0.0), (0.076, 0.007, 0.078, 0.007)))
    res, _ = solve_window_4dof_odom(w, NoiseModel(0.01), cfg)
    s = Solution4.of(res)
    e = np.r_[_wrap(s.yaw_rad - run.truth_yaw_rad[1000]), s.t_m[:2] - run.truth_t_m[1000, :2]]
    assert res.status != "ok" or float(e @ np.linalg.solve(s.cov[:3, :3], e)) < 16.3, (res.status, e)
    assert np.linalg.norm(e[1:]) < 0.6 and abs(e[0]) < 0.15, e
