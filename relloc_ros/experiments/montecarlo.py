"""Seeded, parallel, resumable Monte Carlo of the pose estimators (the engine behind ``experiments``).

A *cell* is one (trajectory, method, noise, N) combination run ``runs`` times.
Per run it stores the error norms ``|phi_hat - phi|`` (rad), ``|t_hat - t|`` (m),
the geodesic rotation error (rad) and the solve time; a failed estimate
(exception or non-finite pose) is a NaN run counted in ``failures``.

Seeding: run ``k`` of a cell draws from
``SeedSequence(seed, spawn_key=(cell_id, k))``, i.e. the ``k``-th child of the
``cell_id``-th child of ``SeedSequence(seed)``, where ``cell_id`` is a CRC-32 of
the data-generating part of the cell (trajectory, noise level, mu, d_ref, N).
Results therefore do not depend on the number of jobs, the chunking or the
order of execution, and all methods of a noise setting see the same noisy
windows (common random numbers). ``eta`` is left out of ``cell_id`` on purpose:
the range draws come first in :func:`relloc_ros.sim.scenario.simulate`, so TOA-only
methods see identical ranges for every ``eta`` and a TOA cell is shared by all
``eta`` values (its cache key drops ``eta`` too).

Cache: one ``.npz`` per cell under ``cache_dir`` holding the per-run arrays and
the JSON key (trajectory, method, noise, N, runs, seed, variant, SDP solver, and a code
version that includes a digest of the core sources, so a changed estimator or
scenario never reuses stale numbers);
a key mismatch or a corrupt file is recomputed. Files are written atomically,
so an interrupted sweep resumes from its finished cells.

Parallelism: a ``ProcessPoolExecutor`` (spawn context) over chunks of runs;
each worker process builds its own cached SDP structures. As with any spawn
pool, a script that calls :meth:`MonteCarlo.run` with ``jobs > 1`` must do so
under ``if __name__ == "__main__":``. Methods are looked up by name in
:func:`method_registry` inside the workers, so a method must be importable there.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import multiprocessing
import os
import sys
import time
import zlib
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from relloc_ros.core.errors import RellocError
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import rotation_angle_rad, so3_log
from relloc_ros.core.types import Window
from relloc_ros.estimation.lifting import SOLVERS
from relloc_ros.estimation.sdr import METHODS as SDR_METHODS
from relloc_ros.estimation.sdr import estimate
from relloc_ros.sim.scenario import Scenario, make_scenario, simulate

__all__ = [
    "CODE_VERSION",
    "MonteCarloError",
    "MethodFn",
    "Cell",
    "CellResult",
    "MonteCarlo",
    "method_registry",
    "available_methods",
    "uses_bearings",
    "run_seed",
]

#: The sub-packages whose sources can change the numbers (plots, CLI, ROS nodes and bag I/O cannot).
NUMERIC_PACKAGES = ("core", "kernels", "solvers", "estimation", "sim")


def code_files() -> list[Path]:
    """Every source file of :data:`NUMERIC_PACKAGES`, and this module."""
    pkg = Path(__file__).resolve().parents[1]
    files = [f for sub in NUMERIC_PACKAGES for f in (pkg / sub).rglob("*.py")]
    return sorted([*files, Path(__file__).resolve()])


def _code_digest() -> str:
    """SHA-1 (12 hex) of :func:`code_files`: any edit to them invalidates every cache cell."""
    pkg = Path(__file__).resolve().parents[1]
    h = hashlib.sha1()
    for f in code_files():
        h.update(str(f.relative_to(pkg)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:12]


#: Cache version: a manual tag plus the digest of the core sources.
CODE_VERSION = "mc-1-" + _code_digest()
#: ``callable(window, noise) -> (R, t_m)``.
MethodFn = Callable[[Window, NoiseModel], tuple[np.ndarray, np.ndarray]]
VARIANTS = ("ours", "paper")
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS")


class MonteCarloError(RellocError, ValueError):
    """A bad Monte Carlo parameter (unknown method, runs < 1, jobs < 1, ...)."""


# ------------------------------------------------------------------ methods
def _sdr_method(method: str, constraints: str, polish: bool, solver: str, w: Window, noise: NoiseModel):
    e = estimate(method, w, noise, constraints=constraints, polish=polish, solver=solver)
    return e.R, e.t_m


def _pipeline_method(method: str, constraints: str, w: Window, noise: NoiseModel):
    from relloc_ros.estimation.pipeline import solve_window

    r = solve_window(method, w, noise, constraints=constraints)
    return r.pose.R, r.pose.t_m


def _pipeline_methods() -> tuple[str, ...]:
    try:
        from relloc_ros.estimation.pipeline import PIPELINE_METHODS
    except ImportError:  # pragma: no cover - the pipeline is part of the core
        return ()
    return tuple(m for m in PIPELINE_METHODS if m not in SDR_METHODS)


def method_registry(variant: str = "ours", solver: str = "dense") -> dict[str, MethodFn]:
    """Estimators by name: the three SDR methods plus any extra ``pipeline.PIPELINE_METHODS``.

    ``variant="ours"`` is the tight constraint set with Gauss-Newton polish;
    ``"paper"`` the paper's constraints without polish (extra pipeline methods get the paper's constraints).
    ``solver``: the SDP back end of the SDR methods (:data:`relloc_ros.estimation.lifting.SOLVERS`: "dense", the
    package's interior-point solver, or "clarabel", the reference); the pipeline methods use the default.

    Raises:
        MonteCarloError: unknown variant or solver.
    """
    if variant not in VARIANTS:
        raise MonteCarloError(f"variant must be one of {VARIANTS}, got {variant!r}")
    _check_solver(solver)
    constraints, polish = ("tight", True) if variant == "ours" else ("paper", False)
    reg: dict[str, MethodFn] = {m: functools.partial(_sdr_method, m, constraints, polish, solver) for m in SDR_METHODS}
    for m in _pipeline_methods():
        reg[m] = functools.partial(_pipeline_method, m, constraints)
    return reg


def _check_solver(solver: str) -> None:
    if solver not in SOLVERS:
        raise MonteCarloError(f"solver must be one of {SOLVERS}, got {solver!r}")


def available_methods() -> tuple[str, ...]:
    """Names accepted by ``--methods``."""
    return tuple(method_registry())


def uses_bearings(method: str) -> bool:
    """True for methods that read the bearings (by convention their name contains ``aoa``)."""
    return "aoa" in method


def check_methods(methods: list[str] | tuple[str, ...]) -> None:
    """Raise :class:`MonteCarloError` naming the first unknown method."""
    known = available_methods()
    for m in methods:
        if m not in known:
            raise MonteCarloError(f"unknown method {m!r}; choose from {known}")


# ------------------------------------------------------------------ cells
@dataclass(frozen=True)
class Cell:
    """One Monte Carlo cell; everything that affects its numbers."""

    trajectory: str
    method: str
    level_db: float
    eta: float | None = 0.3
    mu: float = 0.0
    d_ref_m: float = 1.0
    n_samples: int = 25
    runs: int = 1000
    seed: int = 0
    variant: str = "ours"
    solver: str = "dense"

    def __post_init__(self) -> None:
        for name in ("level_db", "mu", "d_ref_m"):  # normalize so -20 and -20.0 give the same key
            object.__setattr__(self, name, float(getattr(self, name)))
        for name in ("n_samples", "runs", "seed"):
            object.__setattr__(self, name, int(getattr(self, name)))
        if self.eta is not None:
            object.__setattr__(self, "eta", float(self.eta))
        if self.runs < 1:
            raise MonteCarloError(f"runs must be >= 1, got {self.runs}")
        if self.variant not in VARIANTS:
            raise MonteCarloError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        _check_solver(self.solver)
        if not uses_bearings(self.method):
            # TOA-only results do not depend on eta: one cell for every eta
            object.__setattr__(self, "eta", None)

    @property
    def noise(self) -> NoiseModel:
        """The noise model of the cell (eta 0 for TOA-only cells)."""
        eta = 0.0 if self.eta is None else self.eta
        return NoiseModel.from_db(self.level_db, mu=self.mu, d_ref_m=self.d_ref_m, eta=eta)

    @property
    def data_id(self) -> int:
        """CRC-32 of the data-generating parameters (the seed's spawn key)."""
        text = f"{self.trajectory}|{self.level_db:.6g}|{self.mu:.6g}|{self.d_ref_m:.6g}|{self.n_samples}"
        return zlib.crc32(text.encode())

    def key(self) -> dict:
        """The cache key (JSON-able)."""
        k = asdict(self)
        k["code_version"] = CODE_VERSION
        return k

    def filename(self) -> str:
        """Cache file name: readable prefix plus a hash of the full key."""
        digest = hashlib.sha1(json.dumps(self.key(), sort_keys=True).encode()).hexdigest()[:10]
        eta = "toa" if self.eta is None else f"eta{self.eta:g}"
        return f"{self.trajectory}_{self.method}_{self.level_db:+g}dB_{eta}_N{self.n_samples}_{digest}.npz"


@dataclass(frozen=True)
class CellResult:
    """Per-run errors of a cell (NaN for failed runs).

    Attributes:
        cell: the cell.
        err_phi_rad: ``|phi_hat - phi|`` per run.
        err_t_m: ``|t_hat - t|`` per run.
        err_angle_rad: geodesic angle between ``R_hat`` and ``R`` per run.
        solve_time_s: wall time of each estimate.
        first_error: message of the first failure ("" if none).
    """

    cell: Cell
    err_phi_rad: np.ndarray
    err_t_m: np.ndarray
    err_angle_rad: np.ndarray
    solve_time_s: np.ndarray
    first_error: str = ""

    @property
    def failures(self) -> int:
        """Number of failed runs."""
        return int(np.sum(~np.isfinite(self.err_phi_rad)))

    @staticmethod
    def _rms(x: np.ndarray) -> float:
        ok = x[np.isfinite(x)]
        return float(np.sqrt(np.mean(ok**2))) if ok.size else float("nan")

    @property
    def rmse_phi_rad(self) -> float:
        """RMS over successful runs of ``|phi_hat - phi|``."""
        return self._rms(self.err_phi_rad)

    @property
    def rmse_t_m(self) -> float:
        """RMS over successful runs of ``|t_hat - t|``."""
        return self._rms(self.err_t_m)

    @property
    def rmse_angle_rad(self) -> float:
        """RMS over successful runs of the geodesic rotation error."""
        return self._rms(self.err_angle_rad)


def run_seed(cell: Cell, run: int) -> np.random.SeedSequence:
    """The seed of run ``run`` of ``cell`` (independent of jobs and order)."""
    return np.random.SeedSequence(cell.seed, spawn_key=(cell.data_id, run))


@functools.lru_cache(maxsize=64)
def _scenario(trajectory: str, n_samples: int) -> Scenario:
    return make_scenario(trajectory, n_samples=max(50, n_samples))


def run_chunk(cell: Cell, lo: int, hi: int) -> tuple[int, np.ndarray, str]:
    """Runs ``lo..hi-1`` of ``cell``.

    Returns:
        ``(lo, arr (hi - lo, 4) of err_phi, err_t, err_angle, solve_time, first_error)``.
    """
    sc = _scenario(cell.trajectory, cell.n_samples)
    fn = method_registry(cell.variant, cell.solver)[cell.method]
    noise = cell.noise
    out = np.full((hi - lo, 4), np.nan)
    first_error = ""
    for i, k in enumerate(range(lo, hi)):
        w = simulate(sc, noise, np.random.default_rng(run_seed(cell, k)), n_samples=cell.n_samples)
        t0 = time.perf_counter()
        try:
            R, t_m = fn(w, noise)
            R, t_m = np.asarray(R, float), np.asarray(t_m, float)
            if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t_m))):
                raise FloatingPointError("non-finite pose")
            out[i, 0] = np.linalg.norm(so3_log(R) - sc.pose.phi_rad)
            out[i, 1] = np.linalg.norm(t_m - sc.pose.t_m)
            out[i, 2] = rotation_angle_rad(R, sc.pose.R)
        except Exception as exc:  # noqa: BLE001 - a failed estimate is counted, not fatal
            first_error = first_error or f"run {k}: {type(exc).__name__}: {exc}"
        out[i, 3] = time.perf_counter() - t0
    return lo, out, first_error


