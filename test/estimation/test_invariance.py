"""solve_window does not depend on where either odometry origin sits or how its axes are turned."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import hat, rotation_angle_rad, so3_exp, so3_log, so3_log_batch
from relloc_ros.core.types import Pose, Window
from relloc_ros.estimation.pipeline import solve_window
from relloc_ros.sim.scenario import make_scenario, simulate

NOISE = NoiseModel.from_db(-20, eta=0.3)
Q1 = so3_exp(np.array([0.7, -1.9, 0.4]))
Q2 = so3_exp(np.array([-2.1, 0.3, 1.2]))
I3 = np.eye(3)
MOVES = {  # (Q1, b1_m, Q2, b2_m): new coordinates p1' = Q1 p1 + b1, p2' = Q2 p2 + b2
    "uav2 origin 1e3 m": (I3, np.zeros(3), I3, 1e3 * np.array([0.6, -0.8, 0.0])),
    "uav2 origin 1e4 m": (I3, np.zeros(3), I3, 1e4 * np.array([0.0, 0.6, 0.8])),
    "uav2 origin 1e5 m": (I3, np.zeros(3), I3, 1e5 * np.array([-0.8, 0.0, 0.6])),
    "uav2 origin 1e6 m": (I3, np.zeros(3), I3, 1e6 * np.array([0.6, -0.8, 0.0])),
    "uav1 origin 1e6 m": (I3, 1e6 * np.array([0.0, 0.28, 0.96]), I3, np.zeros(3)),
    "uav2 axes turned": (I3, np.zeros(3), Q2, np.zeros(3)),
    "both turned and moved": (Q1, 3e5 * np.array([1.0, 1.0, 0.0]), Q2, 1e6 * np.array([0.0, -0.6, 0.8])),
}


def _moved(w: Window, Q1, b1, Q2, b2) -> Window:
    return Window(w.p1_m @ Q1.T + b1, w.p2_m @ Q2.T + b2, w.d_m, None if w.u is None else w.u @ Q2.T, w.stamps_s)


@pytest.mark.parametrize("move", list(MOVES))
@pytest.mark.parametrize("name,method", [("s2", "sdr_toa_aoa"), ("s3", "sdr_toa_aoa"), ("s3", "sdr_toa")])
def test_moved_or_turned_frames_give_the_same_status_and_pose(name, method, move):
    Q1m, b1, Q2m, b2 = MOVES[move]
    w = simulate(make_scenario(name), NOISE, np.random.default_rng(3)).head(25)
    if method == "sdr_toa":
        w = Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s)
    r0 = solve_window(method, w, NOISE)
    r = solve_window(method, _moved(w, Q1m, b1, Q2m, b2), NOISE)
    assert r0.status == "ok"
    assert r.status == r0.status and r.message == r0.message  # decided in the window's own frames
    R_back = Q1m.T @ r.pose.R @ Q2m  # the estimate expressed back in the original frames
    t_back = Q1m.T @ (r.pose.t_m - b1) + R_back @ Q2m.T @ b2
    scale = 1.0 + np.linalg.norm(b1) + np.linalg.norm(b2)
    assert rotation_angle_rad(R_back, r0.pose.R) <= 1e-9
    assert np.linalg.norm(t_back - r0.pose.t_m) <= 1e-12 * (scale + np.linalg.norm(r0.pose.t_m))  # measured <= 5e-14
    if r.status != "ok":
        return
    # the rotation block turns with UAV 1's axes; the covariance stays symmetric PSD and finite
    rot0 = r0.cov_ros[3:, 3:]
    np.testing.assert_allclose(Q1m.T @ r.cov_ros[3:, 3:] @ Q1m, rot0, rtol=1e-6, atol=1e-12 * np.abs(rot0).max())
    assert np.all(np.isfinite(r.cov_ros)) and np.allclose(r.cov_ros, r.cov_ros.T)
    assert np.linalg.eigvalsh(r.cov_ros).min() > -1e-9 * np.abs(r.cov_ros).max()


@pytest.mark.parametrize("offset_m", [100.0, 1e6])
def test_the_published_pose_does_not_depend_on_where_the_search_stopped(offset_m):
    """A window whose refinement stops (decrement 1e-6) one step apart in the moved frames: the published pose is
    refined to the rounding floor, so both agree to ~1e-11 (2e-8 rad apart when stopped at the search's tolerance)."""
    w = simulate(make_scenario("s3"), NOISE, np.random.default_rng([11, 65])).head(25)
    w = Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s)
    b2, turn = offset_m * np.array([0.6, -0.48, 0.64]), so3_exp(np.array([0.3, -1.1, 0.7]))
    r0 = solve_window("sdr_toa", w, NOISE)
    r = solve_window("sdr_toa", _moved(w, I3, np.zeros(3), turn, b2), NOISE)
    assert r0.status == r.status == "ok"
    R_back = r.pose.R @ turn
    assert rotation_angle_rad(R_back, r0.pose.R) <= 1e-9
    assert np.linalg.norm(r.pose.t_m + r.pose.R @ b2 - r0.pose.t_m) <= 1e-9 * (offset_m + 100.0)


