"""Core types: a window is checked once, at the boundary, whatever the method; the pose inverse."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from relloc_ros.core import types
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import so3_exp
from relloc_ros.core.types import Pose, Window, WindowError, validate_window
from relloc_ros.estimation.pipeline import BEARING_METHODS, PIPELINE_METHODS, solve_window
from relloc_ros.sim.scenario import make_scenario, simulate


@pytest.mark.parametrize("method", PIPELINE_METHODS)
def test_solve_window_checks_the_values_once(monkeypatch, method: str) -> None:
    calls = []
    real = types._check_values
    monkeypatch.setattr(types, "_check_values", lambda *a: (calls.append(1), real(*a))[1])
    noise = NoiseModel.from_db(-20, eta=0.3)
    w = simulate(make_scenario("s3", n_samples=25), noise, np.random.default_rng(0))
    if method not in BEARING_METHODS:
        w = Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s)
    solve_window(method, w, noise)
    assert len(calls) == 1


def test_a_window_made_from_a_checked_one_is_checked_again() -> None:
    noise = NoiseModel.from_db(-20, eta=0.3)
    w = simulate(make_scenario("s3", n_samples=25), noise, np.random.default_rng(0))
    validate_window(w)
    bad = dataclasses.replace(w, d_m=np.where(np.arange(w.n) == 3, -1.0, w.d_m))
    with pytest.raises(WindowError, match="ranges must be > 0"):
        validate_window(bad)
    with pytest.raises(WindowError, match="too few samples"):
        validate_window(w, min_samples=26)  # the requirements of a stage are checked on a checked window too
    with pytest.raises(WindowError, match="needs bearings"):
        validate_window(Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s), need_bearings=True)


def test_pose_inverse_undoes_the_pose() -> None:
    pose = Pose(so3_exp(np.array([0.3, -1.2, 2.0])), np.array([4.0, -7.5, 120.0]))
    inv = pose.inverse()
    p_local = np.array([[1.0, 2.0, 3.0], [-40.0, 0.5, 9.0]])
    assert np.allclose(inv.apply(pose.apply(p_local)), p_local, atol=1e-12)
    assert np.allclose(inv.apply(np.zeros(3)), pose.inverse_apply(np.zeros(3)), atol=1e-12)
    assert np.allclose(inv.R @ pose.R, np.eye(3), atol=1e-15) and np.allclose(inv.inverse().t_m, pose.t_m, atol=1e-12)
