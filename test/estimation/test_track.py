"""The fused track: information fusion, the drift model, gating, peer_pose, and its NEES on the synthetic run."""

from __future__ import annotations

import numpy as np
import pytest

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import rot_z
from relloc_ros.estimation.dof4 import Dof4Config, Solution4, solve_window_4dof
from relloc_ros.estimation.track import FusedTrack, TrackConfig, peer_pose
from relloc_ros.io.odometry import OdomAssembler, OdomAssemblerConfig, OdomErrorModel
from relloc_ros.sim.ground import GroundConfig, feed, ground_run

S = 1_000_000_000


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def test_two_equal_estimates_halve_the_covariance_and_drift_grows_it():
    tr = FusedTrack(TrackConfig(yaw_rate_std_rad=0.0, t_rate_std_m=0.0))
    C = np.diag([0.01, 0.04, 0.04, 0.01])
    assert tr.update(S, 0.5, np.array([1.0, 2.0, 0.0]), C)
    assert tr.update(2 * S, 0.5 + 0.02, np.array([1.1, 2.0, 0.0]), C)
    np.testing.assert_allclose(tr.P, C / 2, atol=1e-12)
    np.testing.assert_allclose(tr.x, [0.51, 1.05, 2.0, 0.0], atol=1e-12)
    drifting = FusedTrack(TrackConfig(yaw_rate_std_rad=0.01, t_rate_std_m=0.02))
    drifting.update(S, 0.5, np.zeros(3), C)
    drifting.set_positions(np.zeros(3), np.array([5.0, 0.0, 0.0]))
    _, P10 = drifting.predicted(11 * S)
    # UAV 2's heading drift turns the transform about UAV 2, 5 m from its odometry origin: t varies with yaw
    assert P10[0, 0] > C[0, 0] and P10[2, 2] - C[2, 2] > 10 * 0.02**2 and abs(P10[0, 2]) > 0


