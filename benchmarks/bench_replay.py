"""Replay throughput (messages/s, x real time, with the estimator keeping up) and offline evaluation speed.

    python benchmarks/bench_replay.py [--samples 1000] [--window 25] [--method sdr_toa_aoa]

1. A synthetic contract bag of s4 (``--samples`` samples at 5 Hz: range, bearing,
   two twists, ground truth) is written with :mod:`relloc_ros.io.bag_reader`.
2. Baseline: reading the bag's raw messages (no DDS).
3. ``replay --rate 0`` (a subprocess, the CLI) publishes the inputs to an
   estimator node (this process, its own thread, reliable keep_all QoS). Reported:
   replay messages/s and x real time (bag duration / replay wall time) as
   logged by replay itself, and end to end (replay start -> last pose received);
   "keeping up" means every window solved and published, none dropped, every
   message received.
4. Offline evaluation (``evaluate_bag``) in windows/s, against the baseline of
   ``pipeline.solve_window`` alone on the same windows.
DDS stays on loopback, on a random domain, logs in a temporary directory.
"""

from __future__ import annotations

import argparse
import os
import random
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
_TMP = tempfile.mkdtemp(prefix="relloc_bench_replay_")
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ["ROS_DOMAIN_ID"] = os.environ.get("RELLOC_BENCH_DOMAIN", str(random.SystemRandom().randint(1, 100)))
os.environ["ROS_LOG_DIR"] = os.path.join(_TMP, "log")
os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)

import numpy as np  # noqa: E402

from relloc_ros.core.noise import NoiseModel  # noqa: E402
from relloc_ros.estimation import pipeline  # noqa: E402
from relloc_ros.experiments import evaluate  # noqa: E402
from relloc_ros.io.bag_reader import BagReader  # noqa: E402
from relloc_ros.io.bag_writer import write_window_bag  # noqa: E402
from relloc_ros.io.topics import stamp_ns_of  # noqa: E402
from relloc_ros.sim.scenario import make_scenario, simulate  # noqa: E402

INPUTS = ["range", "bearing", "uav1/twist", "uav2/twist"]


def make_bag(path: Path, samples: int, seed: int = 1) -> dict:
    """Write the benchmark bag; returns its run configuration."""
    sc = make_scenario("s4", n_samples=samples)  # circles: the geometry stays bounded over a long bag
    w = simulate(sc, NoiseModel.from_db(-20), np.random.default_rng(seed))
    cfg = {"p1_initial_m": sc.p1_m[0].tolist(), "p2_initial_m": sc.p2_m[0].tolist()}
    write_window_bag(path, w, sc.v1_mps, sc.v2_mps, sc.pose, cfg)
    return cfg


def bench_read(path: Path) -> tuple[int, float]:
    """Raw read of every message: (count, seconds)."""
    t0 = time.perf_counter()
    with BagReader(path) as r:
        n = sum(1 for _ in r.raw_messages())
    return n, time.perf_counter() - t0


