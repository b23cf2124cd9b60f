"""Speed of the 4-DoF window solve at N = 25 against a baseline revision of the same code, in the same run.

``python benchmarks/bench_dof4_speed.py [--base REV] [--reps 3]`` solves 25-sample windows (the shared real
run's windows cut to their first 25 samples when the run is there, else synthetic ground-robot windows,
:mod:`relloc_ros.sim.ground`) with ``Dof4Config(tz_prior_m=0)`` and prints the median solve time of this tree and
of ``relloc_ros/estimation/dof4.py`` at git revision ``REV`` (default ``main``; loaded from ``git show`` as a
separate module on top of this tree's other modules), their ratio, and how many windows get the same status and
yaw (1e-3 rad) from both (the published ones, ``ok`` in either, listed apart). Without git or the revision
only this tree's figure is printed. Target: <= 1 ms.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from relloc_ros import kernels
from relloc_ros.core.noise import NoiseModel
from relloc_ros.estimation import dof4
from relloc_ros.io.odometry import OdomAssembler, OdomAssemblerConfig

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT.parent / "shared" / "realdata" / "upf_rpe_exp1"
if not BAG.exists():
    BAG = Path("/work/shared/realdata/upf_rpe_exp1")


def baseline_module(rev: str):
    """``relloc_ros/estimation/dof4.py`` at ``rev`` as a module, or None."""
    try:
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:relloc_ros/estimation/dof4.py"],
                             capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    path = Path(tempfile.mkdtemp()) / "dof4_baseline.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("dof4_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["dof4_baseline"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def short_windows(n: int = 25) -> list:
    """25-sample windows: the real run's when present, else the synthetic ground run's."""
    if BAG.exists():
        from relloc_ros.experiments.evaluate_odom import read_odom_bag, windows_of

        run = read_odom_bag(BAG, "/tb2/odom", "/tb3/odom", "/uwb/range", "/vicon/tb2", "/vicon/tb3")
        return [w.head(n) for w in windows_of(run, 200, 100)[0]]
    from relloc_ros.sim.ground import GroundConfig, feed, ground_run

    out = []
    for seed in range(3):
        run = ground_run(GroundConfig(duration_s=100.0, seed=seed))
        out += feed(run, OdomAssembler(OdomAssemblerConfig(window_size=n, window_stride=4 * n)))
    return out


def time_solver(mod, windows: list, noise: NoiseModel, reps: int) -> tuple[float, list]:
    """Median solve time (s) over ``reps`` passes and the results of the first pass."""
    cfg = mod.Dof4Config(tz_prior_m=0.0)
    mod.solve_window_4dof(windows[0], noise, cfg)  # compile / load the kernels
    times, results = [], []
    for rep in range(reps):
        for w in windows:
            t0 = time.perf_counter()
            r = mod.solve_window_4dof(w, noise, cfg)
            times.append(time.perf_counter() - t0)
            if rep == 0:
                results.append(r)
    return float(np.median(times)), results


def _yaw(r) -> float:
    return float(np.arctan2(r.pose.R[1, 0], r.pose.R[0, 0]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="main", help="git revision of the baseline")
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args(argv)
    state = kernels.warm_up()  # compile or load the kernels first (the numpy path runs while they are cold)
    noise = NoiseModel(0.15**2)
    ws = short_windows()
    base = baseline_module(a.base)
    t_new, r_new = time_solver(dof4, ws, noise, a.reps)
    print(f"kernels: {state}")
    print(f"4-DoF solve, N = 25, {len(ws)} windows x {a.reps}: this tree median {1e3 * t_new:.3f} ms (target <= 1 ms)")
    if base is None:
        print(f"baseline {a.base!r} not available (no git or no such revision)")
        return 0
    t_old, r_old = time_solver(base, ws, noise, a.reps)
    pairs = list(zip(r_new, r_old, strict=True))
    same_status = sum(x.status == y.status for x, y in pairs)
    ok = [(x, y) for x, y in pairs if x.status == "ok" or y.status == "ok"]
    same_ok = sum(x.status == y.status and abs(np.angle(np.exp(1j * (_yaw(x) - _yaw(y))))) < 1e-3 for x, y in ok)
    withheld = sum(x.status != "ok" and y.status != "ok" for x, y in pairs)
    print(f"baseline {a.base}: median {1e3 * t_old:.3f} ms; speed-up {t_old / t_new:.2f}x; same status on "
          f"{same_status}/{len(ws)} windows; published by either: {len(ok)}, same status and yaw (1e-3 rad) on "
          f"{same_ok}; withheld by both: {withheld}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
