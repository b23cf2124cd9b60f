"""The ROS-free swarm core: topic contract, K-UAV scenario, covariance propagation, cycle tests, fusion."""

from __future__ import annotations

import os

import numpy as np
import pytest

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import rotation_angle_rad, so3_exp
from relloc_ros.core.types import Pose
from relloc_ros.estimation.pipeline import solve_window
from relloc_ros.sim.scenario import dead_reckon
from relloc_ros.swarm import (
    CHI2_999_6DOF,
    PoseEstimate,
    SwarmTopics,
    TopicError,
    compose,
    cycle_test,
    fuse,
    invert,
    make_swarm,
    pose_error,
    simulate_swarm,
    triangle_tests,
)
from relloc_ros.swarm.frames import perturb, point_with_covariance
from relloc_ros.swarm.scenario import directed_edges
from relloc_ros.swarm.solver import window_phase

NOISE = NoiseModel.from_db(-20.0, eta=0.3)


# ------------------------------------------------------------------ topics
def test_default_topic_contract():
    t = SwarmTopics()
    assert t.name("twist", 3) == "uav_3/twist"
    assert t.name("odom", 3) == "uav_3/odom"
    assert t.name("range", 1, 4) == "uwb/uav_1/uav_4/range"
    assert t.name("bearing", 1, 4) == "uwb/uav_1/uav_4/bearing"
    assert t.name("pose", 1, 4) == "uav_1/neighbours/uav_4/relative_pose"
    assert t.name("truth_pose", 1, 4) == "truth/uav_1/neighbours/uav_4/relative_pose"
    assert t.name("frame", 2) == "uav_2/odom"


def test_topic_patterns_map_a_drivers_names():
    t = SwarmTopics(range="drone{i}/uwb/peer{j}/distance")
    assert t.name("range", 0, 7) == "drone0/uwb/peer7/distance"
    assert SwarmTopics.from_params({"topic_twist": "/fleet/r{i}/vel"}).name("twist", 5) == "/fleet/r5/vel"


@pytest.mark.parametrize("field, pattern, why", [
    ("range", "uwb/uav_{i}/range", "exactly the fields"),          # the neighbour is missing
    ("twist", "uav_{i}/{k}/twist", "exactly the fields"),          # an unknown field
    ("range", "uwb/uav {i}/uav_{j}", "invalid name"),              # a space
    ("pose", "{i}{j}x", "invalid name"),                           # starts with a digit
    ("range", "uwb/p{i}{j}/range", "does not tell"),               # (1, 11) and (11, 1) collide
])
def test_bad_topic_pattern_is_refused_with_a_reason(field, pattern, why):
    with pytest.raises(TopicError, match=why):
        SwarmTopics(**{field: pattern})


def test_topic_name_needs_distinct_ids():
    with pytest.raises(TopicError):
        SwarmTopics().name("range", 2, 2)
    with pytest.raises(TopicError):
        SwarmTopics().name("range", 2)


# ---------------------------------------------------------------- scenario
def test_swarm_scenario_is_seeded_and_consistent():
    a, b = make_swarm(5, seed=4), make_swarm(5, seed=4)
    assert np.array_equal(a.world_tracks_m(np.arange(10) / 5.0), b.world_tracks_m(np.arange(10) / 5.0))
    assert len(a.edges) == 20
    ts = a.stamps_s(0, 60)
    speed = np.linalg.norm(np.diff(a.world_tracks_m(ts), axis=1), axis=-1) * a.rate_hz
    assert speed.max() <= 10.0 + 1e-9
    loc = a.local_tracks_m(ts)
    assert np.allclose(loc[:, 0], 0.0, atol=1e-9)  # each local track starts at its odometry origin
    v = a.local_velocities_mps(0, 60)
    for k in range(5):  # the published velocities dead-reckon the local tracks exactly
        assert np.allclose(dead_reckon(loc[k, 0], v[k], ts), loc[k], atol=1e-9)
    for i, j in a.edges:  # the pair's truth maps j's local track onto i's view of it
        w = a.world_tracks_m(ts)
        assert np.allclose(a.frames[i].apply(a.relative_pose(i, j).apply(loc[j])), w[j], atol=1e-9)


def test_ranges_are_shared_by_both_directions_and_limited_by_max_range():
    sw = make_swarm(4, seed=2, max_range_m=35.0)
    m = simulate_swarm(sw, NOISE, np.random.default_rng(0), 0, 40)
    true_d = {e: np.linalg.norm(sw.world_tracks_m(sw.stamps_s(0, 40))[e[0]]
                                - sw.world_tracks_m(sw.stamps_s(0, 40))[e[1]], axis=1) for e in sw.edges}
    for i, j in sw.edges:
        assert np.array_equal(m.d_m[(i, j)], m.d_m[(j, i)], equal_nan=True)
        out = true_d[(i, j)] > 35.0
        assert np.all(np.isnan(m.d_m[(i, j)][out])) and np.all(np.isfinite(m.d_m[(i, j)][~out]))
        assert np.all(np.isnan(m.u[(i, j)][out]))
    assert any(np.any(np.isnan(d)) for d in m.d_m.values())  # the limit bites in this seeded swarm