def bench_replay(path: Path, cfg: dict, window: int, method: str) -> dict:
    """Replay the inputs at rate 0 into an in-process estimator; returns the figures."""
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from relloc_ros.ros.estimator import EstimatorNode

    with BagReader(path) as r:
        duration_s = r.duration_ns * 1e-9 + 0.2
        n_inputs = sum(c for t, c in r.counts.items() if t.lstrip("/") in INPUTS)
    n_windows = (n_inputs // 4) // window
    rclpy.init()
    params = {"method": method, "window_size": window, "p1_initial_m": cfg["p1_initial_m"],
              "p2_initial_m": cfg["p2_initial_m"], "qos_reliability": "reliable", "qos_history": "keep_all",
              "queue_size": 1000}  # fmt: skip
    est = EstimatorNode("bench_estimator", parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    poses: list[float] = []
    first_in: list[float] = []
    sink = rclpy.create_node("bench_sink")
    sink.create_subscription(
        PoseWithCovarianceStamped, "relative_pose", lambda m: poses.append(time.perf_counter()), 1000
    )
    ex = SingleThreadedExecutor()
    ex.add_node(est)
    ex.add_node(sink)
    stop = threading.Event()

    def _spin() -> None:
        while not stop.is_set():
            ex.spin_once(timeout_sec=0.02)

    def _watch_first_input() -> None:  # the first input's arrival at the estimator starts the end-to-end clock
        while not stop.is_set() and not first_in:
            if est.assembler.received["range"] or est.assembler.received["twist1"]:
                first_in.append(time.perf_counter())
            time.sleep(0.0005)

    spin = threading.Thread(target=_spin)
    spin.start()
    watch = threading.Thread(target=_watch_first_input)
    watch.start()
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "relloc_ros.ros.bag", "replay", str(path), "--rate", "0", "--topics", *INPUTS]
    try:
        proc = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)
        deadline = time.monotonic() + 300
        while est.stats["windows_solved"] + est.stats["windows_dropped"] < n_windows and time.monotonic() < deadline:
            time.sleep(0.001)
        solved_s = time.perf_counter()
    finally:
        stop.set()
        spin.join()
        watch.join()
    if proc.returncode != 0:
        raise RuntimeError(f"replay failed ({proc.returncode}): {proc.stderr}")
    m = re.search(r"replayed (\d+) messages .* in ([0-9.]+) s", proc.stderr)
    if m is None:
        raise RuntimeError(f"no replay summary in: {proc.stderr}")
    published, replay_wall_s = int(m.group(1)), float(m.group(2))
    received = dict(est.assembler.received)
    stats = dict(est.stats)
    out = {
        "messages": published,
        "duration_s": duration_s,
        "replay_wall_s": replay_wall_s,
        "end_to_end_s": solved_s - first_in[0] if first_in else float("nan"),
        "windows_expected": n_windows,
        "poses": len(poses),
        "dropped": stats["windows_dropped"],
        "received": received,
        "lossless": all(v == n_inputs // 4 for v in received.values()),
        "rejections": dict(est.assembler.rejections),
        "stats": stats,
    }
    est.destroy_node()
    sink.destroy_node()
    rclpy.shutdown()
    return out


def bench_evaluate(path: Path, window: int, method: str) -> tuple[int, float, float]:
    """(windows, evaluate_bag seconds, solve_window-only seconds on the same windows)."""
    t0 = time.perf_counter()
    ev = evaluate.evaluate_bag(path, {"window_size": window, "method": method})
    t_eval = time.perf_counter() - t0
    s = ev.settings
    messages, _ = evaluate.load_messages(path, s)
    from relloc_ros.io.assembler import SampleAssembler

    asm = SampleAssembler(s.assembler_config())
    for m in messages:  # the same windows, assembled outside the timing
        h = stamp_ns_of(m.msg.header)
        name = m.topic.lstrip("/")
        if name == "range":
            asm.add_range(h, m.msg.range, m.msg.min_range, m.msg.max_range)
        elif name == "bearing":
            asm.add_bearing(h, (m.msg.vector.x, m.msg.vector.y, m.msg.vector.z))
        elif name in ("uav1/twist", "uav2/twist"):
            v = m.msg.twist.linear
            (asm.add_twist1 if name == "uav1/twist" else asm.add_twist2)(h, (v.x, v.y, v.z))
    asm.flush()
    windows = []
    while (w := asm.pop_window()) is not None:
        windows.append(w)
    noise = s.noise()
    t0 = time.perf_counter()
    for w in windows:
        pipeline.solve_window(method, w, noise, constraints=s.constraints, refine=s.refine)
    t_core = time.perf_counter() - t0
    return len(ev.rows), t_eval, t_core


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--window", type=int, default=25)
    ap.add_argument("--method", default="sdr_toa_aoa")
    a = ap.parse_args(argv)
    bag = Path(_TMP) / "bench"
    cfg = make_bag(bag, a.samples)
    size_kib = sum(f.stat().st_size for f in bag.iterdir()) / 1024
    n, t_read = bench_read(bag)
    print(f"bag: s4, {a.samples} samples at 5 Hz ({a.samples / 5:.0f} s), {n} messages, {size_kib:.0f} KiB")
    print(f"baseline, raw bag read:  {n / t_read:10.0f} messages/s")
    r = bench_replay(bag, cfg, a.window, a.method)
    rate = r["messages"] / r["replay_wall_s"]
    if os.environ.get("RELLOC_BENCH_DEBUG"):
        print(r)
    print(
        f"replay --rate 0 (inputs): {rate:10.0f} messages/s, {r['duration_s'] / r['replay_wall_s']:.0f}x real time"
        f" ({r['messages']} messages in {r['replay_wall_s']:.3f} s; {rate / (n / t_read):.3f} of the raw read rate)"
    )
    keeping_up = r["lossless"] and r["dropped"] == 0 and r["stats"]["windows_solved"] == r["windows_expected"]
    print(
        f"end to end (+ estimator {a.method}, N = {a.window}): {r['duration_s'] / r['end_to_end_s']:.0f}x real time,"
        f" {r['stats']['windows_solved']}/{r['windows_expected']} windows solved ({r['poses']} confident poses),"
        f" {r['dropped']} dropped, rejections {r['rejections'] or 'none'}, received {r['received']}"
        f" -> estimator keeping up: {'yes' if keeping_up else 'NO'}; goal >= 50x:"
        f" {'met' if keeping_up and r['duration_s'] / r['end_to_end_s'] >= 50 else 'NOT met'}"
    )
    nw, t_eval, t_core = bench_evaluate(bag, a.window, a.method)
    print(
        f"offline evaluate: {nw / t_eval:8.1f} windows/s ({nw} windows in {t_eval:.3f} s, bag read + assembler +"
        f" solve); baseline solve_window alone {nw / t_core:.1f} windows/s; ratio {t_core / t_eval:.2f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
