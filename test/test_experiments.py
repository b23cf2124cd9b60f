"""The experiments CLI and its Monte Carlo engine: small runs, files, physics, seeding, cache."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from relloc_ros.experiments import figures as ex
from relloc_ros.experiments import montecarlo as mc
from relloc_ros.experiments.figures import FIG2_COLUMNS, FIG5_COLUMNS, SWEEP_COLUMNS, Settings, main, read_csv

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
RUNS = 5
SMALL = ["--runs", str(RUNS), "--jobs", "1", "--trajectories", "s1,s2", "--levels=-20,0", "--etas", "0.3,10",
         "--n-min", "25", "--n-max", "30", "--quiet"]  # fmt: skip


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory) -> Path:
    """Every subcommand run once, in order, into one folder; then ``all`` (from the cache)."""
    out = tmp_path_factory.mktemp("exp")
    for fig in ("fig2", "fig3", "fig4", "fig5"):
        assert main([fig, "--out", str(out), *SMALL]) == 0
    return out


def _header(path: Path) -> list[str]:
    with path.open(newline="") as f:
        return next(csv.reader(f))


def _assert_png(path: Path) -> None:
    from matplotlib.image import imread

    assert path.read_bytes()[:8] == PNG_MAGIC
    img = imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100


@pytest.mark.parametrize("fig, columns", [("fig2", FIG2_COLUMNS), ("fig3", SWEEP_COLUMNS), ("fig4", SWEEP_COLUMNS),
                                          ("fig5", FIG5_COLUMNS)])  # fmt: skip
def test_subcommand_writes_png_and_csv_with_documented_columns(out_dir, fig, columns):
    _assert_png(out_dir / f"{fig}.png")
    assert _header(out_dir / f"{fig}.csv") == list(columns)
    assert len(read_csv(out_dir / f"{fig}.csv")) > 0


def test_fig2_has_both_uavs_of_each_trajectory(out_dir):
    rows = read_csv(out_dir / "fig2.csv")
    assert {(r["trajectory"], r["uav"]) for r in rows} == {(t, u) for t in ("s1", "s2") for u in ("uav1", "uav2")}
    assert len(rows) == 2 * 2 * ex.FIG2_SAMPLES


def test_fig3_rows_cover_the_grid_with_runs_and_failures(out_dir):
    rows = read_csv(out_dir / "fig3.csv")
    est = [r for r in rows if r["kind"] == "estimator"]
    assert {(r["trajectory"], r["method"], r["level_db"]) for r in est} == {
        (t, m, lv) for t in ("s1", "s2") for m in ex.SDR_METHODS for lv in (-20.0, 0.0)
    }
    assert all(r["runs"] == RUNS and 0 <= r["failures"] <= RUNS for r in est)
    ok = [r for r in est if r["trajectory"] == "s2"]
    assert all(math.isfinite(r["rmse_phi_rad"]) and r["rmse_phi_rad"] > 0 for r in ok)
    assert abs(ok[0]["range_std_m"] - 0.1) < 1e-12  # -20 dB = 0.1 m std
    summary = (out_dir / "fig3_summary.md").read_text()
    assert summary.count("| s2 | RMSE(") == 2 and "0.085 -> 0.026" in summary


def test_fig4_toa_is_one_cell_and_toa_aoa_one_per_eta(out_dir):
    rows = [r for r in read_csv(out_dir / "fig4.csv") if r["kind"] == "estimator"]
    for tr in ("s1", "s2"):
        assert len([r for r in rows if r["trajectory"] == tr and r["method"] == "sdr_toa"]) == 1
        aoa = [r for r in rows if r["trajectory"] == tr and r["method"] == "sdr_toa_aoa"]
        assert sorted(r["eta"] for r in aoa) == [0.3, 10.0]
    assert not [r for r in rows if r["method"] == "sdr_toa_raw"]


def test_fig4_reuses_fig3_cells_at_the_same_setting(out_dir):
    f3 = {(r["trajectory"], r["method"]): r for r in read_csv(out_dir / "fig3.csv")
          if r["kind"] == "estimator" and r["level_db"] == -20.0}  # fmt: skip
    f4 = [r for r in read_csv(out_dir / "fig4.csv") if r["kind"] == "estimator" and r["eta"] in (0.3, "")]
    assert f4
    for r in f4:
        assert r["rmse_phi_rad"] == f3[(r["trajectory"], r["method"])]["rmse_phi_rad"]


def test_all_loads_every_cell_from_the_cache(out_dir, capsys):
    assert main(["all", "--out", str(out_dir), *SMALL]) == 0
    text = capsys.readouterr().out
    assert "fig3:" in text and "fig5:" in text
    assert " 0 estimates solved" in text.split("fig3:")[1].splitlines()[0]
    assert " 0 estimates solved" in text.split("fig4:")[1].splitlines()[0]


# ------------------------------------------------------------------ physics on the produced data
def test_crlb_falls_with_n(out_dir):
    rows = read_csv(out_dir / "fig5.csv")
    s2 = [r for r in rows if r["trajectory"] == "s2"]
    assert [r["n_samples"] for r in s2] == list(range(25, 31))
    for key in ("crlb_toa_phi_rad", "crlb_toa_t_m", "crlb_toa_aoa_phi_rad", "crlb_toa_aoa_t_m"):
        v = np.array([r[key] for r in s2])
        assert np.all(np.isfinite(v))
        assert np.all(np.diff(v) <= 1e-9 * v[:-1]), key
        assert v[-1] < v[0]


def test_toa_aoa_crlb_never_above_toa(out_dir):
    for r in read_csv(out_dir / "fig5.csv"):
        if math.isfinite(r["crlb_toa_phi_rad"]):
            assert r["crlb_toa_aoa_phi_rad"] <= r["crlb_toa_phi_rad"] * (1 + 1e-9)
            assert r["crlb_toa_aoa_t_m"] <= r["crlb_toa_t_m"] * (1 + 1e-9)
    for fig in ("fig3", "fig4"):
        bounds = [r for r in read_csv(out_dir / f"{fig}.csv") if r["kind"] == "crlb"]
        toa = {(r["trajectory"], r["level_db"]): r for r in bounds if r["method"] == "crlb_toa"}
        aoa = [r for r in bounds if r["method"] == "crlb_toa_aoa"]
        assert aoa
        for r in aoa:
            t = toa[(r["trajectory"], r["level_db"])]
            for key in ("rmse_phi_rad", "rmse_t_m"):
                assert r[key] <= t[key] * (1 + 1e-9) or (math.isinf(r[key]) and math.isinf(t[key]))


def test_s1_bound_is_infinite_and_written_as_inf(out_dir):
    s1 = [r for r in read_csv(out_dir / "fig5.csv") if r["trajectory"] == "s1"]
    assert s1 and all(math.isinf(r["crlb_toa_phi_rad"]) and math.isinf(r["crlb_toa_aoa_t_m"]) for r in s1)


# ------------------------------------------------------------------ cache, seeding, failures
def _small_settings(out: Path, **kw) -> Settings:
    base = dict(out=out, runs=4, jobs=1, methods=("sdr_toa", "sdr_toa_aoa"), trajectories=("s2",),
                levels_db=(-20.0, -10.0), quiet=True)  # fmt: skip
    base.update(kw)
    return Settings(**base)


def test_resumed_run_reuses_its_cache(tmp_path):
    s = _small_settings(tmp_path)
    first = ex.fig3(s)
    assert first.n_solves == 4 * 2 * 2 and first.n_cached == 0
    files = sorted((tmp_path / "cache").glob("*.npz"))
    assert len(files) == 4
    files[0].unlink()  # as if the sweep had been interrupted before that cell
    second = ex.fig3(s)
    assert second.n_solves == 4 and second.n_cached == 3
    assert [r["rmse_phi_rad"] for r in second.rows] == [r["rmse_phi_rad"] for r in first.rows]
    assert [r["rmse_t_m"] for r in second.rows] == [r["rmse_t_m"] for r in first.rows]


def test_cache_key_mismatch_or_corrupt_file_is_recomputed(tmp_path):
    s = _small_settings(tmp_path, levels_db=(-20.0,))
    first = ex.fig3(s)
    f = sorted((tmp_path / "cache").glob("*.npz"))
    f[0].write_bytes(b"not an npz")
    again = ex.fig3(s)
    assert again.n_solves == 4 and again.n_cached == 1
    assert [r["rmse_t_m"] for r in again.rows] == [r["rmse_t_m"] for r in first.rows]
    other = ex.fig3(_small_settings(tmp_path, levels_db=(-20.0,), seed=1))  # a different key
    assert other.n_solves == 8
    assert other.rows[0]["rmse_t_m"] != first.rows[0]["rmse_t_m"]


def test_results_do_not_depend_on_jobs_or_chunking():
    cells = [mc.Cell("s3", m, -20.0, runs=4) for m in ("sdr_toa_raw", "sdr_toa_aoa")]
    one = mc.MonteCarlo(None, jobs=1, chunk_runs=4, progress=False).run(cells)
    two = mc.MonteCarlo(None, jobs=2, chunk_runs=1, progress=False).run(cells)
    for c in cells:
        np.testing.assert_array_equal(one[c].err_phi_rad, two[c].err_phi_rad)
        np.testing.assert_array_equal(one[c].err_t_m, two[c].err_t_m)
        assert one[c].failures == 0


def test_toa_cells_ignore_eta_and_share_windows():
    a = mc.Cell("s2", "sdr_toa", -20.0, eta=0.3, runs=3)
    b = mc.Cell("s2", "sdr_toa", -20.0, eta=8.0, runs=3)
    assert a == b and a.filename() == b.filename()
    c = mc.Cell("s2", "sdr_toa_aoa", -20.0, eta=8.0, runs=3)
    assert c.filename() != mc.Cell("s2", "sdr_toa_aoa", -20.0, eta=0.3, runs=3).filename()
    assert mc.run_seed(a, 2).spawn_key == mc.run_seed(c, 2).spawn_key  # common random numbers
    assert mc.run_seed(a, 1).spawn_key != mc.run_seed(a, 2).spawn_key


def _boom(w, noise):
    raise RuntimeError(f"solver exploded at d0 = {w.d_m[0]:.3f}")


def _nan_pose(w, noise):
    return np.full((3, 3), np.nan), np.zeros(3)


def test_estimator_failures_are_counted_not_fatal(tmp_path, monkeypatch):
    real = mc.method_registry

    def registry(variant: str = "ours", solver: str = "dense"):
        reg = real(variant, solver)
        reg.update(boom=_boom, nan_pose=_nan_pose)
        return reg

    monkeypatch.setattr(mc, "method_registry", registry)
    s = _small_settings(tmp_path, methods=("boom", "nan_pose", "sdr_toa"), levels_db=(-20.0,), runs=3)
    out = ex.fig3(s)
    rows = {r["method"]: r for r in out.rows if r["kind"] == "estimator"}
    assert rows["boom"]["failures"] == 3 and math.isnan(rows["boom"]["rmse_phi_rad"])
    assert rows["nan_pose"]["failures"] == 3
    assert rows["sdr_toa"]["failures"] == 0
    csv_rows = {r["method"]: r for r in read_csv(out.csv) if r["kind"] == "estimator"}
    assert csv_rows["boom"]["failures"] == 3
    res = mc.MonteCarlo(tmp_path / "cache", progress=False).run([s.cell("s2", "boom", -20.0)])
    assert "solver exploded" in next(iter(res.values())).first_error


BAD_ARGS = [
    ["fig3", "--runs", "0"],
    ["fig3", "--methods", "sdr_nope"],
    ["fig4", "--trajectories", "s9"],
    ["fig5", "--n-min", "40", "--n-max", "30"],
    ["fig3", "--jobs", "0"],
    ["fig4", "--etas", "0.3,-1"],
    ["fig3", "--d-ref", "0"],
    ["fig3", "--levels="],
    ["fig3", "--levels=-20,abc"],
    ["fig3", "--solver", "mosek"],
]


@pytest.mark.parametrize("args", BAD_ARGS)
def test_bad_arguments_exit_with_a_usage_error(tmp_path, args, capsys):
    with pytest.raises(SystemExit) as e:
        main([*args, "--out", str(tmp_path)])
    assert e.value.code == 2
    assert "error" in capsys.readouterr().err


def test_paper_faithful_is_a_separate_cache_cell(tmp_path):
    ours = _small_settings(tmp_path, levels_db=(-20.0,), runs=2)
    paper = _small_settings(tmp_path, levels_db=(-20.0,), runs=2, paper_faithful=True)
    a, b = ex.fig3(ours), ex.fig3(paper)
    assert a.n_solves == 4 and b.n_solves == 4
    assert {r["variant"] for r in b.rows if r["kind"] == "estimator"} == {"paper"}


def test_clarabel_solver_is_a_separate_cell_with_the_same_answers_on_s3(tmp_path):
    """--solver clarabel: own cache cells, labelled rows, and on s3 (tight relaxation) the same RMSE.

    "Same" to 3 %: SDR-TOA's weights come from a first SDP solved to 1e-4, and the two solvers'
    first-pass answers differ within that tolerance; its final answers then differ by ~1e-3 rad
    (measured median over 30 s3 windows; RMSE 0.05 rad). The other methods agree to ~1e-8 rad.
    """
    dense = _small_settings(tmp_path, levels_db=(-20.0,), runs=3, trajectories=("s3",))
    clar = _small_settings(tmp_path, levels_db=(-20.0,), runs=3, trajectories=("s3",), solver="clarabel")
    a, b = ex.fig3(dense), ex.fig3(clar)
    assert a.n_solves == 6 and b.n_solves == 6  # not served from the dense cells' cache
    ra = {r["method"]: r for r in a.rows if r["kind"] == "estimator"}
    rb = {r["method"]: r for r in b.rows if r["kind"] == "estimator"}
    assert {r["solver"] for r in rb.values()} == {"clarabel"} and {r["solver"] for r in ra.values()} == {"dense"}
    for m in ra:
        rel = 0.03 if m == "sdr_toa" else 1e-5
        assert rb[m]["rmse_phi_rad"] == pytest.approx(ra[m]["rmse_phi_rad"], rel=rel)
        assert rb[m]["rmse_t_m"] == pytest.approx(ra[m]["rmse_t_m"], rel=rel)
    assert "clarabel SDP" in (tmp_path / "fig3_summary.md").read_text()
    with pytest.raises(ex.ExperimentError, match="solver"):
        _small_settings(tmp_path, solver="mosek")