def test_the_translation_covariance_carries_the_lever_arm_of_a_far_origin():
    # t is where UAV 2's origin sits in UAV 1's frame: 1e6 m away, a rotation error moves it by 1e6 m per rad
    w = simulate(make_scenario("s3"), NOISE, np.random.default_rng(3)).head(25)
    b2 = 1e6 * np.array([0.6, -0.8, 0.0])
    r0 = solve_window("sdr_toa_aoa", w, NOISE)
    r = solve_window("sdr_toa_aoa", _moved(w, I3, np.zeros(3), I3, b2), NOISE)
    lever = np.linalg.norm(b2)
    sd_rot = np.sqrt(np.trace(r0.cov_ros[3:, 3:]))
    sd_t = np.sqrt(np.trace(r.cov_ros[:3, :3]))
    assert 0.3 * lever * sd_rot < sd_t < 3 * lever * sd_rot


def _nees(res, truth) -> float:
    e = np.concatenate([res.pose.t_m - truth.t_m, so3_log(res.pose.R @ truth.R.T)])
    return float(e @ np.linalg.solve(res.cov_ros, e))


def test_the_published_covariance_stays_honest_far_from_the_origin():
    """s3 TOA-only (rotation sd ~0.06 rad), 20 seeded windows, UAV 2's origin moved by 1e4 and 1e6 m: every window
    keeps its status and the mean NEES of the published covariance stays near 6 (measured 6.0 / 6.3 / 6.3 at
    0 / 1e4 / 1e6 m), where the linear map of the covariance gives NEES ~5e5 and ~5e9 (the lever arm's second- and
    higher-order terms: the truth sits L theta^2 / 2 off along the lever arm, which a linear map puts at 0)."""
    sc = make_scenario("s3")
    for L in (1e4, 1e6):
        b2 = L * np.array([0.0, 0.6, 0.8])
        truth_R = sc.pose.R
        truth_t = sc.pose.t_m - truth_R @ b2
        pub, lin = [], []
        for seed in range(20):
            w = simulate(sc, NOISE, np.random.default_rng([17, seed])).head(25)
            w = Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s)
            r0 = solve_window("sdr_toa", w, NOISE)
            r = solve_window("sdr_toa", _moved(w, I3, np.zeros(3), I3, b2), NOISE)
            assert r.status == r0.status
            if r.status != "ok":
                continue
            truth = Pose(truth_R, truth_t)
            pub.append(_nees(r, truth))
            J = np.eye(6)
            J[:3, 3:] = hat(r.pose.R @ b2)
            lin.append(_nees(dataclasses.replace(r, cov_ros=J @ r0.cov_ros @ J.T), truth))
        assert len(pub) >= 15
        assert 3.0 < np.mean(pub) < 10.0, (L, np.mean(pub))
        assert np.mean(lin) > 1e3 * np.mean(pub), (L, np.mean(lin))


def _turn_covariance(v: np.ndarray, C_rr: np.ndarray, C_n: np.ndarray) -> np.ndarray:
    """Canonical ROS-order covariance (t, theta) of the first-order model ``dt = theta x v + n``."""
    J = -hat(v)
    cov_c = np.zeros((6, 6))
    cov_c[:3, :3] = J @ C_rr @ J.T + C_n
    cov_c[:3, 3:] = J @ C_rr
    cov_c[3:, :3] = cov_c[:3, 3:].T
    cov_c[3:, 3:] = C_rr
    return cov_c