def test_neighbour_graph_gives_both_directions_and_refuses_bad_edges():
    assert directed_edges(4, [(0, 1), (2, 3)]) == ((0, 1), (1, 0), (2, 3), (3, 2))
    assert make_swarm(4, graph=[(0, 1)]).edges == ((0, 1), (1, 0))
    for bad in ([(0, 0)], [(0, 4)], [(1, 2, 3)]):
        with pytest.raises(ValueError):
            directed_edges(4, bad)


def test_noise_free_swarm_every_pair_exact():
    sw = make_swarm(4, seed=1)
    m = simulate_swarm(sw, None, None, 0, 25)
    for i, j in sw.edges:
        r = solve_window("sdr_toa_aoa", m.window(i, j), NOISE)
        truth = sw.relative_pose(i, j)
        assert r.status == "ok", (i, j, r.message)
        assert rotation_angle_rad(r.pose.R, truth.R) <= 1e-4
        assert np.linalg.norm(r.pose.t_m - truth.t_m) <= 1e-3


# ------------------------------------------------------ frames and covariances
def _random_estimate(rng: np.random.Generator, scale: float = 1.0) -> PoseEstimate:
    A = rng.standard_normal((6, 6)) * 0.1 * scale
    return PoseEstimate(Pose(so3_exp(rng.uniform(-1, 1, 3)), rng.uniform(-30, 30, 3)), A @ A.T + 1e-4 * np.eye(6))


def _numeric_jacobian(f, n: int = 6, h: float = 1e-6) -> np.ndarray:
    cols = []
    for k in range(n):
        d = np.zeros(n)
        d[k] = h
        cols.append((f(d) - f(-d)) / (2 * h))
    return np.stack(cols, axis=1)


def test_compose_and_invert_propagate_the_covariance_to_first_order():
    rng = np.random.default_rng(3)
    a, b = _random_estimate(rng), _random_estimate(rng)
    ab = compose(a, b)
    Ja = _numeric_jacobian(lambda d: pose_error(compose(PoseEstimate(perturb(a.pose, d), a.cov_ros), b).pose, ab.pose))
    Jb = _numeric_jacobian(lambda d: pose_error(compose(a, PoseEstimate(perturb(b.pose, d), b.cov_ros)).pose, ab.pose))
    assert np.allclose(ab.cov_ros, Ja @ a.cov_ros @ Ja.T + Jb @ b.cov_ros @ Jb.T, rtol=1e-5, atol=1e-8)
    ia = invert(a)
    Ji = _numeric_jacobian(lambda d: pose_error(invert(PoseEstimate(perturb(a.pose, d), a.cov_ros)).pose, ia.pose))
    assert np.allclose(ia.cov_ros, Ji @ a.cov_ros @ Ji.T, rtol=1e-5, atol=1e-8)
    back = invert(ia)
    assert np.allclose(back.pose.R, a.pose.R) and np.allclose(back.pose.t_m, a.pose.t_m)
    assert np.allclose(back.cov_ros, a.cov_ros)
    p_local = rng.uniform(-5, 5, 3)
    p, cov = point_with_covariance(a, p_local)
    Jp = _numeric_jacobian(lambda d: perturb(a.pose, d).apply(p_local))
    assert np.allclose(p, a.pose.apply(p_local)) and np.allclose(cov, Jp @ a.cov_ros @ Jp.T, rtol=1e-5, atol=1e-8)


def test_cycle_statistic_is_chi_square_6_for_estimates_drawn_from_their_covariances():
    rng = np.random.default_rng(5)
    truth = [_random_estimate(rng, 0.05) for _ in range(2)]  # small: first order holds
    t_ab, t_bc = truth
    t_ac = compose(t_ab, t_bc)
    stats = []
    for _ in range(2000):
        draws = [PoseEstimate(perturb(x.pose, rng.multivariate_normal(np.zeros(6), x.cov_ros)), x.cov_ros)
                 for x in (t_ab, t_bc, PoseEstimate(t_ac.pose, 0.5 * t_ab.cov_ros))]
        stats.append(cycle_test(*draws).chi2)
    stats = np.array(stats)
    assert 5.6 < stats.mean() < 6.4
    assert np.mean(stats > CHI2_999_6DOF) < 0.01


