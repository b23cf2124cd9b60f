"""The range and bearing Jacobians against central finite differences of the measurement model."""

from __future__ import annotations

import numpy as np

from relloc_ros.core.measurement import bearing_jacobian, range_jacobian
from relloc_ros.core.so3 import exp_left, so3_exp


def _model(R: np.ndarray, t: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    g = p2 @ R.T + t - p1
    r = np.linalg.norm(g, axis=1)
    return r, (g / r[:, None]) @ R  # ranges, bearings in UAV 2's axes


def test_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(3)
    p1, p2 = rng.normal(0, 20, (7, 3)), rng.normal(0, 20, (7, 3))
    R, t = so3_exp(np.array([0.4, -1.1, 2.0])), np.array([30.0, -5.0, 12.0])
    g = p2 @ R.T + t - p1
    r = np.linalg.norm(g, axis=1)
    gh = g / r[:, None]
    Jr, Ju = range_jacobian(p2 @ R.T, gh), np.einsum("ji,njk->nik", R, bearing_jacobian(p2 @ R.T, gh, r))
    h = 1e-6
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        rp, up = _model(exp_left(e[:3]) @ R, t + e[3:], p1, p2)
        rm, um = _model(exp_left(-e[:3]) @ R, t - e[3:], p1, p2)
        assert np.allclose((rp - rm) / (2 * h), Jr[:, k], atol=1e-7)
        assert np.allclose((up - um) / (2 * h), Ju[:, :, k], atol=1e-7)
