"""The compiled kernels agree with the numpy path they mirror (to rounding-level tolerances, never bitwise)."""

from __future__ import annotations

import numpy as np
import pytest

from relloc_ros import kernels
from relloc_ros.core.likelihood import Likelihood
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import exp_left
from relloc_ros.core.types import Pose, Window
from relloc_ros.estimation import lifting, sdr
from relloc_ros.estimation.ambiguity import _diverse, _rotation_grid, grid_starts_toa
from relloc_ros.kernels.inputs import lm_stop
from relloc_ros.kernels.lm import lm_toa_batch
from relloc_ros.kernels.polish import polish_toa_gn
from relloc_ros.sim.scenario import make_scenario, simulate
from relloc_ros.solvers.lm import kernel_inputs, refine

pytestmark = pytest.mark.skipif(not kernels.NUMBA, reason="numba not installed or RELLOC_ROS_NO_NUMBA set")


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
    R, t, f, dec, acc, F = lm_toa_batch(Rs, ts, *kernel_inputs(lik), lm_stop(25, 1e-6))
    for i, p in enumerate(starts):
        with kernels.use_backend("numpy"):
            one = refine(w, noise, p.R, p.t_m, False, max_iter=25, likelihood=lik)
        assert acc[i] == one.iterations and (dec[i] < 1e-6) == one.converged
        assert abs(f[i] - one.nll) < 1e-8 * max(1.0, abs(one.nll))
        if name == "s1":  # unobservable: rounding drifts along the null directions, the NLL does not
            continue
        assert np.allclose(R[i], one.R, atol=1e-8) and np.allclose(t[i], one.t_m, atol=1e-6)
        assert np.allclose(F[i], one.fisher_left, rtol=1e-6, atol=1e-9 * np.max(np.abs(one.fisher_left)))


@pytest.mark.parametrize(("name", "mu", "eta"), [("s2", 0.0, 0.3), ("s3", 2.0, 0.3), ("s4", 0.0, 3.0)])
def test_compiled_batch_with_bearings_equals_the_scalar_refinement(name: str, mu: float, eta: float) -> None:
    """The bearing likelihood through lm_batch / evaluate_full: refine's iterations, its minima and NLLs."""
    noise = NoiseModel.from_db(-20, mu=mu, d_ref_m=30.0, eta=eta)
    sc = make_scenario(name, n_samples=25)
    w = simulate(sc, noise, np.random.default_rng(5))
    lik = Likelihood(w, noise, True)
    far = Pose(exp_left(np.array([0.3, -0.2, 0.4])) @ sc.pose.R, sc.pose.t_m + 3.0)
    starts = [sc.pose, far, *grid_starts_toa(lik, top=4)]
    batch = compiled_refine_batch(lik, starts)
    for p, b in zip(starts, batch, strict=True):
        with kernels.use_backend("numpy"):
            one = refine(w, noise, p.R, p.t_m, True, max_iter=25, likelihood=lik)
        assert b.iterations == one.iterations and b.converged == one.converged
        assert abs(b.nll - one.nll) < 1e-8 * max(1.0, abs(one.nll))
        assert np.allclose(b.R, one.R, atol=1e-8) and np.allclose(b.t_m, one.t_m, atol=1e-6)
        assert np.allclose(b.fisher_left, one.fisher_left, rtol=1e-6, atol=1e-9 * np.max(np.abs(one.fisher_left)))
    assert batch[1].converged and rotation_gap(batch[1].R, far.R) > 0.1  # the far start did travel


def compiled_refine_batch(lik: Likelihood, starts: list[Pose]) -> list:
    from relloc_ros.solvers.lm import _refine_batch_compiled

    Rs = np.stack([p.R for p in starts])
    ts = np.stack([p.t_m for p in starts])
    return _refine_batch_compiled(lik, Rs, ts, 25)


def rotation_gap(Ra: np.ndarray, Rb: np.ndarray) -> float:
    from relloc_ros.core.so3 import rotation_angle_rad

    return rotation_angle_rad(Ra, Rb)


