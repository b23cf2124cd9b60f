"""SampleAssembler: matching by stamp, dead reckoning, windowing, every rejection reason (no ROS)."""

from __future__ import annotations

import numpy as np
import pytest

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.types import NS_PER_S, validate_window
from relloc_ros.io.assembler import AssemblerConfig, AssemblerError, SampleAssembler
from relloc_ros.sim.scenario import make_scenario, simulate

BASE_NS = 1_700_000_000 * NS_PER_S


def _feed(asm: SampleAssembler, sc, w, stamps_ns, order=("twist1", "twist2", "bearing", "range")) -> None:
    v1, v2 = sc.v1_mps, sc.v2_mps
    for n, s in enumerate(stamps_ns):
        for stream in order:
            if stream == "twist1":
                asm.add_twist1(s, v1[n])
            elif stream == "twist2":
                asm.add_twist2(s, v2[n])
            elif stream == "bearing" and w.u is not None:
                asm.add_bearing(s, w.u[n])
            elif stream == "range":
                asm.add_range(s, w.d_m[n], 0.1, 500.0)


def _setup(name="s2", n=30, need_bearing=True, **kw):
    sc = make_scenario(name, n_samples=n)
    w = simulate(sc, NoiseModel.from_db(-20), np.random.default_rng(1))
    cfg = AssemblerConfig(
        window_size=kw.pop("window_size", 10),
        need_bearing=need_bearing,
        p1_initial_m=sc.p1_m[0],
        p2_initial_m=sc.p2_m[0],
        **kw,
    )
    stamps = BASE_NS + np.round(sc.stamps_s * NS_PER_S).astype(np.int64)
    return sc, w, SampleAssembler(cfg), [int(s) for s in stamps]


def test_dead_reckoning_reproduces_tracks_and_batches():
    sc, w, asm, stamps = _setup(n=30)
    _feed(asm, sc, w, stamps)
    wins = []
    while (x := asm.pop_window()) is not None:
        wins.append(x)
    assert len(wins) == 3 and asm.rejections == {}
    for k, x in enumerate(wins):
        sl = slice(10 * k, 10 * k + 10)
        np.testing.assert_allclose(x.p1_m, sc.p1_m[sl], atol=1e-9)
        np.testing.assert_allclose(x.p2_m, sc.p2_m[sl], atol=1e-9)
        np.testing.assert_array_equal(x.d_m, w.d_m[sl])
        np.testing.assert_allclose(x.u, w.u[sl], atol=1e-12)
        assert x.stamps_ns.tolist() == stamps[sl] and x.last_stamp_ns == stamps[sl][-1]
        validate_window(x, need_bearings=True)


@pytest.mark.parametrize("order", [("range", "bearing", "twist2", "twist1"), ("bearing", "range", "twist1", "twist2")])
def test_any_arrival_order_gives_same_samples(order):
    sc, w, asm, stamps = _setup(n=20)
    _feed(asm, sc, w, stamps, order)
    asm.flush()
    x = asm.pop_window()
    np.testing.assert_allclose(x.p1_m, sc.p1_m[:10], atol=1e-9)
    assert asm.rejections == {} and asm.accepted == 20


def test_sliding_window_and_decimating_stride():
    sc, w, asm, stamps = _setup(n=14, window_stride=1)
    _feed(asm, sc, w, stamps)
    starts = []
    while (x := asm.pop_window()) is not None:
        starts.append(x.stamps_ns[0])
    assert starts == stamps[:5]
    sc, w, asm, stamps = _setup(n=40, window_stride=15)
    _feed(asm, sc, w, stamps)
    starts = []
    while (x := asm.pop_window()) is not None:
        starts.append(x.stamps_ns[0])
    assert starts == [stamps[0], stamps[15], stamps[30]]


