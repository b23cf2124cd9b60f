"""Soak: many samples at full speed through the estimator node (sliding windows), one process over loopback DDS.

s4 (circles in parallel planes: the geometry stays the same over any length of run), sdr_toa_aoa, N = 25,
stride 1, -20 dB, eta 0.3, reliable QoS, the node's default ``queue_size`` (2: when the solver falls behind the
oldest window is dropped and counted). Each sample's four messages are published, then the executor spins until
the node has taken the range (full speed: as fast as the node takes messages). Reported: resident memory (RSS)
at each tenth of the run and its growth, end-to-end latency (range published -> pose received) median in the
first and last tenth (drift), windows solved / published / dropped, inputs rejected, and the share of published
poses with NEES > 25 (6 dof chi-square: 0.03 %).

    python benchmarks/bench_soak.py [--samples 100000] [--chunk 1000] [--seed 3]

Sets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a random ``ROS_DOMAIN_ID`` when not set.
"""

from __future__ import annotations

import argparse
import time
from collections import OrderedDict

import numpy as np

from relloc_ros.ros.demo import prepare_environment

prepare_environment()

import rclpy  # noqa: E402
from geometry_msgs.msg import PoseWithCovarianceStamped, TwistStamped, Vector3Stamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import Range  # noqa: E402

from relloc_ros.core.noise import NoiseModel  # noqa: E402
from relloc_ros.core.types import NS_PER_S  # noqa: E402
from relloc_ros.ros.conversions import (  # noqa: E402
    bearing_msg,
    covariance_from_msg,
    pose_error_ros,
    pose_from_msg,
    qos_profile,
    range_msg,
    stamp_to_ns,
    twist_msg,
)
from relloc_ros.ros.estimator import EstimatorNode  # noqa: E402
from relloc_ros.ros.simulator import SimulatedRun  # noqa: E402


def rss_mib() -> float:
    """Resident set size of this process (MiB)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def run(samples: int, chunk: int, seed: int) -> None:
    noise = NoiseModel.from_db(-20.0, eta=0.3)
    sim = SimulatedRun("s4", chunk, 5.0, noise=noise, seed=seed, with_bearings=True)
    first = sim.chunk(0)
    rclpy.init()
    est = EstimatorNode(parameter_overrides=[
        Parameter("method", value="sdr_toa_aoa"), Parameter("window_size", value=25),
        Parameter("window_stride", value=1),
        Parameter("p1_initial_m", value=[float(x) for x in first.p1_m[0]]),
        Parameter("p2_initial_m", value=[float(x) for x in first.p2_m[0]]),
        Parameter("qos_reliability", value="reliable"), Parameter("qos_depth", value=1000),
    ])
    io = Node("soak_io")
    qos = qos_profile("reliable", "keep_last", 1000)
    pubs = {k: io.create_publisher(t, n, qos) for k, t, n in (
        ("t1", TwistStamped, "uav1/twist"), ("t2", TwistStamped, "uav2/twist"),
        ("b", Vector3Stamped, "bearing"), ("r", Range, "range"))}
    sent: OrderedDict[int, float] = OrderedDict()  # send time of each range not yet answered
    got: list[tuple[int, float, float]] = []  # (sample index, latency s, NEES)
    truth = first.pose

    def on_pose(m: PoseWithCovarianceStamped) -> None:
        s = stamp_to_ns(m.header.stamp)
        while sent and next(iter(sent)) < s:  # windows dropped by the node: forget their send times
            sent.popitem(last=False)
        t_sent = sent.pop(s, None)
        e = pose_error_ros(truth, pose_from_msg(m.pose.pose))
        nees = float(e @ np.linalg.solve(covariance_from_msg(m.pose.covariance), e))
        got.append(((s - NS_PER_S) // 200_000_000, time.perf_counter() - t_sent if t_sent else float("nan"), nees))

    io.create_subscription(PoseWithCovarianceStamped, "relative_pose", on_pose, qos)
    ex = SingleThreadedExecutor()
    ex.add_node(est)
    ex.add_node(io)
    rss = [(0, rss_mib())]
    t0 = time.perf_counter()
    try:
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not all(p.get_subscription_count() for p in pubs.values()):
            ex.spin_once(timeout_sec=0.05)
        time.sleep(0.3)
        i = 0
        for k in range(samples // chunk):
            c = first if k == 0 else sim.chunk(k)
            for j in range(chunk):
                s = NS_PER_S + i * 200_000_000
                pubs["t1"].publish(twist_msg(s, c.v1_mps[j], "map"))
                pubs["t2"].publish(twist_msg(s, c.v2_mps[j], "uav2"))
                pubs["b"].publish(bearing_msg(s, c.u[j], "uav2"))
                sent[s] = time.perf_counter()
                pubs["r"].publish(range_msg(s, float(c.d_m[j]), "uav1"))
                i += 1
                spin_end = time.monotonic() + 2.0
                while est.assembler.received["range"] < i and time.monotonic() < spin_end:
                    ex.spin_once(timeout_sec=0.01)
                if i % max(samples // 10, 1) == 0:
                    rss.append((i, rss_mib()))
        end = time.monotonic() + 10.0
        while time.monotonic() < end and (est._queue or len(sent) > 0 and time.monotonic() < end - 8.0):
            ex.spin_once(timeout_sec=0.05)
        wall = time.perf_counter() - t0
        stats, rej = dict(est.stats), dict(est.assembler.rejections)
        received = dict(est.assembler.received)
    finally:
        ex.remove_node(est)
        ex.remove_node(io)
        est.destroy_node()
        io.destroy_node()
        rclpy.try_shutdown()
    lat = np.array([g[1] for g in got if np.isfinite(g[1])])
    nees = np.array([g[2] for g in got])
    tenth = max(len(lat) // 10, 1)
    print(f"\n## Soak: {samples} samples of s4 through the estimator node (sdr_toa_aoa, N = 25, stride 1)\n")
    print(f"- wall time {wall:.1f} s ({samples / wall:.0f} samples/s, {4 * samples / wall:.0f} messages/s)")
    print(f"- received per stream {received}; rejected {sum(rej.values())} {rej or ''}")
    print(f"- windows queued {stats['windows_queued']}, solved {stats['windows_solved']}, published "
          f"{stats['windows_published']}, not confident {stats['windows_not_confident']}, dropped "
          f"{stats['windows_dropped']}, solver errors {stats['solver_errors']}, outliers removed "
          f"{stats['outliers_removed_total']}")
    print("- RSS (MiB) at samples: " + ", ".join(f"{n}: {r:.1f}" for n, r in rss)
          + f"; growth first tenth -> end {rss[-1][1] - rss[1][1]:+.1f} MiB" if len(rss) > 1 else "")
    if lat.size:
        print(f"- end-to-end latency median first tenth {1e3 * np.median(lat[:tenth]):.2f} ms, last tenth "
              f"{1e3 * np.median(lat[-tenth:]):.2f} ms, p95 overall {1e3 * np.percentile(lat, 95):.2f} ms")
    if nees.size:
        print(f"- published poses {nees.size}: mean NEES {np.mean(nees):.2f}, share NEES > 25 "
              f"{100 * np.mean(nees > 25):.3f} % (chi-square 6 dof: 0.034 %)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--chunk", type=int, default=1000, help="samples simulated at a time")
    ap.add_argument("--seed", type=int, default=3)
    a = ap.parse_args()
    run(a.samples, min(a.chunk, a.samples), a.seed)


if __name__ == "__main__":
    main()
