"""Robustness bench: clean vs NLOS ranges vs wild bearings, the robust path against the plain one.

Seeded; s2 and s3, N = 25, -20 dB (0.1 m), eta 0.3, mu 0; ``--runs`` windows per cell (default 200). Each run
draws one clean window; the contaminated cells add to the *same* draw:

* ``nlos``: 10 % of the ranges (rounded, at least 1) get a positive bias uniform in [0.5, 3] m;
* ``wild``: 5 % of the bearings (at least 1) are replaced by uniform random unit vectors (TOA-AOA only).

For each method (``sdr_toa_aoa``, ``sdr_toa``) and cell, with the robust path (``solve_window``'s default)
and with today's plain path (``robust=False``, same windows): ``ok`` %, ``inconsistent`` %, RMSE (rotation
rad / translation m) over the ``ok`` windows and its ratio to the clean cell of the same path,
confident-and-wrong % (``ok`` with Mahalanobis distance > 5 under the published covariance, i.e. NEES > 25,
of all windows), mean NEES of the ``ok`` windows, outlier recall (injected NLOS ranges with bias >= 1 m found
among ``range_outliers``), false rejection (clean windows with any outlier removed or ``inconsistent``),
RMSE / sqrt(CRLB at the truth) on the clean ``ok`` windows, and the median latency of both paths.

    python benchmarks/bench_robust.py [--runs 200] [--seed 7]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field

import numpy as np

from relloc_ros.core.crlb import crlb
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import so3_log
from relloc_ros.core.types import Window
from relloc_ros.estimation.pipeline import solve_window
from relloc_ros.sim.scenario import make_scenario, simulate

N = 25
NOISE = NoiseModel.from_db(-20.0, eta=0.3)
NLOS_SHARE, NLOS_BIAS_M = 0.10, (0.5, 3.0)
WILD_SHARE = 0.05
CELLS = {"sdr_toa_aoa": ("clean", "nlos", "wild"), "sdr_toa": ("clean", "nlos")}


@dataclass
class Tally:
    """What one (scenario, method, cell, path) saw."""

    n: int = 0
    status: dict = field(default_factory=dict)
    err2: list = field(default_factory=list)  # (rot^2, t^2) of ok windows
    nees: list = field(default_factory=list)
    wrong: int = 0
    found: int = 0
    injected: int = 0
    rejected_clean: int = 0
    times_s: list = field(default_factory=list)

    def rmse(self) -> np.ndarray:
        return np.sqrt(np.mean(self.err2, axis=0)) if self.err2 else np.full(2, np.nan)


def contaminate(w: Window, cell: str, rng: np.random.Generator) -> tuple[Window, np.ndarray]:
    """The window with the cell's faults and the bias (m) added to each range."""
    bias = np.zeros(w.n)
    if cell == "nlos":
        k = rng.choice(w.n, max(1, round(NLOS_SHARE * w.n)), replace=False)
        bias[k] = rng.uniform(*NLOS_BIAS_M, k.size)
        return Window(w.p1_m, w.p2_m, w.d_m + bias, w.u, w.stamps_s), bias
    if cell == "wild":
        u = w.u.copy()
        k = rng.choice(w.n, max(1, round(WILD_SHARE * w.n)), replace=False)
        g = rng.normal(size=(k.size, 3))
        u[k] = g / np.linalg.norm(g, axis=1)[:, None]
        return Window(w.p1_m, w.p2_m, w.d_m, u, w.stamps_s), bias
    return w, bias


