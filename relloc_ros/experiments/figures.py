"""The paper's experiments (Figures 2-5): Monte Carlo sweeps, PNG figures and CSV tables.

Usage::

    python -m relloc_ros.experiments {fig2,fig3,fig4,fig5,all} --out DIR [--runs 1000] [--jobs N] ...
    ros2 run relloc_ros experiments all --out DIR

Metric (docs/design.md): RMSE is the RMS over runs of the error vector's norm,
``|phi_hat - phi|`` (rad) and ``|t_hat - t|`` (m); the CRLB curves are the square
roots of the traces of the rotation / translation blocks of the bound at the
truth. A singular Fisher information (s1) gives an infinite bound, which is left
off the plots and written as ``inf`` in the CSV.

CSV columns: :data:`SWEEP_COLUMNS` (Fig. 3 and 4; one row per estimator cell,
``kind="estimator"``, and per bound, ``kind="crlb"`` with ``method`` ``crlb_toa``
or ``crlb_toa_aoa`` and ``runs = 0``), :data:`FIG2_COLUMNS`, :data:`FIG5_COLUMNS`.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from relloc_ros.core.crlb import crlb
from relloc_ros.core.errors import RellocError
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import hat
from relloc_ros.estimation.lifting import SOLVERS
from relloc_ros.estimation.sdr import METHODS as SDR_METHODS
from relloc_ros.experiments.montecarlo import (
    Cell,
    CellResult,
    MonteCarlo,
    MonteCarloError,
    available_methods,
    check_methods,
    uses_bearings,
)
from relloc_ros.sim.scenario import TRAJECTORIES, make_scenario

__all__ = [
    "ExperimentError",
    "Settings",
    "FigureOutput",
    "SWEEP_COLUMNS",
    "FIG2_COLUMNS",
    "FIG5_COLUMNS",
    "fig2",
    "fig3",
    "fig4",
    "fig5",
    "read_csv",
    "main",
]

FIGURES = ("fig2", "fig3", "fig4", "fig5")
DEFAULT_LEVELS_DB = (-40.0, -30.0, -20.0, -10.0, 0.0, 10.0)
DEFAULT_ETAS = (0.1, 0.3, 1.0, 2.0, 5.0, 8.0, 10.0, 15.0, 20.0)
DEFAULT_TRAJECTORIES = ("s1", "s2", "s3", "s4")
FIG2_SAMPLES = 50
MIN_SAMPLES = 6
METHOD_LABELS = {"sdr_toa_raw": "SDR-TOA-RAW", "sdr_toa": "SDR-TOA", "sdr_toa_aoa": "SDR-TOA-AOA"}
CRLB_METHODS = ("crlb_toa", "crlb_toa_aoa")

SWEEP_COLUMNS = (
    "figure", "trajectory", "kind", "method", "variant", "solver", "level_db", "range_std_m", "eta", "mu", "d_ref_m",
    "n_samples", "runs", "failures", "rmse_phi_rad", "rmse_t_m", "rmse_angle_rad", "median_phi_rad",
    "median_t_m", "mean_solve_ms",
)  # fmt: skip
FIG2_COLUMNS = ("trajectory", "uav", "index", "stamp_s", "x_m", "y_m", "z_m")
FIG5_COLUMNS = (
    "trajectory", "n_samples", "level_db", "range_std_m", "eta", "mu", "d_ref_m",
    "crlb_toa_phi_rad", "crlb_toa_t_m", "crlb_toa_aoa_phi_rad", "crlb_toa_aoa_t_m",
)  # fmt: skip


class ExperimentError(RellocError, ValueError):
    """A bad experiment setting (names the offending value)."""


@dataclass(frozen=True)
class Settings:
    """Everything the figures depend on (the CLI options)."""

    out: Path = Path("experiments_out")
    runs: int = 1000
    seed: int = 0
    jobs: int = 1
    methods: tuple[str, ...] = SDR_METHODS
    samples: int = 25
    trajectories: tuple[str, ...] = DEFAULT_TRAJECTORIES
    levels_db: tuple[float, ...] = DEFAULT_LEVELS_DB
    etas: tuple[float, ...] = DEFAULT_ETAS
    eta: float = 0.3
    mu: float = 0.0
    d_ref_m: float = 1.0
    fig4_level_db: float = -20.0
    fig5_level_db: float = -20.0
    n_min: int = 25
    n_max: int = 50
    paper_faithful: bool = False
    solver: str = "dense"
    cache: bool = True
    quiet: bool = False
    chunk_runs: int = 50

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))
        if self.runs < 1:
            raise ExperimentError(f"runs must be >= 1, got {self.runs}")
        if self.jobs < 1:
            raise ExperimentError(f"jobs must be >= 1, got {self.jobs}")
        if self.chunk_runs < 1:
            raise ExperimentError(f"chunk must be >= 1, got {self.chunk_runs}")
        for t in self.trajectories:
            if t not in TRAJECTORIES:
                raise ExperimentError(f"unknown trajectory {t!r}; choose from {sorted(TRAJECTORIES)}")
        if not self.trajectories:
            raise ExperimentError("no trajectories given")
        try:
            check_methods(self.methods)
        except MonteCarloError as exc:
            raise ExperimentError(str(exc)) from exc
        if not self.methods:
            raise ExperimentError("no methods given")
        if self.solver not in SOLVERS:
            raise ExperimentError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        if not MIN_SAMPLES <= self.samples:
            raise ExperimentError(f"samples must be >= {MIN_SAMPLES}, got {self.samples}")
        if not MIN_SAMPLES <= self.n_min <= self.n_max:
            raise ExperimentError(f"need {MIN_SAMPLES} <= n_min <= n_max, got {self.n_min}..{self.n_max}")
        for name in ("eta", "mu", "d_ref_m", "fig4_level_db", "fig5_level_db"):
            if not math.isfinite(getattr(self, name)):
                raise ExperimentError(f"{name} must be finite, got {getattr(self, name)}")
        if self.eta <= 0 or any(not (e > 0 and math.isfinite(e)) for e in self.etas):
            raise ExperimentError(f"eta values must be finite and > 0, got {self.eta} and {self.etas}")
        if not self.levels_db or not self.etas:
            raise ExperimentError(f"need at least one noise level and one eta, got {self.levels_db} and {self.etas}")
        if any(not math.isfinite(v) for v in self.levels_db):
            raise ExperimentError(f"noise levels must be finite, got {self.levels_db}")
        try:
            NoiseModel.from_db(0.0, mu=self.mu, d_ref_m=self.d_ref_m, eta=self.eta)
        except ValueError as exc:
            raise ExperimentError(str(exc)) from exc

    @property
    def variant(self) -> str:
        """``"paper"`` (paper constraints, no polish) or ``"ours"``."""
        return "paper" if self.paper_faithful else "ours"

    @property
    def label(self) -> str:
        """The variant for titles, with the SDP solver when it is not the default."""
        return self.variant if self.solver == "dense" else f"{self.variant}, {self.solver} SDP"

    def noise(self, level_db: float, eta: float | None = None) -> NoiseModel:
        """Noise model at a level (dB) and eta (default ``self.eta``)."""
        return NoiseModel.from_db(level_db, mu=self.mu, d_ref_m=self.d_ref_m, eta=self.eta if eta is None else eta)

    def cell(self, trajectory: str, method: str, level_db: float, eta: float | None = None) -> Cell:
        """The Monte Carlo cell of a setting."""
        return Cell(trajectory, method, level_db, self.eta if eta is None else eta, self.mu, self.d_ref_m,
                    self.samples, self.runs, self.seed, self.variant, self.solver)

    def monte_carlo(self) -> MonteCarlo:
        """A driver on ``<out>/cache`` (or without cache)."""
        cache_dir = self.out / "cache" if self.cache else None
        return MonteCarlo(cache_dir, self.jobs, self.chunk_runs, progress=not self.quiet)


@dataclass
class FigureOutput:
    """What a figure command wrote."""

    name: str
    png: Path
    csv: Path
    rows: list[dict]
    n_solves: int = 0
    n_cached: int = 0
    wall_s: float = 0.0
    extra: list[Path] = field(default_factory=list)


# ------------------------------------------------------------------ csv
def _fmt(v: object) -> str:
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    return "" if v is None else str(v)


def _write_csv(path: Path, columns: Sequence[str], rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(columns))
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k)) for k in columns})


def read_csv(path: Path | str) -> list[dict]:
    """Rows of a CSV written here, numbers parsed to float where possible."""
    out = []
    with Path(path).open(newline="") as f:
        for r in csv.DictReader(f):
            row = {}
            for k, v in r.items():
                try:
                    row[k] = float(v)
                except ValueError:
                    row[k] = v
            out.append(row)
    return out


# ------------------------------------------------------------------ rows
def _estimator_row(figure: str, res: CellResult) -> dict:
    c = res.cell
    ok = np.isfinite(res.err_phi_rad)
    return {
        "figure": figure, "trajectory": c.trajectory, "kind": "estimator", "method": c.method, "variant": c.variant,
        "solver": c.solver, "level_db": c.level_db, "range_std_m": math.sqrt(c.noise.kappa_m2), "eta": c.eta,
        "mu": c.mu, "d_ref_m": c.d_ref_m, "n_samples": c.n_samples, "runs": c.runs, "failures": res.failures,
        "rmse_phi_rad": res.rmse_phi_rad, "rmse_t_m": res.rmse_t_m, "rmse_angle_rad": res.rmse_angle_rad,
        "median_phi_rad": float(np.median(res.err_phi_rad[ok])) if ok.any() else math.nan,
        "median_t_m": float(np.median(res.err_t_m[ok])) if ok.any() else math.nan,
        "mean_solve_ms": float(np.mean(res.solve_time_s) * 1e3),
    }  # fmt: skip


def _crlb_values(s: Settings, trajectory: str, level_db: float, eta: float, n: int, bearings: bool):
    sc = make_scenario(trajectory, n_samples=max(FIG2_SAMPLES, n))
    b = crlb(sc.pose, sc.p1_m[:n], sc.p2_m[:n], s.noise(level_db, eta), with_bearings=bearings)
    return b.rmse_phi_rad, b.rmse_t_m


def _crlb_rows(figure: str, s: Settings, trajectory: str, level_db: float, eta: float) -> list[dict]:
    rows = []
    for method in CRLB_METHODS:
        bearings = method == "crlb_toa_aoa"
        phi, t = _crlb_values(s, trajectory, level_db, eta, s.samples, bearings)
        rows.append({
            "figure": figure, "trajectory": trajectory, "kind": "crlb", "method": method, "variant": "",
            "solver": "", "level_db": float(level_db), "range_std_m": math.sqrt(s.noise(level_db).kappa_m2),
            "eta": float(eta) if bearings else None, "mu": s.mu, "d_ref_m": s.d_ref_m, "n_samples": s.samples,
            "runs": 0, "failures": 0, "rmse_phi_rad": phi, "rmse_t_m": t, "rmse_angle_rad": math.nan,
            "median_phi_rad": math.nan, "median_t_m": math.nan, "mean_solve_ms": math.nan,
        })  # fmt: skip
    return rows


# ------------------------------------------------------------------ plotting
def _figure(size_in: tuple[float, float]):
    """A matplotlib Figure without pyplot (Agg canvas at savefig, no global state)."""
    from matplotlib.figure import Figure

    return Figure(figsize=size_in, dpi=80, layout="constrained")


def _save_png(fig, path: Path, colors: int = 128) -> None:
    """Write a small PNG: Agg render, then an adaptive palette (about 4x smaller than RGBA line art)."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    buf.seek(0)
    with Image.open(buf) as im:
        im.convert("RGB").quantize(colors=colors).save(path, format="PNG", optimize=True)


