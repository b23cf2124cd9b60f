"""The estimator node with ``odom_calibrate``: its parameters, and the scale it learns on loopback DDS."""

from __future__ import annotations

import pytest

from relloc_ros.sim.ground import GroundConfig, ground_run, yaw_quat

pytest.importorskip("rclpy")


def _params(**changes):
    from relloc_ros.ros.realrobot import REALROBOT_PARAMS

    p = {s.name: s.default for s in REALROBOT_PARAMS}
    p.update(changes)
    return p


def test_calibration_from_params():
    from relloc_ros.estimation.odom_calib import OdomCalibration
    from relloc_ros.ros.realrobot import calibration_from_params, dof4_config_from_params

    off = _params(motion_source="odom", dof=4)
    assert calibration_from_params(off, dof4_config_from_params(off), 200, 100) is None
    on = _params(motion_source="odom", dof=4, odom_calibrate=True)
    cal = calibration_from_params(on, dof4_config_from_params(on), 200, 100)
    assert isinstance(cal, OdomCalibration) and cal.config.information_scale == 0.5
    twist = _params(dof=4, odom_calibrate=True)  # no odometry model without odometry
    assert calibration_from_params(twist, dof4_config_from_params(twist), 200, 100) is None
    wide = _params(motion_source="odom", dof=4, odom_calibrate=True, odom_scale_window_std=0.2)
    with pytest.raises(ValueError, match="scale_window_std"):
        calibration_from_params(wide, dof4_config_from_params(wide), 200, 100)


def test_node_learns_the_odometry_scale(ros_context, spin_until):
    """Odometry over-reading by 10 % / 8 % (synthetic ground run): the node's calibration learns both scales as
    negative corrections and reports them in its diagnostics."""
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Range

    from relloc_ros.ros.conversions import ns_to_stamp, qos_profile
    from relloc_ros.ros.estimator import EstimatorNode

    run = ground_run(GroundConfig(duration_s=60.0, seed=0, range_std_m=0.02))
    ns = "/relloc_odom_calib_test"
    qos = qos_profile("reliable", "keep_all", 1000)
    params = [Parameter(k, value=v) for k, v in dict(
        motion_source="odom", dof=4, window_size=150, window_stride=150, kappa_m2=0.0004, qos_reliability="reliable",
        qos_history="keep_all", qos_depth=1000, queue_size=10, odom_calibrate=True).items()]
    est = EstimatorNode(context=ros_context, namespace=ns, parameter_overrides=params)
    io = Node("odom_calib_feeder", context=ros_context, namespace=ns)
    pubs = {k: io.create_publisher(Odometry, f"uav{k}/odom", qos) for k in (1, 2)}
    rng_pub = io.create_publisher(Range, "range", qos)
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
        assert spin_until(ex, lambda: est.stats["windows_solved"] >= 4, 120.0), est.stats
        vals = {kv.key: kv.value for kv in est.diagnostic_status().values}
        assert int(vals["odom_calibration_updates"]) >= 2, vals
        # the corrections -0.091 / -0.074 (true = odometry / 1.1, / 1.08), from a prior at 0
        assert -0.15 < float(vals["odom_scale_uav1"]) < -0.03 and -0.15 < float(vals["odom_scale_uav2"]) < -0.03, vals
    finally:
        for n in (io, est):
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown()
