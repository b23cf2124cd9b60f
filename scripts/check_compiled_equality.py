"""Compiled (numba) vs numpy TOA-only path: the same poses from ``sdr.estimate`` and ``solve_window``.

Usage (from the repository root)::

    PYTHONPATH=. python scripts/check_compiled_equality.py --windows 20

For every scenario s1-s4 and noise level (-30, -20, -10 dB; ``eta = 0.3``) it draws
``--windows`` seeded TOA-only windows (N = 25) and runs ``sdr.estimate("sdr_toa")`` and
``pipeline.solve_window("sdr_toa")`` once with :data:`relloc_ros.fastlm.AVAILABLE` as
installed and once with it forced False (the numpy reference). It prints the largest
differences of ``R`` and ``t`` (m) and the number of status mismatches, and exits 1
when a difference exceeds ``--tol``.

``--refine-numpy`` keeps the ML refinement (:func:`relloc_ros.refine.refine_batch`) on
numpy in the compiled run too, so only the other kernels (SDR polish, grid starts, grid
cost) are compared: the compiled refinement itself agrees with numpy only to its
convergence tolerance (its loops sum in another order, and the stop rule turns rounding
into ~1e-7 m; on the unobservable s1, into drift along the null directions).

The SDP's compiled iteration loop (:mod:`relloc_ros.fastipm`) runs in both passes here (a
``DenseSdp`` fixes its loop when built); it is compared with the numpy loop by
``test/test_ipm.py`` and ``benchmarks/bench_ipm.py``.
"""

from __future__ import annotations

import argparse
import sys
from contextlib import nullcontext
from types import SimpleNamespace
from unittest import mock

import numpy as np

from relloc_ros import fastlm, refine
from relloc_ros.noise import NoiseModel
from relloc_ros.pipeline import solve_window
from relloc_ros.scenario import Window, make_scenario, simulate
from relloc_ros.sdr import estimate

SCENARIOS = ("s1", "s2", "s3", "s4")
LEVELS_DB = (-30.0, -20.0, -10.0)


def _windows(name: str, level_db: float, count: int) -> tuple[list[Window], NoiseModel]:
    """``count`` seeded TOA-only windows (N = 25) of scenario ``name`` at ``level_db``."""
    noise = NoiseModel.from_db(level_db, eta=0.3)
    sc = make_scenario(name, n_samples=25)
    rng = np.random.default_rng(1000 + SCENARIOS.index(name) * 10 + LEVELS_DB.index(level_db))
    wins = [simulate(sc, noise, rng) for _ in range(count)]
    return [Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s) for w in wins], noise


def _poses(
    wins: list[Window], noise: NoiseModel, compiled: bool, refine_numpy: bool = False
) -> list[tuple[np.ndarray, ...]]:
    """Per window: (R_sdr, t_sdr_m, R_pipeline, t_pipeline_m, status) with the kernels on or off.

    ``refine_numpy``: the refinement module sees numba as absent (its numpy batch runs).
    """
    installed = fastlm.AVAILABLE
    fastlm.AVAILABLE = installed and compiled
    hide = mock.patch.object(refine, "fastlm", SimpleNamespace(AVAILABLE=False)) if refine_numpy else nullcontext()
    try:
        out = []
        with hide:
            for w in wins:
                e = estimate("sdr_toa", w, noise)
                r = solve_window("sdr_toa", w, noise)
                out.append((e.R, e.t_m, r.pose.R, r.pose.t_m, r.status))
        return out
    finally:
        fastlm.AVAILABLE = installed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=20, help="windows per scenario and noise level")
    ap.add_argument("--tol", type=float, default=1e-9, help="largest allowed |dR| and |dt| (m)")
    ap.add_argument("--refine-numpy", action="store_true", help="keep the ML refinement on numpy in both runs")
    a = ap.parse_args(argv)
    if not fastlm.AVAILABLE:
        print("numba not available: nothing to compare")
        return 0
    fastlm.warm_up()
    worst = {"sdr_R": 0.0, "sdr_t_m": 0.0, "pipe_R": 0.0, "pipe_t_m": 0.0}
    status_diff = total = 0
    for name in SCENARIOS:
        for level in LEVELS_DB:
            wins, noise = _windows(name, level, a.windows)
            fast, ref = _poses(wins, noise, True, a.refine_numpy), _poses(wins, noise, False)
            cell = {k: 0.0 for k in worst}
            for f, r in zip(fast, ref, strict=True):
                for key, i in (("sdr_R", 0), ("sdr_t_m", 1), ("pipe_R", 2), ("pipe_t_m", 3)):
                    cell[key] = max(cell[key], float(np.max(np.abs(f[i] - r[i]))))
                status_diff += f[4] != r[4]
            total += len(wins)
            print(f"{name} {level:+.0f} dB: " + "  ".join(f"{k} {v:.1e}" for k, v in cell.items()), flush=True)
            worst = {k: max(v, cell[k]) for k, v in worst.items()}
    label = " (refinement on numpy)" if a.refine_numpy else ""
    print(f"{total} windows{label}; worst " + "  ".join(f"{k} {v:.2e}" for k, v in worst.items())
          + f"; status mismatches {status_diff}")
    return int(max(worst.values()) > a.tol or status_diff > 0)


if __name__ == "__main__":
    sys.exit(main())
