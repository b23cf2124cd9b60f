"""SDR estimators: noise-free recovery, constraint sets, Monte Carlo against the CRLB, bad input."""

import numpy as np
import pytest

from relloc_ros.core.crlb import crlb
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import rotation_angle_rad, so3_exp
from relloc_ros.core.types import Window
from relloc_ros.estimation.lifting import toa_rows
from relloc_ros.estimation.sdr import METHODS, SdrOptions, estimate, sdr_toa, sdr_toa_aoa, sdr_toa_raw
from relloc_ros.sim.scenario import make_scenario, simulate

NOISE = NoiseModel.from_db(-20)
N = 25


def _errors(e, pose) -> tuple[float, float]:
    return rotation_angle_rad(e.R, pose.R), float(np.linalg.norm(e.t_m - pose.t_m))


# s4 is a TOA-only mirror by design: only the bearing method is unambiguous there.
UNAMBIGUOUS = [(s, m) for s in ("s2", "s3") for m in METHODS] + [("s4", "sdr_toa_aoa")]


@pytest.mark.parametrize("name, method", UNAMBIGUOUS)
def test_noise_free_recovery_tight_set(name, method):
    sc = make_scenario(name)
    e = estimate(method, simulate(sc, None).head(N), NOISE)
    rot, tr = _errors(e, sc.pose)
    assert rot <= 1e-4 and tr <= 1e-3, (rot, tr)
    assert e.status in ("Solved", "AlmostSolved")
    assert 0.0 <= e.eig_ratio < 1.0 and e.solve_time_s > 0 and e.passes == (1 if method == "sdr_toa_raw" else 2)
    assert np.allclose(so3_exp(e.phi_rad), e.R)


@pytest.mark.parametrize("seed", range(6))
def test_noise_free_recovery_random_poses_up_to_3_rad(seed):
    rng = np.random.default_rng(100 + seed)
    axis = rng.normal(size=3)
    angle = 3.0 if seed == 0 else rng.uniform(0.0, 3.0)
    name = ("s2", "s3")[seed % 2]
    sc = make_scenario(name, phi_rad=axis / np.linalg.norm(axis) * angle, t_m=rng.uniform(-50, 50, 3))
    w = simulate(sc, None).head(N)
    for method in METHODS:
        rot, tr = _errors(estimate(method, w, NOISE), sc.pose)
        assert rot <= 1e-4 and tr <= 1e-3, (method, angle, rot, tr)


def test_paper_constraint_set_is_worse_than_the_tight_set():
    """Why the tight set is the default: with the paper's ten constraints the noise-free s3
    relaxation is further from rank one and the unpolished SDR answer misses the pose more."""
    sc = make_scenario("s3")
    w = simulate(sc, None).head(N)
    tight = sdr_toa_raw(w, SdrOptions("tight", polish=False))
    paper = sdr_toa_raw(w, SdrOptions("paper", polish=False))
    assert paper.eig_ratio > 10 * tight.eig_ratio
    assert _errors(paper, sc.pose)[0] > 3 * _errors(tight, sc.pose)[0]


def test_toa_rows_hold_exactly_at_the_truth():
    sc = make_scenario("s2")
    w = simulate(sc, None)
    A, b = toa_rows(w.p1_m, w.p2_m, w.d_m)
    R, t = sc.pose.R, sc.pose.t_m
    x = np.concatenate([R.flatten(order="F"), t, R.T @ t, [t @ t]])
    assert np.allclose(A @ x, b, atol=1e-8 * np.abs(b).max())


@pytest.mark.parametrize("name", ["s2", "s3"])
def test_monte_carlo_toa_aoa_rmse_near_crlb(name):
    """>= 200 seeded runs, sigma = 0.01 m (mu = 0), eta = 0.3: RMSE / sqrt(CRLB) in [0.8, 1.25]."""
    noise = NoiseModel(kappa_m2=1e-4, mu=0.0, d_ref_m=1.0, eta=0.3)
    sc = make_scenario(name)
    rng = np.random.default_rng(2025)
    errs = np.array([_errors(sdr_toa_aoa(simulate(sc, noise, rng).head(N), noise), sc.pose) for _ in range(200)])
    rmse = np.sqrt(np.mean(errs**2, axis=0))
    bound = crlb(sc.pose, sc.p1_m[:N], sc.p2_m[:N], noise, with_bearings=True)
    ratios = rmse / np.array([bound.rmse_phi_rad, bound.rmse_t_m])
    assert np.all((ratios >= 0.8) & (ratios <= 1.25)), ratios