def _finite(y: Sequence[float]) -> np.ndarray:
    a = np.asarray(y, float)
    return np.where(np.isfinite(a) & (a > 0), a, np.nan)


def _plot_metric(ax, rows: list[dict], xkey: str, ykey: str, trajectory: str, xs: Sequence[float]) -> None:
    styles = {"crlb_toa": ("k", "--"), "crlb_toa_aoa": ("k", ":")}
    methods = list(dict.fromkeys(r["method"] for r in rows if r["trajectory"] == trajectory))
    clipped = []
    for m in methods:
        sel = [r for r in rows if r["trajectory"] == trajectory and r["method"] == m]
        if len(sel) == 1 and len(xs) > 1:
            # a value that does not depend on x (TOA in Fig. 4) is drawn flat over the x range
            sel = [dict(sel[0], **{xkey: x}) for x in xs]
        x = np.array([float(r[xkey]) for r in sel])
        y = _finite([r[ykey] for r in sel])
        order = np.argsort(x)
        label = METHOD_LABELS.get(m, m.upper().replace("_", "-")) if m not in styles else m.upper().replace("_", "-")
        if np.all(np.isnan(y)):
            clipped.append(label)
            continue
        if m in styles:
            color, ls = styles[m]
            ax.plot(x[order], y[order], color=color, linestyle=ls, label=label)
        else:
            ax.plot(x[order], y[order], marker="o", markersize=3, label=label)
    if clipped:
        ax.text(0.02, 0.02, "inf (unobservable), not drawn: " + ", ".join(clipped), transform=ax.transAxes,
                fontsize=7, va="bottom")
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)


