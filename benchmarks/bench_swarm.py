"""Swarm in real time: every ego of a K-UAV swarm composed in one process, fed over DDS by the simulator.

The swarm simulator runs in its own process (as drivers would) and publishes at the real 5 Hz; the
composed swarm estimator (every UAV an ego, one subscription per topic) runs here, solving in its solver
thread or in worker processes (``solver_processes``). Per configuration: windows solved / published /
withheld by the swarm gate (contradicted + unchecked) / dropped, p50 / p95 latency (a window's last
sample arriving -> its pose published or withheld) and from the window's last stamp (the simulator's
publication, transport and the node's intake included), CPU per pair-estimate in ``solve_window`` and in the
route test, CPU per estimate of the node's process (intake, assembly, dispatch, publishing, diagnostics,
this loop) and of the workers, process CPU, intake CPU per message (the node's process less its in-process
solves, per message), mean NEES per pair of the published poses, and the RMSE of the fused estimate
(:func:`relloc_ros.swarm.fuse`) against the pairwise ones on snapshots of the estimates.

Configurations: K = 10 (90 directed pairs = 45 pairs x 2 egos), ranges + bearings at 5 Hz, sliding
windows (stride 1), N = 25, TOA-AOA: EventsExecutor with 2 solver processes (the real-time configuration),
with 1, with the solver thread, and the SingleThreadedExecutor with 2; TOA-only with stride 5; K = 3..10
(2 solver processes) with a linear fit of CPU per second against the number of pairs.

Every window of the simulator's sample completes at once (all 90 pairs range at the same stamp), so a
window's latency includes the wait behind the others of its burst: a lower bound is printed,
``windows per sample x wall per estimate / workers`` (with a stride s > 1 the pairs' staggered windows make
that pairs / s; the TOA-only case also runs with ``stagger_windows`` off, every pair's window at one sample).

Usage: ``python benchmarks/bench_swarm.py [--duration 30] [--sweep-duration 10] [--quick [--toa] [--no-stagger]]``.
Sets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a random ``ROS_DOMAIN_ID`` when not set.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from relloc_ros.ros.demo import prepare_environment  # noqa: E402

prepare_environment()

import rclpy  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from relloc_ros.ros.swarm_estimator import SwarmEstimatorNode, make_executor  # noqa: E402
from relloc_ros.swarm import fuse, make_swarm, pose_error  # noqa: E402

SEED = 7
if os.environ.get("BENCH_SWITCH_S"):
    sys.setswitchinterval(float(os.environ["BENCH_SWITCH_S"]))


def _simulator(k: int, aoa: bool, samples: int) -> subprocess.Popen:
    args = [sys.executable, "-m", "relloc_ros.ros.swarm_simulator", "--ros-args",
            "-p", f"num_uavs:={k}", "-p", f"seed:={SEED}", "-p", f"samples:={samples}", "-p", "loop:=false",
            "-p", f"with_bearings:={'true' if aoa else 'false'}", "-p", "wait_for_subscribers:=1",
            "-p", "truth_every:=1000000", "--log-level", "warn"]
    return subprocess.Popen(args, env=dict(os.environ), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _children_cpu_s(est: SwarmEstimatorNode) -> float:
    """CPU time (s) of the estimator's solver worker processes so far (Linux /proc)."""
    total = 0.0
    for pid in (wk.pid for wk in est.solver_workers):
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            pass
    return total


def _rmse(truth: dict, book: dict) -> tuple[float, float]:
    e = np.array([pose_error(truth[k], book[k].pose) for k in book])
    return float(np.sqrt(np.mean(np.sum(e[:, :3] ** 2, 1)))), float(np.sqrt(np.mean(np.sum(e[:, 3:] ** 2, 1))))


def _nees(truth, e) -> float:
    """NEES (6 dof) of a published estimate against the truth."""
    err = pose_error(truth, e.pose)
    return float(err @ np.linalg.solve(e.cov_ros, err))