def test_window_phase_staggers_every_window_and_keeps_the_stride():
    sc, w, asm, stamps = _setup(n=40, window_size=10, window_stride=5, window_phase=2)
    _feed(asm, sc, w, stamps)
    starts = []
    while (x := asm.pop_window()) is not None:
        starts.append(x.stamps_ns[0])
        np.testing.assert_allclose(x.d_m, w.d_m[stamps.index(x.stamps_ns[0]):][:10])
    assert starts == [stamps[i] for i in (2, 7, 12, 17, 22, 27)]
    sc, w, asm, stamps = _setup(n=40, window_size=10, window_stride=5)
    _feed(asm, sc, w, stamps)
    assert [asm.pop_window().stamps_ns[0] for _ in range(2)] == [stamps[0], stamps[5]]


def test_jittered_stamps_within_tolerance_match():
    sc, w, asm, stamps = _setup(n=10, sync_tolerance_ns=5_000_000)
    v1, v2 = sc.v1_mps, sc.v2_mps
    for n, s in enumerate(stamps):
        asm.add_twist1(s, v1[n])
        asm.add_twist2(s + 2_000_000, v2[n])
        asm.add_bearing(s - 3_000_000, w.u[n])
        asm.add_range(s, w.d_m[n])
    asm.flush()
    x = asm.pop_window()
    assert x is not None and asm.rejections == {}
    # UAV 2's dead-reckoned track is at its twist stamps (2 ms late); each sample carries it back 2 ms
    np.testing.assert_allclose(x.p2_m, sc.p2_m[:10] - 0.002 * v2[:10], atol=1e-9)
    np.testing.assert_allclose(x.p1_m, sc.p1_m[:10], atol=1e-9)


def _count(asm, reason):
    return asm.rejections.get(reason, 0)


def test_every_rejection_reason_is_counted_and_good_samples_kept():
    sc, w, asm, stamps = _setup(n=12, window_size=10)
    seen = []
    asm.on_reject = seen.append
    v1, v2 = sc.v1_mps, sc.v2_mps
    for n, s in enumerate(stamps):
        asm.add_twist1(s, v1[n])
        asm.add_twist2(s, v2[n])
        asm.add_bearing(s, w.u[n])
        asm.add_range(s, w.d_m[n], 0.1, 500.0)
        if n == 2:
            s_bad = s + 50_000_000  # between samples, no twist or bearing there
            assert asm.add_range(s + 1, float("nan")) == "nonfinite"
            assert asm.add_range(s + 2, float("inf")) == "nonfinite"
            assert asm.add_range(s + 3, 0.0) == "range_nonpositive"
            assert asm.add_range(s + 4, -1.0) == "range_nonpositive"
            assert asm.add_range(s + 5, 600.0, 0.1, 500.0) == "range_outside_limits"
            assert asm.add_range(s + 6, 0.05, 0.1, 500.0) == "range_outside_limits"
            assert asm.add_range(s, w.d_m[n]) == "duplicate_stamp"
            assert asm.add_range(s - 1, w.d_m[n]) == "out_of_order_stamp"
            assert asm.add_bearing(s_bad, [float("nan"), 0, 1]) == "nonfinite"
            assert asm.add_bearing(s_bad, [0, 0, 1.1]) == "bearing_not_unit"
            assert asm.add_bearing(s, w.u[n]) == "duplicate_stamp"
            assert asm.add_twist1(s, v1[n]) == "duplicate_stamp"
            assert asm.add_twist2(s - 5, v2[n]) == "out_of_order_stamp"
            assert asm.add_twist1(s_bad, [0, float("inf"), 0]) == "nonfinite"
            assert asm.add_range(s_bad, 30.0) is None  # waits, then has no twist
    asm.flush()
    assert _count(asm, "nonfinite") == 4
    assert _count(asm, "range_nonpositive") == 2
    assert _count(asm, "range_outside_limits") == 2
    assert _count(asm, "duplicate_stamp") == 3
    assert _count(asm, "out_of_order_stamp") == 2
    assert _count(asm, "bearing_not_unit") == 1
    assert _count(asm, "range_without_twist") == 1
    assert len(seen) == asm.rejected_total == 15
    assert asm.accepted == 12
    x = asm.pop_window()
    np.testing.assert_allclose(x.p1_m, sc.p1_m[:10], atol=1e-9)


