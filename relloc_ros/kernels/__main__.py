"""``python -m relloc_ros.kernels [--status]``: fill this machine's kernel cache, or report on it."""

from __future__ import annotations

import argparse
import sys
import time

from relloc_ros.kernels import NUMBA, cache_dir, cache_is_warm, last_error, warm_up


def main(argv: list[str] | None = None) -> int:
    """Compile every kernel into the cache (exit 0 also when numba is unavailable: nothing to build)."""
    ap = argparse.ArgumentParser(prog="python -m relloc_ros.kernels", description=__doc__)
    ap.add_argument("--status", action="store_true", help="only report the cache directory and whether it is warm")
    args = ap.parse_args(argv)
    if not NUMBA:
        print("relloc_ros kernels: unavailable (numba not installed or RELLOC_ROS_NO_NUMBA set); numpy path")
        return 0
    if args.status:
        print(f"relloc_ros kernels: cache {cache_dir()} ({'warm' if cache_is_warm() else 'cold'})")
        return 0
    t0 = time.perf_counter()
    result = warm_up()
    print(f"relloc_ros kernels: {result} in {time.perf_counter() - t0:.1f} s (cache {cache_dir()})")
    if result != "ready":
        print(f"relloc_ros kernels: {last_error()}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