def run(k: int, method: str, stride: int, window: int, duration_s: float, executor_kind: str,
        snapshots: int = 0, solver_processes: int = 0, stagger: bool = True) -> dict:
    """One configuration for ``duration_s`` of simulated (= wall) time; returns its figures."""
    aoa = method != "sdr_toa"
    rclpy.init()
    est = SwarmEstimatorNode(parameter_overrides=[
        Parameter("num_uavs", value=k), Parameter("composed", value=True), Parameter("method", value=method),
        Parameter("window_size", value=window), Parameter("window_stride", value=stride),
        Parameter("qos_reliability", value="reliable"), Parameter("qos_history", value="keep_all"),
        Parameter("markers_period_s", value=0.0), Parameter("diagnostics_period_s", value=5.0),
        Parameter("warn_throttle_s", value=3600.0), Parameter("solver_processes", value=solver_processes),
        Parameter("stagger_windows", value=stagger)])
    executor = make_executor(executor_kind)
    executor.add_node(est)
    while not est.ready.is_set():
        executor.spin_once(timeout_sec=0.1)
    samples = int(round(duration_s * 5.0))
    sim = _simulator(k, aoa, samples)
    truth_sw = make_swarm(k, SEED, max_range_m=1000.0)
    truth = {e: truth_sw.relative_pose(*e) for e in truth_sw.edges}
    books: list[dict] = []
    published: dict = {e: [] for e in truth}
    seen: dict = {}
    # wait for the first sample, then measure the run
    while est.messages_received == 0:
        executor.spin_once(timeout_sec=0.1)
    wall0, cpu0, idle0 = time.perf_counter(), time.process_time(), est.solver_idle_s
    child0 = _children_cpu_s(est)
    next_snap = wall0 + duration_s / (snapshots + 1)
    last_check = wall0
    while sim.poll() is None or time.perf_counter() - wall0 < duration_s + 2.0:
        executor.spin_once(timeout_sec=0.05)
        now = time.perf_counter()
        if snapshots and now >= next_snap and len(books) < snapshots:
            books.append(dict(est.book))
            next_snap += duration_s / (snapshots + 1)
        if now - last_check < 0.1:
            continue
        last_check = now
        for key, st in est.pairs.items():  # every new published pose (10 times a second); NEES after the run
            e = st.estimate
            if e is not None and seen.get(key) != e.stamp_ns:
                seen[key] = e.stamp_ns
                published[key].append(e)
        if sim.poll() is not None and not any(st.pending for st in est.pairs.values()) and now - wall0 > duration_s:
            break
    wall, own_cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    cpu = own_cpu + _children_cpu_s(est) - child0
    with est._lock:
        log = list(est.solve_log)
        stats = {key: dict(st.stats) for key, st in est.pairs.items()}
        msgs = est.messages_received
        idle = est.solver_idle_s - idle0
    est.destroy_node()
    rclpy.try_shutdown()
    if sim.poll() is None:
        sim.terminate()
    sim.wait(timeout=10)
    solver_cpu = float(sum(x[2] for x in log))
    check_cpu = float(sum(x[4] for x in log))
    solver_wall = float(sum(x[1] for x in log))
    children = cpu - own_cpu
    lat = np.array([x[3] for x in log]) * 1e3 if log else np.array([np.nan])
    age = np.array([x[5] for x in log]) * 1e3 if log else np.array([np.nan])
    per_pair_nees = [np.mean([_nees(truth[key], e) for e in v]) for key, v in published.items() if v]
    out = {
        "k": k, "pairs": len(stats), "method": method, "stride": stride, "window": window, "staggered": stagger,
        "executor": executor_kind + (f" + {solver_processes} procs" if solver_processes else "")
        + ("" if stagger or stride == 1 else ", not staggered"),
        "wall_s": wall, "solved": sum(s["windows_solved"] for s in stats.values()),
        "published": sum(s["windows_published"] for s in stats.values()),
        "gated": sum(s["windows_contradicted"] + s["windows_unchecked"] for s in stats.values()),
        "dropped": sum(s["windows_dropped"] for s in stats.values()),
        "lat_p50_ms": float(np.median(lat)), "lat_p95_ms": float(np.percentile(lat, 95)),
        "age_p50_ms": float(np.median(age)), "age_p95_ms": float(np.percentile(age, 95)),
        "cpu_per_estimate_ms": 1e3 * solver_cpu / max(len(log), 1), "process_cpu_per_s": cpu / wall,
        "check_cpu_per_estimate_ms": 1e3 * check_cpu / max(len(log), 1),
        "node_cpu_per_estimate_ms": 1e3 * (own_cpu - (0.0 if solver_processes else solver_cpu + check_cpu))
        / max(len(log), 1),
        "worker_cpu_per_estimate_ms": 1e3 * (children if solver_processes else solver_cpu + check_cpu)
        / max(len(log), 1),
        "workers": max(1, solver_processes),
        "wall_per_estimate_ms": 1e3 * solver_wall / max(len(log), 1), "solver_busy": solver_wall / wall,
        "solver_idle": idle / wall,  # the solver thread, or the dispatcher with no window in any pipe
        # intake: this process's CPU less the solves run in it (none when worker processes solve)
        "messages": msgs, "intake_us_per_msg": 1e6 * (own_cpu - (0.0 if solver_processes else solver_cpu + check_cpu))
        / max(msgs, 1),
        "nees_mean": float(np.mean(per_pair_nees)) if per_pair_nees else float("nan"),
        "nees_pair_min": float(np.min(per_pair_nees)) if per_pair_nees else float("nan"),
        "nees_pair_max": float(np.max(per_pair_nees)) if per_pair_nees else float("nan"),
    }
    if books:
        pair_r, fused_r = [], []
        for b in books:
            b = {e: z for e, z in b.items() if e in truth}
            if len(b) < 2:
                continue
            f = fuse(b)  # the pairs connected to the anchor (a sparse book, e.g. TOA-only, may not be)
            common = [e for e in b if e in f.relative]
            if len(common) < 2:
                continue
            pair_r.append(_rmse(truth, {e: b[e] for e in common}))
            fused_r.append(_rmse(truth, {e: f.relative[e] for e in common}))
        if pair_r:
            out["rmse_pair"] = tuple(np.mean(pair_r, axis=0))
            out["rmse_fused"] = tuple(np.mean(fused_r, axis=0))
    return out


