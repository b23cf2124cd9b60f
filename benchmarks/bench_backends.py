"""Compiled kernels vs the numpy path: the same statuses, paths and poses on every bench cell, and the speed-up.

Usage (from the repository root)::

    python -m benchmarks.bench_backends                 # 20 seeded windows per cell
    python -m benchmarks.bench_backends --windows 3     # a quick look

Cells: trajectories s1-s4 x noise -30 / -20 / -10 dB x mu 0 / 2 (``d_ref`` 30 m) x the four
pipeline methods (N = 25, eta 0.3). Each window is solved by :func:`relloc_ros.solve_window` once
per back end. Agreement: identical status and path; for every published (``ok``) window the two
poses within :data:`SIGMA_TOL` standard deviations of each other (Mahalanobis distance with the
published covariance: the refinement stops at a Newton decrement of 1e-6, so two back ends that
sum in another order stop ~1e-3 sigma apart at most). The absolute differences are printed too.
Prints one Markdown row per method (worst differences, mismatches, median time per back end and
the ratio) and exits 1 on any disagreement.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from relloc_ros import kernels
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import rotation_angle_rad, so3_log
from relloc_ros.core.types import Window
from relloc_ros.estimation.pipeline import BEARING_METHODS, PIPELINE_METHODS, solve_window
from relloc_ros.sim.scenario import make_scenario, simulate

SCENARIOS = ("s1", "s2", "s3", "s4")
LEVELS_DB = (-30.0, -20.0, -10.0)
MUS = (0.0, 2.0)
#: Published poses of the two back ends agree to this many standard deviations (Mahalanobis distance).
SIGMA_TOL = 1e-3


@dataclass
class Agreement:
    """Differences between the back ends over the windows of one method."""

    windows: int = 0
    published: int = 0
    status_mismatch: list[str] = field(default_factory=list)
    path_mismatch: list[str] = field(default_factory=list)
    max_rot_rad: float = 0.0
    max_t_rel: float = 0.0
    max_sigma: float = 0.0
    time_s: dict[str, list[float]] = field(default_factory=lambda: {"numba": [], "numpy": []})

    @property
    def ok(self) -> bool:
        return not self.status_mismatch and not self.path_mismatch and self.max_sigma <= SIGMA_TOL


def cell_windows(name: str, level_db: float, mu: float, count: int) -> tuple[list[Window], NoiseModel]:
    """``count`` seeded windows (N = 25, with bearings) of one cell and its noise model."""
    noise = NoiseModel.from_db(level_db, mu=mu, d_ref_m=30.0, eta=0.3)
    seed = 7000 + 100 * SCENARIOS.index(name) + 10 * LEVELS_DB.index(level_db) + MUS.index(mu)
    rng = np.random.default_rng(seed)
    sc = make_scenario(name, n_samples=25)
    return [simulate(sc, noise, rng) for _ in range(count)], noise


def sigma_distance(a, b) -> float:
    """Mahalanobis distance of ``a``'s pose from ``b``'s with ``b``'s published covariance (ROS order, left)."""
    e = np.concatenate([a.pose.t_m - b.pose.t_m, so3_log(a.pose.R @ b.pose.R.T)])
    return float(np.sqrt(e @ np.linalg.solve(b.cov_ros, e)))


def _solve(backend: str, method: str, w: Window, noise: NoiseModel):
    with kernels.use_backend(backend):
        t0 = time.perf_counter()
        r = solve_window(method, w, noise)
        return r, time.perf_counter() - t0


def compare(method: str, windows: list[Window], noise: NoiseModel, label: str, agg: Agreement) -> None:
    """Solve every window on both back ends and fold the differences into ``agg``."""
    for i, w in enumerate(windows):
        if method not in BEARING_METHODS:
            w = Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s)
        a, ta = _solve("numba", method, w, noise)
        b, tb = _solve("numpy", method, w, noise)
        agg.windows += 1
        agg.time_s["numba"].append(ta)
        agg.time_s["numpy"].append(tb)
        where = f"{label} #{i}"
        if a.status != b.status:
            agg.status_mismatch.append(f"{where}: {a.status} vs {b.status}")
            continue
        if a.path != b.path:
            agg.path_mismatch.append(f"{where}: {a.path} vs {b.path}")
        if a.status == "ok":
            agg.published += 1
            scale_m = max(1.0, float(np.linalg.norm(b.pose.t_m)))
            agg.max_rot_rad = max(agg.max_rot_rad, rotation_angle_rad(a.pose.R, b.pose.R))
            agg.max_t_rel = max(agg.max_t_rel, float(np.linalg.norm(a.pose.t_m - b.pose.t_m)) / scale_m)
            agg.max_sigma = max(agg.max_sigma, sigma_distance(a, b))


def run(windows: int, methods: tuple[str, ...] = PIPELINE_METHODS,
        scenarios: tuple[str, ...] = SCENARIOS) -> dict[str, Agreement]:
    """Every cell of ``scenarios`` x levels x mu for each method; the kernels are compiled first."""
    kernels.warm_up()
    out = {m: Agreement() for m in methods}
    for name in scenarios:
        for level in LEVELS_DB:
            for mu in MUS:
                wins, noise = cell_windows(name, level, mu, windows)
                for m in methods:
                    compare(m, wins, noise, f"{m} {name} {level:.0f} dB mu {mu:.0f}", out[m])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--windows", type=int, default=20, help="seeded windows per cell (default 20)")
    args = ap.parse_args(argv)
    if not kernels.NUMBA:
        print("numba unavailable: nothing to compare")
        return 0
    res = run(args.windows)
    print(f"{args.windows} windows per cell, {len(SCENARIOS) * len(LEVELS_DB) * len(MUS)} cells per method; "
          f"published poses within {SIGMA_TOL:g} sigma\n")
    print("| method | windows | published | status diff | path diff | max rot diff (rad) | max t diff (rel) "
          "| max diff (sigma) | median numba ms | median numpy ms | numpy / numba |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    bad = False
    for m, a in res.items():
        tn, tp = (1e3 * float(np.median(a.time_s[k])) for k in ("numba", "numpy"))
        print(f"| {m} | {a.windows} | {a.published} | {len(a.status_mismatch)} | {len(a.path_mismatch)} | "
              f"{a.max_rot_rad:.1e} | {a.max_t_rel:.1e} | {a.max_sigma:.1e} | {tn:.2f} | {tp:.2f} | {tp / tn:.1f}x |")
        bad |= not a.ok
    for a in res.values():
        for line in a.status_mismatch + a.path_mismatch:
            print(f"MISMATCH {line}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