def score(t: Tally, res, sc, cell: str, bias: np.ndarray, dt_s: float) -> None:
    t.n += 1
    t.times_s.append(dt_s)
    t.status[res.status] = t.status.get(res.status, 0) + 1
    if cell == "nlos":
        big = np.flatnonzero(bias >= 1.0)
        t.injected += big.size
        t.found += int(np.isin(big, res.range_outliers).sum())
    if cell == "clean" and (res.outliers_removed > 0 or res.status == "inconsistent"):
        t.rejected_clean += 1
    if res.status != "ok":
        return
    e = np.concatenate([res.pose.t_m - sc.pose.t_m, so3_log(res.pose.R @ sc.pose.R.T)])
    t.err2.append((float(e[3:] @ e[3:]), float(e[:3] @ e[:3])))
    nees = float(e @ np.linalg.solve(res.cov_ros, e))
    t.nees.append(nees)
    t.wrong += nees > 25.0


def run(runs: int, seed: int) -> dict:
    out: dict = {}
    crlb_rt: dict = {}
    for name in ("s2", "s3"):
        sc = make_scenario(name)
        for method, cells in CELLS.items():
            bearings = method == "sdr_toa_aoa"
            b = crlb(sc.pose, sc.p1_m[:N], sc.p2_m[:N], NOISE, bearings)
            crlb_rt[name, method] = np.sqrt([np.trace(b.cov_left[:3, :3]), np.trace(b.cov_left[3:, 3:])])
            for r in range(runs):
                rng = np.random.default_rng([seed, r])
                w = simulate(sc, NOISE, rng).head(N)
                if not bearings:
                    w = Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s)
                for cell in cells:
                    wc, bias = contaminate(w, cell, np.random.default_rng([seed, r, 1 + cells.index(cell)]))
                    for robust in (True, False):
                        t0 = time.perf_counter()
                        res = solve_window(method, wc, NOISE, robust=robust)
                        dt = time.perf_counter() - t0
                        score(out.setdefault((name, method, cell, robust), Tally()), res, sc, cell, bias, dt)
    return out, crlb_rt


def table(out: dict, crlb_rt: dict, runs: int) -> None:
    print(f"\n## Robustness: s2 / s3, N = {N}, -20 dB, eta 0.3, {runs} runs per cell\n")
    print("| scen | method | cell | path | ok % | inconsistent % | RMSE rot / t (ok) | ratio vs clean rot / t | "
          "conf.-wrong % | mean NEES (ok) | recall (bias >= 1 m) | false rej. (clean) | median ms | ms vs plain |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for (name, method, cell, robust), t in out.items():
        clean = out[name, method, "clean", robust].rmse()
        rm = t.rmse()
        ratio = rm / clean
        ok = 100 * t.status.get("ok", 0) / t.n
        inc = 100 * t.status.get("inconsistent", 0) / t.n
        rec = f"{100 * t.found / t.injected:.1f} %" if t.injected else "-"
        fr = f"{100 * t.rejected_clean / t.n:.1f} %" if cell == "clean" else "-"
        med = 1e3 * np.median(t.times_s)
        plain = 1e3 * np.median(out[name, method, cell, False].times_s)
        nees = f"{np.mean(t.nees):.2f}" if t.nees else "-"
        print(f"| {name} | {method} | {cell} | {'robust' if robust else 'plain'} | {ok:.1f} | {inc:.1f} | "
              f"{rm[0]:.4f} / {rm[1]:.3f} | {ratio[0]:.2f} / {ratio[1]:.2f} | {100 * t.wrong / t.n:.1f} | {nees} | "
              f"{rec} | {fr} | {med:.2f} | {med / plain:.2f} |")
    print("\nClean efficiency (robust path): RMSE / sqrt(CRLB at the truth), rotation / translation\n")
    for (name, method), b in crlb_rt.items():
        rm = out[name, method, "clean", True].rmse()
        print(f"- {name} {method}: {rm[0] / b[0]:.3f} / {rm[1] / b[1]:.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200, help="windows per cell")
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args()
    solve_window("sdr_toa_aoa", simulate(make_scenario("s2"), NOISE, np.random.default_rng(0)).head(N), NOISE)
    out, crlb_rt = run(a.runs, a.seed)
    table(out, crlb_rt, a.runs)


if __name__ == "__main__":
    main()