def test_singular_start_is_rejected_not_raised() -> None:
    w, noise = _toa_window("s3", 0.0, 5)
    lik = Likelihood(w, noise, False)
    far = Pose(np.eye(3), np.full(3, 1e9))  # every range residual huge, Fisher information ~0
    R, t, f, dec, acc, F = lm_toa_batch(far.R[None], far.t_m[None], *kernel_inputs(lik), lm_stop(5, 1e-6))
    assert np.all(np.isfinite(R)) and np.all(np.isfinite(t))


def test_warm_up_makes_the_kernels_ready() -> None:
    assert kernels.warm_up() == "ready" and kernels.state() == "ready"
    with kernels.use_backend("numba"):
        assert kernels.use_compiled()
    with kernels.use_backend("numpy"):
        assert not kernels.use_compiled()


# ----------------------------------------------------------- polish and grid twins
# The polish kernel agrees with the numpy path to rounding: at the basin floor the Gauss-Newton
# accept/reject is decided by rounding, so the answers differ by up to ~1e-8; the tests allow 1e-6.
# The whole SDR-TOA differs more: its first SDP pass is solved to 1e-4 (either loop) and that answer
# sets the second pass's weights, so the two back ends' answers differ by up to ~1e-5 (allowed 1e-4:
# the first pass's tolerance; the ML refinement of the pipeline removes the difference).
POLISH_TOL = 1e-6
SDR_TOL = 1e-4
GRID_TOL = 1e-9
_EQ_CASES = [("s2", 11), ("s2", 12), ("s3", 11), ("s3", 12), ("s3", 13), ("s4", 11), ("s4", 12)]


def _polish_problem(w: Window, noise: NoiseModel) -> tuple[np.ndarray, ...]:
    """Lifted rows, reweighted weights and the unpolished SDR answer (scaled units) of a window."""
    sc = lifting.scale_window(w)
    A, b = lifting.toa_rows(sc.p1, sc.p2, sc.d)
    e = sdr.estimate("sdr_toa", w, noise, polish=False)
    t = (e.t_m + e.R @ sc.c2 - sc.c1) / sc.length_m  # back to the scaled, centred frame
    return A, b, lifting.toa_weights(sc.p1, sc.p2, e.R, t, noise, sc.length_m), e.R, t


def _polish_both(*args: np.ndarray) -> tuple[tuple, tuple]:
    with kernels.use_backend("numba"):
        compiled = sdr.polish_toa(*args)
    with kernels.use_backend("numpy"):
        plain = sdr.polish_toa(*args)
    return compiled, plain


@pytest.mark.parametrize(("name", "seed"), _EQ_CASES)
def test_compiled_polish_equals_numpy(name: str, seed: int) -> None:
    A, b, wts, R, t = _polish_problem(*_toa_window(name, 0.0, seed))
    away = (exp_left(np.array([0.3, -0.2, 0.1])) @ R, t + np.array([0.2, -0.1, 0.1]))  # far from the minimum
    for start in ((R, t), away):
        (Rc, tc), (Rn, tn) = _polish_both(A, b, wts, *start)
        assert np.max(np.abs(Rc - Rn)) <= POLISH_TOL and np.max(np.abs(tc - tn)) <= POLISH_TOL
    assert np.max(np.abs(Rc - away[0])) > 1e-2  # the far start did move


@pytest.mark.parametrize(("name", "seed"), [c for c in _EQ_CASES if c[0] != "s4"])
def test_compiled_sdr_toa_equals_numpy(name: str, seed: int) -> None:
    """Tight relaxations only: on s4 (two global minima, the SDP not rank one) the extracted pose is
    whichever the iterates approach; the pipeline's candidate search, not the SDR, decides there."""
    w, noise = _toa_window(name, 0.0, seed)
    with kernels.use_backend("numba"):
        compiled = sdr.estimate("sdr_toa", w, noise)
    with kernels.use_backend("numpy"):
        plain = sdr.estimate("sdr_toa", w, noise)
    assert np.max(np.abs(compiled.R - plain.R)) <= SDR_TOL
    assert np.max(np.abs(compiled.t_m - plain.t_m)) <= SDR_TOL * max(1.0, float(np.max(np.abs(plain.t_m))))


