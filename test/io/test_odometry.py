"""Odometry input: interpolation, matching and rejections, message covariances, the odometry error model,
and odometry through the estimator node on loopback DDS."""

from __future__ import annotations

import numpy as np
import pytest

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import rot_z, yaw_of
from relloc_ros.estimation.dof4 import Dof4Config, Solution4, solve_window_4dof
from relloc_ros.io.odometry import OdomAssembler, OdomAssemblerConfig, OdomErrorModel, OdomTrack
from relloc_ros.sim.ground import GroundConfig, feed, ground_run, yaw_quat

S = 1_000_000_000


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def test_track_interpolates_position_and_attitude_within_tolerance():
    tr = OdomTrack()
    tr.append(10 * S, np.array([0.0, 0.0, 0.0]), yaw_quat(0.0), None)
    tr.append(11 * S, np.array([1.0, 2.0, 0.0]), yaw_quat(0.4), None)
    p, R, _, _ = tr.at(10 * S + S // 4, tol_ns=S)
    np.testing.assert_allclose(p, [0.25, 0.5, 0.0])
    assert abs(yaw_of(R) - 0.1) < 1e-12
    assert tr.at(10 * S + S // 2, tol_ns=S // 10) is None  # both neighbours 0.5 s away
    assert tr.at(12 * S, tol_ns=S // 10) is None  # no extrapolation
    assert tr.at(11 * S + S // 20, tol_ns=S // 10) is not None  # the end pose within tolerance


def test_assembler_counts_rejections_and_keeps_good_samples():
    asm = OdomAssembler(OdomAssemblerConfig(window_size=6, sync_tolerance_ns=S // 20))
    for k in range(10):
        s = S + k * S // 10
        for uav in (1, 2):
            asm.add_odom(uav, s, [0.1 * k, 0.0, 0.0], yaw_quat(0.01 * k))
        asm.add_range(s, 3.0 + 0.01 * k)
    assert asm.add_odom(1, 5 * S, [np.nan, 0, 0], yaw_quat(0)) == "nonfinite"
    assert asm.add_odom(2, 5 * S, [0, 0, 0], [0, 0, 0.5, 0.5]) == "quaternion_not_unit"
    assert asm.add_odom(1, S, [0, 0, 0], yaw_quat(0)) == "out_of_order_stamp"
    assert asm.add_range(S + 9 * S // 10, 3.0) == "duplicate_stamp"
    assert asm.add_range(3 * S, -1.0) == "range_nonpositive"
    assert asm.add_range(3 * S, 300.0, 0.1, 100.0) == "range_outside_limits"
    asm.add_range(4 * S, 4.0)  # long after the last odometry: no pose within tolerance
    asm.flush()
    assert asm.rejections == {"nonfinite": 1, "quaternion_not_unit": 1, "out_of_order_stamp": 1,
                              "duplicate_stamp": 1, "range_nonpositive": 1, "range_outside_limits": 1,
                              "range_without_odom": 1}
    assert asm.accepted == 10
    w = asm.pop_window()
    assert w.n == 6 and w.R1.shape == (6, 3, 3) and w.cov1_m2 is None
    np.testing.assert_allclose(yaw_of(w.R2), 0.01 * np.arange(6), atol=1e-12)


def test_message_covariances_enter_relative_to_the_anchor():
    asm = OdomAssembler(OdomAssemblerConfig(window_size=7))
    for k in range(7):
        cov = np.zeros(36)
        cov[0] = cov[7] = cov[14] = 0.01 * (k + 1)  # grows along the track (all-zero = not filled)
        for uav in (1, 2):
            asm.add_odom(uav, (k + 1) * S, [0.2 * k, 0.1 * k * uav, 0.0], yaw_quat(0.0), cov)
        asm.add_range((k + 1) * S, 3.0)
    w = asm.pop_window()
    np.testing.assert_allclose(np.diagonal(w.cov1_m2, axis1=1, axis2=2)[:, 0], 0.01 * np.abs(np.arange(7) - 3))


def _window_nees(model, seeds=range(3)):
    nees, published = [], 0
    for seed in seeds:
        run = ground_run(GroundConfig(duration_s=100.0, seed=seed))
        for w in feed(run, OdomAssembler(OdomAssemblerConfig(window_size=200, window_stride=200))):
            res = solve_window_4dof(w, NoiseModel(0.01), Dof4Config(tz_prior_m=0.0, odom_model=model))
            if res.status != "ok":
                continue
            published += 1
            i = int(np.searchsorted(run.stamps_ns, w.stamps_ns[w.n // 2]))
            sol = Solution4.of(res)
            e = np.r_[_wrap(sol.yaw_rad - run.truth_yaw_rad[i]), sol.t_m[:2] - run.truth_t_m[i, :2]]
            nees.append(float(e @ np.linalg.solve(sol.cov[:3, :3], e)))
    return np.array(nees), published


def test_odometry_error_model_keeps_the_covariance_honest():
    """Odometry with 10 % / 8 % scale error and heading drift: taken as exact, the window covariances are far too
    small; with the error model (scale and drift estimated and marginalised) the 3-DoF NEES is near 3."""
    with_model, n1 = _window_nees(OdomErrorModel(0.1, 0.007, 0.02))
    exact, n2 = _window_nees(None)
    assert n1 >= 6 and n2 >= 6
    assert 1.0 <= np.mean(with_model) <= 8.0, with_model
    assert np.mean(exact) > 5 * np.mean(with_model), (exact, with_model)


def test_rot_z_and_yaw_of():
    assert abs(yaw_of(rot_z(2.5)) - 2.5) < 1e-12
    with pytest.raises(ValueError):
        OdomErrorModel(scale_error=-0.1)


# --------------------------------------------------------------- the node, loopback DDS
def test_estimator_node_with_odometry_publishes_window_fused_and_peer_pose(ros_context, spin_until):
    rclpy = pytest.importorskip("rclpy")
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Range

    from relloc_ros.ros.conversions import covariance_from_msg, ns_to_stamp, qos_profile
    from relloc_ros.ros.estimator import EstimatorNode

    del rclpy
    run = ground_run(GroundConfig(duration_s=40.0, seed=2, range_std_m=0.02, scale_error=(0.0, 0.0),
                                  heading_drift_rad_per_s=(0.0, 0.0)))
    ns = "/relloc_odom_test"
    qos = qos_profile("reliable", "keep_all", 1000)
    params = [Parameter(k, value=v) for k, v in dict(
        motion_source="odom", dof=4, window_size=100, window_stride=100, kappa_m2=0.0004, qos_reliability="reliable",
        qos_history="keep_all", qos_depth=1000, queue_size=10, odom_model=False).items()]
    est = EstimatorNode(context=ros_context, namespace=ns, parameter_overrides=params)
    io = Node("odom_feeder", context=ros_context, namespace=ns)
    pubs = {k: io.create_publisher(Odometry, f"uav{k}/odom", qos) for k in (1, 2)}
    rng_pub = io.create_publisher(Range, "range", qos)
    got: dict[str, list] = {"relative_pose": [], "relative_pose_fused": [], "peer_pose": []}
    for topic, lst in got.items():
        io.create_subscription(PoseWithCovarianceStamped, topic, lst.append, 100)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(est)
    ex.add_node(io)
    try:
        assert spin_until(ex, lambda: all(p.get_subscription_count() >= 1 for p in (*pubs.values(), rng_pub)), 10.0)
        for i, s in enumerate(run.stamps_ns):
            for k in (1, 2):
                m = Odometry()
                m.header.stamp = ns_to_stamp(int(s))
                m.header.frame_id = f"robot{k}/odom"
                p = run.odom_p_m[k - 1][i]
                m.pose.pose.position.x, m.pose.pose.position.y = float(p[0]), float(p[1])
                q = yaw_quat(run.odom_yaw_rad[k - 1][i])
                m.pose.pose.orientation.z, m.pose.pose.orientation.w = float(q[2]), float(q[3])
                pubs[k].publish(m)
            r = Range()
            r.header.stamp = ns_to_stamp(int(s))
            r.range, r.min_range, r.max_range = float(run.d_m[i]), 0.1, 100.0
            rng_pub.publish(r)
            if i % 20 == 0:
                ex.spin_once(timeout_sec=0.0)
        assert spin_until(ex, lambda: est.stats["windows_solved"] >= 4, 120.0), \
            (est.stats, {k: len(v) for k, v in got.items()})
        assert spin_until(ex, lambda: len(got["relative_pose_fused"]) >= 1, 10.0)  # delivered, not only sent
        # peer_pose follows UAV 2's odometry once the track exists: a few more odometry messages, at its origin
        n_peer = len(got["peer_pose"])
        last = int(run.stamps_ns[-1])
        for j in range(1, 6):
            m = Odometry()
            m.header.stamp = ns_to_stamp(last + j * 100_000_000)
            m.header.frame_id = "robot2/odom"
            m.pose.pose.orientation.w = 1.0
            pubs[2].publish(m)
        assert spin_until(ex, lambda: len(got["peer_pose"]) >= n_peer + 5, 30.0), {k: len(v) for k, v in got.items()}
        assert len(got["relative_pose"]) >= 1
        m = got["relative_pose"][0]
        assert m.header.frame_id == "robot1/odom"
        q = m.pose.pose.orientation
        yaw = 2 * np.arctan2(q.z, q.w)
        i = int(np.searchsorted(run.stamps_ns, run.stamps_ns[50]))
        assert abs(_wrap(yaw - run.truth_yaw_rad[i])) < 0.1
        C = covariance_from_msg(m.pose.covariance)
        assert C[3, 3] > 0 and C[5, 5] > 0
        peer = got["peer_pose"][-1]
        assert peer.header.frame_id == "robot1/odom"
        # UAV 2 at its odometry origin: its pose in UAV 1's frame is the fused transform itself
        fused = got["relative_pose_fused"][-1].pose.pose.position
        assert abs(peer.pose.pose.position.x - fused.x) < 1e-9 and abs(peer.pose.pose.position.y - fused.y) < 1e-9
        vals = {kv.key: kv.value for kv in est.diagnostic_status().values}
        assert vals["motion_source"] == "odom" and vals["dof"] == "4"
    finally:
        for n in (io, est):
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown()


def test_assembler_bearings_and_an_observer_window():
    """Bearings ride along with the ranges (nearest within tolerance, else the range is rejected) and the
    4-DoF estimator uses them in observer mode."""
    from relloc_ros.core.so3 import rot_z as rz

    run = ground_run(GroundConfig(duration_s=20.0, seed=1, range_std_m=0.0, scale_error=(0.0, 0.0),
                                  heading_drift_rad_per_s=(0.0, 0.0)))
    asm = OdomAssembler(OdomAssemblerConfig(window_size=150, need_bearing=True))
    for i, s in enumerate(run.stamps_ns):
        for k in (1, 2):
            asm.add_odom(k, int(s), run.odom_p_m[k - 1][i], yaw_quat(run.odom_yaw_rad[k - 1][i]))
        rel = run.world_p_m[1][i] - run.world_p_m[0][i]
        u = rz(run.world_yaw_rad[0][i]).T @ rel
        if i != 7:  # one bearing lost
            asm.add_bearing(int(s), u / np.linalg.norm(u))
        asm.add_range(int(s), float(run.d_m[i]))
    asm.flush()
    assert asm.rejections == {"missing_bearing": 1}
    assert asm.add_bearing(int(run.stamps_ns[-1]) + 1, [0.0, 0.0, 2.0]) == "bearing_not_unit"
    w = asm.pop_window()
    assert w.u.shape == (150, 3)
    res = solve_window_4dof(w, NoiseModel(0.01, eta=0.3),
                            Dof4Config(tz_prior_m=0.0, bearings=True, bearing_frame_mode="observer"))
    i = int(np.searchsorted(run.stamps_ns, w.stamps_ns[0]))
    assert res.status == "ok" and abs(_wrap(Solution4.of(res).yaw_rad - run.truth_yaw_rad[i])) < 1e-6
