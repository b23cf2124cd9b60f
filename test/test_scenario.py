"""Noise model, trajectories and simulated windows."""

import numpy as np
import pytest

from relloc_ros.core.crlb import crlb
from relloc_ros.core.noise import NoiseModel, kappa_from_db
from relloc_ros.core.types import Window, WindowError, validate_window
from relloc_ros.sim.scenario import TRAJECTORIES, dead_reckon, make_scenario, simulate, true_bearings, true_ranges


def test_noise_level_in_db():
    assert kappa_from_db(-20) == pytest.approx(0.01)
    nm = NoiseModel.from_db(-20, mu=2.0, d_ref_m=30.0, eta=0.5)
    assert nm.range_std_m(np.array([30.0]))[0] == pytest.approx(0.1)
    assert nm.range_std_m(np.array([60.0]))[0] == pytest.approx(0.2)
    assert nm.bearing_std_rad(np.array([30.0]))[0] == pytest.approx(0.05)
    assert nm.level_db == pytest.approx(-20)


@pytest.mark.parametrize("kwargs", [{"kappa_m2": 0.0}, {"d_ref_m": -1.0}, {"eta": -0.1}, {"mu": float("nan")}])
def test_noise_model_rejects_bad_parameters(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        NoiseModel(**kwargs)


@pytest.mark.parametrize("name", sorted(TRAJECTORIES))
def test_trajectories_respect_cube_speed_and_rate(name):
    sc = make_scenario(name)
    assert sc.p1_m.shape == (50, 3) and np.allclose(np.diff(sc.stamps_s), 0.2)
    for track in (sc.p1_m, sc.p2_global_m):
        assert np.all(track >= 0) and np.all(track <= 100)
        speed = np.linalg.norm(np.diff(track, axis=0), axis=1) / 0.2
        assert speed.max() <= 10.0 + 1e-9
    assert np.allclose(sc.p2_m[0], 0.0)  # UAV 2's local origin is its start (default t)
    assert np.allclose(sc.pose.phi_rad, [0.1, 0.2, 0.3])


def test_velocities_dead_reckon_the_tracks_exactly():
    sc = make_scenario("s3")
    assert np.allclose(dead_reckon(sc.p1_m[0], sc.v1_mps, sc.stamps_s), sc.p1_m, atol=1e-9)
    assert np.allclose(dead_reckon(sc.p2_m[0], sc.v2_mps, sc.stamps_s), sc.p2_m, atol=1e-9)


def test_s1_is_unobservable_and_s2_s3_are_not():
    nm = NoiseModel.from_db(-20)
    for name, observable in (("s1", False), ("s2", True), ("s3", True)):
        sc = make_scenario(name)
        for bearings in (False, True):
            assert crlb(sc.pose, sc.p1_m[:25], sc.p2_m[:25], nm, bearings).observable is observable


def test_s4_mirror_pose_gives_identical_ranges():
    sc = make_scenario("s4")
    M = np.diag([1.0, 1.0, -1.0])  # reflection in UAV 1's plane z = 45 m
    c = np.array([0.0, 0.0, 45.0])
    S = np.diag([1.0, 1.0, -1.0])  # UAV 2's local track is planar: z_local = const after R
    # UAV 2's local plane: fit its normal and reflect through it
    q = sc.p2_m - sc.p2_m.mean(0)
    n2 = np.linalg.svd(q)[2][-1]
    S = np.eye(3) - 2 * np.outer(n2, n2)
    S_aff = sc.p2_m.mean(0) @ n2 * 2 * n2
    R_m = M @ sc.pose.R @ S
    t_m = M @ (sc.pose.R @ S_aff + sc.pose.t_m - c) + c
    from relloc_ros.core.types import Pose

    mirror = Pose(R_m, t_m)
    assert np.linalg.det(R_m) == pytest.approx(1.0)
    assert np.allclose(true_ranges(mirror, sc.p1_m, sc.p2_m), true_ranges(sc.pose, sc.p1_m, sc.p2_m), atol=1e-9)
    assert np.linalg.norm(mirror.t_m - sc.pose.t_m) > 1.0


def test_simulation_is_seeded_and_noise_has_the_model_std():
    sc = make_scenario("s2")
    nm = NoiseModel.from_db(-20, eta=0.3)
    w1 = simulate(sc, nm, np.random.default_rng(7))
    w2 = simulate(sc, nm, np.random.default_rng(7))
    assert np.array_equal(w1.d_m, w2.d_m) and np.array_equal(w1.u, w2.u)
    d0 = true_ranges(sc.pose, sc.p1_m, sc.p2_m)
    res = np.concatenate([simulate(sc, nm, np.random.default_rng(k)).d_m - d0 for k in range(200)])
    assert res.std() == pytest.approx(0.1, rel=0.05)
    assert np.allclose(np.linalg.norm(w1.u, axis=1), 1.0)
    u0 = true_bearings(sc.pose, sc.p1_m, sc.p2_m)
    ang = np.concatenate(
        [np.arccos(np.clip(np.sum(simulate(sc, nm, np.random.default_rng(k)).u * u0, 1), -1, 1)) for k in range(200)]
    )
    # angle between u and u0: Rayleigh with scale sigma_q = 0.03 rad -> RMS = sqrt(2) sigma_q
    assert np.sqrt(np.mean(ang**2)) == pytest.approx(np.sqrt(2) * 0.03, rel=0.05)


def _window(**over):
    sc = make_scenario("s2")
    w = simulate(sc, None).head(10)
    fields = {"p1_m": w.p1_m, "p2_m": w.p2_m, "d_m": w.d_m, "u": w.u, "stamps_s": w.stamps_s}
    fields.update(over)
    return Window(**fields)


@pytest.mark.parametrize(
    "over, match",
    [
        ({"d_m": np.r_[np.nan, np.ones(9)]}, "NaN"),
        ({"d_m": np.r_[-1.0, np.ones(9)]}, "> 0"),
        ({"d_m": np.r_[0.0, np.ones(9)]}, "> 0"),
        ({"p1_m": np.ones((9, 3))}, "p1_m must have shape"),
        ({"p2_m": np.full((10, 3), np.inf)}, "p2_m contains NaN or inf"),
        ({"u": np.full((10, 3), 0.9)}, "unit"),
        ({"stamps_s": np.r_[0.0, 0.0, np.arange(2, 10)]}, "strictly increasing"),
        ({"stamps_s": np.arange(10)[::-1] * 1.0}, "strictly increasing"),
    ],
)
def test_validate_window_names_the_problem(over, match):
    with pytest.raises(WindowError, match=match):
        validate_window(_window(**over))


def test_validate_window_too_few_samples_and_missing_bearings():
    with pytest.raises(WindowError, match="too few samples"):
        validate_window(_window().head(3))
    with pytest.raises(WindowError, match="needs bearings"):
        validate_window(_window(u=None), need_bearings=True)


def test_make_scenario_rejects_unknown_names():
    with pytest.raises(ValueError, match="unknown trajectory"):
        make_scenario("s9")


def test_samples_cuts_one_window_of_a_long_run() -> None:
    big = make_scenario("s3", n_samples=151)
    sub = big.samples(50, 100)
    assert sub.pose is big.pose and sub.name == big.name
    np.testing.assert_array_equal(sub.p1_m, big.p1_m[50:100])
    np.testing.assert_array_equal(sub.p2_m, big.p2_m[50:100])
    np.testing.assert_array_equal(sub.stamps_s, big.stamps_s[50:100])