def _sweep_figure(rows: list[dict], trajectories: Sequence[str], xkey: str, xlabel: str, xs: Sequence[float],
                  logx: bool, title: str, path: Path) -> None:
    n = len(trajectories)
    fig = _figure((9.0, 2.6 * n + 0.6))
    axes = fig.subplots(n, 2, squeeze=False)
    letters = "abcdefghijklmnopqrstuvwxyz"
    for i, tr in enumerate(trajectories):
        for j, (ykey, ylabel) in enumerate((("rmse_phi_rad", "RMSE(phi) (rad)"), ("rmse_t_m", "RMSE(t) (m)"))):
            ax = axes[i, j]
            _plot_metric(ax, rows, xkey, ykey, tr, xs)
            if logx:
                ax.set_xscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylabel(ylabel)
            ax.set_title(f"({letters[(2 * i + j) % 26]}) {tr}", fontsize=9)
    _figure_legend(fig, axes.ravel())
    fig.suptitle(title, fontsize=10)
    _save_png(fig, path)


def _figure_legend(fig, axes) -> None:
    """One legend for the whole figure, every label once."""
    seen: dict[str, object] = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            seen.setdefault(lab, h)
    if seen:
        fig.legend(list(seen.values()), list(seen), loc="outside lower center", ncol=min(len(seen), 6), fontsize=8)


