"""Stream hygiene of the odometry assembler: bad stamps, pose jumps, odometry resets, gaps, clock resets.

Every case feeds one noise-free ground run (10 Hz, odometry and ranges at the same stamps) plus the glitch and
checks what is counted and that the windows after it hold exactly the odometry poses again (to 1e-12 m), never
samples of two segments.
"""

from __future__ import annotations

import numpy as np
import pytest

from relloc_ros.core.so3 import yaw_of
from relloc_ros.io.odometry import OdomAssembler, OdomAssemblerConfig
from relloc_ros.sim.ground import GroundConfig, ground_run, yaw_quat

S = 1_000_000_000
DAY_NS = 86_400 * S
N_SAMPLES = 120


@pytest.fixture(scope="module")
def run():
    return ground_run(GroundConfig(duration_s=N_SAMPLES / 10.0, seed=3, range_std_m=0.0, scale_error=(0.0, 0.0),
                                   heading_drift_rad_per_s=(0.0, 0.0)))


def _feed(run, glitch=None, at: int = 40, offset_m=((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), skip=(), **cfg):
    """Feed the run (odometry of both UAVs, then the range, per stamp); ``glitch(asm, i)`` runs before sample
    ``at``; from ``at`` on each UAV's odometry is moved by ``offset_m[k]``; samples in ``skip`` send no odometry."""
    asm = OdomAssembler(OdomAssemblerConfig(window_size=cfg.pop("window_size", 20), **cfg))
    wins = []
    for i, s in enumerate(run.stamps_ns):
        if i == at and glitch is not None:
            glitch(asm, i)
        if i not in skip:
            for k in (1, 2):
                p = run.odom_p_m[k - 1][i] + (np.asarray(offset_m[k - 1]) if i >= at else 0.0)
                asm.add_odom(k, int(s), p, yaw_quat(run.odom_yaw_rad[k - 1][i]))
        asm.add_range(int(s), float(run.d_m[i]))
        while (w := asm.pop_window()) is not None:
            wins.append(w)
    asm.flush()
    while (w := asm.pop_window()) is not None:
        wins.append(w)
    return asm, wins


def _index(run, w):
    return np.searchsorted(run.stamps_ns, w.stamps_ns)


def _assert_exact(run, wins, offset_from=None, offset_m=((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), except_at=()):
    """Every window holds the odometry poses at its stamps (moved by ``offset_m`` from ``offset_from`` on)."""
    assert wins
    for w in wins:
        i = _index(run, w)
        for k, (p, R) in enumerate(((w.p1_m, w.R1), (w.p2_m, w.R2))):
            want = run.odom_p_m[k][i].copy()
            if offset_from is not None:
                want[i >= offset_from] += np.asarray(offset_m[k])
            keep = ~np.isin(i, except_at)
            np.testing.assert_allclose(p[keep], want[keep], atol=1e-12)
            np.testing.assert_allclose([yaw_of(r) for r in R[keep]], run.odom_yaw_rad[k][i[keep]], atol=1e-12)


def _one_segment(run, wins, cut: int):
    """No window holds samples on both sides of sample ``cut``."""
    for w in wins:
        i = _index(run, w)
        assert i[-1] < cut or i[0] >= cut, (i[0], i[-1])


def test_clean_run_loses_nothing(run):
    asm, wins = _feed(run)
    assert asm.rejections == {} and asm.track_breaks == 0 and asm.accepted == N_SAMPLES
    assert len(wins) == N_SAMPLES // 20
    _assert_exact(run, wins)


@pytest.mark.parametrize("uav", [1, 2])
def test_a_pose_stamped_one_day_ahead_is_rejected_and_changes_nothing(run, uav):
    def glitch(asm, i):
        asm.add_odom(uav, int(run.stamps_ns[i - 1]) + DAY_NS, [5.0, 0.0, 0.0], yaw_quat(0.0))

    asm, wins = _feed(run, glitch)
    assert asm.rejections == {"stamp_far_future": 1}
    assert asm.accepted == N_SAMPLES and len(wins) == N_SAMPLES // 20
    _assert_exact(run, wins)


@pytest.mark.parametrize("uav", [1, 2])
def test_a_zero_first_stamp_is_rejected(run, uav):
    def glitch(asm, i):
        asm.add_odom(uav, 0, [1e3, 0.0, 0.0], yaw_quat(1.0))

    asm, wins = _feed(run, glitch, at=0)
    assert asm.rejections == {"stamp_invalid": 1}
    assert asm.accepted == N_SAMPLES
    _assert_exact(run, wins)


@pytest.mark.parametrize("uav", [1, 2])
def test_a_single_pose_spike_is_rejected_and_changes_nothing(run, uav):
    """A pose 1 km off at a range's stamp, then the real pose of that stamp: the spike is rejected (its stamp
    not taken), every sample is exact and no segment starts."""
    def glitch(asm, i):
        p = run.odom_p_m[uav - 1][i] + np.array([1000.0, 0.0, 0.0])
        asm.add_odom(uav, int(run.stamps_ns[i]), p, yaw_quat(run.odom_yaw_rad[uav - 1][i]))

    asm, wins = _feed(run, glitch, at=47)
    assert asm.rejections == {"odom_pose_jump": 1}
    assert asm.track_breaks == 0 and asm.accepted == N_SAMPLES
    _assert_exact(run, wins)


def test_a_missing_pose_after_a_spike_is_interpolated(run):
    """UAV 1's pose at sample 47 is only a spike (the real one lost): the spike is rejected and that range's
    pose interpolated between its neighbours (a smooth path: within 1 cm); every other sample is exact."""
    at = 47

    def glitch(asm, i):
        asm.add_odom(1, int(run.stamps_ns[i]), run.odom_p_m[0][i] + 1000.0, yaw_quat(0.0))
        asm.add_odom(2, int(run.stamps_ns[i]), run.odom_p_m[1][i], yaw_quat(run.odom_yaw_rad[1][i]))

    asm, wins = _feed(run, glitch, at=at, skip={at}, sync_tolerance_ns=150_000_000)
    assert asm.rejections == {"odom_pose_jump": 1} and asm.track_breaks == 0
    _assert_exact(run, wins, except_at=(at,))
    w = next(w for w in wins if at in _index(run, w))
    j = int(np.flatnonzero(_index(run, w) == at)[0])
    assert np.linalg.norm(w.p1_m[j] - run.odom_p_m[0][at]) < 0.01


@pytest.mark.parametrize("uav", [1, 2])
def test_an_odometry_reset_breaks_the_track(run, uav):
    """From sample 40 on the UAV's odometry sits 500 m away (a reset): the first moved pose is rejected, the
    second confirms it and starts a segment; no window spans it and the windows after it are exact in the
    moved frame."""
    at = 40
    off = [(0.0, 0.0, 0.0), (0.0, 0.0, 0.0)]
    off[uav - 1] = (500.0, -200.0, 0.0)
    asm, wins = _feed(run, at=at, offset_m=off)
    assert asm.rejections == {"odom_pose_jump": 1, "range_without_odom": 1}
    assert asm.track_breaks == 1
    _one_segment(run, wins, at)
    _assert_exact(run, wins, offset_from=at, offset_m=off)
    assert any(_index(run, w)[0] > at for w in wins)


def test_a_stamp_gap_breaks_the_track(run):
    """No odometry for 2 s (20 samples): the ranges in the gap are rejected, the track breaks, no window spans
    the gap, every window is exact."""
    asm, wins = _feed(run, skip=set(range(40, 60)))
    assert asm.rejections == {"range_without_odom": 20}
    assert asm.track_breaks == 1
    _one_segment(run, wins, 50)
    _assert_exact(run, wins)
    assert any(_index(run, w)[0] >= 60 for w in wins)


def test_a_gap_within_tolerance_does_not_break(run):
    """A 0.6 s gap within a 2 s tolerance: the ranges in it have no pose within the sync tolerance, the track
    goes on (a window may span the gap) and every window is exact."""
    asm, wins = _feed(run, skip=set(range(40, 45)), max_gap_ns=2 * S, window_size=25)
    assert asm.track_breaks == 0 and asm.rejections == {"range_without_odom": 5}
    assert any(_index(run, w)[0] < 40 < _index(run, w)[-1] for w in wins)
    _assert_exact(run, wins)


@pytest.mark.parametrize("uav", [1, 2])
def test_a_confirmed_clock_step_then_back_is_a_reset(run, uav):
    """Two poses a day ahead (the second confirms the first: accepted), then the stream is back on time: the
    step was the glitch, the day-ahead poses are discarded (``stamp_jump_back``) and the windows are exact."""
    def glitch(asm, i):
        for j in (1, 2):
            asm.add_odom(uav, int(run.stamps_ns[i - 1]) + DAY_NS + j * S // 10, [0.0, 0.0, 0.0], yaw_quat(0.0))

    asm, wins = _feed(run, glitch)
    assert asm.rejections == {"stamp_far_future": 1, "stamp_jump_back": 1}
    assert asm.accepted == N_SAMPLES
    _assert_exact(run, wins)


def test_replayed_and_older_poses_are_counted_and_change_nothing(run):
    def glitch(asm, i):
        for k in (1, 2):
            asm.add_odom(k, int(run.stamps_ns[i - 1]), run.odom_p_m[k - 1][i - 1], yaw_quat(0.0))
            asm.add_odom(k, int(run.stamps_ns[i - 5]), [9.0, 9.0, 0.0], yaw_quat(0.0))

    asm, wins = _feed(run, glitch)
    assert asm.rejections == {"duplicate_stamp": 2, "out_of_order_stamp": 2}
    assert asm.accepted == N_SAMPLES and asm.track_breaks == 0
    _assert_exact(run, wins)


def test_a_jumping_stream_does_not_lock_out_and_every_pose_keeps_its_bound(run):
    """Poses alternating between two places 1 km apart never confirm each other: each one off the track is
    rejected, the track stays on the good poses."""
    def glitch(asm, i):
        for j in range(1, 4):
            asm.add_odom(1, int(run.stamps_ns[i - 1]) + j * S // 40, [1000.0 * (j % 2), 1000.0, 0.0], yaw_quat(0.0))

    asm, wins = _feed(run, glitch)
    assert asm.rejections == {"odom_pose_jump": 3}
    assert asm.track_breaks == 0 and asm.accepted == N_SAMPLES
    _assert_exact(run, wins)


def test_bad_hygiene_configuration_is_refused():
    from relloc_ros.io.assembler import AssemblerError

    for kw in ({"max_speed_mps": 0.0}, {"max_gap_ns": -1}, {"jump_tolerance_m": float("nan")}):
        with pytest.raises(AssemblerError):
            OdomAssemblerConfig(**kw)


def test_estimator_node_counts_odometry_glitches_in_diagnostics(ros_context, run):
    """The node with ``motion_source:=odom``: a zero stamp, a pose a day ahead, a 1 km spike and an odometry reset
    are counted in ``/diagnostics`` (``rejected.<reason>``, ``track_breaks``) and windows keep coming."""
    pytest.importorskip("rclpy")
    from nav_msgs.msg import Odometry
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Range

    from relloc_ros.ros.conversions import ns_to_stamp
    from relloc_ros.ros.estimator import EstimatorNode

    params = [Parameter(k, value=v) for k, v in dict(motion_source="odom", dof=4, window_size=20, queue_size=50,
                                                      odom_model=False, odom_max_gap_s=0.5).items()]
    est = EstimatorNode(context=ros_context, namespace="/relloc_odom_hygiene", parameter_overrides=params)
    on_odom = (est.real._on_odom1, est.real._on_odom2)

    def odom(k, stamp_ns, p, yaw):
        m = Odometry()
        m.header.stamp = ns_to_stamp(int(stamp_ns))
        m.pose.pose.position.x, m.pose.pose.position.y = float(p[0]), float(p[1])
        q = yaw_quat(yaw)
        m.pose.pose.orientation.z, m.pose.pose.orientation.w = float(q[2]), float(q[3])
        on_odom[k - 1](m)

    try:
        odom(1, 0, (0.0, 0.0), 0.0)
        for i, s in enumerate(run.stamps_ns):
            if i == 30:
                odom(2, int(s) + DAY_NS, (0.0, 0.0), 0.0)
            if i == 50:
                odom(1, int(s), run.odom_p_m[0][i] + 1000.0, 0.0)
            for k in (1, 2):
                shift = 300.0 if (k == 2 and i >= 80) else 0.0
                odom(k, s, run.odom_p_m[k - 1][i] + shift, run.odom_yaw_rad[k - 1][i])
            r = Range()
            r.header.stamp = ns_to_stamp(int(s))
            r.range, r.min_range, r.max_range = float(run.d_m[i]), 0.1, 100.0
            est._on_range(r)
        vals = {kv.key: kv.value for kv in est.diagnostic_status().values}
        assert vals["rejected.stamp_invalid"] == "1"
        assert vals["rejected.stamp_far_future"] == "1"
        assert vals["rejected.odom_pose_jump"] == "2"  # the spike, and the first pose of the reset
        assert vals["track_breaks"] == "1"
        assert est.stats["windows_queued"] == 5  # 0-19, 20-39, 40-59, 60-79, and 81-100 after the reset
    finally:
        est.destroy_node()


@pytest.mark.parametrize("uav", [1, 2])
def test_an_attitude_flip_is_a_pose_jump(run, uav):
    """A pose at its real position but turned by pi (a quaternion glitch), then the real pose of that stamp: the
    flip is rejected and every window holds the odometry attitudes."""
    def glitch(asm, i):
        yaw = run.odom_yaw_rad[uav - 1][i] + np.pi
        asm.add_odom(uav, int(run.stamps_ns[i]), run.odom_p_m[uav - 1][i], yaw_quat(yaw))

    asm, wins = _feed(run, glitch, at=47)
    assert asm.rejections == {"odom_pose_jump": 1} and asm.track_breaks == 0
    _assert_exact(run, wins)