def test_compiled_polish_hands_a_nonfinite_input_back() -> None:
    A, b, wts, R, t = _polish_problem(*_toa_window("s3", 0.0, 11))
    bad = b.copy()
    bad[3] = np.nan
    _, _, ok = polish_toa_gn(A, bad, np.sqrt(wts), R, t, 15)
    assert not ok  # sdr.polish_toa then runs the numpy reference


@pytest.mark.parametrize(("name", "seed"), [*_EQ_CASES, ("s3", 4)])
def test_compiled_grid_starts_equal_numpy(name: str, seed: int) -> None:
    w, noise = _toa_window(name, 0.0, seed)
    lik = Likelihood(w, noise, False)
    with kernels.use_backend("numba"):
        compiled = grid_starts_toa(lik, top=12)
    with kernels.use_backend("numpy"):
        plain = grid_starts_toa(lik, top=12)
    assert len(compiled) == len(plain) == 12
    for a in compiled:  # the same grid rotations picked, in any order (near-equal costs may sort either way)
        match = [b for b in plain if np.allclose(a.R, b.R, atol=1e-12)]
        assert len(match) == 1 and np.allclose(a.t_m, match[0].t_m, rtol=GRID_TOL, atol=GRID_TOL)


def test_compiled_diverse_picks_equal_numpy() -> None:
    Rs = _rotation_grid(512)
    rng = np.random.default_rng(7)
    orders = [rng.permutation(512) for _ in range(5)]
    with kernels.use_backend("numba"):
        compiled = [_diverse(Rs, o, top, ang) for o in orders for top, ang in ((12, 0.5), (40, 1.0), (600, 2.5))]
    with kernels.use_backend("numpy"):
        plain = [_diverse(Rs, o, top, ang) for o in orders for top, ang in ((12, 0.5), (40, 1.0), (600, 2.5))]
    assert compiled == plain
    assert any(len(p) < top for p, top in zip(plain, [12, 40, 600] * 5, strict=True))  # a run out of free rotations


@pytest.mark.parametrize(("name", "eta"), [("s2", 0.3), ("s3", 1.0), ("s4", 3.0)])
def test_compiled_cwls_polish_equals_numpy(name: str, eta: float) -> None:
    """joint._polish through polish_cwls: the joint 17 x 17 and the reduced 10 x 10 TOA-AOA problems."""
    from relloc_ros.estimation import joint

    noise = NoiseModel.from_db(-20, eta=eta)
    w = simulate(make_scenario(name, n_samples=25), noise, np.random.default_rng(8))
    sc = lifting.scale_window(w)
    R0, t0 = joint.linear_aoa_start(w)
    prob17 = joint._problem(w, noise)
    prob10 = joint._aoa_problem(sc, joint._aoa_base_rows(sc, np.asarray(w.u, float)), None)
    for prob, t in ((prob17, prob17.scaled_t(R0, t0)), (prob10, np.zeros(3))):
        with kernels.use_backend("numba"):
            Rc, tc, cc = joint._polish(prob, R0, t)
        Rn, tn, cn = joint._polish_numpy(prob, R0, t)
        assert np.max(np.abs(Rc - Rn)) < POLISH_TOL and np.max(np.abs(tc - tn)) < POLISH_TOL
        assert abs(cc - cn) <= 1e-8 * abs(cn)
        assert rotation_gap(Rc, R0) > 1e-6  # the polish moved the linear start
        if prob.size == 10:
            assert np.array_equal(tc, t)  # t is eliminated: untouched