def test_cached_and_rebuilt_solvers_agree():
    sc = make_scenario("s3")
    w = simulate(sc, NOISE, np.random.default_rng(3)).head(N)
    a, b = sdr_toa(w, NOISE, SdrOptions(cached=True)), sdr_toa(w, NOISE, SdrOptions(cached=False))
    assert rotation_angle_rad(a.R, b.R) < 1e-6 and np.allclose(a.t_m, b.t_m, atol=1e-5)


def _good_window() -> Window:
    return simulate(make_scenario("s2"), None).head(N)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda w: Window(w.p1_m, w.p2_m, np.where(np.arange(N) == 3, np.nan, w.d_m), w.u, w.stamps_s), "NaN"),
        (lambda w: Window(w.p1_m, w.p2_m, np.where(np.arange(N) == 3, np.inf, w.d_m), w.u, w.stamps_s), "inf"),
        (lambda w: Window(w.p1_m, w.p2_m, np.where(np.arange(N) == 3, 0.0, w.d_m), w.u, w.stamps_s), "> 0"),
        (lambda w: Window(w.p1_m, w.p2_m, -w.d_m, w.u, w.stamps_s), "> 0"),
        (lambda w: Window(w.p1_m[:, :2], w.p2_m, w.d_m, w.u, w.stamps_s), "p1_m must have shape"),
        (lambda w: Window(w.p1_m, w.p2_m, w.d_m, 2 * w.u, w.stamps_s), "unit"),
        (lambda w: Window(w.p1_m, w.p2_m, w.d_m, w.u[:-1], w.stamps_s), "u must have shape"),
        (lambda w: w.head(4), "too few samples"),
        (lambda w: Window(w.p1_m, w.p2_m, w.d_m, w.u, w.stamps_s[::-1]), "strictly increasing"),
    ],
)
@pytest.mark.parametrize("method", METHODS)
def test_bad_input_raises_value_error_naming_the_problem(mutate, match, method):
    w = mutate(_good_window())  # TOA methods also validate bearings they are given
    with pytest.raises(ValueError, match=match):
        estimate(method, w, NOISE)


def test_aoa_without_bearings_and_unknown_names_are_refused():
    w = _good_window()
    with pytest.raises(ValueError, match="needs bearings"):
        sdr_toa_aoa(Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s), NOISE)
    with pytest.raises(ValueError, match="unknown method"):
        estimate("sdr_magic", w, NOISE)
    with pytest.raises(ValueError, match="constraints must be one of"):
        SdrOptions("loose")
    with pytest.raises(ValueError, match="solver must be one of"):
        estimate("sdr_toa", w, NOISE, solver="scs")


@pytest.mark.parametrize("method", METHODS)
def test_dense_solver_failure_falls_back_to_clarabel(method, monkeypatch):
    from relloc_ros.solvers.ipm import DenseSdp
    from relloc_ros.solvers.sdp import SdpError, SdpStructure

    noise = NoiseModel.from_db(-20, eta=0.3)
    w = simulate(make_scenario("s3", n_samples=25), noise, np.random.default_rng(5))
    ref = estimate(method, w, noise, solver="clarabel")

    def fail(self, *args, **kwargs):
        raise SdpError("stalled (test)")

    monkeypatch.setattr(DenseSdp, "solve", fail)
    e = estimate(method, w, noise)
    assert e.status.endswith("(clarabel fallback)")
    assert rotation_angle_rad(e.R, ref.R) < 1e-9 and np.allclose(e.t_m, ref.t_m, atol=1e-6)
    monkeypatch.setattr(SdpStructure, "solve", fail)  # both fail: the error reaches the caller
    with pytest.raises(SdpError, match="stalled"):
        estimate(method, w, noise)
