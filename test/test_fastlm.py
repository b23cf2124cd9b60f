"""The compiled TOA-only kernels equal the numpy path they replace."""

from __future__ import annotations

import numpy as np
import pytest

from relloc_ros import fastlm
from relloc_ros.ambiguity import grid_starts_toa
from relloc_ros.noise import NoiseModel
from relloc_ros.refine import Likelihood, refine
from relloc_ros.scenario import Pose, Window, make_scenario, simulate

pytestmark = pytest.mark.skipif(not fastlm.AVAILABLE, reason="numba not installed")


def _toa_window(name: str, mu: float, seed: int) -> tuple[Window, NoiseModel]:
    noise = NoiseModel.from_db(-20, mu=mu, d_ref_m=30.0, eta=0.3)
    w = simulate(make_scenario(name, n_samples=25), noise, np.random.default_rng(seed))
    return Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s), noise


@pytest.mark.parametrize(("name", "mu"), [("s2", 0.0), ("s3", 2.0), ("s4", 0.0), ("s1", 0.0)])
def test_compiled_batch_equals_the_scalar_refinement(name: str, mu: float) -> None:
    w, noise = _toa_window(name, mu, 3)
    lik = Likelihood(w, noise, False)
    starts = grid_starts_toa(lik, top=12)
    Rs = np.stack([p.R for p in starts])
    ts = np.stack([p.t_m for p in starts])
    R, t, f, dec, acc, F = fastlm.lm_toa_batch(Rs, ts, lik.p1, lik.p2, lik.d, noise.kappa_m2, float(noise.mu),
                                               noise.d_ref_m, 25, 1e-6)
    for i, p in enumerate(starts):
        one = refine(w, noise, p.R, p.t_m, False, max_iter=25, likelihood=lik)
        assert acc[i] == one.iterations and (dec[i] < 1e-6) == one.converged
        assert abs(f[i] - one.nll) < 1e-8 * max(1.0, abs(one.nll))
        if name == "s1":  # unobservable: rounding drifts along the null directions, the NLL does not
            continue
        assert np.allclose(R[i], one.R, atol=1e-8) and np.allclose(t[i], one.t_m, atol=1e-6)
        assert np.allclose(F[i], one.fisher_left, rtol=1e-6, atol=1e-9 * np.max(np.abs(one.fisher_left)))


def test_compiled_grid_cost_equals_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    w, noise = _toa_window("s3", 0.0, 4)
    lik = Likelihood(w, noise, False)
    compiled = grid_starts_toa(lik, top=12)
    monkeypatch.setattr(fastlm, "AVAILABLE", False)
    plain = grid_starts_toa(lik, top=12)
    assert len(compiled) == len(plain) == 12
    for a, b in zip(compiled, plain, strict=True):
        assert np.array_equal(a.R, b.R) and np.allclose(a.t_m, b.t_m, atol=1e-9)


def test_singular_start_is_rejected_not_raised() -> None:
    w, noise = _toa_window("s3", 0.0, 5)
    lik = Likelihood(w, noise, False)
    far = Pose(np.eye(3), np.full(3, 1e9))  # every range residual huge, Fisher information ~0
    R, t, f, dec, acc, F = fastlm.lm_toa_batch(far.R[None], far.t_m[None], lik.p1, lik.p2, lik.d,
                                               noise.kappa_m2, 0.0, noise.d_ref_m, 5, 1e-6)
    assert np.all(np.isfinite(R)) and np.all(np.isfinite(t))


def test_warm_up_compiles_without_error() -> None:
    fastlm.warm_up()  # a tiny problem through both kernels
    assert fastlm.AVAILABLE
