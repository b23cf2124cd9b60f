"""Latency of the estimator node: a window's last sample arrives -> its pose is published (in-process, DDS).

Three figures per method, over the same windows:
- node: the estimator's own measure, last sample's callback -> ``relative_pose`` published
  (queue wait + solve + message); this is the figure reported in docs/ros.md;
- end to end: the feeder publishes the last sample -> the listener receives the pose
  (adds two DDS hops on loopback);
- baseline: ``pipeline.solve_window`` called directly on the same windows, no ROS;
  the ratios node / baseline show the node's overhead.

Usage: ``python benchmarks/bench_node_latency.py [--windows 15] [--window 50] [--rate-hz 50]``.
Sets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a random ``ROS_DOMAIN_ID`` when not set.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from relloc_ros.ros.demo import prepare_environment  # noqa: E402

prepare_environment()

import rclpy  # noqa: E402
from geometry_msgs.msg import PoseWithCovarianceStamped, TwistStamped, Vector3Stamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import Range  # noqa: E402

from relloc_ros.core.noise import NoiseModel  # noqa: E402
from relloc_ros.core.types import NS_PER_S, Window  # noqa: E402
from relloc_ros.estimation import pipeline  # noqa: E402
from relloc_ros.ros.conversions import bearing_msg, qos_profile, range_msg, stamp_to_ns, twist_msg  # noqa: E402
from relloc_ros.ros.estimator import EstimatorNode  # noqa: E402
from relloc_ros.ros.simulator import SimulatedRun  # noqa: E402


def _pct(x: list[float]) -> tuple[float, float]:
    a = np.asarray(x) * 1e3
    return float(np.median(a)), float(np.percentile(a, 95))


def run(method: str, n_windows: int, window: int, rate_hz: float, seed: int) -> dict[str, list[float]]:
    """Feed ``n_windows`` windows of s3 at ``rate_hz``; return the latencies (s)."""
    aoa = method == "sdr_toa_aoa"
    noise = NoiseModel.from_db(-20.0, eta=0.3)
    sim = SimulatedRun("s3", window * n_windows, 5.0, noise=noise, seed=seed, with_bearings=aoa)
    c = sim.chunk(0)
    stamps = [NS_PER_S + int(round(i * NS_PER_S / 5.0)) for i in c.index]
    rclpy.init()
    est = EstimatorNode(parameter_overrides=[
        Parameter("method", value=method), Parameter("window_size", value=window),
        Parameter("p1_initial_m", value=[float(x) for x in c.p1_m[0]]),
        Parameter("p2_initial_m", value=[float(x) for x in c.p2_m[0]]),
        Parameter("qos_reliability", value="reliable"), Parameter("queue_size", value=4),
    ])
    io = Node("bench_io")
    qos = qos_profile("reliable", "keep_last", 200)
    pubs = {
        "t1": io.create_publisher(TwistStamped, "uav1/twist", qos),
        "t2": io.create_publisher(TwistStamped, "uav2/twist", qos),
        "b": io.create_publisher(Vector3Stamped, "bearing", qos),
        "r": io.create_publisher(Range, "range", qos),
    }
    sent: dict[int, float] = {}
    e2e: list[float] = []

    def on_pose(m: PoseWithCovarianceStamped) -> None:
        s = stamp_to_ns(m.header.stamp)
        if s in sent:
            e2e.append(time.perf_counter() - sent[s])

    io.create_subscription(PoseWithCovarianceStamped, "relative_pose", on_pose, 100)
    ex = SingleThreadedExecutor()
    ex.add_node(est)
    ex.add_node(io)
    try:
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not all(
            p.get_subscription_count() for k, p in pubs.items() if aoa or k != "b"
        ):
            ex.spin_once(timeout_sec=0.05)
        time.sleep(0.3)
        period = 1.0 / rate_hz
        t_next = time.perf_counter()
        for i, s in enumerate(stamps):
            pubs["t1"].publish(twist_msg(s, c.v1_mps[i], "map"))
            pubs["t2"].publish(twist_msg(s, c.v2_mps[i], "uav2"))
            if aoa:
                pubs["b"].publish(bearing_msg(s, c.u[i], "uav2"))
            sent[s] = time.perf_counter()
            pubs["r"].publish(range_msg(s, float(c.d_m[i]), "uav1"))
            t_next += period
            while (left := t_next - time.perf_counter()) > 0:
                ex.spin_once(timeout_sec=left)
        end = time.monotonic() + 10.0
        while time.monotonic() < end and len(e2e) < n_windows:
            ex.spin_once(timeout_sec=0.05)
        node_lat = list(est.latencies_s)
        stats = dict(est.stats)
    finally:
        ex.remove_node(est)
        ex.remove_node(io)
        est.destroy_node()
        io.destroy_node()
        rclpy.try_shutdown()
    base = []
    for k in range(n_windows):
        sl = slice(k * window, (k + 1) * window)
        w = Window(c.p1_m[sl], c.p2_m[sl], c.d_m[sl], None if c.u is None else c.u[sl])
        t0 = time.perf_counter()
        pipeline.solve_window(method, w, noise)
        base.append(time.perf_counter() - t0)
    if stats["windows_published"] != n_windows:
        print(f"  note: {stats['windows_published']}/{n_windows} windows published "
              f"(not confident {stats['windows_not_confident']}, dropped {stats['windows_dropped']})")
    return {"node": node_lat, "end_to_end": e2e, "baseline": base}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=15)
    ap.add_argument("--window", type=int, default=50)
    ap.add_argument("--rate-hz", type=float, default=50.0, help="publishing rate (5 Hz stamps, accelerated)")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    print(f"s3, N = {args.window}, {args.windows} windows per method, samples published at {args.rate_hz:g} Hz, "
          "one process, SingleThreadedExecutor + solver thread, reliable QoS")
    print(f"{'method':12s} {'measure':12s} {'median ms':>10s} {'p95 ms':>8s} {'n':>4s} {'median / baseline':>18s}")
    for method in ("sdr_toa", "sdr_toa_aoa"):
        res = run(method, args.windows, args.window, args.rate_hz, args.seed)
        base_med = _pct(res["baseline"])[0]
        for name in ("node", "end_to_end", "baseline"):
            if not res[name]:
                print(f"{method:12s} {name:12s} {'-':>10s}")
                continue
            med, p95 = _pct(res[name])
            print(f"{method:12s} {name:12s} {med:10.2f} {p95:8.2f} {len(res[name]):4d} {med / base_med:18.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
