"""Outliers: NLOS ranges and wild bearings are found and left out; what cannot be explained is `inconsistent`."""

from __future__ import annotations

import numpy as np
import pytest

from relloc_ros import kernels
from relloc_ros.core.likelihood import Likelihood
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import so3_log
from relloc_ros.core.types import Window
from relloc_ros.estimation.pipeline import solve_window
from relloc_ros.estimation.robust import consistency
from relloc_ros.sim.scenario import make_scenario, simulate

NOISE = NoiseModel.from_db(-20, eta=0.3)


def _window(name: str, seed: int, bearings: bool = True) -> tuple[Window, object]:
    sc = make_scenario(name)
    w = simulate(sc, NOISE, np.random.default_rng(seed)).head(25)
    return (w if bearings else Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s)), sc


def _nees(r, sc) -> float:
    e = np.concatenate([r.pose.t_m - sc.pose.t_m, so3_log(r.pose.R @ sc.pose.R.T)])
    return float(e @ np.linalg.solve(r.cov_ros, e))


def _nlos(w: Window, idx, bias_m) -> Window:
    d = w.d_m.copy()
    d[list(idx)] += bias_m
    return Window(w.p1_m, w.p2_m, d, w.u, w.stamps_s)


@pytest.mark.parametrize("name", ["s2", "s3"])
def test_nlos_ranges_are_removed_and_the_pose_is_honest_again(name):
    w, sc = _window(name, 5)
    bad = _nlos(w, [3, 11, 20], np.array([1.2, 2.6, 0.8]))
    plain = solve_window("sdr_toa_aoa", bad, NOISE, robust=False)
    assert plain.status == "ok" and _nees(plain, sc) > 25.0  # what the plain path publishes: confident and wrong
    r = solve_window("sdr_toa_aoa", bad, NOISE)
    assert r.status == "ok" and r.range_outliers == (3, 11, 20) and r.outliers_removed == 3
    assert r.outlier_stamps_ns == tuple(int(round(w.stamps_s[i] * 1e9)) for i in (3, 11, 20))
    assert "3 range and 0 bearing outliers removed" in r.message
    assert _nees(r, sc) < 25.0 and r.consistency_dof == 22 + 2 * 22 - 6
    np.testing.assert_allclose(r.cov_ros, r.cov_ros.T)


def test_wild_bearings_lose_only_their_bearing():
    w, sc = _window("s3", 8)
    u = w.u.copy()
    u[6], u[17] = -u[6], np.array([0.0, 0.0, 1.0])  # pointing backwards (sine 0: looks perfect to the likelihood)
    r = solve_window("sdr_toa_aoa", Window(w.p1_m, w.p2_m, w.d_m, u, w.stamps_s), NOISE)
    assert r.status == "ok" and r.bearing_outliers == (6, 17) and r.range_outliers == ()
    assert _nees(r, sc) < 25.0


def test_toa_only_nlos_is_never_confident_and_wrong():
    w, sc = _window("s3", 9, bearings=False)
    r = solve_window("sdr_toa", _nlos(w, [4, 15], np.array([1.5, 2.2])), NOISE)
    assert set(r.range_outliers) >= {4, 15}
    assert r.status != "ok" or _nees(r, sc) < 25.0


def test_a_window_no_subset_explains_is_inconsistent():
    sc = make_scenario("s2")
    w = simulate(sc, NoiseModel.from_db(0, eta=0.3), np.random.default_rng(2)).head(25)  # 1 m noise, model 0.1 m
    r = solve_window("sdr_toa_aoa", w, NOISE)
    assert r.status == "inconsistent" and not r.confident and "residual chi-square" in r.message
    assert r.outliers_removed > 0 and np.all(np.isfinite(r.cov_ros))


@pytest.mark.parametrize(("name", "method"), [("s2", "sdr_toa_aoa"), ("s3", "sdr_toa_aoa"), ("s3", "sdr_toa")])
def test_clean_windows_keep_the_plain_answer(name, method):
    for seed in range(12):
        w, _ = _window(name, 100 + seed, bearings=method != "sdr_toa")
        r = solve_window(method, w, NOISE)
        p = solve_window(method, w, NOISE, robust=False)
        assert r.status == p.status and r.outliers_removed == 0
        np.testing.assert_allclose(r.pose.t_m, p.pose.t_m, atol=1e-12)
        np.testing.assert_allclose(r.cov_ros, p.cov_ros, rtol=1e-12, atol=0)


def test_consistency_counts_only_weighted_bearings():
    w, sc = _window("s2", 3)
    lik = Likelihood(w, NOISE, True)
    c = consistency(lik, sc.pose)
    lik.bw = lik.bw.copy()
    lik.bw[:5] = 0.0
    c5 = consistency(lik, sc.pose)
    assert c.dof == 25 + 50 - 6 and c5.dof == c.dof - 10 and c5.chi2 <= c.chi2 and c.passed