def test_the_exact_map_is_the_second_moment_of_a_rotation_about_uav1s_track():
    """Canonical errors drawn as a rotation ``theta`` of UAV 2's track about a point 80 m from it
    (``dt_c = (exp(theta) - I) v + n``) plus independent noise: :func:`rotation_lever_m` reads ``v`` back from
    the covariance, and :func:`ros_cov_back_exact` equals the Monte Carlo second moment of the published error
    (UAV 2's origin 30 m from its track), where the linear map is off by orders of magnitude along the lever."""
    from relloc_ros.core.so3 import exp_left_batch
    from relloc_ros.estimation.canonical import Frames, pose_back, ros_cov_back, ros_cov_back_exact, rotation_lever_m

    rng = np.random.default_rng(5)
    v = np.array([20.0, -70.0, 30.0])  # canonical lever arm: UAV 2's track seen from the rotation's centre (m)
    C_rr = np.diag([0.004, 0.01, 0.02])  # rad^2
    C_n = np.diag([0.01, 0.02, 0.015])  # m^2
    f = Frames(np.array([1.0, 2.0, 3.0]), Q1, np.array([10.0, -25.0, 12.0]), Q2)
    pose_c = Pose(so3_exp(np.array([0.2, -0.1, 0.4])), v + np.array([3.0, 1.0, -2.0]))
    cov_c = _turn_covariance(v, C_rr, C_n)
    np.testing.assert_allclose(rotation_lever_m(cov_c), v, rtol=1e-9)
    # Monte Carlo of the published error: back-map the perturbed canonical pose, minus the mapped estimate
    n = 200_000
    th = rng.multivariate_normal(np.zeros(3), C_rr, n)
    dt_c = (exp_left_batch(th) - I3) @ v + rng.multivariate_normal(np.zeros(3), C_n, n)
    Rc = exp_left_batch(th) @ pose_c.R
    R = f.A1.T @ Rc @ f.A2  # pose_back, batched
    t = (f.A1.T @ (pose_c.t_m + dt_c).T).T + f.m1_m - R @ f.m2_m
    ref = pose_back(pose_c, f)
    err = np.concatenate([t - ref.t_m, so3_log_batch(R @ ref.R.T)], axis=1)
    mc = err.T @ err / n
    exact = ros_cov_back_exact(cov_c, pose_c, f)
    lin = ros_cov_back(cov_c, ref.R, f)
    Li = np.linalg.inv(np.linalg.cholesky(mc))
    assert np.allclose(np.linalg.eigvalsh(Li @ exact @ Li.T), 1.0, atol=0.03)  # within Monte Carlo error (1.2 %)
    assert np.linalg.eigvalsh(Li @ lin @ Li.T)[0] < 0.05  # the linear map misses the bend along the lever (0.005)


def test_a_far_pair_whose_rotation_turns_it_about_the_observer_publishes_an_honest_covariance():
    """K = 10 swarm (seed 7), pair 8 -> 9, 75 m apart, TOA-AOA window of samples 30-54: UAV 1 hardly moves
    for the distance, so the weakest rotation turns UAV 2's whole track about UAV 1 (ranges and bearings barely
    change) and the truth sits 0.19 rad and 8 m from the estimate, 4.5 nats up a curved valley. The canonical
    covariance correlates rotation and translation as that turn does (lever ~75 m); carried through the exact map
    the truth's NEES is ~30 (469 under the canonical Gaussian taken as linear in the translation)."""
    from relloc_ros.swarm import make_swarm, pose_error, simulate_swarm

    swarm = make_swarm(10, 7)  # the swarm simulator's seed-7 run (SwarmRun(10, 7, samples=60), chunk 0)
    w = simulate_swarm(swarm, NOISE, np.random.default_rng(8), 0, 60).window(8, 9, 30, 25)
    w = dataclasses.replace(w, d_m=w.d_m.astype(np.float32).astype(float))  # as sensor_msgs/Range carries it
    r = solve_window("sdr_toa_aoa", w, NOISE)
    e = pose_error(swarm.relative_pose(8, 9), r.pose)
    assert r.status == "ok" and e @ np.linalg.solve(r.cov_ros, e) < 60.0
    assert r.covariance_inflation > 2.0


def test_the_second_order_gate_predicts_the_exact_maps_bend():
    """The closed-form second order of the bend (:func:`lever_bend_second_order`, the pipeline's gate) against the
    Gauss-Hermite map it spares: within 3 % of the bend's excess where it matters (rotation sd 0.06-0.14 and
    0.02-0.045 rad about an 80 m lever), both inside ``UT_GATE`` where it does not (sd 0.006-0.014 rad)."""
    from relloc_ros.estimation.canonical import (
        Frames,
        lever_bend_second_order,
        pose_back,
        ros_cov_back,
        ros_cov_back_exact,
    )
    from relloc_ros.estimation.pipeline import UT_GATE, _bend, _bend_t

    v = np.array([20.0, -70.0, 30.0])
    f = Frames(np.array([1.0, 2.0, 3.0]), Q1, np.array([10.0, -25.0, 12.0]), Q2)
    pose_c = Pose(so3_exp(np.array([0.2, -0.1, 0.4])), v + np.array([3.0, 1.0, -2.0]))
    ref = pose_back(pose_c, f)
    for scale in (1.0, 0.1, 0.01):
        cov_c = _turn_covariance(v, scale * np.diag([0.004, 0.01, 0.02]), np.diag([0.01, 0.02, 0.015]))
        lin = ros_cov_back(cov_c, ref.R, f)
        gate = _bend_t(lin, lever_bend_second_order(cov_c, ref.R, f))
        exact = _bend(lin, ros_cov_back_exact(cov_c, pose_c, f))
        if scale < 0.05:
            assert gate <= UT_GATE and exact <= UT_GATE
        else:
            assert abs(gate - exact) < 0.03 * (exact - 1.0), (scale, gate, exact)
