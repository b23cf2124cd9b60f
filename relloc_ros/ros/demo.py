"""Demo: simulator and estimator in one process over DDS; prints estimate, truth, error and covariance.

``python -m relloc_ros.ros.demo`` (or ``ros2 run relloc_ros demo``): by default two windows of
25 samples of s2 with SDR-TOA-AOA, published 10x faster than real time; exits 0 once they are
estimated (1 on timeout). DDS stays on this machine: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
and, when not set, a random ``ROS_DOMAIN_ID`` (1..100) and a tmp ``ROS_LOG_DIR`` are chosen
before rclpy initialises.
"""

from __future__ import annotations

import argparse
import os
import random
import sys
import tempfile
import time

import numpy as np

__all__ = ["main", "prepare_environment"]


def prepare_environment() -> None:
    """Keep DDS on this machine and pick a domain / log dir when the caller did not."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] not in ("LOCALHOST", "OFF"):
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
    os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="relloc_ros_log_"))
    os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="relloc_ros demo", description=__doc__.splitlines()[0])
    ap.add_argument("--trajectory", default="s2", help="s1..s4 (default s2)")
    ap.add_argument("--method", default="sdr_toa_aoa", help="a pipeline method (default sdr_toa_aoa)")
    ap.add_argument("--window", type=int, default=25, help="samples per window N (default 25)")
    ap.add_argument("--windows", type=int, default=2, help="windows to estimate before exiting (default 2)")
    ap.add_argument("--noise-db", type=float, default=-20.0, help="range noise level in dB (default -20: 0.1 m)")
    ap.add_argument("--eta", type=float, default=0.3, help="bearing std / range std, rad per m (default 0.3)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--speedup", type=float, default=10.0, help="publish faster than the 5 Hz stamps (default 10)")
    ap.add_argument("--timeout", type=float, default=45.0, help="give up after this many seconds (default 45)")
    args, _ros_args = ap.parse_known_args(argv)
    return args


def _fmt(v: np.ndarray, digits: int = 4) -> str:
    return "[" + ", ".join(f"{x:+.{digits}f}" for x in np.asarray(v, float)) + "]"


def _print_pose(k: int, msg, truth_msg) -> None:
    """Estimate, truth, error (with its chi-square against the covariance) and the covariance's std."""
    from relloc_ros.core.so3 import rotation_angle_rad
    from relloc_ros.ros.conversions import covariance_from_msg, pose_error_ros, pose_from_msg, stamp_to_ns

    est_pose, true_pose = pose_from_msg(msg.pose.pose), pose_from_msg(truth_msg.pose)
    cov = covariance_from_msg(msg.pose.covariance)
    err = pose_error_ros(true_pose, est_pose)
    chi2 = float(err @ np.linalg.solve(cov, err))
    std = np.sqrt(np.diag(cov))
    print(f"window {k} (stamp {stamp_to_ns(msg.header.stamp)} ns, frame {msg.header.frame_id}):")
    print(f"  estimate  phi_rad {_fmt(est_pose.phi_rad)}  t_m {_fmt(est_pose.t_m, 3)}")
    print(f"  truth     phi_rad {_fmt(true_pose.phi_rad)}  t_m {_fmt(true_pose.t_m, 3)}")
    print(f"  error     rot {rotation_angle_rad(est_pose.R, true_pose.R):.4f} rad, "
          f"t {np.linalg.norm(err[:3]):.4f} m; chi2(6 dof) {chi2:.2f}")
    print(f"  std (CRLB) x y z {_fmt(std[:3])} m, rot X Y Z {_fmt(std[3:])} rad")


def main(argv: list[str] | None = None) -> int:
    """Run the demo; returns the exit code."""
    prepare_environment()
    args = _parse(sys.argv[1:] if argv is None else argv)

    import rclpy
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from relloc_ros.estimation import pipeline
    from relloc_ros.ros.conversions import shutdown, stamp_to_ns
    from relloc_ros.ros.estimator import EstimatorNode
    from relloc_ros.ros.simulator import SimulatorNode

    rclpy.init(args=None)
    nodes: list = []
    try:
        sim = SimulatorNode(parameter_overrides=[
            Parameter("trajectory", value=args.trajectory),
            Parameter("samples", value=args.window * args.windows),
            Parameter("speedup", value=args.speedup),
            Parameter("noise_db", value=args.noise_db),
            Parameter("eta", value=args.eta),
            Parameter("seed", value=args.seed),
            Parameter("with_bearings", value=args.method in getattr(pipeline, "BEARING_METHODS", ("sdr_toa_aoa",))),
            Parameter("wait_for_subscribers", value=1),
        ])
        nodes.append(sim)
        p1_0, p2_0 = sim.initial_positions_m
        est = EstimatorNode(parameter_overrides=[
            Parameter("method", value=args.method),
            Parameter("window_size", value=args.window),
            Parameter("noise_db", value=args.noise_db),
            Parameter("eta", value=args.eta),
            Parameter("p1_initial_m", value=[float(x) for x in p1_0]),
            Parameter("p2_initial_m", value=[float(x) for x in p2_0]),
            Parameter("qos_reliability", value="reliable"),
        ])
        nodes.append(est)
        listener = Node("relloc_demo_listener")
        nodes.append(listener)
        truth: dict[int, PoseStamped] = {}
        poses: list[PoseWithCovarianceStamped] = []
        listener.create_subscription(
            PoseStamped, "ground_truth", lambda m: truth.__setitem__(stamp_to_ns(m.header.stamp), m), 100
        )
        listener.create_subscription(PoseWithCovarianceStamped, "relative_pose", poses.append, 10)
        executor = SingleThreadedExecutor()
        for n in nodes:
            executor.add_node(n)
        print(f"relloc_ros demo: {args.trajectory}, {args.method}, N = {args.window}, "
              f"{args.noise_db:+.0f} dB, eta {args.eta}, seed {args.seed}, "
              f"ROS_DOMAIN_ID {os.environ['ROS_DOMAIN_ID']} (LOCALHOST)")
        deadline = time.monotonic() + args.timeout
        done = 0  # windows reported by the estimator (published or withheld)
        while time.monotonic() < deadline and done < args.windows:
            executor.spin_once(timeout_sec=0.05)
            reports = list(est.reports)
            while done < min(len(reports), args.windows):
                rep = reports[done]
                if rep.published:
                    msg = next((m for m in poses if stamp_to_ns(m.header.stamp) == rep.last_stamp_ns), None)
                    if msg is None or rep.last_stamp_ns not in truth:
                        break  # not delivered to the listener yet
                    _print_pose(done + 1, msg, truth[rep.last_stamp_ns])
                else:
                    print(f"window {done + 1} (stamp {rep.last_stamp_ns} ns): not published, "
                          f"{rep.status}: {rep.message}")
                done += 1
        st = est.diagnostic_status()
        values = {kv.key: kv.value for kv in st.values}
        print(f"diagnostics: level {int.from_bytes(st.level, 'little')} ({st.message}); "
              f"solve {float(values['solve_time_s']) * 1e3:.1f} ms, rejected {values['rejected_total']}, "
              f"tightness {values['tightness_eig_ratio']}, Fisher cond {values['fisher_cond']}, "
              f"kernels {values['kernels']}")
        if done < args.windows:
            print(f"timeout: {done}/{args.windows} windows estimated in {args.timeout} s", file=sys.stderr)
            return 1
        return 0
    finally:
        shutdown(nodes)


if __name__ == "__main__":
    sys.exit(main())