@pytest.mark.skipif(not kernels.NUMBA, reason="numba not installed or RELLOC_ROS_NO_NUMBA set")
def test_robust_pass_numpy_and_compiled_agree():
    w, _ = _window("s2", 5)
    bad = _nlos(w, [3, 11, 20], np.array([1.2, 2.6, 0.8]))
    with kernels.use_backend("numba"):
        fast = solve_window("sdr_toa_aoa", bad, NOISE)
    with kernels.use_backend("numpy"):
        slow = solve_window("sdr_toa_aoa", bad, NOISE)
    assert slow.range_outliers == fast.range_outliers and slow.status == fast.status
    np.testing.assert_allclose(slow.pose.t_m, fast.pose.t_m, atol=1e-6)  # same iteration, tolerance of the LM stop
    np.testing.assert_allclose(slow.pose.R, fast.pose.R, atol=1e-7)


def test_inconsistent_windows_are_a_warning_in_diagnostics():
    pytest.importorskip("rclpy")
    from diagnostic_msgs.msg import DiagnosticStatus

    from relloc_ros.ros.params import diagnostic_level

    level, text = diagnostic_level("inconsistent", "residual chi-square 900 above 90", 0, 0, 0)
    assert level == DiagnosticStatus.WARN and "pose not published" in text


def _draw(seed, name: str = "s3") -> tuple[Window, object]:
    sc = make_scenario(name)
    w = simulate(sc, NOISE, np.random.default_rng(seed)).head(25)
    return Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s), sc


@pytest.mark.parametrize(("seed", "idx", "bias_m"), [((7, 69), (10, 24), (2.73, 0.89)),
                                                     ((7, 84), (14, 24), (2.58, 0.67))])
def test_an_nlos_range_the_toa_only_fit_absorbs_is_found_once_the_window_had_an_outlier(seed, idx, bias_m):
    """s3 TOA-only: a 2.6-2.7 m NLOS range and a 0.7-0.9 m one on the track's last sample (leverage ~0.65-0.86: the
    fit absorbs most of its bias, its residual is 1.3-1.8 sigma). After the large one is removed, the one-sided
    studentised test at the family level finds it: both removed, `ok` and honest (the 4-sigma residual test alone
    published these `ok` with NEES 73 and 33)."""
    w, sc = _draw(seed)
    r = solve_window("sdr_toa", _nlos(w, idx, np.array(bias_m)), NOISE)
    assert r.range_outliers == idx
    assert r.status == "ok" and _nees(r, sc) < 25.0


def test_range_leverages_are_the_share_of_a_bias_the_fit_absorbs():
    """Noise-free s3 TOA-only window at the truth: leverages in [0, 1] summing to 6 (ranges only), the ends of the
    track the highest; a small bias b on range k moves the ML fit so that range k's residual is (1 - h_k) b."""
    from relloc_ros.solvers.lm import refine_batch

    sc = make_scenario("s3")
    w = simulate(sc, NoiseModel.from_db(-120), np.random.default_rng(0)).head(25)
    w = Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s)
    fine = NoiseModel.from_db(-60)  # 1 mm: the fit resolves a 1 mm bias
    lik = Likelihood(w, fine, False)
    h = lik.range_leverages(sc.pose.R, sc.pose.t_m)
    assert np.all((h >= 0) & (h <= 1)) and abs(h.sum() - 6.0) < 1e-9
    assert h[-1] > 0.5 and h[-1] > np.median(h) * 2
    for k in (0, 12, 24):
        b = 1e-3
        wb = _nlos(w, [k], b)
        fit = refine_batch(Likelihood(wb, fine, False), [sc.pose], max_iter=50)[0]
        r_k = np.linalg.norm(fit.R @ w.p2_m[k] + fit.t_m - w.p1_m[k])
        assert abs((wb.d_m[k] - r_k) - (1 - h[k]) * b) < 1e-2 * b
    F = lik.evaluate(sc.pose.R, sc.pose.t_m)[2]
    sub = Likelihood(Window(w.p1_m[:-1], w.p2_m[:-1], w.d_m[:-1], None, None), fine, False)
    g = lik.range_leverages(sc.pose.R, sc.pose.t_m, fisher=sub.evaluate(sc.pose.R, sc.pose.t_m)[2])
    assert abs(g[-1] - h[-1] / (1 - h[-1])) < 1e-6 * g[-1]  # a left-out range's predictive variance: 1 + h / (1 - h)
    assert np.allclose(F, F.T)
