"""The compiled kernels and the numpy path give the same answers: statuses, paths, poses, and the switch itself."""

from __future__ import annotations

import numpy as np
import pytest

from relloc_ros import kernels
from relloc_ros.core.noise import NoiseModel
from relloc_ros.estimation.pipeline import solve_window
from relloc_ros.sim.scenario import make_scenario, simulate

needs_numba = pytest.mark.skipif(not kernels.NUMBA, reason="numba not installed or RELLOC_ROS_NO_NUMBA set")


@needs_numba
def test_every_bench_cell_agrees_between_the_back_ends() -> None:
    """One seeded window per cell (s1-s4 x -30/-20/-10 dB x mu 0/2 x four methods): same status and path,
    published poses within ``SIGMA_TOL`` standard deviations (``python -m benchmarks.bench_backends`` runs 20)."""
    from benchmarks.bench_backends import SIGMA_TOL, run

    res = run(windows=1)
    for method, a in res.items():
        assert a.windows == 24, method
        assert not a.status_mismatch and not a.path_mismatch, (method, a.status_mismatch, a.path_mismatch)
        assert a.max_sigma <= SIGMA_TOL, (method, a.max_sigma)
    assert sum(a.published for a in res.values()) > 20  # the pose comparison did run


def test_numpy_backend_never_runs_a_kernel() -> None:
    with kernels.use_backend("numpy"):
        assert not kernels.use_compiled()
        noise = NoiseModel.from_db(-20, eta=0.3)
        w = simulate(make_scenario("s3", n_samples=25), noise, np.random.default_rng(2))
        r = solve_window("sdr_toa_aoa", w, noise)
    assert r.status == "ok"


def test_backend_names_are_checked() -> None:
    with pytest.raises(ValueError, match="backend must be one of"):
        kernels.set_backend("fast")
    assert kernels.backend() in kernels.BACKENDS


@needs_numba
def test_the_cache_lives_in_one_per_user_directory_keyed_by_the_sources() -> None:
    """The compiled code sits under ``cache_dir()`` (not next to the sources) with a marker for this CPU."""
    assert kernels.warm_up() == "ready" and kernels.cache_is_warm()
    d = kernels.cache_dir()
    assert d.name.startswith("kernels-") and d.is_dir()
    assert any(p.suffix == ".nbi" for p in d.rglob("*"))  # numba's index files, one folder per kernel module


def test_cache_directory_follows_the_environment(tmp_path, monkeypatch) -> None:
    from relloc_ros.kernels import cache

    monkeypatch.setenv(cache.CACHE_ENV, str(tmp_path))
    assert cache.cache_root() == tmp_path
    monkeypatch.delenv(cache.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.cache_root() == tmp_path / "xdg" / "relloc_ros"