# ------------------------------------------------------------------ figures
def fig2(s: Settings) -> FigureOutput:
    """Fig. 2: the trajectory pairs in 3-D (global frame; start circles, end stars)."""
    t0 = time.perf_counter()
    rows = []
    n = len(s.trajectories)
    fig = _figure((3.6 * n, 3.8))
    for i, tr in enumerate(s.trajectories):
        sc = make_scenario(tr, n_samples=max(FIG2_SAMPLES, s.samples))
        ax = fig.add_subplot(1, n, i + 1, projection="3d")
        for uav, p, color in (("uav1", sc.p1_m, "tab:blue"), ("uav2", sc.p2_global_m, "tab:red")):
            ax.plot(p[:, 0], p[:, 1], p[:, 2], color=color, label=uav.upper().replace("UAV", "UAV "))
            ax.scatter(*p[0], marker="o", s=30, color=color)
            ax.scatter(*p[-1], marker="*", s=80, color=color)
            for k, (stamp, xyz) in enumerate(zip(sc.stamps_s, p, strict=True)):
                rows.append({"trajectory": tr, "uav": uav, "index": k, "stamp_s": float(stamp),
                             "x_m": float(xyz[0]), "y_m": float(xyz[1]), "z_m": float(xyz[2])})
        ax.set_xlabel("x (m)", fontsize=8)
        ax.set_ylabel("y (m)", fontsize=8)
        ax.set_zlabel("z (m)", fontsize=8)
        ax.tick_params(labelsize=6)
        ax.set_title(tr + (" (degenerate)" if sc.degenerate else ""), fontsize=9)
        if i == 0:
            ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(f"Fig. 2: trajectories, {FIG2_SAMPLES} samples at 5 Hz (o start, * end), global frame", fontsize=10)
    s.out.mkdir(parents=True, exist_ok=True)
    png, csv_path = s.out / "fig2.png", s.out / "fig2.csv"
    _save_png(fig, png)
    _write_csv(csv_path, FIG2_COLUMNS, rows)
    return FigureOutput("fig2", png, csv_path, rows, wall_s=time.perf_counter() - t0)


def _run_cells(s: Settings, cells: list[Cell]) -> tuple[dict[Cell, CellResult], MonteCarlo]:
    mc = s.monte_carlo()
    return mc.run(cells), mc


def _sweep_output(name: str, s: Settings, rows: list[dict], axis: tuple, title: str, summary_md: str,
                  mc: MonteCarlo, t0: float) -> FigureOutput:
    """Write a sweep figure's PNG, CSV and Markdown summary; ``axis`` = (x key, x label, x values, log x)."""
    s.out.mkdir(parents=True, exist_ok=True)
    png, csv_path, summary = s.out / f"{name}.png", s.out / f"{name}.csv", s.out / f"{name}_summary.md"
    xkey, xlabel, xs, logx = axis
    _sweep_figure(rows, s.trajectories, xkey, xlabel, xs, logx, title, png)
    _write_csv(csv_path, SWEEP_COLUMNS, rows)
    summary.write_text(summary_md)
    return FigureOutput(name, png, csv_path, rows, mc.n_solves, mc.n_cached, time.perf_counter() - t0, [summary])


