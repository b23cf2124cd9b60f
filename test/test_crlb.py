"""Fisher information against central finite differences, and facts about the bound."""

import numpy as np
import pytest

from relloc_ros.core.crlb import crlb, fisher_information, left_jacobian, measurement_jacobians
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import so3_exp
from relloc_ros.core.types import Pose
from relloc_ros.sim.scenario import make_scenario, true_bearings, true_ranges

NOISES = {"mu0": NoiseModel(0.01, 0.0, 1.0, 0.3), "mu2": NoiseModel(0.01, 2.0, 30.0, 0.3)}


def _measure(eps: np.ndarray, sc) -> tuple[np.ndarray, np.ndarray]:
    pose = Pose.from_phi(eps[:3], eps[3:])
    return true_ranges(pose, sc.p1_m, sc.p2_m), true_bearings(pose, sc.p1_m, sc.p2_m)


def _fisher_by_finite_differences(sc, noise: NoiseModel, with_bearings: bool, h: float = 1e-6) -> np.ndarray:
    """Slepian-Bangs information from central differences of the measurement model in (phi, t)."""
    eps0 = np.concatenate([sc.pose.phi_rad, sc.pose.t_m])
    n = sc.p1_m.shape[0]
    Jd, Ju, Jv = np.zeros((n, 6)), np.zeros((n, 3, 6)), np.zeros((n, 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        (dp, up), (dm, um) = _measure(eps0 + e, sc), _measure(eps0 - e, sc)
        Jd[:, k], Ju[:, :, k] = (dp - dm) / (2 * h), (up - um) / (2 * h)
        Jv[:, k] = (noise.range_var_m2(dp) - noise.range_var_m2(dm)) / (2 * h)
    d, u = _measure(eps0, sc)
    var = noise.range_var_m2(d)
    F = (Jd / var[:, None]).T @ Jd + 0.5 * (Jv / var[:, None]).T @ (Jv / var[:, None])
    if with_bearings:
        vq = noise.bearing_var_rad2(d)
        P = np.eye(3) - np.einsum("ni,nj->nij", u, u)
        F += np.einsum("nia,nij,njb->ab", Ju, P / vq[:, None, None], Ju)
        Jq = np.zeros((n, 6))
        for k in range(6):
            e = np.zeros(6)
            e[k] = h
            plus, minus = _measure(eps0 + e, sc)[0], _measure(eps0 - e, sc)[0]
            Jq[:, k] = noise.bearing_var_rad2(plus) - noise.bearing_var_rad2(minus)
        Jq /= 2 * h
        F += 2 * 0.5 * (Jq / vq[:, None]).T @ (Jq / vq[:, None])  # two tangent directions
    return F


@pytest.mark.parametrize("noise_name", sorted(NOISES))
@pytest.mark.parametrize("with_bearings", [False, True])
@pytest.mark.parametrize("name", ["s2", "s3"])
def test_fisher_matches_finite_differences(name, with_bearings, noise_name):
    sc = make_scenario(name)
    noise = NOISES[noise_name]
    F = fisher_information(sc.pose, sc.p1_m, sc.p2_m, noise, with_bearings)
    F_fd = _fisher_by_finite_differences(sc, noise, with_bearings)
    assert np.abs(F - F_fd).max() / np.abs(F_fd).max() <= 1e-6


def test_left_jacobian_against_finite_differences():
    phi = np.array([0.4, -0.7, 1.1])
    h = 1e-6
    Jl = left_jacobian(phi)
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        dR = (so3_exp(phi + e) - so3_exp(phi - e)) / (2 * h) @ so3_exp(phi).T  # = [Jl e_k]x
        assert np.allclose([dR[2, 1], dR[0, 2], dR[1, 0]], Jl[:, k], atol=1e-8)


def test_measurement_jacobians_against_finite_differences_left_perturbation():
    sc = make_scenario("s3")
    _, _, Jd, Ju = measurement_jacobians(sc.pose, sc.p1_m, sc.p2_m)
    h = 1e-6
    for k in range(6):
        e = np.zeros(6)
        e[k] = h

        def meas(sign: float, e=e):
            R = so3_exp(sign * e[:3]) @ sc.pose.R
            p = Pose(R, sc.pose.t_m + sign * e[3:])
            return true_ranges(p, sc.p1_m, sc.p2_m), true_bearings(p, sc.p1_m, sc.p2_m)

        (dp, up), (dm, um) = meas(1.0), meas(-1.0)
        assert np.allclose((dp - dm) / (2 * h), Jd[:, k], atol=1e-7)
        assert np.allclose((up - um) / (2 * h), Ju[:, :, k], atol=1e-7)


@pytest.mark.parametrize("name", ["s2", "s3", "s4"])
def test_bearings_never_raise_the_bound_and_more_samples_lower_it(name):
    sc = make_scenario(name)
    noise = NOISES["mu0"]
    toa = crlb(sc.pose, sc.p1_m[:25], sc.p2_m[:25], noise, False)
    both = crlb(sc.pose, sc.p1_m[:25], sc.p2_m[:25], noise, True)
    assert np.linalg.eigvalsh(toa.cov - both.cov).min() >= -1e-9 * np.abs(toa.cov).max()
    more = crlb(sc.pose, sc.p1_m, sc.p2_m, noise, True)
    assert more.rmse_phi_rad < both.rmse_phi_rad and more.rmse_t_m < both.rmse_t_m


def test_rank_and_condition_flag_s1():
    sc = make_scenario("s1")
    b = crlb(sc.pose, sc.p1_m[:25], sc.p2_m[:25], NOISES["mu0"], True)
    assert b.rank < 6 and not b.observable and np.isinf(b.rmse_phi_rad)
    s2 = make_scenario("s2")
    good = crlb(s2.pose, s2.p1_m[:25], s2.p2_m[:25], NOISES["mu0"], True)
    assert good.rank == 6 and good.observable and np.isfinite(good.cond)
