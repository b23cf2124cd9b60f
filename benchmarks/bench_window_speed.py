"""``solve_window`` time of this tree against a baseline revision, interleaved in the same run.

``python benchmarks/bench_window_speed.py [--base REV] [--rounds 5]`` exports ``REV`` (default ``HEAD``) with
``git archive`` into a temporary directory, then runs one timing child per tree in turn (this tree, the baseline,
this tree, ...). Each child imports ``relloc_ros`` from its tree, builds the same seeded windows, solves each once to
load the kernels, then times every window ``--reps`` times and prints its median per case. Cases: the K = 10 swarm's
pair windows (TOA-AOA, N = 25, the swarm benchmark's load), s2 TOA-AOA and s3 TOA-only (N = 25). Printed: per case
the median over rounds of each tree's median, and the median of the per-round ratios (baseline / this tree: > 1
is faster). Pairing round by round keeps the ratio meaningful when the machine's speed drifts. Also checked: every
window gets the same status from both trees.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys, time
import numpy as np
from relloc_ros import kernels
from relloc_ros.core.noise import NoiseModel
from relloc_ros.estimation.pipeline import solve_window
from relloc_ros.sim.scenario import make_scenario, simulate
from relloc_ros.swarm import make_swarm, simulate_swarm

reps = int(sys.argv[1])
kernels.warm_up()
noise = NoiseModel.from_db(-20, eta=0.3)
sw = make_swarm(10, seed=7)
m = simulate_swarm(sw, noise, np.random.default_rng(3), 0, 30)
cases = {
    "swarm K=10 TOA-AOA": ("sdr_toa_aoa", [m.window(i, j, 0, 25) for (i, j) in sw.edges[::3]]),
    "s2 TOA-AOA": ("sdr_toa_aoa", [simulate(make_scenario("s2", n_samples=25), noise, np.random.default_rng(s))
                                   for s in range(20)]),
    "s3 TOA-only": ("sdr_toa", [simulate(make_scenario("s3", n_samples=25), noise, np.random.default_rng(s))
                                for s in range(8)]),
}
out = {}
for name, (method, ws) in cases.items():
    status = [solve_window(method, w, noise).status for w in ws]
    times = []
    for _ in range(reps):
        for w in ws:
            t0 = time.perf_counter()
            solve_window(method, w, noise)
            times.append(time.perf_counter() - t0)
    out[name] = {"median_ms": 1e3 * float(np.median(times)), "status": status}
print("RESULT " + json.dumps(out))
"""


def export(rev: str) -> Path:
    """The tree of ``rev`` in a new temporary directory."""
    dest = Path(tempfile.mkdtemp(prefix="relloc_base_"))
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    return dest


def run_child(tree: Path, reps: int) -> dict:
    """One timing child importing ``relloc_ros`` from ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    p = subprocess.run([sys.executable, "-c", CHILD, str(reps)], capture_output=True, text=True, env=env, cwd=tree,
                       check=True)
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("RESULT "))
    return json.loads(line[len("RESULT "):])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="HEAD", help="git revision of the baseline")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args(argv)
    base = export(a.base)
    run_child(base, 1)  # the baseline's kernels into its own cache before timing
    new, old = [], []
    for _ in range(a.rounds):
        new.append(run_child(ROOT, a.reps))
        old.append(run_child(base, a.reps))
    print(f"solve_window, this tree vs {a.base}, {a.rounds} interleaved rounds x {a.reps} reps")
    print("| case | this tree (ms, median) | baseline (ms, median) | speed-up (median of round ratios, range)"
          " | same status |")
    print("|---|---|---|---|---|")
    for case in new[0]:
        tn = [r[case]["median_ms"] for r in new]
        to = [r[case]["median_ms"] for r in old]
        ratios = [o / n for o, n in zip(to, tn, strict=True)]
        ratio = float(np.median(ratios))
        sn, so = new[0][case]["status"], old[0][case]["status"]
        same = sum(x == y for x, y in zip(sn, so, strict=True))
        print(f"| {case} | {np.median(tn):.2f} | {np.median(to):.2f} | {ratio:.2f}x"
              f" ({min(ratios):.2f}-{max(ratios):.2f}) | {same}/{len(sn)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