def fig3(s: Settings) -> FigureOutput:
    """Fig. 3: RMSE(phi), RMSE(t) against the noise level, per trajectory, with both CRLBs."""
    t0 = time.perf_counter()
    cells = [s.cell(tr, m, lv) for tr in s.trajectories for lv in s.levels_db for m in s.methods]
    results, mc = _run_cells(s, cells)
    rows = [_estimator_row("fig3", results[c]) for c in cells]
    for tr in s.trajectories:
        for lv in s.levels_db:
            rows += _crlb_rows("fig3", s, tr, lv, s.eta)
    title = (f"Fig. 3: RMSE vs noise level (kappa = 10^(L/10) m^2, mu = {s.mu:g}), eta = {s.eta:g}, "
             f"N = {s.samples}, {s.runs} runs, {s.label}")
    return _sweep_output("fig3", s, rows, ("level_db", "noise level L (dB)", s.levels_db, False), title,
                         fig3_summary(rows, s), mc, t0)


def _fig4_methods(methods: Sequence[str]) -> list[str]:
    """Fig. 4 compares TOA and TOA-AOA: every selected method except the RAW baseline (unless it is alone)."""
    chosen = [m for m in methods if m != "sdr_toa_raw"]
    return chosen or list(methods)


def fig4(s: Settings) -> FigureOutput:
    """Fig. 4: RMSE against eta at a fixed noise level, TOA vs TOA-AOA, with both CRLBs."""
    t0 = time.perf_counter()
    lv = s.fig4_level_db
    cells = []
    for tr in s.trajectories:
        for m in _fig4_methods(s.methods):
            etas = s.etas if uses_bearings(m) else s.etas[:1]  # TOA cells do not depend on eta
            cells += [s.cell(tr, m, lv, eta) for eta in etas]
    results, mc = _run_cells(s, list(dict.fromkeys(cells)))
    rows = [_estimator_row("fig4", results[c]) for c in dict.fromkeys(cells)]
    for tr in s.trajectories:
        for eta in s.etas:
            for r in _crlb_rows("fig4", s, tr, lv, eta):
                if r["method"] == "crlb_toa_aoa" or eta == s.etas[0]:
                    rows.append(r)
    title = (f"Fig. 4: RMSE vs eta (sigma_q = eta sigma_d) at {lv:+g} dB, N = {s.samples}, {s.runs} runs, "
             f"{s.label}; TOA does not depend on eta (flat)")
    return _sweep_output("fig4", s, rows, ("eta", "eta (rad/m)", s.etas, True), title, fig4_summary(rows, s), mc, t0)


def fig5(s: Settings) -> FigureOutput:
    """Fig. 5: CRLB (TOA and TOA-AOA) against the number of samples N (no Monte Carlo)."""
    t0 = time.perf_counter()
    lv = s.fig5_level_db
    ns = list(range(s.n_min, s.n_max + 1))
    rows = []
    for tr in s.trajectories:
        for n in ns:
            toa = _crlb_values(s, tr, lv, s.eta, n, False)
            aoa = _crlb_values(s, tr, lv, s.eta, n, True)
            rows.append({"trajectory": tr, "n_samples": n, "level_db": lv,
                         "range_std_m": math.sqrt(s.noise(lv).kappa_m2), "eta": s.eta, "mu": s.mu,
                         "d_ref_m": s.d_ref_m, "crlb_toa_phi_rad": toa[0], "crlb_toa_t_m": toa[1],
                         "crlb_toa_aoa_phi_rad": aoa[0], "crlb_toa_aoa_t_m": aoa[1]})
    fig = _figure((9.0, 3.8))
    axes = fig.subplots(1, 2, squeeze=False)[0]
    colors = dict(zip(DEFAULT_TRAJECTORIES, ("tab:gray", "tab:blue", "tab:green", "tab:red"), strict=True))
    clipped = []
    for j, (what, ylabel) in enumerate((("phi_rad", "sqrt CRLB(phi) (rad)"), ("t_m", "sqrt CRLB(t) (m)"))):
        ax = axes[j]
        for tr in s.trajectories:
            sel = [r for r in rows if r["trajectory"] == tr]
            for kind, ls in (("toa", "--"), ("toa_aoa", "-")):
                y = _finite([r[f"crlb_{kind}_{what}"] for r in sel])
                if np.all(np.isnan(y)):
                    clipped.append(f"{tr} {kind.upper().replace('_', '-')}")
                    continue
                ax.plot(ns, y, linestyle=ls, color=colors.get(tr), label=f"{tr} {kind.upper().replace('_', '-')}")
        ax.set_yscale("log")
        ax.set_xlabel("number of samples N")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    if clipped:
        axes[1].text(0.02, 0.02, "inf (unobservable), not drawn: " + ", ".join(sorted(set(clipped))),
                     transform=axes[1].transAxes, fontsize=7)
    fig.suptitle(f"Fig. 5: CRLB vs N at {lv:+g} dB (sigma_d = {math.sqrt(s.noise(lv).kappa_m2):g} m), "
                 f"eta = {s.eta:g}", fontsize=10)
    s.out.mkdir(parents=True, exist_ok=True)
    png, csv_path = s.out / "fig5.png", s.out / "fig5.csv"
    _save_png(fig, png)
    _write_csv(csv_path, FIG5_COLUMNS, rows)
    return FigureOutput("fig5", png, csv_path, rows, wall_s=time.perf_counter() - t0)


