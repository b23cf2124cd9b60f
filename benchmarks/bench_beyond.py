"""Beyond the paper: CRLB efficiency, joint vs TOA-only over eta, NEES, flags, latency, the Laplace check, long runs.

Usage (from the repository root)::

    python -m benchmarks.bench_beyond --runs 200          # the full table (~10 min on 1 core)
    python -m benchmarks.bench_beyond --runs 20 --sweep-runs 10   # a quick look

Every table is printed as Markdown. All runs are seeded; TOA-only windows are
the same draws as the TOA-AOA windows with the bearings dropped (paired).
RMSE is the RMS over runs of ``|phi_hat - phi|`` (rad) and ``|t_hat - t|`` (m);
the ratio is RMSE / sqrt(CRLB trace) at the truth.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass

import numpy as np

from relloc_ros.core.crlb import crlb
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import so3_log
from relloc_ros.core.types import Window
from relloc_ros.estimation.joint import JOINT_METHOD
from relloc_ros.estimation.laplace import LAPLACE_K_OUTER, LAPLACE_RATIO
from relloc_ros.estimation.pipeline import ros_covariance, solve_window
from relloc_ros.estimation.sdr import estimate
from relloc_ros.sim.scenario import Scenario, make_scenario, simulate

N_SAMPLES = 25
LEVEL_DB = -20.0
D_REF_M = 30.0  # mu = 2: the range std is 0.1 m at 30 m (the scenarios' typical range)
METHODS = ("sdr_toa", "sdr_toa_aoa", JOINT_METHOD)
ETAS = (0.1, 0.3, 1.0, 3.0, 10.0, 20.0)


def _toa_only(w: Window) -> Window:
    return Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s)


@dataclass
class Runs:
    """Per-run outcomes of one (scenario, method, noise) cell."""

    err_phi: list[float]
    err_t: list[float]
    status: list[str]
    nees: list[float]
    time_s: list[float]
    path: list[str]

    @classmethod
    def empty(cls) -> Runs:
        return cls([], [], [], [], [], [])

    def rmse(self, mask: np.ndarray | None = None) -> tuple[float, float]:
        ep, et = np.asarray(self.err_phi), np.asarray(self.err_t)
        if mask is not None:
            ep, et = ep[mask], et[mask]
        if ep.size == 0:
            return float("nan"), float("nan")
        return float(np.sqrt(np.mean(ep**2))), float(np.sqrt(np.mean(et**2)))

    def frac(self, status: str) -> float:
        return float(np.mean([s == status for s in self.status]))


def _record(runs: Runs, sc: Scenario, method: str, w: Window, noise: NoiseModel) -> None:
    r = solve_window(method, w, noise)
    runs.err_phi.append(float(np.linalg.norm(r.pose.phi_rad - sc.pose.phi_rad)))
    runs.err_t.append(float(np.linalg.norm(r.pose.t_m - sc.pose.t_m)))
    runs.status.append(r.status)
    runs.time_s.append(r.solve_time_s)
    runs.path.append(r.path)
    if r.status == "ok":
        e = np.concatenate([sc.pose.t_m - r.pose.t_m, so3_log(sc.pose.R @ r.pose.R.T)])
        runs.nees.append(float(e @ np.linalg.solve(r.cov_ros, e)))


def _cell(name: str, noise: NoiseModel, runs: int, seed: int, methods=METHODS) -> dict[str, Runs]:
    sc = make_scenario(name, n_samples=N_SAMPLES)
    rng = np.random.default_rng(seed)
    out = {m: Runs.empty() for m in methods}
    for _ in range(runs):
        w = simulate(sc, noise, rng)
        for m in methods:
            _record(out[m], sc, m, _toa_only(w) if m == "sdr_toa" else w, noise)
    return out


def table_efficiency(runs: int) -> None:
    print("\n## RMSE / sqrt(CRLB), sigma = 0.1 m, eta = 0.3, N = 25\n")
    print("TOA-only ratios over the runs it calls unambiguous (`ok`); `ok %` is that share.\n")
    print("| scen | mu | method | rot ratio | trans ratio | ok % | ambiguous % | mean NEES (ok) |")
    print("|---|---|---|---|---|---|---|---|")
    for mu in (0.0, 2.0):
        noise = NoiseModel.from_db(LEVEL_DB, mu=mu, d_ref_m=D_REF_M, eta=0.3)
        for name in ("s2", "s3", "s4"):
            sc = make_scenario(name, n_samples=N_SAMPLES)
            cells = _cell(name, noise, runs, seed=100 + int(mu))
            for m, rr in cells.items():
                b = crlb(sc.pose, sc.p1_m, sc.p2_m, noise, m != "sdr_toa")
                ok = np.array([s == "ok" for s in rr.status])
                rp, rt = rr.rmse(ok if m == "sdr_toa" else None)
                nees = np.mean(rr.nees) if rr.nees else float("nan")
                print(f"| {name} | {mu:g} | {m} | {rp / b.rmse_phi_rad:.3f} | {rt / b.rmse_t_m:.3f} | "
                      f"{100 * ok.mean():.0f} | {100 * rr.frac('ambiguous'):.0f} | {nees:.2f} |", flush=True)


def table_eta(runs: int) -> None:
    print("\n## Joint TOA+AOA vs TOA-only over eta (sigma = 0.1 m, mu = 0, paired windows)\n")
    print("`all`: every run, the published (best) pose; `TOA ok`: runs where TOA-only says `ok`.\n")
    print("| scen | eta | joint/TOA rot (all) | joint/TOA trans (all) | joint/TOA rot (TOA ok) | "
          "paper TOA-AOA/TOA rot (all) | joint ok % |")
    print("|---|---|---|---|---|---|---|")
    worst_all, worst_ok = 0.0, 0.0
    for name in ("s2", "s3", "s4"):
        for eta in ETAS:
            noise = NoiseModel.from_db(LEVEL_DB, eta=eta)
            sc = make_scenario(name, n_samples=N_SAMPLES)
            rng = np.random.default_rng(200)
            toa, joint, paper = Runs.empty(), Runs.empty(), []
            for _ in range(runs):
                w = simulate(sc, noise, rng)
                _record(toa, sc, "sdr_toa", _toa_only(w), noise)
                _record(joint, sc, JOINT_METHOD, w, noise)
                e = estimate("sdr_toa_aoa", w, noise)
                paper.append(float(np.linalg.norm(e.phi_rad - sc.pose.phi_rad)))
            ok = np.array([s == "ok" for s in toa.status])
            (jp, jt), (tp, tt) = joint.rmse(), toa.rmse()
            (jpo, _), (tpo, _) = joint.rmse(ok), toa.rmse(ok)
            pp = float(np.sqrt(np.mean(np.square(paper))))
            ratio_ok = jpo / tpo if ok.any() else float("nan")
            worst_all = max(worst_all, jp / tp)
            if ok.any():
                worst_ok = max(worst_ok, ratio_ok)
            print(f"| {name} | {eta:g} | {jp / tp:.3f} | {jt / tt:.3f} | {ratio_ok:.3f} | {pp / tp:.3f} | "
                  f"{100 * joint.frac('ok'):.0f} |", flush=True)
    print(f"\nworst joint/TOA rotation RMSE ratio: all runs {worst_all:.3f}, TOA-ok runs {worst_ok:.3f}")


def _laplace_row(label: str, method: str, results: list[tuple[float, float, float, bool]]) -> None:
    """One row: windows the check ran on, their profile ratios, the NEES under the CRLB of the kept / flagged."""
    if not results:
        print(f"| {label} | {method} | 0 | - | - | - | - | - | - |", flush=True)
        return
    ratio, outer, nees, kept = np.array(results).T
    kept = kept.astype(bool)
    outer = outer[np.isfinite(outer)]
    out_text = f"{outer.min():.3f}" if outer.size else "-"
    print(f"| {label} | {method} | {ratio.size} | {ratio.min():.3f} / {np.median(ratio):.3f} | {out_text} | "
          f"{kept.sum()} | {_mean_text(nees[kept])} | {(~kept).sum()} | {_mean_text(nees[~kept])} |", flush=True)


def _mean_text(x: np.ndarray) -> str:
    return f"{x.mean():.2f}" if x.size else "-"


def _laplace_results(sc: Scenario, method: str, w: Window, noise: NoiseModel,
                     out: list[tuple[float, float, float, bool]]) -> None:
    r = solve_window(method, w, noise)
    if np.isfinite(r.laplace_ratio):  # the check ran: the window would be `ok` without it
        e = np.concatenate([sc.pose.t_m - r.pose.t_m, so3_log(sc.pose.R @ r.pose.R.T)])
        out.append((r.laplace_ratio, r.laplace_ratio_outer, float(e @ np.linalg.solve(ros_covariance(r.bound), e)),
                    r.status == "ok"))


def table_laplace(runs: int, sweep_runs: int) -> None:
    print("\n## Laplace check per cell (the windows it ran on: `ok` without it)\n")
    print("ratio: smallest profile NLL rise at the 3-sigma probes / 4.5 nats (a flagged probe stops once below "
          f"{LAPLACE_RATIO}); outer: the same at the {LAPLACE_K_OUTER:g}-sigma probes / "
          f"{LAPLACE_K_OUTER**2 / 2:g} nats (windows passing the first ring); NEES under the CRLB at the estimate.\n")
    print("| cell | method | checked | ratio min / median | outer min | kept `ok` | NEES kept | flagged | "
          "NEES flagged |")
    print("|---|---|---|---|---|---|---|---|---|")
    for mu in (0.0, 2.0):
        noise = NoiseModel.from_db(LEVEL_DB, mu=mu, d_ref_m=D_REF_M, eta=0.3)
        for name in ("s2", "s3", "s4"):
            sc = make_scenario(name, n_samples=N_SAMPLES)
            rng = np.random.default_rng(100 + int(mu))
            res: dict[str, list[tuple[float, float, float, bool]]] = {m: [] for m in METHODS}
            for _ in range(runs):
                w = simulate(sc, noise, rng)
                for m in METHODS:
                    _laplace_results(sc, m, _toa_only(w) if m == "sdr_toa" else w, noise, res[m])
            for m in METHODS:
                _laplace_row(f"{name} mu {mu:g}", m, res[m])
    for name in ("s2", "s3", "s4"):
        for eta in ETAS:
            noise = NoiseModel.from_db(LEVEL_DB, eta=eta)
            sc = make_scenario(name, n_samples=N_SAMPLES)
            rng = np.random.default_rng(200)
            res = {m: [] for m in ("sdr_toa", JOINT_METHOD)}
            for _ in range(sweep_runs):
                w = simulate(sc, noise, rng)
                _laplace_results(sc, "sdr_toa", _toa_only(w), noise, res["sdr_toa"])
                _laplace_results(sc, JOINT_METHOD, w, noise, res[JOINT_METHOD])
            for m, rr in res.items():
                _laplace_row(f"{name} eta {eta:g}", m, rr)


LONG_SAMPLES = 50  # window length of the estimator node's default (10 s at 5 Hz)
LONG_WINDOWS = 15  # a 150 s run: 751 samples, windows k = samples [50 k, 50 k + 50)
LONG_GROUPS = ((0, 5), (5, 10), (10, 15))


def _long_windows(name: str) -> tuple[Scenario, list[Scenario]]:
    """The consecutive windows of one long run, cut as ``relloc_ros.ros.simulator.SimulatedRun`` does."""
    big = make_scenario(name, n_samples=LONG_SAMPLES * LONG_WINDOWS + 1)
    return big, [big.samples(k * LONG_SAMPLES, (k + 1) * LONG_SAMPLES) for k in range(LONG_WINDOWS)]


def table_longrun(draws: int, scenarios: tuple[str, ...] = ("s3", "s2", "s4")) -> None:
    print(f"\n## Long run: consecutive N = {LONG_SAMPLES} windows of a 150 s run (sigma = 0.1 m, eta = 0.3, mu = 0)\n")
    print(f"Windows k = samples [{LONG_SAMPLES} k, {LONG_SAMPLES} k + {LONG_SAMPLES}) of one "
          f"{LONG_SAMPLES * LONG_WINDOWS + 1}-sample run, {draws} seeded draws per window (generator seed 600 + k,"
          " the same draws for every method; TOA-only drops the bearings). sep: mean UAV distance of the windows."
          " NEES and RMSE / sqrt(CRLB) (CRLB at the truth, summed over the windows; windows with an infinite CRLB left"
          " out) over the `ok` windows.\n")
    print("| scen | windows | sep (m) | method | ok % | ambiguous % | unobservable % | mean NEES (ok) | "
          "p95 NEES (ok) | rot ratio (ok) | trans ratio (ok) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    noise = NoiseModel.from_db(LEVEL_DB, eta=0.3)
    for name in scenarios:
        big, subs = _long_windows(name)
        for lo, hi in LONG_GROUPS:
            out = {m: Runs.empty() for m in METHODS}
            crlb_sum = {m: np.zeros(2) for m in METHODS}
            err_sum = {m: np.zeros(2) for m in METHODS}
            seps = []
            for k in range(lo, hi):
                sub = subs[k]
                seps.append(float(np.mean(np.linalg.norm(big.pose.apply(sub.p2_m) - sub.p1_m, axis=1))))
                bounds = {m: crlb(big.pose, sub.p1_m, sub.p2_m, noise, m != "sdr_toa") for m in METHODS}
                rng = np.random.default_rng(600 + k)
                for _ in range(draws):
                    w = simulate(sub, noise, rng)
                    for m in METHODS:
                        rr = out[m]
                        _record(rr, sub, m, _toa_only(w) if m == "sdr_toa" else w, noise)
                        b = bounds[m]
                        if rr.status[-1] == "ok" and np.isfinite(b.rmse_phi_rad) and np.isfinite(b.rmse_t_m):
                            crlb_sum[m] += (b.rmse_phi_rad**2, b.rmse_t_m**2)
                            err_sum[m] += (rr.err_phi[-1] ** 2, rr.err_t[-1] ** 2)
            for m, rr in out.items():
                nees = np.asarray(rr.nees)
                mean = f"{nees.mean():.2f}" if nees.size else "-"
                p95 = f"{np.percentile(nees, 95):.1f}" if nees.size else "-"
                ratio = np.sqrt(err_sum[m] / crlb_sum[m]) if crlb_sum[m][0] > 0 else (np.nan, np.nan)
                print(f"| {name} | {lo}-{hi - 1} | {min(seps):.0f}-{max(seps):.0f} | {m} | {100 * rr.frac('ok'):.0f} | "
                      f"{100 * rr.frac('ambiguous'):.0f} | {100 * rr.frac('unobservable'):.0f} | {mean} | {p95} | "
                      f"{ratio[0]:.3f} | {ratio[1]:.3f} |", flush=True)


def table_flags(runs: int) -> None:
    print("\n## Flags (sigma = 0.1 m, eta = 0.3, N = 25)\n")
    print("| case | method | flagged % |")
    print("|---|---|---|")
    noise = NoiseModel.from_db(LEVEL_DB, eta=0.3)
    cells = _cell("s1", noise, runs, seed=300)
    for m, rr in cells.items():
        print(f"| s1 unobservable | {m} | {100 * rr.frac('unobservable'):.1f} |", flush=True)
    rr = _cell("s4", noise, runs, seed=301, methods=("sdr_toa",))["sdr_toa"]
    print(f"| s4 TOA-only ambiguous | sdr_toa | {100 * rr.frac('ambiguous'):.1f} |", flush=True)


def table_latency(runs: int) -> None:
    print("\n## Latency, N = 25, s3, sigma = 0.1 m, eta = 0.3 (median over runs, this machine)\n")
    print("| method | raw SDR `sdr.estimate` (ms) | solve_window refine=True (ms) | ratio | fast path % |")
    print("|---|---|---|---|---|")
    noise = NoiseModel.from_db(LEVEL_DB, eta=0.3)
    sc = make_scenario("s3", n_samples=N_SAMPLES)
    rng = np.random.default_rng(400)
    wins = [simulate(sc, noise, rng) for _ in range(runs)]
    for m in METHODS:
        ws = [_toa_only(w) if m == "sdr_toa" else w for w in wins]
        solve_window(m, ws[0], noise)  # warm caches
        base, full, fast = [], [], []
        for w in ws:
            if m != JOINT_METHOD:
                t0 = time.perf_counter()
                estimate(m, w, noise)
                base.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            r = solve_window(m, w, noise)
            full.append(time.perf_counter() - t0)
            fast.append(r.path == "certified")
        b = 1e3 * np.median(base) if base else float("nan")
        f = 1e3 * np.median(full)
        print(f"| {m} | {b:.2f} | {f:.2f} | {f / b:.2f} | {100 * np.mean(fast):.0f} |", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200, help="Monte Carlo runs per cell (efficiency, flags)")
    ap.add_argument("--sweep-runs", type=int, default=100, help="runs per eta in the joint vs TOA sweep")
    ap.add_argument("--latency-runs", type=int, default=50)
    ap.add_argument("--longrun-draws", type=int, default=20, help="draws per window index in the long-run table")
    ap.add_argument("--only", choices=["efficiency", "eta", "flags", "latency", "laplace", "longrun"], default=None)
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    if a.only in (None, "latency"):
        table_latency(a.latency_runs)
    if a.only in (None, "flags"):
        table_flags(a.runs)
    if a.only in (None, "efficiency"):
        table_efficiency(a.runs)
    if a.only in (None, "eta"):
        table_eta(a.sweep_runs)
    if a.only in (None, "laplace"):
        table_laplace(a.runs, a.sweep_runs)
    if a.only in (None, "longrun"):
        table_longrun(a.longrun_draws)
    print(f"\n(total {time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