@pytest.mark.parametrize(("name", "eta", "seed"), [("s2", 0.3, 1), ("s3", 1.0, 2), ("s4", 3.0, 3), ("s3", 0.3, 4)])
def test_compiled_certificate_equals_numpy(name: str, eta: float, seed: int) -> None:
    """ambiguity.certify through certificate_spectrum: the same verdict and spectrum on the TOA-AOA CWLS (10 x 10)
    and the TOA CWLS (17 x 17), at the polished answer and at a point off it (where the multiplier steps run)."""
    from relloc_ros.estimation import joint
    from relloc_ros.estimation.ambiguity import _certificate_spectrum, certify

    noise = NoiseModel.from_db(-20, eta=eta)
    w = simulate(make_scenario(name, n_samples=25), noise, np.random.default_rng(seed))
    sc = lifting.scale_window(w)
    R0, t0 = joint.linear_aoa_start(w)
    prob10 = joint._aoa_problem(sc, joint._aoa_base_rows(sc, np.asarray(w.u, float)), None)
    prob17 = joint._toa_problem(sc, joint._toa_base_rows(sc), np.ones(w.n))
    checked = 0
    for prob, Cs in ((prob10, joint._rotation_stack()), (prob17, joint._constraint_stack())):
        R, t, _ = joint._polish_numpy(prob, R0, prob.scaled_t(R0, t0))
        for Ry in (R, exp_left(np.array([0.2, -0.1, 0.15])) @ R):
            y = prob.lift(Ry, t)
            with kernels.use_backend("numba"):
                c = certify(prob.D, y, Cs)
            rel, res = _certificate_spectrum(prob.D, y, Cs, 12)
            assert c.certified == (rel > -1e-7 and res < 1e-6)
            assert abs(c.min_eig_rel - rel) < 1e-8 and abs(c.residual_rel - res) < 1e-8 * max(1.0, res)
            checked += c.certified
    assert checked >= 1  # at least one certified answer among them (not only failures compared)


@pytest.mark.parametrize(("name", "eta", "mu", "some_certified"),
                         [("s2", 0.3, 0.0, True), ("s3", 1.0, 2.0, True), ("s4", 3.0, 0.0, True),
                          ("s1", 0.3, 0.0, False)])
def test_compiled_certified_toa_aoa_equals_numpy(name: str, eta: float, mu: float, some_certified: bool) -> None:
    """joint.certified_sdr('sdr_toa_aoa') through certified_aoa: the same verdict and, when certified, the same
    certificate and answer (s1's relaxation is not tight: both refuse every window)."""
    from relloc_ros.estimation import joint

    noise = NoiseModel.from_db(-20, mu=mu, d_ref_m=30.0, eta=eta)
    sc = make_scenario(name, n_samples=25)
    certified = 0
    for seed in range(4):
        w = simulate(sc, noise, np.random.default_rng(seed))
        with kernels.use_backend("numba"):
            c = joint.certified_sdr("sdr_toa_aoa", w, noise)
        with kernels.use_backend("numpy"):
            n = joint.certified_sdr("sdr_toa_aoa", w, noise)
        assert c.certificate.certified == n.certificate.certified
        if n.estimate is None:
            assert c.estimate is None
            continue
        certified += 1
        assert abs(c.certificate.min_eig_rel - n.certificate.min_eig_rel) < 1e-6
        assert rotation_gap(c.estimate.R, n.estimate.R) < POLISH_TOL
        scale = max(1.0, float(np.abs(n.estimate.t_m).max()))
        assert np.max(np.abs(c.estimate.t_m - n.estimate.t_m)) < POLISH_TOL * scale
    assert (certified >= 1) == some_certified


def test_compiled_exact_map_and_gate_equal_numpy() -> None:
    """canonical.ros_cov_back_exact and lever_bend_second_order through their compiled twins: far pairs' windows
    (where the map bends), a near window and a singular rotation block (the pseudo-inverse branch)."""
    from relloc_ros.estimation import canonical
    from relloc_ros.estimation.pipeline import solve_window
    from relloc_ros.swarm import make_swarm, simulate_swarm

    noise = NoiseModel.from_db(-20, eta=0.3)
    sw = make_swarm(10, seed=7)
    m = simulate_swarm(sw, noise, np.random.default_rng(8), 0, 30)
    covs = []
    for e in [(8, 9), (0, 5), (2, 7)]:
        w = m.window(*e, 0, 25)
        f = canonical.frames_of(w)
        r = solve_window("sdr_toa_aoa", canonical.to_canonical(w, f), noise)
        covs.append((r.cov_ros, r.pose, f))
    singular = covs[0][0].copy()
    singular[3:, :] = 0.0
    singular[:, 3:] = 0.0
    singular[5, 5] = 1e-4  # rank-one rotation block
    covs.append((singular, covs[0][1], covs[0][2]))
    for cov_c, pose_c, f in covs:
        R = canonical.pose_back(pose_c, f).R
        with kernels.use_backend("numba"):
            ut_c = canonical.ros_cov_back_exact(cov_c, pose_c, f)
            q_c = canonical.lever_bend_second_order(cov_c, R, f)
        with kernels.use_backend("numpy"):
            ut_n = canonical.ros_cov_back_exact(cov_c, pose_c, f)
            q_n = canonical.lever_bend_second_order(cov_c, R, f)
        assert np.allclose(ut_c, ut_n, rtol=1e-9, atol=1e-12 * np.max(np.abs(ut_n)))
        assert np.allclose(q_c, q_n, rtol=1e-9, atol=1e-12 * max(np.max(np.abs(q_n)), 1e-300))
        assert np.max(np.abs(q_n)) > 0  # a lever arm: the gate has something to compare