# ------------------------------------------------------------------ summaries
def _pick(rows: list[dict], **kw) -> dict | None:
    for r in rows:
        if all(r.get(k) == v for k, v in kw.items()):
            return r
    return None


def _num(v: object, digits: int = 3) -> str:
    if not isinstance(v, float) or math.isnan(v):
        return "-"
    return "inf" if math.isinf(v) else f"{v:.{digits}g}"


PAPER_MINUS20 = {  # Section 5.2: TOA -> TOA-AOA at -20 dB, N = 25
    "s2": {"phi": (0.085, 0.026), "t": (0.019, 0.017)},
    "s3": {"phi": (0.12, 0.031), "t": (0.045, 0.032)},
}


def fig3_summary(rows: list[dict], s: Settings, level_db: float = -20.0) -> str:
    """Markdown: the paper's -20 dB numbers vs ours vs the CRLB, and the trajectory ranking."""
    lines = [f"# Fig. 3 at {level_db:+g} dB, N = {s.samples}, eta = {s.eta:g}, {s.runs} runs ({s.label})", "",
             "| traj | quantity | paper TOA -> TOA-AOA | ours " + " / ".join(s.methods) +
             " | CRLB TOA -> TOA-AOA |", "|---|---|---|---|---|"]
    for tr in s.trajectories:
        for q, key, unit in (("phi", "rmse_phi_rad", "rad"), ("t", "rmse_t_m", "m")):
            paper = PAPER_MINUS20.get(tr, {}).get(q)
            ptxt = f"{paper[0]} -> {paper[1]} {unit}" if paper else "-"
            ours = [_pick(rows, trajectory=tr, method=m, level_db=level_db, kind="estimator") for m in s.methods]
            otxt = " / ".join(_num(o[key]) if o else "-" for o in ours)
            bt = _pick(rows, trajectory=tr, method="crlb_toa", level_db=level_db)
            ba = _pick(rows, trajectory=tr, method="crlb_toa_aoa", level_db=level_db)
            btxt = f"{_num(bt[key]) if bt else '-'} -> {_num(ba[key]) if ba else '-'}"
            lines.append(f"| {tr} | RMSE({q}) ({unit}) | {ptxt} | {otxt} | {btxt} |")
    lines += ["", "Ranking by RMSE(phi) at this level (best first):", ""]
    for m in s.methods:
        vals = [(r["rmse_phi_rad"], tr) for tr in s.trajectories
                if (r := _pick(rows, trajectory=tr, method=m, level_db=level_db, kind="estimator"))]
        lines.append(f"- {m}: " + ", ".join(f"{tr} {_num(v)}" for v, tr in sorted(vals, key=lambda p: p[0])))
    lines += ["", "Medians of the error norms at this level (robust to outliers), " + " / ".join(s.methods) + ":", ""]
    for tr in s.trajectories:
        ours = [_pick(rows, trajectory=tr, method=m, level_db=level_db, kind="estimator") for m in s.methods]
        lines.append(f"- {tr}: phi " + " / ".join(_num(o["median_phi_rad"]) if o else "-" for o in ours)
                     + " rad; t " + " / ".join(_num(o["median_t_m"]) if o else "-" for o in ours) + " m")
    lines += lever_arm_lines(s, level_db)
    fails = sum(int(r["failures"]) for r in rows if r["kind"] == "estimator")
    lines += ["", f"Failed estimates over the whole sweep: {fails}."]
    return "\n".join(lines) + "\n"


