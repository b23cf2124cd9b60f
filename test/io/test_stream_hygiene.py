"""Stream hygiene of the sample assembler: glitched twists, bad stamps, clock resets, gaps, bursts (no ROS).

Every case feeds one good s2 run plus the glitch and checks that the windows after it hold exactly the
true positions again (the assembler's dead reckoning reproduces the simulator's tracks to rounding).
"""

from __future__ import annotations

import numpy as np
import pytest

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.types import NS_PER_S
from relloc_ros.io.assembler import AssemblerConfig, SampleAssembler
from relloc_ros.sim.scenario import make_scenario, simulate

BASE_NS = 1_700_000_000 * NS_PER_S
DAY_NS = 86_400 * NS_PER_S


def _run(n: int = 30, need_bearing: bool = True, **kw):
    sc = make_scenario("s2", n_samples=n)
    w = simulate(sc, NoiseModel.from_db(-20), np.random.default_rng(1))
    cfg = AssemblerConfig(window_size=kw.pop("window_size", 10), need_bearing=need_bearing,
                          p1_initial_m=sc.p1_m[0], p2_initial_m=sc.p2_m[0], **kw)
    stamps = [int(s) for s in BASE_NS + np.round(sc.stamps_s * NS_PER_S).astype(np.int64)]
    return sc, w, SampleAssembler(cfg), stamps


def _sample(asm, sc, w, stamps, n):
    asm.add_twist1(stamps[n], sc.v1_mps[n])
    asm.add_twist2(stamps[n], sc.v2_mps[n])
    if asm.config.need_bearing:
        asm.add_bearing(stamps[n], w.u[n])
    asm.add_range(stamps[n], w.d_m[n], 0.1, 500.0)


def _windows(asm):
    asm.flush()
    out = []
    while (x := asm.pop_window()) is not None:
        out.append(x)
    return out


def _assert_exact(wins, sc, stamps):
    """Each window's positions are the true positions at its stamps."""
    assert wins
    index = {s: k for k, s in enumerate(stamps)}
    for x in wins:
        k = [index[int(s)] for s in x.stamps_ns]
        np.testing.assert_allclose(x.p1_m, sc.p1_m[k], atol=1e-9)
        np.testing.assert_allclose(x.p2_m, sc.p2_m[k], atol=1e-9)


def _glitch_run(glitch, at: int = 12, n: int = 30):
    sc, w, asm, stamps = _run(n)
    for k in range(n):
        if k == at:
            glitch(asm, stamps)
        _sample(asm, sc, w, stamps, k)
    return sc, asm, stamps, _windows(asm)


@pytest.mark.parametrize("uav", [1, 2])
def test_a_twist_stamped_one_day_ahead_is_rejected_and_changes_nothing(uav):
    def glitch(asm, stamps):
        getattr(asm, f"add_twist{uav}")(stamps[11] + DAY_NS, (1.0, 0.0, 0.0))

    sc, asm, stamps, wins = _glitch_run(glitch)
    assert len(wins) == 3 and asm.accepted == 30
    assert asm.rejections == {"stamp_far_future": 1}
    _assert_exact(wins, sc, stamps)


@pytest.mark.parametrize("uav", [1, 2])
def test_a_1000_mps_twist_spike_is_rejected_and_changes_nothing(uav):
    def glitch(asm, stamps):
        getattr(asm, f"add_twist{uav}")(stamps[11] + 100_000_000, (1000.0, 0.0, 0.0))

    sc, asm, stamps, wins = _glitch_run(glitch)
    assert asm.rejections == {"twist_implausible_speed": 1} and len(wins) == 3
    _assert_exact(wins, sc, stamps)


def test_an_implausible_acceleration_is_rejected():
    def glitch(asm, stamps):
        asm.add_twist1(stamps[11] + 100_000_000, np.asarray((40.0, 0.0, 0.0)))  # 40 m/s within 0.1 s of ~5 m/s

    sc, asm, stamps, wins = _glitch_run(glitch)
    assert asm.rejections == {"twist_implausible_accel": 1}
    _assert_exact(wins, sc, stamps)


@pytest.mark.parametrize("uav", [1, 2])
def test_a_zero_first_stamp_is_rejected_and_the_track_starts_at_the_first_good_twist(uav):
    def glitch(asm, stamps):
        getattr(asm, f"add_twist{uav}")(0, (3.0, 1.0, 0.0))

    sc, asm, stamps, wins = _glitch_run(glitch, at=0)
    assert asm.rejections == {"stamp_invalid": 1} and len(wins) == 3
    _assert_exact(wins, sc, stamps)


def test_a_first_message_far_ahead_is_undone_by_the_next_stamps_clock_reset():
    # nothing to compare the very first message with: it is accepted, then the stream's next stamp (which agrees
    # with the other streams) is a clock reset that discards it
    def glitch(asm, stamps):
        asm.add_twist2(stamps[0] + DAY_NS, (2.0, 0.0, 0.0))

    sc, w, asm, stamps = _run(30)
    glitch(asm, stamps)
    for k in range(30):
        _sample(asm, sc, w, stamps, k)
    wins = _windows(asm)
    assert asm.rejections == {"stamp_jump_back": 1} and len(wins) == 3
    _assert_exact(wins, sc, stamps)


