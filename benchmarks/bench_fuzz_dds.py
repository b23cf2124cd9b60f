"""Bounded DDS fuzz: bad messages mixed into a clean run, through the estimator node over loopback DDS.

A clean s4 run (``--samples`` samples, -20 dB, sdr_toa_aoa, N = 25 disjoint windows) is published with
``--bad`` bad messages spread over it, each on a random input topic: NaN / inf / huge values, negative and
out-of-limit ranges, non-unit bearings, wrong bearing frames, zero stamps, stamps a day ahead, 1000 m/s twists,
replays of the previous message (duplicate stamps) and stamps older than the stream's last. None shares a stamp
with a clean message (a bad message never takes a good one's place). Reported: the node alive (answers
``/diagnostics`` at the end), every clean sample accepted, the rejections by reason, and every published pose
against ``solve_window`` on the clean windows (the same samples, positions from the truth): the largest
difference (the inputs differ by the dead reckoning's rounding; the answers agree to the refinement's stopping
tolerance).

    python benchmarks/bench_fuzz_dds.py [--bad 10000] [--samples 500] [--seed 5]

Sets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a random ``ROS_DOMAIN_ID`` when not set.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from relloc_ros.ros.demo import prepare_environment

prepare_environment()

import rclpy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseWithCovarianceStamped, TwistStamped, Vector3Stamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import Range  # noqa: E402

from relloc_ros.core.noise import NoiseModel  # noqa: E402
from relloc_ros.core.so3 import rotation_angle_rad  # noqa: E402
from relloc_ros.core.types import NS_PER_S, Window  # noqa: E402
from relloc_ros.estimation.pipeline import solve_window  # noqa: E402
from relloc_ros.ros.conversions import bearing_msg, pose_from_msg, qos_profile, range_msg, stamp_to_ns, twist_msg  # noqa: E402
from relloc_ros.ros.estimator import EstimatorNode  # noqa: E402
from relloc_ros.sim.scenario import make_scenario, simulate  # noqa: E402

DAY_NS = 86_400 * NS_PER_S
KINDS = ("nan", "inf", "huge", "negative", "outside_limits", "not_unit", "wrong_frame", "zero_stamp",
         "far_future", "spike", "replay", "older")


def bad_message(kind: str, topic: str, stamp: int, prev: dict, rng: np.random.Generator):
    """One bad message of ``kind`` on ``topic`` near ``stamp`` (None when the kind does not apply there)."""
    s = {"zero_stamp": 0, "far_future": stamp + DAY_NS, "older": stamp - 300_000_000}.get(kind, stamp)
    if kind == "replay":
        return prev.get(topic)
    if topic == "r":
        d = {"nan": float("nan"), "inf": float("inf"), "huge": 1e30, "negative": -3.0,
             "outside_limits": 900.0}.get(kind, 5.0)
        return range_msg(s, d, "uav1")
    if topic == "b":
        u = {"nan": (np.nan, 0, 1), "inf": (np.inf, 0, 0), "huge": (1e30, 0, 0), "not_unit": (0.0, 0.0, 2.0)}.get(
            kind, (0.0, 0.6, 0.8))
        return bearing_msg(s, np.asarray(u, float), "not_uav2" if kind == "wrong_frame" else "uav2")
    v = {"nan": (np.nan, 0, 0), "inf": (0, np.inf, 0), "huge": (1e30, 0, 0), "spike": (1000.0, 0, 0)}.get(kind)
    if v is None and kind not in ("zero_stamp", "far_future", "older"):
        return None
    return twist_msg(s, np.asarray(v if v is not None else rng.normal(size=3), float), "map")


def run(n_bad: int, samples: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    noise = NoiseModel.from_db(-20.0, eta=0.3)
    sc = make_scenario("s4", n_samples=samples)
    w = simulate(sc, noise, np.random.default_rng(seed + 1))
    stamps = [NS_PER_S + k * 200_000_000 for k in range(samples)]
    rclpy.init()
    est = EstimatorNode(parameter_overrides=[
        Parameter("method", value="sdr_toa_aoa"), Parameter("window_size", value=25),
        Parameter("p1_initial_m", value=[float(x) for x in sc.p1_m[0]]),
        Parameter("p2_initial_m", value=[float(x) for x in sc.p2_m[0]]),
        Parameter("bearing_frame", value="uav2"), Parameter("queue_size", value=1000),
        Parameter("qos_reliability", value="reliable"), Parameter("qos_depth", value=5000),
    ])
    io = Node("fuzz_io")
    qos = qos_profile("reliable", "keep_last", 5000)
    pubs = {"t1": io.create_publisher(TwistStamped, "uav1/twist", qos),
            "t2": io.create_publisher(TwistStamped, "uav2/twist", qos),
            "b": io.create_publisher(Vector3Stamped, "bearing", qos), "r": io.create_publisher(Range, "range", qos)}
    got: dict[int, PoseWithCovarianceStamped] = {}
    diags: list = []
    io.create_subscription(PoseWithCovarianceStamped, "relative_pose", lambda m: got.__setitem__(
        stamp_to_ns(m.header.stamp), m), qos)
    io.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 10)
    ex = SingleThreadedExecutor()
    ex.add_node(est)
    ex.add_node(io)
    per_sample = np.bincount(rng.integers(5, samples, n_bad), minlength=samples)  # none before sample 5
    sent_bad: dict[str, int] = {}
    prev: dict = {}
    total = 0
    t0 = time.perf_counter()
    try:
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not all(p.get_subscription_count() for p in pubs.values()):
            ex.spin_once(timeout_sec=0.05)
        time.sleep(0.3)
        for k, s in enumerate(stamps):
            for _ in range(per_sample[k]):
                msg = None
                while msg is None:  # draw until the kind applies to the topic
                    kind, topic = KINDS[rng.integers(len(KINDS))], ("t1", "t2", "b", "r")[rng.integers(4)]
                    msg = bad_message(kind, topic, s - 100_000_000, prev, rng)  # between samples k - 1 and k
                pubs[topic].publish(msg)
                sent_bad[kind] = sent_bad.get(kind, 0) + 1
                total += 1
            msgs = {"t1": twist_msg(s, sc.v1_mps[k], "map"), "t2": twist_msg(s, sc.v2_mps[k], "uav2"),
                    "b": bearing_msg(s, w.u[k], "uav2"), "r": range_msg(s, float(w.d_m[k]), "uav1")}
            for topic in ("t1", "t2", "b", "r"):
                pubs[topic].publish(msgs[topic])
                prev[topic] = msgs[topic]
            spin_end = time.monotonic() + 2.0
            while est.assembler.received["range"] < 1 and time.monotonic() < spin_end:
                ex.spin_once(timeout_sec=0.01)
            for _ in range(3 + per_sample[k]):
                ex.spin_once(timeout_sec=0.0)
        end = time.monotonic() + 20.0
        while time.monotonic() < end and est.stats["windows_solved"] + est.stats["solver_errors"] < samples // 25:
            ex.spin_once(timeout_sec=0.05)
        n_diag = len(diags)
        est.publish_diagnostics()
        end = time.monotonic() + 2.0
        while time.monotonic() < end and len(diags) == n_diag:
            ex.spin_once(timeout_sec=0.05)
        alive = len(diags) > n_diag
        wall = time.perf_counter() - t0
        accepted, rej, stats = est.assembler.accepted, dict(est.assembler.rejections), dict(est.stats)
    finally:
        ex.remove_node(est)
        ex.remove_node(io)
        est.destroy_node()
        io.destroy_node()
        rclpy.try_shutdown()
    worst_t, worst_r, compared = 0.0, 0.0, 0
    for i in range(samples // 25):
        sl = slice(25 * i, 25 * i + 25)
        ref = solve_window("sdr_toa_aoa", Window(sc.p1_m[sl], sc.p2_m[sl], w.d_m[sl], w.u[sl]), noise)
        m = got.get(stamps[sl.stop - 1])
        if ref.status != "ok" or m is None:
            continue
        p = pose_from_msg(m.pose.pose)
        worst_t = max(worst_t, float(np.linalg.norm(p.t_m - ref.pose.t_m)))
        worst_r = max(worst_r, rotation_angle_rad(p.R, ref.pose.R))
        compared += 1
    print(f"\n## DDS fuzz: {total} bad messages in a clean run of {samples} samples (s4, sdr_toa_aoa, N = 25)\n")
    print(f"- wall time {wall:.1f} s; node alive at the end: {alive}; solver errors {stats['solver_errors']}")
    print(f"- bad messages sent by kind: {sent_bad}")
    print(f"- clean samples accepted {accepted} / {samples}; rejections {sum(rej.values())}: {rej}")
    print(f"- windows published {stats['windows_published']}, not confident {stats['windows_not_confident']}, "
          f"dropped {stats['windows_dropped']}")
    print(f"- {compared} published poses against solve_window on the clean windows: largest difference "
          f"{worst_t:.2e} m, {worst_r:.2e} rad")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bad", type=int, default=10_000)
    ap.add_argument("--samples", type=int, default=500)
    ap.add_argument("--seed", type=int, default=5)
    a = ap.parse_args()
    run(a.bad, a.samples, a.seed)


if __name__ == "__main__":
    main()