def centroid_bound_m(s: Settings, trajectory: str, level_db: float, bearings: bool) -> tuple[float, float]:
    """``(|c| (m), sqrt trace CRLB (m))`` of UAV 2's global position at its local window centroid ``c``.

    ``R c + t`` is what the ranges pin down; ``t`` alone (UAV 2's local origin)
    adds the lever arm ``|c| x`` the rotation error.
    """
    sc = make_scenario(trajectory, n_samples=max(FIG2_SAMPLES, s.samples))
    p1, p2 = sc.p1_m[: s.samples], sc.p2_m[: s.samples]
    c = p2.mean(axis=0)
    b = crlb(sc.pose, p1, p2, s.noise(level_db), with_bearings=bearings)
    if not b.observable:
        return float(np.linalg.norm(c)), math.inf
    J = np.hstack([-hat(sc.pose.R @ c), np.eye(3)])  # d(R c + t) over (dtheta_left, dt)
    return float(np.linalg.norm(c)), float(np.sqrt(np.trace(J @ b.cov_left @ J.T)))


def known_rotation_bound_m(s: Settings, trajectory: str, level_db: float, bearings: bool) -> float:
    """sqrt trace of the translation CRLB if the rotation were known exactly (``F_tt^-1``): a floor for RMSE(t)."""
    sc = make_scenario(trajectory, n_samples=max(FIG2_SAMPLES, s.samples))
    b = crlb(sc.pose, sc.p1_m[: s.samples], sc.p2_m[: s.samples], s.noise(level_db), with_bearings=bearings)
    f_tt = b.fisher[3:, 3:]
    if np.linalg.matrix_rank(f_tt) < 3:
        return math.inf
    return float(np.sqrt(np.trace(np.linalg.inv(f_tt))))


def lever_arm_lines(s: Settings, level_db: float) -> list[str]:
    """Markdown table: translation bound at UAV 2's local origin vs at its window centroid."""
    lines = ["", "Translation bound at UAV 2's local origin (t) and at its window centroid (R c + t):", "",
             "| traj | centroid distance from local origin (m) | CRLB t TOA -> TOA-AOA (m) | "
             "CRLB R c + t TOA -> TOA-AOA (m) | CRLB t with R known TOA -> TOA-AOA (m) |", "|---|---|---|---|---|"]
    for tr in s.trajectories:
        c_m, toa = centroid_bound_m(s, tr, level_db, False)
        _, aoa = centroid_bound_m(s, tr, level_db, True)
        t_toa = _crlb_values(s, tr, level_db, s.eta, s.samples, False)[1]
        t_aoa = _crlb_values(s, tr, level_db, s.eta, s.samples, True)[1]
        k_toa = known_rotation_bound_m(s, tr, level_db, False)
        k_aoa = known_rotation_bound_m(s, tr, level_db, True)
        lines.append(f"| {tr} | {c_m:.1f} | {_num(t_toa)} -> {_num(t_aoa)} | {_num(toa)} -> {_num(aoa)} | "
                     f"{_num(k_toa)} -> {_num(k_aoa)} |")
    return lines