# ------------------------------------------------------------------ cache
def _load(path: Path, cell: Cell) -> CellResult | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            if json.loads(str(z["key"])) != json.loads(json.dumps(cell.key())):
                return None
            arr = z["runs"]
            first_error = str(z["first_error"])
    except (OSError, ValueError, KeyError, json.JSONDecodeError):
        return None
    if arr.shape != (cell.runs, 4):
        return None
    return CellResult(cell, arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], first_error)


def _save(path: Path, res: CellResult) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    arr = np.stack([res.err_phi_rad, res.err_t_m, res.err_angle_rad, res.solve_time_s], 1)
    tmp = path.with_suffix(f".tmp{os.getpid()}.npz")
    np.savez(tmp, runs=arr, key=json.dumps(res.cell.key(), sort_keys=True), first_error=res.first_error)
    os.replace(tmp, path)


@contextlib.contextmanager
def _single_threaded_children() -> Iterator[None]:
    """Spawned workers inherit one BLAS / Rayon thread each (2 cores shared: no oversubscription)."""
    old = {v: os.environ.get(v) for v in _THREAD_VARS}
    for v in _THREAD_VARS:
        os.environ[v] = "1"
    try:
        yield
    finally:
        for v, val in old.items():
            if val is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = val


# ------------------------------------------------------------------ driver
class MonteCarlo:
    """Runs cells, with cache and process pool.

    Args:
        cache_dir: folder of the per-cell cache files (None: no cache).
        jobs: worker processes (1: in this process).
        chunk_runs: runs per task.
        progress: show a tqdm bar (only on a TTY).

    Attributes:
        n_solves: estimates computed (not loaded from the cache) since construction.
        n_cached: cells loaded from the cache since construction.
    """

    def __init__(self, cache_dir: Path | str | None = None, jobs: int = 1, chunk_runs: int = 50,
                 progress: bool = True) -> None:
        if jobs < 1:
            raise MonteCarloError(f"jobs must be >= 1, got {jobs}")
        if chunk_runs < 1:
            raise MonteCarloError(f"chunk_runs must be >= 1, got {chunk_runs}")
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.jobs = jobs
        self.chunk_runs = chunk_runs
        self.progress = progress
        self.n_solves = 0
        self.n_cached = 0

    def _path(self, cell: Cell) -> Path | None:
        return None if self.cache_dir is None else self.cache_dir / cell.filename()

    def run(self, cells: list[Cell]) -> dict[Cell, CellResult]:
        """Results of every cell (loaded or computed), in the order given.

        Raises:
            MonteCarloError: an unknown method.
        """
        check_methods(sorted({c.method for c in cells}))
        unique = list(dict.fromkeys(cells))
        results: dict[Cell, CellResult] = {}
        todo: list[Cell] = []
        for c in unique:
            path = self._path(c)
            res = _load(path, c) if path is not None and path.exists() else None
            if res is None:
                todo.append(c)
            else:
                results[c] = res
                self.n_cached += 1
        if todo:
            results.update(self._compute(todo))
        return {c: results[c] for c in unique}

    def _tasks(self, cells: list[Cell]) -> list[tuple[Cell, int, int]]:
        return [(c, lo, min(lo + self.chunk_runs, c.runs)) for c in cells for lo in range(0, c.runs, self.chunk_runs)]

    def _bar(self, total: int):
        from tqdm import tqdm

        disable = not self.progress or not sys.stderr.isatty()
        return tqdm(total=total, unit="est", disable=disable, smoothing=0.05, desc="monte carlo")

    def _compute(self, cells: list[Cell]) -> dict[Cell, CellResult]:
        tasks = self._tasks(cells)
        parts: dict[Cell, dict[int, np.ndarray]] = {c: {} for c in cells}
        errors: dict[Cell, str] = {c: "" for c in cells}
        n_chunks = {c: 0 for c in cells}
        for c, _, _ in tasks:
            n_chunks[c] += 1
        done: dict[Cell, CellResult] = {}

        def collect(c: Cell, lo: int, arr: np.ndarray, err: str) -> None:
            parts[c][lo] = arr
            errors[c] = errors[c] or err
            self.n_solves += arr.shape[0]
            if len(parts[c]) == n_chunks[c]:
                full = np.vstack([parts[c][k] for k in sorted(parts[c])])
                res = CellResult(c, full[:, 0], full[:, 1], full[:, 2], full[:, 3], errors[c])
                path = self._path(c)
                if path is not None:
                    _save(path, res)
                done[c] = res

        with self._bar(sum(hi - lo for _, lo, hi in tasks)) as bar:
            if self.jobs == 1:
                for c, lo, hi in tasks:
                    _, arr, err = run_chunk(c, lo, hi)
                    collect(c, lo, arr, err)
                    bar.update(hi - lo)
            else:
                self._parallel(tasks, collect, bar)
        return done

    def _parallel(self, tasks, collect, bar) -> None:
        ctx = multiprocessing.get_context("spawn")
        # workers start lazily at submit(): keep the single-thread environment for the whole pool life
        with _single_threaded_children(), ProcessPoolExecutor(max_workers=self.jobs, mp_context=ctx) as pool:
            pending: dict[Future, tuple[Cell, int, int]] = {}
            queue = list(reversed(tasks))
            try:
                # a bounded number in flight, so cells finish (and are saved) early and in order
                while queue or pending:
                    while queue and len(pending) < 4 * self.jobs:
                        c, lo, hi = queue.pop()
                        pending[pool.submit(run_chunk, c, lo, hi)] = (c, lo, hi)
                    finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for f in finished:
                        c, lo, hi = pending.pop(f)
                        _, arr, err = f.result()
                        collect(c, lo, arr, err)
                        bar.update(hi - lo)
            except BaseException:
                for f in pending:
                    f.cancel()
                raise
