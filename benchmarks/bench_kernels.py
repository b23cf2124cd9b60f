"""What each group of compiled kernels pays: ``solve_window`` time with every group on, each group off, all off.

Usage (from the repository root)::

    python -m benchmarks.bench_kernels              # 40 seeded s3 windows (N = 25) per method
    python -m benchmarks.bench_kernels --windows 10

A group is switched off by giving its calling module a back-end switch that always says numpy (the
measurement only; the package has one switch). Groups: ``ipm`` (the SDP iterations, solvers.ipm),
``lm`` (the ML refinement, solvers.lm), ``polish`` (the CWLS polishes and the certified SDR-TOA-AOA path,
estimation.sdr / joint), ``grid`` (grid range cost and pick, and the dual certificate, estimation.ambiguity),
``laplace`` (the Laplace probes). Prints the median ms
per window and, per group, what switching it off costs.
"""

from __future__ import annotations

import argparse
import sys
import time
from contextlib import contextmanager
from types import SimpleNamespace

import numpy as np

from relloc_ros import kernels
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.types import Window
from relloc_ros.estimation import ambiguity, joint, laplace, pipeline, sdr
from relloc_ros.sim.scenario import make_scenario, simulate
from relloc_ros.solvers import ipm, lm

GROUPS = {"ipm": (ipm,), "lm": (lm,), "polish": (sdr, joint), "grid": (ambiguity,), "laplace": (laplace,)}
_NUMPY = SimpleNamespace(use_compiled=lambda: False)


@contextmanager
def group_off(name: str):
    """Run a block with one group's calling modules on the numpy path."""
    mods = GROUPS[name]
    saved = [m.kernels for m in mods]
    for m in mods:
        m.kernels = _NUMPY
    try:
        yield
    finally:
        for m, k in zip(mods, saved, strict=True):
            m.kernels = k


def median_ms(method: str, windows: list[Window], noise: NoiseModel) -> float:
    times = []
    for w in windows:
        t0 = time.perf_counter()
        pipeline.solve_window(method, w, noise)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--windows", type=int, default=40)
    args = ap.parse_args(argv)
    if kernels.warm_up() != "ready":
        print("numba unavailable: nothing to measure")
        return 0
    kernels.set_backend("numba")
    noise = NoiseModel.from_db(-20, eta=0.3)
    rng = np.random.default_rng(11)
    sc = make_scenario("s3", n_samples=25)
    full = [simulate(sc, noise, rng) for _ in range(args.windows)]
    toa = [Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s) for w in full]
    cases = {"sdr_toa": toa, "sdr_toa_aoa": full, "joint_toa_aoa": full}
    for method, ws in cases.items():
        median_ms(method, ws[:3], noise)  # warm caches
    print(f"{args.windows} s3 windows, N = 25, -20 dB; median ms per window (solve_window, refinement on)\n")
    print("| method | all kernels | " + " | ".join(f"{g} off" for g in GROUPS) + " | all off |")
    print("|---|---|" + "---|" * (len(GROUPS) + 1))
    for method, ws in cases.items():
        base = median_ms(method, ws, noise)
        cells = []
        for g in GROUPS:
            with group_off(g):
                t = median_ms(method, ws, noise)
            cells.append(f"{t:.2f} (+{t - base:.2f})")
        with kernels.use_backend("numpy"):
            off = median_ms(method, ws, noise)
        print(f"| {method} | {base:.2f} | " + " | ".join(cells) + f" | {off:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