def _noisy_book(k: int, seed: int, n: int = 25) -> tuple:
    sw = make_swarm(k, seed=seed)
    m = simulate_swarm(sw, NOISE, np.random.default_rng(seed), 0, n)
    book = {}
    for e in sw.edges:
        r = solve_window("sdr_toa_aoa", m.window(*e), NOISE)
        if r.confident:
            book[e] = PoseEstimate(r.pose, r.cov_ros)
    return sw, book


def _rotated(est: PoseEstimate, angle_rad: float, axis: np.ndarray = np.array([1.0, 0.0, 0.0])) -> PoseEstimate:
    return PoseEstimate(perturb(est.pose, np.concatenate([np.zeros(3), angle_rad * axis / np.linalg.norm(axis)])),
                        est.cov_ros)


def test_consistent_triangles_pass_and_a_corrupted_pair_fails():
    sw, book = _noisy_book(4, seed=3)
    assert len(book) == len(sw.edges)
    tests = triangle_tests(book)
    assert len(tests) == 4 and all(t.consistent for t in tests), [t.chi2 for t in tests]
    bad = dict(book)
    bad[(0, 2)] = _rotated(book[(0, 2)], 0.3)
    verdict = {t.triangle: t.consistent for t in triangle_tests(bad)}
    assert verdict == {(0, 1, 2): False, (0, 1, 3): True, (0, 2, 3): False, (1, 2, 3): True}


def _rmse(sw, book, keys) -> tuple[float, float]:
    e = np.array([pose_error(sw.relative_pose(*k), book[k].pose) for k in keys])
    return float(np.sqrt(np.mean(np.sum(e[:, :3] ** 2, 1)))), float(np.sqrt(np.mean(np.sum(e[:, 3:] ** 2, 1))))


def test_fusion_beats_pairwise_and_its_covariance_is_honest():
    sw, book = _noisy_book(5, seed=3)
    f = fuse(book)
    assert f.rejected == ()
    t_pair, r_pair = _rmse(sw, book, book)
    t_fused, r_fused = _rmse(sw, f.relative, book)
    assert t_fused < 0.7 * t_pair and r_fused < 0.7 * r_pair
    nees = [pose_error(sw.relative_pose(*k), f.relative[k].pose) for k in book]
    nees = [e @ np.linalg.solve(f.relative[k].cov_ros, e) for e, k in zip(nees, book, strict=True)]
    assert 2.0 < np.mean(nees) < 12.0
    # fused pairs are exactly consistent: every triangle composes
    fused_tests = triangle_tests(f.relative)
    assert all(np.linalg.norm(t.residual_ros) < 1e-6 for t in fused_tests)


def test_one_corrupt_uav_is_gated_out_and_does_not_harm_the_others():
    sw, book = _noisy_book(5, seed=3)
    rng = np.random.default_rng(0)  # confident and wrong, differently per pair: UAV 3's data are corrupt
    bad = {e: (_rotated(z, 0.4, rng.standard_normal(3)) if 3 in e else z) for e, z in book.items()}
    tests = triangle_tests(bad)
    assert all(t.consistent == (3 not in t.triangle) for t in tests)
    clean = fuse({e: z for e, z in book.items() if 3 not in e})
    f = fuse(bad)
    assert f.rejected and all(3 in e for e in f.rejected)
    others = [e for e in book if 3 not in e]
    t_bad, r_bad = _rmse(sw, f.relative, others)
    t_clean, r_clean = _rmse(sw, clean.relative, others)
    assert t_bad < 1.5 * t_clean and r_bad < 1.5 * r_clean
    assert t_bad < _rmse(sw, book, others)[0]


def test_snapshot_png_is_written(tmp_path):
    from relloc_ros.swarm.snapshot import snapshot_png

    sw, book = _noisy_book(3, seed=1)
    ts = sw.stamps_s(24, 25)
    loc = sw.local_tracks_m(ts)[:, 0]
    mine = {j: book[(0, j)] for j in (1, 2)}
    out = tmp_path / "s.png"
    snapshot_png(str(out), 0, mine, loc[0], {1: loc[1], 2: loc[2]}, {j: sw.relative_pose(0, j) for j in (1, 2)})
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


def test_fusion_edge_jacobian_matches_finite_differences():
    from relloc_ros.swarm.fusion import _edge_jacobian, _predict

    rng = np.random.default_rng(9)
    xi, xj = _random_estimate(rng).pose, _random_estimate(rng).pose
    p = _predict(xi, xj)
    Ji, Jj = _edge_jacobian(xi, xj)
    assert np.allclose(Ji, _numeric_jacobian(lambda d: pose_error(_predict(perturb(xi, d), xj), p)), atol=1e-6)
    assert np.allclose(Jj, _numeric_jacobian(lambda d: pose_error(_predict(xi, perturb(xj, d)), p)), atol=1e-6)


