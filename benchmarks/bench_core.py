"""Latency of one estimate (N = 25) per method: ours vs a cvxpy rebuild-per-solve baseline.

Ours: the dense interior-point SDP solver (``relloc_ros.solvers.ipm.DenseSdp``, all structure
built once), data centred and scaled, TOA-AOA translation eliminated (10 x 10 SDP),
Gauss-Newton polish. Also timed: the same with the cached Clarabel problem (only the
cost vector changes; ``solver="clarabel"``), the previous design.
Baseline: the same algorithms (two passes, same weights, tight constraint set)
written the obvious way: a cvxpy problem built and solved with Clarabel per pass,
positions in metres (only the cost divided by its largest entry), the 17 x 17 /
13 x 13 lifted matrices, no polish. Baseline solver failures are counted.

Prints median and p95 latency, the median time inside the SDP solver, the Clarabel
variant, the speed-up over the baseline and the RMSE of ours and the baseline over
the same windows (accuracy must not be lost).

    python benchmarks/bench_core.py [--runs 40] [--trajectory s3]
"""

from __future__ import annotations

import argparse
import time

import cvxpy as cp
import numpy as np

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import project_to_so3, rotation_angle_rad
from relloc_ros.core.types import Window
from relloc_ros.estimation import lifting, sdr
from relloc_ros.sim.scenario import make_scenario, simulate


def _cvxpy_sdp(D: np.ndarray, cons: list) -> np.ndarray:
    n = D.shape[0]
    X = cp.Variable((n, n), PSD=True)
    constraints = [sum(v * X[i, j] for (i, j), v in terms.items()) == rhs for terms, rhs in cons]
    cp.Problem(cp.Minimize(cp.trace(D / np.abs(D).max() @ X)), constraints).solve(solver=cp.CLARABEL)
    return X.value


def _top_vector(X: np.ndarray) -> np.ndarray:
    v = np.linalg.eigh(X)[1][:, -1]
    return v / v[-1]


def baseline_toa(w: Window, noise: NoiseModel, passes: int) -> tuple[np.ndarray, np.ndarray]:
    """Algorithm 1 via cvxpy, rebuilt per pass, unscaled."""
    cons = (lifting.rotation_constraints(16, "tight") + lifting.toa_lifting_constraints("tight")
            + [({(16, 16): 1.0}, 1.0)])
    A, b = lifting.toa_rows(w.p1_m, w.p2_m, w.d_m)
    weights = np.ones(w.n)
    for k in range(passes):
        if k:
            dist = np.linalg.norm(w.p2_m @ R.T + t - w.p1_m, axis=1)  # noqa: F821 (set in pass 0)
            weights = 1.0 / (4 * dist**2 * noise.range_var_m2(dist))
        x = _top_vector(_cvxpy_sdp(lifting.cost_matrix_rows(A, b, weights), cons))
        R, t = project_to_so3(x[:9].reshape(3, 3, order="F")), x[9:12]
    return R, t


def baseline_aoa(w: Window, noise: NoiseModel) -> tuple[np.ndarray, np.ndarray]:
    """Algorithm 2 via cvxpy, rebuilt per pass, unscaled, full 13 x 13."""
    cons = lifting.rotation_constraints(12, "tight") + [({(12, 12): 1.0}, 1.0)]
    A, b = lifting.aoa_rows(w.p1_m, w.p2_m, w.d_m, w.u)
    W = np.broadcast_to(np.eye(3), (w.n, 3, 3))
    for k in range(2):
        if k:
            W = lifting.aoa_weights(w.p1_m, w.p2_m, w.u, R, t, noise, 1.0)  # noqa: F821 (set in pass 0)
        x = _top_vector(_cvxpy_sdp(lifting.cost_matrix_blocks(A, b, W), cons))
        R, t = project_to_so3(x[:9].reshape(3, 3, order="F")), x[9:12]
    return R, t


BASELINES = {
    "sdr_toa_raw": lambda w, nm: baseline_toa(w, nm, 1),
    "sdr_toa": lambda w, nm: baseline_toa(w, nm, 2),
    "sdr_toa_aoa": baseline_aoa,
}
GOALS_MS = {"sdr_toa_raw": None, "sdr_toa": 5.0, "sdr_toa_aoa": 2.0}


def _rmse(errs: list[tuple[float, float]]) -> tuple[float, float]:
    e = np.asarray(errs)
    return tuple(np.sqrt(np.mean(e**2, axis=0)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--baseline-runs", type=int, default=10)
    ap.add_argument("--trajectory", default="s3")
    ap.add_argument("--noise-db", type=float, default=-20.0)
    a = ap.parse_args()
    sc = make_scenario(a.trajectory)
    noise = NoiseModel.from_db(a.noise_db)
    rng = np.random.default_rng(0)
    windows = [simulate(sc, noise, rng).head(25) for _ in range(a.runs)]
    print(f"trajectory {a.trajectory}, N = 25, {a.noise_db:+.0f} dB, {a.runs} windows", end="")
    print(f" (baseline: first {a.baseline_runs})")
    hdr = (f"{'method':12s} {'ours med':>9s} {'p95':>7s} {'in SDP':>9s} {'clarabel':>9s} {'base med':>9s}"
           f" {'speed-up':>8s}")
    print(hdr + f" {'goal':>6s}  RMSE ours rot/t   RMSE base rot/t (same windows)")
    for method in sdr.METHODS:
        for solver in lifting.SOLVERS:
            sdr.estimate(method, windows[0], noise, solver=solver)  # build the cached solvers once
        lat, inner, errs, lat_cl = [], [], [], []
        for w in windows:
            t0 = time.perf_counter()
            e = sdr.estimate(method, w, noise)
            lat.append(time.perf_counter() - t0)
            inner.append(e.solver_time_s)
            errs.append((rotation_angle_rad(e.R, sc.pose.R), float(np.linalg.norm(e.t_m - sc.pose.t_m))))
            t0 = time.perf_counter()
            sdr.estimate(method, w, noise, solver="clarabel")
            lat_cl.append(time.perf_counter() - t0)
        blat, berrs, fails = [], [], 0
        for w in windows[: a.baseline_runs]:
            t0 = time.perf_counter()
            try:
                R, t = BASELINES[method](w, noise)
            except cp.error.SolverError:
                fails += 1
                continue
            blat.append(time.perf_counter() - t0)
            berrs.append((rotation_angle_rad(R, sc.pose.R), float(np.linalg.norm(t - sc.pose.t_m))))
        med, p95, base = np.median(lat) * 1e3, np.percentile(lat, 95) * 1e3, np.median(blat) * 1e3
        ours_sub = _rmse(errs[: a.baseline_runs])
        goal = GOALS_MS[method]
        print(
            f"{method:12s} {med:8.2f}ms {p95:6.2f}ms {np.median(inner) * 1e3:8.2f}ms {np.median(lat_cl) * 1e3:8.2f}ms"
            f" {base:8.2f}ms {base / med:7.1f}x"
            f" {'-' if goal is None else f'{goal:.0f}ms':>6s}  {ours_sub[0]:.4f}/{ours_sub[1]:.3f}"
            f"       {_rmse(berrs)[0]:.4f}/{_rmse(berrs)[1]:.3f}  (baseline failures {fails}/{a.baseline_runs})"
        )
    print("in SDP = median time inside the SDP solver summed over the passes; clarabel = median latency of the same")
    print("estimate with the cached Clarabel problem instead of the dense solver (solver='clarabel').")


if __name__ == "__main__":
    main()