def test_compiled_published_crlb_equals_numpy() -> None:
    """pipeline._published_crlb through kernels.publish.published_crlb: pose, bound (both parametrisations, its
    condition) and the published covariance with its bend, on far swarm pairs (the exact map bends: both sides of
    the gate) and near windows."""
    from relloc_ros.estimation import canonical, pipeline
    from relloc_ros.swarm import make_swarm, simulate_swarm

    noise = NoiseModel.from_db(-20, eta=0.3)
    sw = make_swarm(10, seed=7)
    m = simulate_swarm(sw, noise, np.random.default_rng(8), 0, 30)
    windows = [m.window(*e, 0, 25) for e in sw.edges[:12]]
    windows += [simulate(make_scenario(name, n_samples=25), noise, np.random.default_rng(3)) for name in ("s2", "s3")]
    bends = []
    for w in windows:
        f = canonical.frames_of(w)
        with kernels.use_backend("numpy"):
            r = pipeline.solve_window("sdr_toa_aoa", canonical.to_canonical(w, f), noise)
        lik = Likelihood(canonical.to_canonical(w, f), noise, True)
        _, _, F_c = lik.evaluate(r.pose.R, r.pose.t_m)
        cov_left_c = np.linalg.inv(F_c)
        with kernels.use_backend("numba"):
            pc, bc, cc, kc = pipeline._published_crlb(r.pose, F_c, cov_left_c, f)
        with kernels.use_backend("numpy"):
            pn, bn, cn, kn = pipeline._published_crlb(r.pose, F_c, cov_left_c, f)
        assert np.allclose(pc.R, pn.R, atol=1e-12) and np.allclose(pc.t_m, pn.t_m, rtol=1e-12, atol=1e-9)
        for a, b in ((bc.fisher, bn.fisher), (bc.cov, bn.cov), (bc.cov_left, bn.cov_left), (cc, cn)):
            assert np.allclose(a, b, rtol=1e-8, atol=1e-10 * np.max(np.abs(b)))
        assert bc.rank == bn.rank == 6 and abs(bc.cond - bn.cond) <= 1e-6 * bn.cond
        assert abs(kc - kn) <= 1e-8 * kn
        bends.append(kn)
    assert min(bends) == 1.0 and max(bends) > pipeline.UT_GATE  # the gate's both sides were compared


def test_compiled_track_axes_equal_numpy() -> None:
    """canonical._axes through kernels.canonical.track_axes: curved, closed (no chord), straight and stationary
    tracks, each a proper rotation's rows."""
    from relloc_ros.estimation import canonical
    from relloc_ros.kernels.canonical import track_axes

    rng = np.random.default_rng(4)
    s = np.linspace(0.0, 1.0, 25)[:, None]
    curved = rng.normal(size=(25, 3)).cumsum(axis=0)
    closed = np.concatenate([np.cos(2 * np.pi * s), np.sin(2 * np.pi * s), 0.1 * s], axis=1)
    closed[-1] = closed[0]
    straight = s * np.array([[1.0, 2.0, -0.5]])
    for x in (curved, closed, straight, np.zeros((5, 3)), 1e6 + curved):
        xc = np.ascontiguousarray(x - x.mean(axis=0))
        a_c, a_n = track_axes(xc), canonical._axes(xc)
        assert np.allclose(a_c, a_n, atol=1e-12)
        assert np.allclose(a_c @ a_c.T, np.eye(3), atol=1e-12) and np.linalg.det(a_c) > 0


