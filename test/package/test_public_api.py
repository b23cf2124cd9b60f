"""The public API (``from relloc_ros import ...``) on both back ends: exact answers on noise-free windows,
the observability and mirror statuses, and honest bad-input errors."""

from __future__ import annotations

import numpy as np
import pytest

from relloc_ros import NoiseModel, RellocError, make_scenario, simulate, solve_window
from relloc_ros.core.so3 import rotation_angle_rad
from relloc_ros.core.types import Window

METHODS = ("sdr_toa", "sdr_toa_aoa", "joint_toa_aoa")


@pytest.mark.parametrize("method", METHODS)
def test_noise_free_window_is_exact_with_a_finite_psd_covariance(backend: str, method: str) -> None:
    sc = make_scenario("s3", n_samples=25)
    r = solve_window(method, simulate(sc, None), NoiseModel.from_db(-20, eta=0.3))
    assert r.status == "ok", r.message
    assert rotation_angle_rad(r.pose.R, sc.pose.R) < 1e-6 and np.linalg.norm(r.pose.t_m - sc.pose.t_m) < 1e-5
    cov = r.cov_ros
    assert np.all(np.isfinite(cov)) and np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > 0


def test_statuses_say_what_the_geometry_cannot_tell(backend: str) -> None:
    noise = NoiseModel.from_db(-20, eta=0.3)
    s1 = simulate(make_scenario("s1", n_samples=25), noise, np.random.default_rng(1))
    assert solve_window("sdr_toa_aoa", s1, noise).status == "unobservable"  # straight parallel tracks
    s4 = simulate(make_scenario("s4", n_samples=25), noise, np.random.default_rng(1))
    toa = Window(s4.p1_m, s4.p2_m, s4.d_m, None, s4.stamps_s)
    assert solve_window("sdr_toa", toa, noise).status == "ambiguous"  # planar tracks: the mirror image fits too


def test_bad_input_is_a_relloc_error_naming_the_problem(backend: str) -> None:
    w = simulate(make_scenario("s3", n_samples=25), None)
    bad = Window(w.p1_m, w.p2_m, np.where(np.arange(w.n) == 3, -1.0, w.d_m), w.u, w.stamps_s)
    with pytest.raises(RellocError, match="ranges must be > 0"):
        solve_window("sdr_toa_aoa", bad, NoiseModel())