_PUBLISHER = """
import sys, time, rclpy
from rclpy.node import Node
from sensor_msgs.msg import Range
from relloc_ros.ros.conversions import qos_profile, range_msg
topics, rounds = int(sys.argv[1]), int(sys.argv[2])
rclpy.init(); n = Node("intake_pub"); q = qos_profile("reliable", "keep_all", 1000)
pubs = [n.create_publisher(Range, f"intake/t{k}", q) for k in range(topics)]
while any(p.get_subscription_count() < 1 for p in pubs):
    time.sleep(0.05)
time.sleep(0.5)
for r in range(rounds):
    for p in pubs:
        p.publish(range_msg(10**9 + r * 2 * 10**8, 30.0, "uav_0/odom"))
    time.sleep(0.002)
time.sleep(1.0)
"""


def intake(executor_kind: str, raw: bool, topics: int = 90, rounds: int = 60) -> float:
    """CPU (us) of this process per Range message taken by a trivial callback (publisher in another process)."""
    from sensor_msgs.msg import Range

    from relloc_ros.ros.conversions import qos_profile

    rclpy.init()
    node = rclpy.create_node("intake_sub")
    got = [0]

    def cb(_msg) -> None:
        got[0] += 1

    q = qos_profile("reliable", "keep_all", 1000)
    for k in range(topics):
        node.create_subscription(Range, f"intake/t{k}", cb, q, raw=raw)
    ex = make_executor(executor_kind)
    ex.add_node(node)
    pub = subprocess.Popen([sys.executable, "-c", _PUBLISHER, str(topics), str(rounds)], env=dict(os.environ))
    while got[0] == 0:
        ex.spin_once(timeout_sec=0.05)
    cpu0 = time.process_time()
    n0 = got[0]
    while got[0] < topics * rounds and pub.poll() is None:
        ex.spin_once(timeout_sec=0.05)
    cpu, n = time.process_time() - cpu0, got[0] - n0
    pub.wait(timeout=30)
    node.destroy_node()
    rclpy.try_shutdown()
    return 1e6 * cpu / max(n, 1)


def _row(r: dict) -> str:
    return (f"| {r['k']} | {r['pairs']} | {r['method']} | {r['stride']} | {r['executor']} | {r['solved']} | "
            f"{r['published']} | {r['gated']} | {r['dropped']} | {r['lat_p50_ms']:.1f} | {r['lat_p95_ms']:.1f} | "
            f"{r['age_p50_ms']:.1f} / {r['age_p95_ms']:.1f} | "
            f"{r['cpu_per_estimate_ms']:.2f} + {r['check_cpu_per_estimate_ms']:.2f} | "
            f"{r['node_cpu_per_estimate_ms']:.2f} / {r['worker_cpu_per_estimate_ms']:.2f} | "
            f"{r['process_cpu_per_s']:.2f} | {r['messages'] / r['wall_s']:.0f} | "
            f"{r['intake_us_per_msg']:.0f} | {r['nees_mean']:.2f} "
            f"({r['nees_pair_min']:.2f}-{r['nees_pair_max']:.2f}) |")


