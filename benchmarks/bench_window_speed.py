"""``solve_window`` time of this tree against a baseline revision, interleaved in the same run.

``python benchmarks/bench_window_speed.py [--base REV] [--passes 30]`` exports ``REV`` (default ``HEAD``) with
``git archive`` into a temporary directory and starts one timing child per tree (each imports ``relloc_ros`` from
its tree, builds the same seeded windows and solves each once to load the kernels). Then the two children time one
pass over every window in turn, this tree then the baseline, ``--passes`` times: a pair of adjacent passes (about a
second) sees the same machine, so the ratio of a pair's times holds where the machine's speed drifts within
seconds (it does on shared virtual machines). Cases: the K = 10 swarm's pair windows (TOA-AOA, N = 25, the swarm
benchmark's load), s2 TOA-AOA and s3 TOA-only (N = 25). Printed per case: the median over the windows of each
window's fastest pass per tree, the median and quartiles of the pairs' ratios (baseline / this tree: > 1 is
faster), and how many windows get the same status from both trees.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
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
status = {name: [solve_window(method, w, noise).status for w in ws] for name, (method, ws) in cases.items()}
print("READY " + json.dumps(status), flush=True)
for _ in sys.stdin:  # one pass over every window per line
    out = {}
    for name, (method, ws) in cases.items():
        times = []
        for w in ws:
            t0 = time.perf_counter()
            solve_window(method, w, noise)
            times.append(time.perf_counter() - t0)
        out[name] = times
    print("PASS " + json.dumps(out), flush=True)
"""


class Child:
    """A timing child importing ``relloc_ros`` from ``tree``; :meth:`one_pass` times every window once."""

    def __init__(self, tree: Path) -> None:
        env = dict(os.environ, PYTHONPATH=str(tree))
        self.p = subprocess.Popen([sys.executable, "-c", CHILD], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  text=True, env=env, cwd=tree)
        self.status = json.loads(self._read("READY "))

    def _read(self, tag: str) -> str:
        for line in self.p.stdout:
            if line.startswith(tag):
                return line[len(tag):]
        raise RuntimeError(f"timing child ended (exit {self.p.wait()})")

    def one_pass(self) -> dict[str, list[float]]:
        self.p.stdin.write("go\n")
        self.p.stdin.flush()
        return json.loads(self._read("PASS "))

    def close(self) -> None:
        self.p.stdin.close()
        self.p.wait()


def export(rev: str) -> Path:
    """The tree of ``rev`` in a new temporary directory."""
    dest = Path(tempfile.mkdtemp(prefix="relloc_base_"))
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    return dest


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="HEAD", help="git revision of the baseline")
    ap.add_argument("--passes", type=int, default=30)
    a = ap.parse_args(argv)
    base = export(a.base)
    try:
        new, old = Child(ROOT), Child(base)
        passes = []
        for _ in range(a.passes):  # adjacent passes of the two trees: a pair sees the same machine
            passes.append((new.one_pass(), old.one_pass()))
        new.close()
        old.close()
    finally:
        shutil.rmtree(base, ignore_errors=True)
    print(f"solve_window, this tree vs {a.base}, {a.passes} pairs of adjacent passes")
    print("| case | windows | this tree (ms, median of per-window fastest) | baseline (ms) | speed-up (median of pair"
          " ratios, quartiles) | same status |")
    print("|---|---|---|---|---|---|")
    for case, sn in new.status.items():
        tn = np.array([p[0][case] for p in passes])  # (passes, windows)
        to = np.array([p[1][case] for p in passes])
        ratios = to.sum(axis=1) / tn.sum(axis=1)
        q1, q2, q3 = np.percentile(ratios, [25, 50, 75])
        same = sum(x == y for x, y in zip(sn, old.status[case], strict=True))
        print(f"| {case} | {len(sn)} | {1e3 * np.median(tn.min(axis=0)):.2f} | {1e3 * np.median(to.min(axis=0)):.2f} |"
              f" {q2:.2f}x ({q1:.2f}-{q3:.2f}) | {same}/{len(sn)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
