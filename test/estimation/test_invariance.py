"""solve_window does not depend on where either odometry origin sits or how its axes are turned."""

from __future__ import annotations

import numpy as np
import pytest

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import rotation_angle_rad, so3_exp
from relloc_ros.core.types import Window
from relloc_ros.estimation.pipeline import solve_window
from relloc_ros.sim.scenario import make_scenario, simulate

NOISE = NoiseModel.from_db(-20, eta=0.3)
Q1 = so3_exp(np.array([0.7, -1.9, 0.4]))
Q2 = so3_exp(np.array([-2.1, 0.3, 1.2]))
I3 = np.eye(3)
MOVES = {  # (Q1, b1_m, Q2, b2_m): new coordinates p1' = Q1 p1 + b1, p2' = Q2 p2 + b2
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
    if method == "sdr_toa" and np.linalg.norm(b2) > 0:
        # TOA-only, UAV 2's origin 1e6 m from its track: the rotation sd (~0.06 rad) bends the published pose into a
        # banana 1e6 m in radius; the Laplace check along the published axes withholds it (published anyway, its
        # mean NEES would be 120: docs/robustness.md). The best candidate is still the same pose.
        assert r.status == "ambiguous" and r.message.startswith("Laplace check failed")
    else:
        assert r.status == r0.status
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
