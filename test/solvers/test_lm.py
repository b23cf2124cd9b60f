"""Unit tests of the ML refinement: gradient, Fisher information, convergence."""

from __future__ import annotations

import numpy as np
import pytest

from relloc_ros.core.crlb import fisher_information
from relloc_ros.core.likelihood import Likelihood, RefineError
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import exp_left, exp_left_batch, hat_rows, rotation_angle_rad, so3_exp
from relloc_ros.core.types import Pose, Window
from relloc_ros.sim.scenario import make_scenario, simulate
from relloc_ros.solvers.lm import refine, refine_batch

N = 25


def _perturbed(pose, dphi, dt):
    return so3_exp(np.asarray(dphi, float)) @ pose.R, pose.t_m + np.asarray(dt, float)


@pytest.mark.parametrize("with_bearings", [False, True])
@pytest.mark.parametrize("mu", [0.0, 2.0])
def test_gradient_matches_finite_differences(with_bearings: bool, mu: float) -> None:
    noise = NoiseModel.from_db(-20, mu=mu, d_ref_m=30.0)
    sc = make_scenario("s3", n_samples=N)
    w = simulate(sc, noise, np.random.default_rng(3))
    lik = Likelihood(w, noise, with_bearings)
    R, t = _perturbed(sc.pose, [0.05, -0.02, 0.03], [0.3, -0.2, 0.1])
    _, g, _ = lik.evaluate(R, t)
    h = 1e-6
    g_fd = np.zeros(6)
    for k in range(6):
        dv = np.zeros(6)
        dv[k] = h
        fp = lik.nll(so3_exp(dv[:3]) @ R, t + dv[3:])
        fm = lik.nll(so3_exp(-dv[:3]) @ R, t - dv[3:])
        g_fd[k] = (fp - fm) / (2 * h)
    assert np.max(np.abs(g - g_fd)) < 1e-6 * np.max(np.abs(g))


@pytest.mark.parametrize("with_bearings", [False, True])
def test_fisher_at_truth_equals_crlb_module(with_bearings: bool) -> None:
    noise = NoiseModel.from_db(-20, mu=2.0, d_ref_m=30.0)
    sc = make_scenario("s2", n_samples=N)
    w = simulate(sc, None)
    _, _, F = Likelihood(w, noise, with_bearings).evaluate(sc.pose.R, sc.pose.t_m)
    F_ref = fisher_information(sc.pose, sc.p1_m[:N], sc.p2_m[:N], noise, with_bearings, "left")
    assert np.allclose(F, F_ref, rtol=1e-9, atol=1e-9 * np.max(np.abs(F_ref)))


@pytest.mark.parametrize(
    ("name", "with_bearings", "dphi", "dt"),
    [
        ("s3", True, [0.3, -0.2, 0.25], [5.0, -3.0, 2.0]),
        ("s4", True, [0.2, 0.3, -0.2], [4.0, 2.0, -3.0]),
        ("s3", False, [0.1, -0.08, 0.1], [2.0, -1.0, 1.0]),
    ],
)
def test_noise_free_start_away_from_truth_converges(name, with_bearings, dphi, dt) -> None:
    noise = NoiseModel.from_db(-20)
    sc = make_scenario(name, n_samples=N)
    w = simulate(sc, None)
    R0, t0 = _perturbed(sc.pose, dphi, dt)
    r = refine(w, noise, R0, t0, with_bearings)
    assert r.converged
    assert rotation_angle_rad(r.R, sc.pose.R) < 1e-6
    assert np.linalg.norm(r.t_m - sc.pose.t_m) < 1e-5


def test_refinement_never_raises_the_nll() -> None:
    noise = NoiseModel.from_db(-20, eta=3.0)
    sc = make_scenario("s2", n_samples=N)
    w = simulate(sc, noise, np.random.default_rng(11))
    lik = Likelihood(w, noise, True)
    R0, t0 = _perturbed(sc.pose, [1.0, -0.5, 0.7], [20.0, 10.0, -5.0])
    r = refine(w, noise, R0, t0, True)
    assert r.nll <= lik.nll(R0, t0)
    assert np.isclose(r.nll, lik.nll(r.R, r.t_m))


