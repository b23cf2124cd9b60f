"""The compiled kernels and the numpy path give the same answers: statuses, paths, poses, and the switch itself."""

from __future__ import annotations

import numpy as np
import pytest

from relloc_ros import kernels
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.types import Window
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


@needs_numba
def test_warm_up_compiles_every_signature_the_pipeline_uses() -> None:
    """After ``warm_up`` no window compiles anything: the warm-ups use the real calls' argument types."""
    import importlib

    from relloc_ros.estimation.pipeline import PIPELINE_METHODS

    assert kernels.warm_up() == "ready"
    from relloc_ros.estimation.dof4 import Dof4Config, solve_window_4dof
    from relloc_ros.io.odometry import OdomAssembler, OdomAssemblerConfig, OdomErrorModel
    from relloc_ros.sim.ground import GroundConfig, feed, ground_run

    mods = [importlib.import_module(f"relloc_ros.kernels.{m}") for m in ("ipm", "lm", "linalg", "polish", "grid",
                                                                         "laplace", "dof4", "publish")]
    dispatchers = {f"{m.__name__}.{k}": v for m in mods for k, v in vars(m).items() if hasattr(v, "signatures")}
    before = {k: len(v.signatures) for k, v in dispatchers.items()}
    noise = NoiseModel.from_db(-20, mu=2.0, d_ref_m=30.0, eta=0.3)
    with kernels.use_backend("numba"):
        for name in ("s2", "s3", "s4"):
            w = simulate(make_scenario(name, n_samples=25), noise, np.random.default_rng(1))
            for method in PIPELINE_METHODS:
                solve_window(method, w, noise)
            solve_window("sdr_toa", Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s), noise)  # bearings dropped
        assembler = OdomAssembler(OdomAssemblerConfig(window_size=100))
        ground = feed(ground_run(GroundConfig(duration_s=25.0, seed=4)), assembler)
        for cfg in (Dof4Config(), Dof4Config(bias=True, bias_prior_std_m=0.3, tz_prior_m=0.0,
                                             odom_model=OdomErrorModel(0.1, 0.01, 0.02))):
            solve_window_4dof(ground[0], NoiseModel(0.01), cfg)
    after = {k: len(v.signatures) for k, v in dispatchers.items()}
    assert after == before, {k: (before[k], after[k]) for k in after if after[k] != before[k]}


def test_the_build_groups_hold_every_kernel_module_once_after_the_modules_it_calls() -> None:
    """``python -m relloc_ros.kernels`` builds an empty cache one process per group: a module left out of
    :data:`BUILD_GROUPS` would be compiled late (by the loading pass), one in two groups twice, and a module
    before one it calls in its own group would compile the callee inside its own build."""
    import ast
    from pathlib import Path

    from relloc_ros.kernels.backend import BUILD_GROUPS, compile_modules

    kdir = Path(kernels.__file__).parent
    with_warm_up = {p.stem for p in kdir.glob("*.py")
                    if p.stem != "backend" and "\ndef warm_up(" in p.read_text(encoding="utf-8")}
    listed = [n for group in BUILD_GROUPS for n in group]
    assert sorted(listed) == sorted(with_warm_up) and len(set(listed)) == len(listed)
    for group in BUILD_GROUPS:
        for i, name in enumerate(group):
            tree = ast.parse((kdir / f"{name}.py").read_text(encoding="utf-8"))
            imports = [(node.module.rsplit(".", 1)[-1], alias.name) for node in ast.walk(tree)
                       if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("relloc_ros.kernels.")
                       for alias in node.names]
            assert not {m for m, _ in imports} & set(group[i + 1:]), name  # a callee is built before its caller
            across = {(m, f) for m, f in imports if m in with_warm_up and m not in group}
            assert across <= {("lm", "tiny_problem")}, (name, across)  # the warm-ups' test data, not a kernel
    with pytest.raises(ValueError, match="unknown kernel modules"):
        compile_modules(["lm", "nope"])
