"""Per-pair NEES of the swarm's sliding windows, without and with the swarm gate's route test (no ROS).

The benchmark's swarm (K = 10, seed 7, -20 dB, eta 0.3, TOA-AOA, N = 25, stride 1) for ``--samples``
samples: every directed pair's windows are solved by ``solve_window`` (ranges through float32 as
``sensor_msgs/Range`` carries them); a confident window's NEES is against the truth. The gate tests each
confident window against the other pairs' confident estimates of the same window
(:func:`relloc_ros.swarm.consistency.route_test`). Prints the per-pair mean NEES (min-max, mean), the
confident windows with a NEES above 30 and how many of them the gate withholds, and its false withholds.

The sliding windows of one run share 24 of 25 samples, so a pair's mean over them is the mean of a few
independent draws. The second part measures each pair's honesty properly: ``--draws`` independent noise draws
of the same window (samples ``--start`` .. ``--start`` + 24) per pair, each pair's mean NEES (for a chi-square
with 6 dof its standard deviation is ``sqrt(12 / draws)``, 0.35 at 100), the pairs outside [4.5, 7.5], the
overall mean and the share above 25 (0.034 % for the chi-square).

Usage: ``python benchmarks/bench_swarm_nees.py [--samples 60] [--draws 100] [--start 30]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from relloc_ros import kernels  # noqa: E402
from relloc_ros.core.noise import NoiseModel  # noqa: E402
from relloc_ros.estimation.pipeline import solve_window  # noqa: E402
from relloc_ros.ros.swarm_simulator import SwarmRun  # noqa: E402
from relloc_ros.swarm import CHI2_999_6DOF, PoseEstimate, pose_error, simulate_swarm  # noqa: E402
from relloc_ros.swarm.consistency import route_test  # noqa: E402

SEED, K, N = 7, 10, 25


def _solve(w, truth, noise: NoiseModel):
    """``solve_window`` on ``w`` with its ranges through float32 (as ``sensor_msgs/Range`` carries them), and, when
    the answer is confident, its NEES against ``truth`` under its published covariance (else nan)."""
    r = solve_window("sdr_toa_aoa", replace(w, d_m=w.d_m.astype(np.float32).astype(float)), noise)
    if not r.confident:
        return r, float("nan")
    err = pose_error(truth, r.pose)
    return r, float(err @ np.linalg.solve(r.cov_ros, err))


def _summary(per_pair: dict) -> str:
    m = [np.mean(v) for v in per_pair.values() if v]
    return f"per-pair mean NEES {min(m):.2f}-{max(m):.2f}, mean {np.mean(m):.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=60, help="samples of the run (default 60: 36 windows per pair)")
    ap.add_argument("--draws", type=int, default=100, help="independent noise draws per pair (0: skip that part)")
    ap.add_argument("--start", type=int, default=30, help="first sample of the drawn window")
    args = ap.parse_args(argv)
    kernels.warm_up()
    noise = NoiseModel.from_db(-20.0, eta=0.3)
    run = SwarmRun(K, SEED, samples=args.samples, noise=noise)
    chunk = run.chunk(0)
    t0 = time.perf_counter()
    rows = []
    for e in run.swarm.edges:
        truth = run.swarm.relative_pose(*e)
        for f in range(args.samples - N + 1):
            r, nees = _solve(chunk.window(*e, f, N), truth, noise)
            if r.confident:
                rows.append((e, f, PoseEstimate(r.pose, r.cov_ros), nees))
    print(f"{len(rows)} confident windows of {len(run.swarm.edges) * (args.samples - N + 1)} in "
          f"{time.perf_counter() - t0:.0f} s")
    by_window = defaultdict(dict)
    for e, f, z, _ in rows:
        by_window[f][e] = z
    plain, gated = defaultdict(list), defaultdict(list)
    caught = false = 0
    clean_chi2 = []
    for e, f, z, nees in rows:
        plain[e].append(nees)
        test = route_test(by_window[f], *e, z, CHI2_999_6DOF)
        if test is not None and nees <= 30:
            clean_chi2.append(test.chi2)
        if test is not None and not test.consistent:
            caught += nees > 30
            false += nees <= 30
        else:
            gated[e].append(nees)
    big = sum(nees > 30 for *_, nees in rows)
    over25 = sum(nees > 25 for *_, nees in rows)
    print(f"without the gate: {_summary(plain)}; {over25} windows with NEES > 25, {big} with NEES > 30")
    print(f"with the route test ({CHI2_999_6DOF:.2f}): {_summary(gated)}; withheld {caught} of the {big} "
          f"and {false} of the {len(rows) - big} others; route chi2 of the windows with NEES <= 30: mean "
          f"{np.mean(clean_chi2):.2f} (6 expected)")
    if args.draws > 0:
        _independent_draws(run, noise, args.draws, args.start)
    return 0


def _independent_draws(run: SwarmRun, noise: NoiseModel, draws: int, start: int) -> None:
    """Each pair's mean NEES over ``draws`` independent noise draws of its window at ``start``."""
    t0 = time.perf_counter()
    per_pair = defaultdict(list)
    for k in range(draws):
        m = simulate_swarm(run.swarm, noise, np.random.default_rng([99, k]), start, start + N)
        for e in run.swarm.edges:
            r, nees = _solve(m.window(*e), run.swarm.relative_pose(*e), noise)
            if r.confident:
                per_pair[e].append(nees)
    means = np.array([np.mean(v) for v in per_pair.values()])
    every = np.concatenate([np.asarray(v) for v in per_pair.values()])
    print(f"{draws} independent draws of samples {start}-{start + N - 1} per pair ({time.perf_counter() - t0:.0f} s):"
          f" {every.size} confident of {draws * len(run.swarm.edges)}; mean NEES {every.mean():.2f}, > 25:"
          f" {100 * np.mean(every > 25):.2f} %; per-pair mean {means.min():.2f}-{means.max():.2f}"
          f" (sd of one if chi-square: {np.sqrt(12 / draws):.2f}), outside [4.5, 7.5]:"
          f" {int(np.sum((means < 4.5) | (means > 7.5)))} of {means.size} pairs")


if __name__ == "__main__":
    sys.exit(main())