HEADER = ("| K | directed pairs | method | stride | executor | windows solved | published | gated | dropped | "
          "latency p50 (ms) | p95 (ms) | from the stamp p50 / p95 (ms) | "
          "CPU per estimate: solve_window + route test (ms) | "
          "CPU per estimate: node / workers (ms) | process CPU (cores) | msgs/s | "
          "intake CPU per msg (us) | mean NEES (pair min-max) |\n|" + "---|" * 18)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per main configuration (default 30)")
    ap.add_argument("--sweep-duration", type=float, default=10.0, help="seconds per K of the sweep (default 10)")
    ap.add_argument("--quick", action="store_true", help="K = 10 TOA-AOA with one executor only")
    ap.add_argument("--executor", default="events", choices=("events", "single"), help="executor of --quick")
    ap.add_argument("--solver-processes", type=int, default=2, help="solver worker processes of --quick (2)")
    ap.add_argument("--toa", action="store_true", help="--quick on TOA-only (sdr_toa) with stride 5")
    ap.add_argument("--no-stagger", action="store_true", help="--quick with stagger_windows off")
    ap.add_argument("--intake-only", action="store_true", help="only the rclpy intake measurement")
    args = ap.parse_args(argv)
    ap_intake = args.intake_only
    print(f"bench_swarm: ROS_DOMAIN_ID {os.environ['ROS_DOMAIN_ID']} (LOCALHOST), load average before "
          f"{os.getloadavg()[0]:.2f}, {os.cpu_count()} cores")
    print("rclpy intake (90 Range topics, 5400 messages from another process, trivial callback): CPU per message")
    for kind in ("events", "single"):
        for raw in (False, True):
            print(f"  {kind:6s} {'raw (serialized bytes)' if raw else 'deserialized':24s} "
                  f"{intake(kind, raw):6.0f} us", flush=True)
    if ap_intake:
        return 0
    rows = []
    quick_toa = args.quick and args.toa
    main_run = run(10, "sdr_toa" if quick_toa else "sdr_toa_aoa", 5 if quick_toa else 1, 25, args.duration,
                   args.executor if args.quick else "events", snapshots=3,
                   solver_processes=args.solver_processes if args.quick else 2, stagger=not args.no_stagger)
    rows.append(main_run)
    print(HEADER)
    print(_row(main_run), flush=True)
    burst = -(-main_run["pairs"] // (main_run["stride"] if main_run["staggered"] else 1))
    print(f"solvers: {main_run['wall_per_estimate_ms']:.2f} ms wall per estimate in solve_window, busy "
          f"{main_run['solver_busy'] / main_run['workers']:.2f} of the time each, waiting for a window "
          f"{main_run['solver_idle']:.2f}; burst bound on the latency of the last window of a sample: "
          f"{burst} x {main_run['wall_per_estimate_ms']:.2f} ms / {main_run['workers']} = "
          f"{burst * main_run['wall_per_estimate_ms'] / main_run['workers']:.0f} ms")
    if not args.quick:
        for cfg in (dict(k=10, method="sdr_toa_aoa", stride=1, window=25, executor_kind="events", solver_processes=1),
                    dict(k=10, method="sdr_toa_aoa", stride=1, window=25, executor_kind="events"),
                    dict(k=10, method="sdr_toa_aoa", stride=1, window=25, executor_kind="single", solver_processes=2),
                    dict(k=10, method="sdr_toa", stride=5, window=25, executor_kind="events", solver_processes=2),
                    dict(k=10, method="sdr_toa", stride=5, window=25, executor_kind="events", solver_processes=2,
                         stagger=False)):
            r = run(duration_s=args.duration, **cfg)
            rows.append(r)
            print(_row(r), flush=True)
    if "rmse_pair" in main_run:
        (pt, pr), (ft, fr) = main_run["rmse_pair"], main_run["rmse_fused"]
        print(f"\nfused vs pairwise (K = 10, TOA-AOA, 3 snapshots of the latest estimates): pairwise RMSE t {pt:.3f} m"
              f" / rot {pr:.4f} rad, fused {ft:.3f} m / {fr:.4f} rad (ratio {ft / pt:.2f} / {fr / pr:.2f})")
    if not args.quick:
        sweep = [run(k, "sdr_toa_aoa", 1, 25, args.sweep_duration, "events", solver_processes=2) for k in range(3, 11)]
        print("\nK sweep (TOA-AOA, stride 1, N = 25, EventsExecutor, 2 solver processes): K, directed pairs, "
              "process CPU (cores, workers included), solve_window CPU per estimate (ms), dropped")
        for r in sweep:
            print(f"  K = {r['k']:2d}: {r['pairs']:3d} pairs, {r['process_cpu_per_s']:.3f} cores, "
                  f"{r['cpu_per_estimate_ms']:.2f} ms, dropped {r['dropped']}, p95 {r['lat_p95_ms']:.1f} ms "
                  f"(from the stamp {r['age_p95_ms']:.1f} ms)")
        for name, rows_fit in (("all K", sweep), ("K without dropped windows", [r for r in sweep if not r["dropped"]])):
            if len(rows_fit) < 3:
                print(f"  linear fit over {name}: fewer than 3 points")
                continue
            x = np.array([r["pairs"] for r in rows_fit], float)
            y = np.array([r["process_cpu_per_s"] for r in rows_fit])
            b, a = np.polyfit(x, y, 1)
            r2 = 1 - np.sum((y - (a + b * x)) ** 2) / np.sum((y - y.mean()) ** 2)
            print(f"  linear fit over {name}: cores = {a:.4f} + {b:.5f} x pairs (R^2 = {r2:.4f}); "
                  f"{1e3 * b:.2f} ms CPU per pair per second (the runs include the first window's fill)")
    print(f"load average after {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
