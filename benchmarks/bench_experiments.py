"""Wall time of the full default Fig. 3 grid: 4 trajectories x 6 noise levels x 1000 runs x 3 methods.

Goal: <= 600 s on the 2-core machine with ``--jobs 2``. Baseline in the same
run: a serial (1 job) sample of the same grid, so the parallel speed-up and the
per-method cost per estimate are printed beside the full-grid wall time.

    python benchmarks/bench_experiments.py [--runs 1000] [--jobs 2] [--out DIR] [--baseline-runs 10]

The grid is solved into ``<out>/cache`` (default: a fresh temporary folder). A
folder that already holds cells of the grid is loaded, not solved: the script
then prints how many estimates it really solved and the rate of those.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from relloc_ros.estimation.sdr import METHODS  # noqa: E402
from relloc_ros.experiments.figures import DEFAULT_LEVELS_DB, DEFAULT_TRAJECTORIES, Settings, fig3  # noqa: E402
from relloc_ros.experiments.montecarlo import Cell, MonteCarlo  # noqa: E402

GOAL_S = 600.0


def baseline(runs: int, seed: int) -> dict[str, float]:
    """Serial ms per estimate per method over the whole grid (``runs`` per cell, no cache)."""
    cells = [Cell(tr, m, lv, runs=runs, seed=seed + 1) for tr in DEFAULT_TRAJECTORIES for lv in DEFAULT_LEVELS_DB
             for m in METHODS]  # fmt: skip
    res = MonteCarlo(None, jobs=1, chunk_runs=runs, progress=False).run(cells)
    return {m: float(np.mean([res[c].solve_time_s.mean() for c in cells if c.method == m]) * 1e3) for m in METHODS}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: fresh temporary)")
    ap.add_argument("--baseline-runs", type=int, default=10, help="runs per cell of the serial sample (0: skip)")
    a = ap.parse_args(argv)
    out = a.out or Path(tempfile.mkdtemp(prefix="bench_experiments_"))
    print(f"machine: {os.cpu_count()} cores; jobs {a.jobs}; runs {a.runs}; out {out}")
    base = {}
    if a.baseline_runs > 0:
        t0 = time.perf_counter()
        base = baseline(a.baseline_runs, a.seed)
        n = a.baseline_runs * len(DEFAULT_TRAJECTORIES) * len(DEFAULT_LEVELS_DB) * len(METHODS)
        wall = time.perf_counter() - t0
        print(f"serial sample: {n} estimates in {wall:.1f} s = {n / wall:.1f} estimates/s (1 job)")
        for m, ms in base.items():
            print(f"  {m:12s} {ms:7.2f} ms per estimate (serial)")
    s = Settings(out=out, runs=a.runs, seed=a.seed, jobs=a.jobs, quiet=False)
    t0 = time.perf_counter()
    res = fig3(s)
    wall = time.perf_counter() - t0
    expected = a.runs * len(s.trajectories) * len(s.levels_db) * len(s.methods)
    rate = res.n_solves / wall if wall > 0 else float("nan")
    print(f"full grid: {len(s.trajectories)} trajectories x {len(s.levels_db)} levels x {a.runs} runs x "
          f"{len(s.methods)} methods = {expected} estimates")
    print(f"  solved {res.n_solves} (cells from cache: {res.n_cached}) in {wall:.1f} s wall = {rate:.1f} estimates/s")
    print(f"  goal {GOAL_S:.0f} s: ratio wall / goal = {wall / GOAL_S:.2f}"
          + ("" if res.n_solves == expected else "  (NOT a full measurement: cells came from the cache)"))
    est = [r for r in res.rows if r["kind"] == "estimator"]
    for m in s.methods:
        ms = float(np.mean([r["mean_solve_ms"] for r in est if r["method"] == m]))
        extra = f"; serial {base[m]:.2f} ms, ratio {ms / base[m]:.2f}" if m in base else ""
        print(f"  {m:12s} {ms:7.2f} ms per estimate inside the workers{extra}")
    if base:
        serial_rate = 1e3 / float(np.mean(list(base.values())))
        print(f"  parallel speed-up vs the serial sample: {rate / serial_rate:.2f}x")
    fails = sum(int(r["failures"]) for r in est)
    print(f"  failed estimates: {fails}; figures: {res.png} {res.csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
