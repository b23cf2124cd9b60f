"""The odometry random walk in the 4-DoF covariance (relloc_ros.estimation.dof4_walk) on the synthetic ground run."""

from __future__ import annotations

import numpy as np
import pytest

from relloc_ros.core.noise import NoiseModel
from relloc_ros.estimation.dof4 import Dof4Config, Solution4, solve_window_4dof
from relloc_ros.estimation.dof4_walk import excess_steps_m, glitch_step_var, walk_covariance, walk_kernel
from relloc_ros.io.odometry import OdomAssembler, OdomAssemblerConfig, OdomErrorModel
from relloc_ros.sim.ground import GroundConfig, feed, ground_run


def test_walk_kernel_is_pinned_and_positive_semidefinite():
    tau = np.linspace(-10.0, 10.0, 41)
    K = walk_kernel(tau)
    assert np.all(K[20] == 0.0) and np.all(K[:, 20] == 0.0)  # tau = 0 is the anchor
    assert K[0, 0] == 10.0 and K[0, 40] == 0.0 and K[1, 3] == 8.5
    assert np.linalg.eigvalsh(K).min() > -1e-9


def test_walk_covariance_adds_the_sandwich_term():
    rng = np.random.default_rng(1)
    J = rng.standard_normal((31, 4))
    w = np.full(31, 4.0)
    F = (J * w[:, None]).T @ J
    h = np.tile([1.0, 0.0, 0.0], (31, 1))
    tau = np.linspace(-5, 5, 31)
    np.testing.assert_allclose(walk_covariance(F, J, w, h, tau, 0.0), np.linalg.inv(F))
    C = walk_covariance(F, J, w, h, tau, 0.05)
    assert np.linalg.eigvalsh(C - np.linalg.inv(F)).min() > -1e-12
    # sampled: residual errors drawn from the walk, the estimate's spread matches the added term
    S = 2 * 0.05**2 * walk_kernel(tau)
    L = np.linalg.cholesky(S + 1e-12 * np.eye(31))
    dx = np.linalg.solve(F, (J * w[:, None]).T @ (L @ rng.standard_normal((31, 4000))))
    np.testing.assert_allclose(np.cov(dx), C - np.linalg.inv(F), rtol=0.15, atol=1e-6)


def test_a_glitch_widens_the_covariance_of_the_samples_beyond_it():
    t = np.arange(11) * 0.1
    p = np.column_stack([0.2 * t, np.zeros(11), np.zeros(11)])
    p[8:, 0] += 0.5  # a 0.5 m jump between samples 7 and 8
    ex = excess_steps_m(p, t, 0.3)
    np.testing.assert_allclose(ex, np.r_[np.zeros(7), 0.52 - 0.03, np.zeros(2)], atol=1e-12)
    assert not np.any(excess_steps_m(p, t, 0.0))
    K = walk_kernel(t - t[5], np.r_[np.zeros(7), ex[7] ** 2, np.zeros(2)])
    assert K[9, 10] == ex[7] ** 2 and K[7, 9] == 0.0 and K[2, 3] == 0.0


def _window_nees(model_walk: float, sim_walk: float, seeds=range(3)) -> tuple[np.ndarray, int]:
    nees = []
    model = OdomErrorModel(0.1, 0.007, 0.02, 0.0, model_walk)
    for seed in seeds:
        run = ground_run(GroundConfig(duration_s=100.0, seed=seed, odom_walk_std_m_per_sqrt_s=sim_walk))
        for w in feed(run, OdomAssembler(OdomAssemblerConfig(window_size=200, window_stride=200))):
            res = solve_window_4dof(w, NoiseModel(0.01), Dof4Config(tz_prior_m=0.0, odom_model=model))
            if res.status != "ok":
                continue
            i = int(np.searchsorted(run.stamps_ns, w.stamps_ns[w.n // 2]))
            sol = Solution4.of(res)
            e = np.r_[(sol.yaw_rad - run.truth_yaw_rad[i] + np.pi) % (2 * np.pi) - np.pi,
                      sol.t_m[:2] - run.truth_t_m[i, :2]]
            nees.append(float(e @ np.linalg.solve(sol.cov[:3, :3], e)))
    return np.array(nees), len(nees)


def test_walk_model_keeps_the_window_nees_honest_on_wandering_odometry():
    """Odometry with a 0.02 m/sqrt(s) random walk: without the walk term the windows are overconfident
    (mean NEES(3) several times 3); with it the mean is near 3 and the windows are still published."""
    honest, n1 = _window_nees(0.02, 0.02)
    tight, n2 = _window_nees(0.0, 0.02)
    assert n1 >= 10 and n1 == n2
    assert 1.0 <= np.mean(honest) <= 6.0, honest
    assert np.mean(tight) > 2.5 * np.mean(honest), (tight, honest)


def test_a_run_of_fast_steps_counts_as_one_coherent_jump():
    ex = np.array([0.0, 0.1, 0.2, 0.0, 0.0, 0.3, 0.1, 0.0])  # 8 steps, 9 samples, anchor 4
    v = glitch_step_var(ex, 4)
    np.testing.assert_allclose(v, [0.0, 0.0, 0.09, 0.0, 0.0, 0.16, 0.0, 0.0])
    np.testing.assert_allclose(glitch_step_var(np.array([0.0, 0.2, 0.3, 0.0]), 2), [0.0, 0.04, 0.09, 0.0])


def test_track_widens_its_translation_by_an_odometry_glitch():
    from relloc_ros.estimation.track import FusedTrack, TrackConfig

    tr = FusedTrack(TrackConfig(0.0, 0.0, max_speed_mps=0.3))
    tr.update(0, 0.1, np.array([1.0, 2.0, 0.0]), np.diag([1e-4, 1e-2, 1e-2, 1e-2]))
    st = (np.arange(11) * 1e8).astype(np.int64) + 10**9
    p = np.column_stack([0.02 * np.arange(11), np.zeros(11), np.zeros(11)])
    p2 = p.copy()
    p2[6:, 0] += 0.6  # 0.6 m in 0.1 s on UAV 2: a glitch of 0.6 + 0.02 - 0.03 m
    assert tr.observe_odometry(st, p, p2) == pytest.approx(0.59**2)
    assert tr.observe_odometry(st, p, p2) == 0.0  # the same samples again: nothing new
    P = tr.predicted(2 * 10**9)[1]
    np.testing.assert_allclose(np.diag(P), [1e-4, 1e-2 + 0.59**2, 1e-2 + 0.59**2, 1e-2])
    tr.update(2 * 10**9, 0.1, np.array([1.0, 2.0, 0.0]), np.diag([1e-4, 1e-2, 1e-2, 1e-2]))
    assert tr.jump_var_m2 == 0.0
