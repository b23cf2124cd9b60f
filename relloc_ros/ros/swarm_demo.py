"""Swarm demo: K simulated UAVs and the composed swarm estimator over DDS; every pair estimated, a PNG.

``ros2 run relloc_ros swarm_demo`` (or ``python -m relloc_ros.ros.swarm_demo``): K = 6 UAVs, all 30
directed pairs, one window of 25 samples each with SDR-TOA-AOA, published 10x faster than the 5 Hz
stamps. Prints each pair's estimate against the truth, the triangles' cycle tests and the fused
estimate's RMSE against the pairwise one, and writes ``swarm_snapshot.png`` (UAV 0's view). Exits 0
when every pair was estimated, 1 otherwise. DDS stays on this machine (``demo.prepare_environment``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

__all__ = ["main"]


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="relloc_ros swarm_demo", description=__doc__.splitlines()[0])
    ap.add_argument("--uavs", type=int, default=6, help="K (default 6)")
    ap.add_argument("--method", default="sdr_toa_aoa")
    ap.add_argument("--window", type=int, default=25, help="samples per window N (default 25)")
    ap.add_argument("--noise-db", type=float, default=-20.0)
    ap.add_argument("--eta", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--speedup", type=float, default=10.0)
    ap.add_argument("--png", default="swarm_snapshot.png", help="output PNG (default swarm_snapshot.png)")
    ap.add_argument("--timeout", type=float, default=90.0)
    args, _ = ap.parse_known_args(argv)
    return args


def main(argv: list[str] | None = None) -> int:
    """Run the demo; returns the exit code."""
    from relloc_ros.ros.demo import prepare_environment

    prepare_environment()
    args = _parse(sys.argv[1:] if argv is None else argv)

    import rclpy
    from rclpy.parameter import Parameter

    from relloc_ros.core.so3 import rotation_angle_rad
    from relloc_ros.estimation import pipeline
    from relloc_ros.ros.conversions import shutdown
    from relloc_ros.ros.swarm_estimator import SwarmEstimatorNode, make_executor
    from relloc_ros.ros.swarm_simulator import SwarmSimulatorNode
    from relloc_ros.swarm import fuse, pose_error
    from relloc_ros.swarm.snapshot import snapshot_png

    def params(**kw):
        return [Parameter(k, value=v) for k, v in kw.items()]

    rclpy.init(args=None)
    nodes: list = []
    try:
        est = SwarmEstimatorNode(parameter_overrides=params(
            num_uavs=args.uavs, composed=True, method=args.method, window_size=args.window,
            noise_db=args.noise_db, eta=args.eta, qos_reliability="reliable", qos_history="keep_all",
            stagger_windows=False))  # one window per pair, from the first sample: nothing to stagger
        nodes.append(est)
        executor = make_executor("events")
        executor.add_node(est)
        deadline = time.monotonic() + args.timeout
        while not est.ready.is_set() and time.monotonic() < deadline:  # kernels compiled / loaded
            executor.spin_once(timeout_sec=0.1)
        sim = SwarmSimulatorNode(parameter_overrides=params(
            num_uavs=args.uavs, seed=args.seed, samples=args.window, speedup=args.speedup, noise_db=args.noise_db,
            eta=args.eta, with_bearings=args.method in pipeline.BEARING_METHODS, wait_for_subscribers=1))
        nodes.append(sim)
        executor.add_node(sim)
        print(f"relloc_ros swarm_demo: {args.uavs} UAVs, {len(est.pairs)} directed pairs, {args.method}, "
              f"N = {args.window}, {args.noise_db:+.0f} dB, eta {args.eta}, seed {args.seed}, "
              f"ROS_DOMAIN_ID {os.environ['ROS_DOMAIN_ID']} (LOCALHOST)")
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
            if all(st.stats["windows_solved"] + st.stats["solver_errors"] >= 1 for st in est.pairs.values()):
                break
        sw = sim.run.swarm
        print(f"{'pair':>12} {'status':>12} {'rot err':>9} {'t err':>8} {'chi2':>7} {'std t (m)':>10} "
              f"{'std rot':>8}")
        book = {}
        for key, st in sorted(est.pairs.items(), key=lambda kv: kv[0]):
            name = f"uav_{key[0]}->uav_{key[1]}"
            if st.estimate is None:
                print(f"{name:>12} {st.stats['last_status']:>12}  {st.stats['last_message']}")
                continue
            book[key] = st.estimate
            truth = sw.relative_pose(*key)
            err = pose_error(truth, st.estimate.pose)
            chi2 = float(err @ np.linalg.solve(st.estimate.cov_ros, err))
            std = np.sqrt(np.diag(st.estimate.cov_ros))
            print(f"{name:>12} {'ok':>12} {rotation_angle_rad(truth.R, st.estimate.pose.R):9.4f} "
                  f"{np.linalg.norm(err[:3]):8.3f} {chi2:7.2f} {np.linalg.norm(std[:3]):10.3f} "
                  f"{np.linalg.norm(std[3:]):8.4f}")
        tests = est.run_cycle_tests()
        bad = [t for t in tests if not t.consistent]
        print(f"cycle consistency: {len(tests) - len(bad)} of {len(tests)} triangles consistent"
              + (f"; inconsistent: {' '.join('-'.join(map(str, t.triangle)) for t in bad)}" if bad else ""))
        rev = est.reverse_tests
        bad_rev = [t for t in rev if not t.consistent]
        print(f"both directions: {len(rev) - len(bad_rev)} of {len(rev)} pairs agree"
              + (f"; disagree: {' '.join(f'{t.triangle[0]}-{t.triangle[1]}' for t in bad_rev)}" if bad_rev else ""))
        if len(book) >= 2:
            fused = fuse(book)

            def rmse(b):
                e = np.array([pose_error(sw.relative_pose(*k), b[k].pose) for k in book])
                return np.sqrt(np.mean(np.sum(e[:, :3] ** 2, 1))), np.sqrt(np.mean(np.sum(e[:, 3:] ** 2, 1)))

            (pt, pr), (ft, fr) = rmse(book), rmse(fused.relative)
            print(f"RMSE over {len(book)} pairs: pairwise t {pt:.3f} m / rot {pr:.4f} rad; fused t {ft:.3f} m / "
                  f"rot {fr:.4f} rad ({len(fused.rejected)} edges gated out)")
        ego = 0
        mine = {k[1]: e for k, e in book.items() if k[0] == ego}
        if mine:
            st0 = next(st for k, st in est.pairs.items() if k[0] == ego and st.last_positions_m is not None)
            p_ego = st0.last_positions_m[0]
            local = {k[1]: est.pairs[k].last_positions_m[1] for k in book if k[0] == ego}
            snapshot_png(args.png, ego, mine, p_ego, local, {j: sw.relative_pose(ego, j) for j in mine},
                         title=f"swarm_demo: {args.uavs} UAVs, {args.method}, N = {args.window}")
            print(f"snapshot: {os.path.abspath(args.png)}")
        missing = [k for k, st in est.pairs.items() if st.stats["windows_solved"] + st.stats["solver_errors"] < 1]
        if missing:
            print(f"timeout: {len(missing)} pairs without a window in {args.timeout} s", file=sys.stderr)
            return 1
        print(f"all {len(est.pairs)} pairs estimated ({len(book)} published)")
        return 0
    finally:
        shutdown(nodes)


if __name__ == "__main__":
    sys.exit(main())