def test_missing_bearing_and_missing_twist():
    sc, w, asm, stamps = _setup(n=12)
    v1, v2 = sc.v1_mps, sc.v2_mps
    for n, s in enumerate(stamps):
        if n != 3:
            asm.add_twist1(s, v1[n])
        asm.add_twist2(s, v2[n])
        if n != 5:
            asm.add_bearing(s, w.u[n])
        asm.add_range(s, w.d_m[n])
    asm.flush()
    assert asm.rejections == {"range_without_twist": 1, "missing_bearing": 1}
    assert asm.accepted == 10
    x = asm.pop_window()
    keep = [n for n in range(12) if n not in (3, 5)]
    # UAV 1's missing twist at sample 3: the step 2 -> 4 uses v_2, which is wrong by (v_3 - v_2) * dt
    np.testing.assert_allclose(x.p1_m[:2], sc.p1_m[:2], atol=1e-9)
    np.testing.assert_array_equal(x.d_m, w.d_m[keep][:10])


def test_toa_needs_no_bearing_and_timeout_gives_up():
    sc, w, asm, stamps = _setup(n=12, need_bearing=False, match_timeout_ns=500_000_000)
    for n, s in enumerate(stamps):
        asm.add_twist1(s, sc.v1_mps[n])
        asm.add_range(s, w.d_m[n])  # UAV 2's twists never come
    assert asm.rejections == {"range_without_twist": 12 - 3}  # the last 3 are within 0.5 s of the newest
    assert asm.pop_window() is None and asm.pending == 3


def test_a_dead_stream_holds_at_most_max_waiting_ranges():
    sc, w, asm, stamps = _setup(n=30, need_bearing=False, max_waiting=5)
    for n, s in enumerate(stamps):
        asm.add_twist1(s, sc.v1_mps[n])
        asm.add_range(s, w.d_m[n])
    assert asm.pending == 5 and asm.rejections == {"range_without_twist": 25}


def test_lagging_stream_at_any_pace_loses_nothing():
    # UAV 2's twists arrive 40 samples late (a fast replay with one slow topic): no timeout by default
    sc, w, asm, stamps = _setup(n=60, need_bearing=False)
    for n, s in enumerate(stamps):
        asm.add_twist1(s, sc.v1_mps[n])
        asm.add_range(s, w.d_m[n])
        if n >= 40:
            asm.add_twist2(stamps[n - 40], sc.v2_mps[n - 40])
    for n in range(20, 60):
        asm.add_twist2(stamps[n], sc.v2_mps[n])
    assert asm.rejections == {} and asm.accepted == 60


def test_wrong_bearing_frame():
    sc, w, asm, stamps = _setup(n=12, expected_bearing_frame="uav2")
    assert asm.add_bearing(stamps[0], w.u[0], "uav1") == "bearing_wrong_frame"
    assert asm.add_bearing(stamps[0], w.u[0], "uav2") is None


@pytest.mark.parametrize(
    "kw",
    [
        {"window_size": 3},
        {"window_stride": -1},
        {"window_stride": 5, "window_phase": 5},
        {"window_phase": -1},
        {"p1_initial_m": (0.0, float("nan"), 0.0)},
        {"p2_initial_m": (0.0, 0.0)},
        {"sync_tolerance_ns": -1},
        {"bearing_unit_tol": 0.0},
    ],
)
def test_bad_config_is_refused_with_a_message(kw):
    key = list(kw)[-1]
    with pytest.raises(AssemblerError, match=key):
        AssemblerConfig(**kw)