def fig4_summary(rows: list[dict], s: Settings) -> str:
    """Markdown: per trajectory, the smallest eta where TOA-AOA is worse than TOA."""
    lines = [f"# Fig. 4 at {s.fig4_level_db:+g} dB, N = {s.samples}, {s.runs} runs ({s.label})", "",
             "| traj | TOA method | TOA-AOA method | first eta with TOA-AOA RMSE(phi) > TOA | same for RMSE(t) |",
             "|---|---|---|---|---|"]
    toa = [m for m in _fig4_methods(s.methods) if not uses_bearings(m)]
    aoa = [m for m in _fig4_methods(s.methods) if uses_bearings(m)]
    for tr in s.trajectories:
        for mt in toa:
            base = _pick(rows, trajectory=tr, method=mt, kind="estimator")
            for ma in aoa:
                sel = sorted((r for r in rows if r["trajectory"] == tr and r["method"] == ma), key=lambda r: r["eta"])
                cross = []
                for key in ("rmse_phi_rad", "rmse_t_m"):
                    hit = next((r["eta"] for r in sel if base and r[key] > base[key]), None)
                    cross.append(_num(hit) if hit is not None else "none")
                lines.append(f"| {tr} | {mt} | {ma} | {cross[0]} | {cross[1]} |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ CLI
def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from exc


def _names(text: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in text.split(",") if v.strip())


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser (one subcommand per figure, and ``all``)."""
    common = argparse.ArgumentParser(add_help=False)
    d = Settings()
    common.add_argument("--out", type=Path, default=d.out, help="output folder (PNG, CSV, cache/)")
    common.add_argument("--runs", type=int, default=d.runs, help="Monte Carlo runs per cell")
    common.add_argument("--seed", type=int, default=d.seed)
    common.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes")
    common.add_argument("--methods", type=_names, default=d.methods,
                        help=f"comma-separated, from {','.join(available_methods())}")
    common.add_argument("--samples", type=int, default=d.samples, help="N, samples per window (Fig. 3, 4)")
    common.add_argument("--trajectories", type=_names, default=d.trajectories)
    common.add_argument("--levels", type=_floats, default=d.levels_db, help="dB, Fig. 3; --levels=-40,-20 (with =)")
    common.add_argument("--etas", type=_floats, default=d.etas, help="eta values, Fig. 4")
    common.add_argument("--eta", type=float, default=d.eta, help="bearing/range std ratio (rad/m), Fig. 3, 5")
    common.add_argument("--mu", type=float, default=d.mu, help="range variance exponent in distance")
    common.add_argument("--d-ref", type=float, default=d.d_ref_m, help="reference distance (m)")
    common.add_argument("--fig4-level", type=float, default=d.fig4_level_db, help="noise level (dB) of Fig. 4")
    common.add_argument("--fig5-level", type=float, default=d.fig5_level_db, help="noise level (dB) of Fig. 5")
    common.add_argument("--n-min", type=int, default=d.n_min, help="smallest N of Fig. 5")
    common.add_argument("--n-max", type=int, default=d.n_max, help="largest N of Fig. 5")
    common.add_argument("--paper-faithful", action="store_true", help="paper's constraints, no Gauss-Newton polish")
    common.add_argument("--solver", choices=SOLVERS, default=d.solver,
                        help="SDP back end of the SDR methods (clarabel: the reference solver)")
    common.add_argument("--no-cache", action="store_true", help="do not read or write <out>/cache")
    common.add_argument("--chunk", type=int, default=d.chunk_runs, help="runs per parallel task")
    common.add_argument("--quiet", action="store_true", help="no progress bar")
    ap = argparse.ArgumentParser(prog="experiments", description="The paper's experiments (Figures 2-5).")
    sub = ap.add_subparsers(dest="figure", required=True)
    for name, text in (("fig2", "trajectories in 3-D"), ("fig3", "RMSE vs noise level"), ("fig4", "RMSE vs eta"),
                       ("fig5", "CRLB vs N"), ("all", "every figure")):
        sub.add_parser(name, parents=[common], help=text)
    return ap


def settings_from_args(a: argparse.Namespace) -> Settings:
    """Settings from parsed arguments (raises :class:`ExperimentError`)."""
    return Settings(out=a.out, runs=a.runs, seed=a.seed, jobs=a.jobs, methods=a.methods, samples=a.samples,
                    trajectories=a.trajectories, levels_db=a.levels, etas=a.etas, eta=a.eta, mu=a.mu,
                    d_ref_m=a.d_ref, fig4_level_db=a.fig4_level, fig5_level_db=a.fig5_level, n_min=a.n_min,
                    n_max=a.n_max, paper_faithful=a.paper_faithful, solver=a.solver, cache=not a.no_cache,
                    quiet=a.quiet, chunk_runs=a.chunk)


RUNNERS = {"fig2": fig2, "fig3": fig3, "fig4": fig4, "fig5": fig5}


def run(figure: str, s: Settings) -> list[FigureOutput]:
    """Run one figure or ``"all"``."""
    names = FIGURES if figure == "all" else (figure,)
    return [RUNNERS[n](s) for n in names]


def main(argv: list[str] | None = None) -> int:
    """Entry point (console script ``experiments``)."""
    ap = build_parser()
    a = ap.parse_args(argv)
    try:
        s = settings_from_args(a)
    except ExperimentError as exc:
        ap.error(str(exc))
    names = FIGURES if a.figure == "all" else (a.figure,)
    for name in names:
        try:
            out = RUNNERS[name](s)
        except KeyboardInterrupt:
            where = f"{s.out / 'cache'}; run the same command again to resume" if s.cache else "nowhere (--no-cache)"
            print(f"{name}: interrupted; finished cells are saved in {where}", file=sys.stderr)
            return 130
        print(f"{out.name}: {out.png} {out.csv} ({len(out.rows)} rows; {out.n_solves} estimates solved, "
              f"{out.n_cached} cells from cache; {out.wall_s:.1f} s)", file=sys.stdout, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