def test_bad_inputs_raise() -> None:
    noise = NoiseModel.from_db(-20)
    sc = make_scenario("s3", n_samples=N)
    w = simulate(sc, None)
    no_u = Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s)
    with pytest.raises(RefineError, match="no bearings"):
        Likelihood(no_u, noise, True)
    with pytest.raises(RefineError, match="eta"):
        Likelihood(w, NoiseModel(eta=0.0), True)
    with pytest.raises(RefineError, match="finite"):
        refine(w, noise, np.full((3, 3), np.nan), np.zeros(3), False)


def test_helpers_match_geometry() -> None:
    rng = np.random.default_rng(0)
    v = rng.standard_normal((5, 3))
    b = rng.standard_normal((5, 3))
    assert np.allclose(hat_rows(v) @ b[:, :, None], np.cross(v, b)[:, :, None])
    for w in (np.array([0.3, -1.2, 2.0]), np.array([1e-10, 0.0, 0.0])):
        assert np.allclose(exp_left(w), so3_exp(w), atol=1e-12)


@pytest.mark.parametrize("with_bearings", [False, True])
def test_batch_evaluation_equals_one_pose_at_a_time(with_bearings: bool) -> None:
    noise = NoiseModel.from_db(-20, mu=2.0, d_ref_m=30.0, eta=0.3)
    sc = make_scenario("s3", n_samples=N)
    w = simulate(sc, noise, np.random.default_rng(4))
    lik = Likelihood(w, noise, with_bearings)
    poses = [_perturbed(sc.pose, d, 3 * np.asarray(d)) for d in ([0, 0, 0], [0.2, -0.1, 0.3], [1.0, 0.5, -2.0])]
    f, g, F = lik.evaluate_batch(np.stack([p[0] for p in poses]), np.stack([p[1] for p in poses]))
    nll = lik.nll_batch(np.stack([p[0] for p in poses]), np.stack([p[1] for p in poses]))
    for k, (R, t) in enumerate(poses):
        f1, g1, F1 = lik.evaluate(R, t)
        assert np.isclose(f[k], f1, rtol=1e-12) and np.isclose(nll[k], f1, rtol=1e-12)
        assert np.allclose(g[k], g1, rtol=1e-10, atol=1e-10 * np.max(np.abs(g1)))
        assert np.allclose(F[k], F1, rtol=1e-10, atol=1e-10 * np.max(np.abs(F1)))


def test_each_row_of_a_batch_is_its_start_refined_alone() -> None:
    """Noise-free far starts converge to the truth; from noisy near and far starts every row of a batch is the
    refinement of its start alone (rows never mix: own damping, own stop)."""
    noise = NoiseModel.from_db(-20, eta=0.3)
    sc = make_scenario("s3", n_samples=N)
    clean = simulate(sc, None)
    starts = [Pose(*_perturbed(sc.pose, d, 10 * np.asarray(d))) for d in ([0.3, -0.2, 0.25], [-0.4, 0.1, 0.2])]
    for r in refine_batch(Likelihood(clean, noise, True), starts):
        assert r.converged
        assert rotation_angle_rad(r.R, sc.pose.R) < 1e-6 and np.linalg.norm(r.t_m - sc.pose.t_m) < 1e-5
    w = simulate(sc, noise, np.random.default_rng(8))
    for with_bearings in (False, True):
        lik = Likelihood(w, noise, with_bearings)
        starts = [Pose(*_perturbed(sc.pose, d, 20 * np.asarray(d))) for d in ([0.02, 0.01, -0.02], [0.5, -0.4, 0.3],
                                                                               [-1.0, 0.8, 0.5])]
        for b, p in zip(refine_batch(lik, starts, 15), starts, strict=True):
            one = refine(w, noise, p.R, p.t_m, with_bearings, max_iter=15, likelihood=lik)
            assert (b.iterations, b.converged) == (one.iterations, one.converged)
            assert abs(b.nll - one.nll) < 1e-8 * max(1.0, abs(one.nll))
            assert rotation_angle_rad(b.R, one.R) < 1e-8 and np.linalg.norm(b.t_m - one.t_m) < 1e-6
            assert np.allclose(b.fisher_left, one.fisher_left, rtol=1e-8)


def test_batch_exp_matches_single() -> None:
    w = np.array([[0.3, -1.2, 2.0], [1e-10, 0.0, 0.0], [0.0, 0.0, 0.0]])
    for k, R in enumerate(exp_left_batch(w)):
        assert np.allclose(R, so3_exp(w[k]), atol=1e-12)
