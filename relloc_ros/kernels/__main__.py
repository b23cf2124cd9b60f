"""``python -m relloc_ros.kernels [--status] [--jobs N]``: fill this machine's kernel cache, or report on it."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

from relloc_ros.kernels import NUMBA, cache_dir, cache_is_warm, last_error, warm_up
from relloc_ros.kernels.backend import BUILD_GROUPS, compile_modules


def _usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        return os.cpu_count() or 1


def _build_side_by_side(jobs: int) -> None:
    """Fill an empty cache with one process per build group (at most ``jobs`` at a time)."""
    groups = list(BUILD_GROUPS)
    running: list[tuple[tuple[str, ...], subprocess.Popen]] = []
    while groups or running:
        while groups and len(running) < jobs:
            group = groups.pop(0)
            cmd = [sys.executable, "-m", "relloc_ros.kernels", "--modules", ",".join(group)]
            running.append((group, subprocess.Popen(cmd)))
        group, proc = running.pop(0)
        if proc.wait() != 0:  # the loading pass below compiles what it left out
            print(f"relloc_ros kernels: building {', '.join(group)} exited {proc.returncode}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Compile every kernel into the cache (exit 0 also when numba is unavailable: nothing to build)."""
    ap = argparse.ArgumentParser(prog="python -m relloc_ros.kernels", description=__doc__)
    ap.add_argument("--status", action="store_true", help="only report the cache directory and whether it is warm")
    ap.add_argument("--jobs", type=int, default=None,
                    help="processes that build an empty cache side by side (default: the usable CPUs, at most"
                         f" {len(BUILD_GROUPS)})")
    ap.add_argument("--modules", default=None, help=argparse.SUPPRESS)  # one build group's worker
    args = ap.parse_args(argv)
    if not NUMBA:
        print("relloc_ros kernels: unavailable (numba not installed or RELLOC_ROS_NO_NUMBA set); numpy path")
        return 0
    if args.status:
        print(f"relloc_ros kernels: cache {cache_dir()} ({'warm' if cache_is_warm() else 'cold'})")
        return 0
    if args.modules is not None:
        compile_modules(args.modules.split(","))
        return 0
    jobs = args.jobs if args.jobs is not None else min(len(BUILD_GROUPS), _usable_cpus())
    if jobs < 1:
        ap.error("--jobs must be at least 1")
    t0 = time.perf_counter()
    if jobs > 1 and not cache_is_warm():
        _build_side_by_side(jobs)
    result = warm_up()  # loads what the workers compiled, compiles anything missing, marks the cache warm
    print(f"relloc_ros kernels: {result} in {time.perf_counter() - t0:.1f} s (cache {cache_dir()}, {jobs} jobs)")
    if result != "ready":
        print(f"relloc_ros kernels: {last_error()}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