def test_yaw_wraps_and_gate_rejects_then_resets():
    tr = FusedTrack(TrackConfig(yaw_rate_std_rad=0.0, t_rate_std_m=0.0, reset_after=2))
    C = np.diag([0.01, 0.01, 0.01, 0.01])
    tr.update(S, np.pi - 0.01, np.zeros(3), C)
    tr.update(2 * S, -np.pi + 0.01, np.zeros(3), C)
    assert abs(abs(tr.x[0]) - np.pi) < 1e-9  # fused across the wrap, not to 0
    assert not tr.update(3 * S, 0.0, np.array([5.0, 0.0, 0.0]), C) and tr.gated == 1
    assert tr.update(4 * S, 0.0, np.array([5.0, 0.0, 0.0]), C) and tr.resets == 1
    np.testing.assert_allclose(tr.x[1:], [5.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        tr.update(5 * S, 0.0, np.zeros(3), -C)


def test_peer_pose_composition_and_covariance():
    x = np.array([0.8, 1.0, -2.0, 0.1])
    P = np.diag([0.01, 0.02, 0.03, 0.001])
    p2 = np.array([2.0, 1.0, 0.0])
    R2 = rot_z(0.3)
    pose, cov = peer_pose(x, P, p2, R2)
    np.testing.assert_allclose(pose.t_m, rot_z(0.8) @ p2 + x[1:])
    np.testing.assert_allclose(pose.R, rot_z(1.1), atol=1e-12)
    rng = np.random.default_rng(0)
    xs = rng.multivariate_normal(x, P, 20000)
    pts = np.array([rot_z(a[0]) @ p2 + a[1:] for a in xs])
    np.testing.assert_allclose(np.cov(pts.T)[:2, :2], cov[:2, :2], rtol=0.05, atol=1e-4)
    assert abs(cov[5, 5] - P[0, 0]) < 1e-12


@pytest.mark.parametrize("walk", [0.0, 0.02])
def test_fused_track_nees_on_the_synthetic_ground_run(walk):
    """Drifting odometry (scale 10 % / 8 %, heading drift; with ``walk`` also a position random walk, modelled
    at its rate), 20 s windows every 10 s, 3 seeded runs of 150 s:
    the fused track's 3-DoF NEES (yaw, x, y) against the drifting truth is honest in the bulk (median near the
    chi^2(3) median 2.37) with few points beyond its 99 % point (11.3): the window model is an approximation
    (a window estimates the transform averaged over 20 s; the truth drifts within it)."""
    nees, yaw_err = [], []
    for seed in range(3):
        run = ground_run(GroundConfig(duration_s=150.0, seed=seed, odom_walk_std_m_per_sqrt_s=walk))
        ws = feed(run, OdomAssembler(OdomAssemblerConfig(window_size=200, window_stride=100)))
        # drift rate: the run's relative heading drift 0.0065 rad/s over a 10 s stride is 0.065 rad
        # = sqrt(2 * 10 s) * 0.015 rad/sqrt(s) (both UAVs' heading random walks)
        tr = FusedTrack(TrackConfig(0.015, 0.02, information_scale=0.5, odom_walk_std_m_per_sqrt_s=walk))
        cfg = Dof4Config(tz_prior_m=0.0, odom_model=OdomErrorModel(0.1, 0.007, 0.02, 0.0, walk))
        for w in ws:
            res = solve_window_4dof(w, NoiseModel(0.01), cfg)
            mid = int(w.stamps_ns[w.n // 2])
            tr.set_positions(w.p1_m[w.n // 2], w.p2_m[w.n // 2])
            if res.status == "ok":
                sol = Solution4.of(res)
                tr.update(mid, sol.yaw_rad, sol.t_m, sol.cov)
            if tr.x is None:
                continue
            i = int(np.searchsorted(run.stamps_ns, mid))
            x, P = tr.predicted(mid)
            e = np.r_[_wrap(x[0] - run.truth_yaw_rad[i]), x[1:3] - run.truth_t_m[i, :2]]
            nees.append(float(e @ np.linalg.solve(P[:3, :3], e)))
            yaw_err.append(abs(e[0]))
    assert len(nees) >= 20
    nees = np.array(nees)
    assert 1.5 <= np.median(nees) <= 6.0, np.round(nees, 1)
    assert np.mean(nees > 11.34) <= 0.15, np.round(nees, 1)
    assert np.degrees(np.median(yaw_err)) < 10.0


def _write_ground_bag(path, run) -> None:
    """The synthetic run as a rosbag2 (odometry, UWB range, mocap truth of each body), like the real run."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from relloc_ros.sim.ground import yaw_quat

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Point, Quat, PoseM = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Pose"]
    PwC, TwC = T["geometry_msgs/msg/PoseWithCovariance"], T["geometry_msgs/msg/TwistWithCovariance"]
    Twist, Vec = T["geometry_msgs/msg/Twist"], T["geometry_msgs/msg/Vector3"]
    Odom, PoseSt, Rng = T["nav_msgs/msg/Odometry"], T["geometry_msgs/msg/PoseStamped"], T["sensor_msgs/msg/Range"]

    def pose(p, yaw):
        q = yaw_quat(yaw)
        return PoseM(Point(*map(float, p)), Quat(float(q[0]), float(q[1]), float(q[2]), float(q[3])))

    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {t: w.add_connection(t, m, typestore=ts) for t, m in (
            ("/r1/odom", Odom.__msgtype__), ("/r2/odom", Odom.__msgtype__), ("/uwb", Rng.__msgtype__),
            ("/mocap/r1", PoseSt.__msgtype__), ("/mocap/r2", PoseSt.__msgtype__))}
        zero = Twist(Vec(0.0, 0.0, 0.0), Vec(0.0, 0.0, 0.0))
        for i, s in enumerate(run.stamps_ns):
            s = int(s)
            hdr = lambda f: Header(Time(s // 10**9, s % 10**9), f)  # noqa: E731
            for k in (0, 1):
                o = Odom(hdr(f"r{k + 1}/odom"), f"r{k + 1}/base_link",
                         PwC(pose(run.odom_p_m[k][i], run.odom_yaw_rad[k][i]), np.zeros(36)), TwC(zero, np.zeros(36)))
                w.write(conns[f"/r{k + 1}/odom"], s, ts.serialize_cdr(o, Odom.__msgtype__))
                m = PoseSt(hdr("world"), pose(run.world_p_m[k][i], run.world_yaw_rad[k][i]))
                w.write(conns[f"/mocap/r{k + 1}"], s, ts.serialize_cdr(m, PoseSt.__msgtype__))
            r = Rng(hdr("r1/uwb"), 2, 0.1, 0.1, 100.0, float(run.d_m[i]), 0.0)
            w.write(conns["/uwb"], s, ts.serialize_cdr(r, Rng.__msgtype__))


def test_evaluate_odom_on_a_synthetic_bag(tmp_path, capsys):
    """The offline evaluation reads odometry, ranges and mocap truth from a bag, recovers the drifting truth
    the simulator knows, and writes a CSV and a PNG."""
    from relloc_ros.experiments import evaluate_odom

    run = ground_run(GroundConfig(duration_s=60.0, seed=1))
    bag = tmp_path / "ground"
    _write_ground_bag(bag, run)
    data = evaluate_odom.read_odom_bag(bag, "/r1/odom", "/r2/odom", "/uwb", "/mocap/r1", "/mocap/r2")
    for k in (50, 300, 550):
        yaw, t = evaluate_odom.truth_at(data, int(run.stamps_ns[k]))
        assert abs(_wrap(yaw - run.truth_yaw_rad[k])) < 1e-6 and np.linalg.norm(t - run.truth_t_m[k]) < 1e-5
    args = [str(bag), "--odom1", "/r1/odom", "--odom2", "/r2/odom", "--range", "/uwb", "--truth1", "/mocap/r1",
            "--truth2", "/mocap/r2", "--range-std-m", "0.1", "--csv", str(tmp_path / "w.csv"),
            "--plot", str(tmp_path / "w.png"), "-q"]
    assert evaluate_odom.main(args) == 0
    out = capsys.readouterr().out
    assert "5 windows" in out and "published" in out
    assert (tmp_path / "w.png").stat().st_size > 10_000
    assert len((tmp_path / "w.csv").read_text().splitlines()) == 6
    assert evaluate_odom.main(args[:13] + ["--calibrate", "-q"]) == 0  # the odometry calibration across windows
    assert "5 windows" in capsys.readouterr().out
    assert evaluate_odom.main([str(bag), "--odom1", "/nope"]) == 1
