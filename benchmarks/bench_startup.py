"""Start-up: time from process start to the first published pose, cold and warm kernel cache, one core and two.

Usage (from the repository root)::

    python -m benchmarks.bench_startup              # 3 runs per row, plus the blocking-compile baseline
    python -m benchmarks.bench_startup --runs 1 --no-baseline

Each run starts the demo (``python -m relloc_ros.ros.demo --windows 1``: simulator and estimator
nodes in one fresh process, the 25 samples of one s2 window published at 100x their 5 Hz stamps,
i.e. within 0.05 s) and times process start -> the line that prints the first pose. Rows:

* ``cold``: an empty kernel cache (``RELLOC_ROS_CACHE_DIR`` a new temporary directory): the
  estimator answers on the numpy path while the kernels compile in the background;
* ``warm``: this machine's cache, filled by set-up: the kernels load (~1 s) before the first window;
* ``numpy``: ``RELLOC_ROS_NO_NUMBA=1``, numba never imported;
* ``blocking`` (baseline): an empty cache and ``RELLOC_ROS_BACKEND=numba``: the first window waits
  for the compiler, as a node that compiles before it estimates would.

Each row once on both cores and once pinned to one (``taskset -c 0``), for SDR-TOA-AOA and SDR-TOA.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("sdr_toa_aoa", "sdr_toa")


def _env(mode: str, cache_dir: str) -> dict[str, str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1", ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env.pop("RELLOC_ROS_BACKEND", None)
    env.pop("RELLOC_ROS_NO_NUMBA", None)
    env.pop("RELLOC_ROS_CACHE_DIR", None)
    if mode in ("cold", "blocking"):
        env["RELLOC_ROS_CACHE_DIR"] = cache_dir
    if mode == "blocking":
        env["RELLOC_ROS_BACKEND"] = "numba"
    if mode == "numpy":
        env["RELLOC_ROS_NO_NUMBA"] = "1"
    return env


def first_pose_s(mode: str, method: str, one_core: bool, timeout_s: float = 400.0) -> tuple[float, str]:
    """Seconds from process start to the printed first pose, and the kernel state the demo reported."""
    cache = tempfile.mkdtemp(prefix="relloc_ros_cold_")
    cmd = [sys.executable, "-m", "relloc_ros.ros.demo", "--windows", "1", "--speedup", "100",
           "--method", method, "--timeout", str(timeout_s)]
    if one_core:
        cmd = ["taskset", "-c", "0", *cmd]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(mode, cache), stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    first, kernels_state = float("nan"), "?"
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if line.startswith("window 1") and np.isnan(first):
                first = time.perf_counter() - t0
            if line.startswith("diagnostics:") and "kernels " in line:
                kernels_state = line.rsplit("kernels ", 1)[1].strip()
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        shutil.rmtree(cache, ignore_errors=True)
    return first, kernels_state


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3, help="runs per row (default 3)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the blocking-compile baseline (about a minute)")
    args = ap.parse_args(argv)
    warm_env = {k: v for k, v in os.environ.items() if k not in ("RELLOC_ROS_CACHE_DIR", "RELLOC_ROS_NO_NUMBA")}
    subprocess.run([sys.executable, "-m", "relloc_ros.kernels"], cwd=ROOT, check=False, env=warm_env)
    modes = ["cold", "warm", "numpy"] + ([] if args.no_baseline else ["blocking"])
    print(f"\n{args.runs} runs per row; seconds from process start to the first pose (min / median / max)\n")
    print("| kernels | method | cores | first pose s | kernels at exit |")
    print("|---|---|---|---|---|")
    medians: dict[tuple[str, str, int], float] = {}
    for one_core in (False, True):
        cores = 1 if one_core else 2
        for method in METHODS:
            for mode in modes:
                if mode == "blocking" and method != "sdr_toa_aoa":
                    continue
                runs = [first_pose_s(mode, method, one_core) for _ in range(args.runs if mode != "blocking" else 1)]
                times = np.array([r[0] for r in runs])
                medians[(mode, method, cores)] = float(np.median(times))
                print(f"| {mode} | {method} | {cores} | {np.min(times):.2f} / {np.median(times):.2f} / "
                      f"{np.max(times):.2f} | {runs[-1][1]} |", flush=True)
    for cores in (2, 1):
        base = medians.get(("blocking", "sdr_toa_aoa", cores))
        cold = medians.get(("cold", "sdr_toa_aoa", cores))
        if base and cold:
            print(f"\n{cores} core(s), sdr_toa_aoa: blocking compile / background compile = {base / cold:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