def test_reverse_test_flags_one_wrong_direction_of_a_pair():
    from relloc_ros.swarm import reverse_tests

    sw, book = _noisy_book(4, seed=3)
    assert all(t.consistent for t in reverse_tests(book))
    bad = dict(book)
    bad[(2, 1)] = _rotated(book[(2, 1)], 0.3)
    verdict = {t.triangle: t.consistent for t in reverse_tests(bad)}
    assert len(verdict) == 6 and verdict.pop((1, 2, 1)) is False and all(verdict.values())


def _route_test_one_by_one(book: dict, i: int, j: int, est: PoseEstimate) -> float:
    """The route statistic from :func:`relloc_ros.swarm.consistency.routes`, composed one route at a time."""
    from relloc_ros.swarm.consistency import routes

    zs = routes({e: z for e, z in book.items() if e != (i, j)}, i, j)
    info = sum(np.linalg.inv(z.cov_ros) for z in zs)
    vec = sum(np.linalg.inv(z.cov_ros) @ pose_error(z.pose, est.pose) for z in zs)
    m_cov = np.linalg.inv(info)
    m = m_cov @ vec
    return float(m @ np.linalg.solve(m_cov + est.cov_ros, m))


def test_route_test_in_one_batch_equals_the_routes_composed_one_by_one():
    from relloc_ros.swarm.consistency import DenseBook, route_test

    sw, book = _noisy_book(6, seed=4)
    for e in ((0, 3), (4, 1), (5, 2)):  # some edges known in one direction only: inverted
        book.pop(e, None)
    dense = DenseBook.of(book, 6)
    for (i, j), est in book.items():
        got = dense.route_test(i, j, est)
        assert got.routes == int((j, i) in book) + sum(
            1 for k in range(6) if k not in (i, j) and {(i, k), (k, i)} & set(book) and {(k, j), (j, k)} & set(book))
        assert got.chi2 == pytest.approx(_route_test_one_by_one(book, i, j, est), rel=1e-9)
        assert route_test(book, i, j, est).chi2 == pytest.approx(got.chi2, rel=1e-12)
    assert route_test({(0, 1): book[(0, 1)]}, 0, 1, book[(0, 1)]) is None  # no other route


def test_route_test_catches_an_error_most_triangles_miss():
    from relloc_ros.swarm.consistency import route_test

    sw, book = _noisy_book(8, seed=6)
    assert len(book) == len(sw.edges)
    assert all(route_test(book, *e, z).consistent for e, z in book.items())  # no false alarm on 56 pairs
    # (0, 1), its reverse direction unknown, moved by 5.5 standard deviations along its least certain direction
    w, v = np.linalg.eigh(book[(0, 1)].cov_ros)
    moved = PoseEstimate(perturb(book[(0, 1)].pose, 5.5 * np.sqrt(w[-1]) * v[:, -1]), book[(0, 1)].cov_ros)
    bad = {**{e: z for e, z in book.items() if e != (1, 0)}, (0, 1): moved}
    triangles = [t for t in triangle_tests(bad) if {0, 1} <= set(t.triangle)]
    test = route_test(bad, 0, 1, moved)
    assert len(triangles) == 6 and sum(t.consistent for t in triangles) >= 4, [t.chi2 for t in triangles]
    assert test.routes == 6 and not test.consistent, test  # a majority vote of the triangles would miss it


@pytest.mark.parametrize("k, stride", [(10, 5), (6, 25), (3, 2), (4, 7)])
def test_window_phases_spread_the_pairs_evenly_and_match_both_directions(k, stride):
    pairs = [(a, b) for a in range(k) for b in range(a + 1, k)]
    phases = [window_phase(a, b, k, stride) for a, b in pairs]
    assert all(window_phase(b, a, k, stride) == p for (a, b), p in zip(pairs, phases))
    assert all(0 <= p < stride for p in phases)
    counts = np.bincount(phases, minlength=stride)
    assert counts.max() - counts.min() <= 1
    with pytest.raises(ValueError, match="distinct ids"):
        window_phase(2, 2, k, stride)
    with pytest.raises(ValueError, match="distinct ids"):
        window_phase(0, k, k, stride)


def test_solver_workers_start_with_one_blas_thread_and_leave_this_process_environment_alone(monkeypatch):
    from pathlib import Path

    from relloc_ros.swarm.pool import SINGLE_THREAD_VARS, SolverWorker

    for var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")  # a user's own setting is kept
    before = dict(os.environ)
    wk = SolverWorker()
    try:
        wk.wait_started()
        raw = Path(f"/proc/{wk.pid}/environ").read_bytes().split(b"\0")
        env = dict(kv.decode().split("=", 1) for kv in raw if b"=" in kv)
    finally:
        wk.close()
    assert env["OPENBLAS_NUM_THREADS"] == "1" and env["MKL_NUM_THREADS"] == "1" and env["OMP_NUM_THREADS"] == "3"
    assert set(SINGLE_THREAD_VARS) <= set(env)
    assert dict(os.environ) == before