@pytest.mark.parametrize(("name", "with_bearings"), [("s2", True), ("s3", False), ("s4", True)])
def test_compiled_residual_sums_equal_numpy(name: str, with_bearings: bool) -> None:
    """robust.consistency through kernels.lm.residual_sums: the chi-square and its dof at the truth and off it,
    with some bearings at weight 0 (left out of both)."""
    from relloc_ros.estimation.robust import consistency

    noise = NoiseModel.from_db(-20, mu=2.0, d_ref_m=30.0, eta=0.3)
    sc = make_scenario(name, n_samples=25)
    w = simulate(sc, noise, np.random.default_rng(6))
    lik = Likelihood(w, noise, with_bearings)
    if with_bearings:
        lik.bw = lik.bw * (np.arange(lik.d.shape[0]) % 4 != 0)
    for pose in (sc.pose, Pose(exp_left(np.array([0.05, -0.02, 0.03])) @ sc.pose.R, sc.pose.t_m + 0.4)):
        with kernels.use_backend("numba"):
            a = consistency(lik, pose)
        with kernels.use_backend("numpy"):
            b = consistency(lik, pose)
        assert a.dof == b.dof and a.threshold == b.threshold
        assert abs(a.chi2 - b.chi2) <= 1e-10 * b.chi2


def _noisy_book(k: int, seed: int) -> tuple[object, list]:
    """A K-UAV DenseBook of noisy relative poses with random covariances; some pairs known one way only,
    some not at all."""
    from relloc_ros.swarm.consistency import DenseBook
    from relloc_ros.swarm.frames import PoseEstimate

    rng = np.random.default_rng(seed)
    Rw = [exp_left(rng.normal(size=3)) for _ in range(k)]
    tw = [rng.normal(size=3) * 10.0 for _ in range(k)]
    book = DenseBook.empty(k)
    for i in range(k):
        for j in range(k):
            if i == j or rng.random() < 0.25:
                continue
            A = rng.normal(size=(6, 6)) * 0.02
            C = A @ A.T + 1e-4 * np.eye(6)
            R = exp_left(rng.multivariate_normal(np.zeros(3), C[3:, 3:])) @ Rw[i].T @ Rw[j]
            t = Rw[i].T @ (tw[j] - tw[i]) + rng.multivariate_normal(np.zeros(3), C[:3, :3])
            book.set((i, j), PoseEstimate(Pose(R, t), C))
    return book, [PoseEstimate(Pose(Rw[i].T @ Rw[j], Rw[i].T @ (tw[j] - tw[i])), 1e-3 * np.eye(6))
                  for i, j in ((0, 1), (2, 3), (4, 1))]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compiled_route_test_equals_numpy(seed: int) -> None:
    """DenseBook.route_test through kernels.routes.route_chi2: the same routes and chi-square (to rounding)
    at the truth and off it, None where no route is known, inf for a singular route covariance."""
    book, truths = _noisy_book(6, seed)
    pairs = ((0, 1), (2, 3), (4, 1))
    for (i, j), est in zip(pairs, truths, strict=True):
        off = type(est)(Pose(exp_left(np.array([0.05, -0.02, 0.03])) @ est.pose.R, est.pose.t_m + 0.4), est.cov_ros)
        for e in (est, off):
            with kernels.use_backend("numba"):
                a = book.route_test(i, j, e)
            with kernels.use_backend("numpy"):
                b = book.route_test(i, j, e)
            assert a is not None and b is not None
            assert a.routes == b.routes >= 1 and a.threshold == b.threshold
            assert abs(a.chi2 - b.chi2) <= 1e-9 * max(b.chi2, 1.0)
    lone = type(book).empty(4)
    lone.set((0, 1), truths[0])
    for backend in ("numba", "numpy"):
        with kernels.use_backend(backend):
            assert lone.route_test(0, 1, truths[0]) is None
    bad = book.copy()
    bad.known[1, 0] = True
    bad.cov_ros[1, 0] = 0.0  # a singular route covariance
    for backend in ("numba", "numpy"):
        with kernels.use_backend(backend):
            assert bad.route_test(0, 1, truths[0]).chi2 == np.inf