def test_a_confirmed_far_future_jump_is_accepted_after_one_message():
    # every stream jumps ahead together (e.g. a clock step): each loses its first message, then continues
    sc, w, asm, stamps = _run(30)
    for k in range(15):
        _sample(asm, sc, w, stamps, k)
    jumped = [s + DAY_NS if k >= 15 else s for k, s in enumerate(stamps)]
    for k in range(15, 30):
        _sample(asm, sc, w, jumped, k)
    assert asm.rejections.get("stamp_far_future", 0) >= 1
    assert asm.accepted >= 13 and asm.track_breaks >= 1


def test_a_twist_gap_breaks_the_track_and_no_window_spans_it():
    sc, w, asm, stamps = _run(40, window_size=8)
    for k in range(40):
        if 10 <= k < 17:  # 1.4 s without twists: beyond max_twist_gap (1 s)
            asm.add_bearing(stamps[k], w.u[k])
            asm.add_range(stamps[k], w.d_m[k], 0.1, 500.0)
            continue
        _sample(asm, sc, w, stamps, k)
    wins = _windows(asm)
    assert asm.track_breaks == 1 and asm.rejections["range_without_twist"] == 7
    first, later = wins[0], wins[1:]
    _assert_exact([first], sc, stamps)
    assert all(int(x.stamps_ns[0]) >= stamps[17] for x in later) and len(later) == 2
    index = {s: k for k, s in enumerate(stamps)}
    for x in later:  # one segment: the displacements inside the window are the true ones
        k = [index[int(s)] for s in x.stamps_ns]
        np.testing.assert_allclose(x.p1_m - x.p1_m[0], sc.p1_m[k] - sc.p1_m[k[0]], atol=1e-9)
        np.testing.assert_allclose(x.p2_m - x.p2_m[0], sc.p2_m[k] - sc.p2_m[k[0]], atol=1e-9)


def test_a_burst_of_5000_bearings_then_400_samples_loses_no_sample():
    n = 400
    sc, w, asm, stamps = _run(n)
    # 5000 bearings in one burst: the 400 good ones plus 4600 at stamps between the samples (>= 15 ms off)
    extra = [(stamps[k] + 15_000_000 * (j + 1), w.u[k]) for k in range(n) for j in range(12)][:5000 - n]
    burst = sorted([(stamps[k], w.u[k]) for k in range(n)] + extra, key=lambda x: x[0])
    for s, u in burst:
        asm.add_bearing(s, u)
    for k in range(n):
        asm.add_twist1(stamps[k], sc.v1_mps[k])
        asm.add_twist2(stamps[k], sc.v2_mps[k])
        asm.add_range(stamps[k], w.d_m[k], 0.1, 500.0)
    wins = _windows(asm)
    assert asm.rejections == {} and asm.accepted == n and len(wins) == n // 10
    for i, x in enumerate(wins):
        np.testing.assert_allclose(x.u, w.u[10 * i:10 * i + 10], atol=1e-12)
    _assert_exact(wins, sc, stamps)


def test_a_burst_of_400_ranges_before_their_twists_loses_no_sample():
    n = 400
    sc, w, asm, stamps = _run(n, need_bearing=False)
    for k in range(n):
        asm.add_range(stamps[k], w.d_m[k], 0.1, 500.0)
    for k in range(n):
        asm.add_twist1(stamps[k], sc.v1_mps[k])
        asm.add_twist2(stamps[k], sc.v2_mps[k])
    wins = _windows(asm)
    assert asm.rejections == {} and asm.accepted == n
    _assert_exact(wins, sc, stamps)


def test_a_range_waiting_for_its_twist_keeps_its_bearing_against_2500_newer_bearings():
    sc, w, asm, stamps = _run(10)
    asm.add_twist1(stamps[0], sc.v1_mps[0])
    asm.add_bearing(stamps[0], w.u[0])
    asm.add_range(stamps[0], w.d_m[0], 0.1, 500.0)  # waits for UAV 2's twist
    for j in range(2500):
        asm.add_bearing(stamps[0] + 1_000_000 * (j + 25), w.u[0])
    asm.add_twist2(stamps[0], sc.v2_mps[0])
    assert asm.accepted == 1 and asm.rejections == {}


def test_two_streams_glitched_ahead_do_not_block_each_others_clock_reset():
    # twist1 jumps a day ahead and its next stamp confirms the jump (accepted); then twist2 glitches a day ahead
    sc, w, asm, stamps = _run(40)
    for k in range(40):
        if k == 12:
            asm.add_twist1(stamps[11] + DAY_NS, sc.v1_mps[11])
            asm.add_twist1(stamps[11] + DAY_NS + 100_000_000, sc.v1_mps[11])
            asm.add_twist2(stamps[11] + DAY_NS + 150_000_000, sc.v2_mps[11])
        _sample(asm, sc, w, stamps, k)
    wins = _windows(asm)
    assert asm.accepted == 40 and asm.rejections["stamp_far_future"] == 2
    _assert_exact(wins, sc, stamps)
