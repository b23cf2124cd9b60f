"""Property-based tests (hypothesis) of the sample assembler and solve_window under bad, reordered input."""

from __future__ import annotations

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from relloc_ros.core.noise import NoiseModel  # noqa: E402
from relloc_ros.core.types import NS_PER_S, Window  # noqa: E402
from relloc_ros.estimation.pipeline import solve_window  # noqa: E402
from relloc_ros.io.assembler import AssemblerConfig, SampleAssembler  # noqa: E402
from relloc_ros.sim.scenario import make_scenario, simulate  # noqa: E402

BASE_NS = 1_750_000_000 * NS_PER_S
N_SAMPLES = 30
SC = make_scenario("s2", n_samples=N_SAMPLES)
W = simulate(SC, NoiseModel.from_db(-20, eta=0.3), np.random.default_rng(4))
STAMPS = [int(s) for s in BASE_NS + np.round(SC.stamps_s * NS_PER_S).astype(np.int64)]
STREAMS = ("twist1", "twist2", "bearing", "range")
BAD_KINDS = ("replay", "zero_stamp", "far_future", "spike", "nan", "negative_range", "older_stamp")


def _good(asm: SampleAssembler, stream: str, k: int) -> None:
    s = STAMPS[k]
    if stream == "twist1":
        asm.add_twist1(s, SC.v1_mps[k])
    elif stream == "twist2":
        asm.add_twist2(s, SC.v2_mps[k])
    elif stream == "bearing":
        asm.add_bearing(s, W.u[k])
    else:
        asm.add_range(s, W.d_m[k], 0.1, 500.0)


def _bad(asm: SampleAssembler, kind: str, stream: str, k: int) -> None:
    """A bad message near sample ``k`` (never at a good message's stamp: it cannot take a good one's place)."""
    mid = STAMPS[k] + 100_000_000  # between samples k and k + 1
    if kind == "replay":
        if k > 0:
            _good(asm, stream, k - 1)
        return
    special = {"zero_stamp": 0, "far_future": STAMPS[k] + 86_400 * NS_PER_S,
               "older_stamp": STAMPS[max(k - 1, 0)] - 50_000_000}
    stamp = special.get(kind, mid)
    if stream in ("twist1", "twist2"):
        v = {"spike": (1000.0, 0.0, 0.0), "nan": (np.nan, 0.0, 0.0)}.get(kind, (9.0, 9.0, 9.0))
        if kind in ("negative_range",):
            v = (np.inf, 0.0, 0.0)
        getattr(asm, f"add_{stream}")(stamp, v)
    elif stream == "bearing":
        asm.add_bearing(stamp, (np.nan, 0.0, 1.0) if kind in ("nan", "spike", "negative_range") else (0.0, 0.6, 0.8))
    else:
        asm.add_range(stamp, -1.0 if kind in ("negative_range", "spike") else (np.nan if kind == "nan" else 5.0))


events = st.lists(
    st.tuples(st.integers(0, N_SAMPLES - 1), st.sampled_from(BAD_KINDS), st.sampled_from(STREAMS)), max_size=25
)
orders = st.lists(st.permutations(STREAMS), min_size=N_SAMPLES, max_size=N_SAMPLES)


@settings(max_examples=60, deadline=None)
@given(bad=events, order=orders, stride=st.sampled_from([0, 1, 3]))
def test_assembler_keeps_every_good_sample_exact_whatever_comes_between(bad, order, stride):
    asm = SampleAssembler(AssemblerConfig(window_size=10, window_stride=stride, need_bearing=True,
                                          p1_initial_m=SC.p1_m[0], p2_initial_m=SC.p2_m[0]))
    wins = []
    by_k: dict[int, list] = {}
    for k, kind, stream in bad:
        by_k.setdefault(k, []).append((kind, stream))
    for k in range(N_SAMPLES):
        for kind, stream in by_k.get(k, []):
            # before the first good sample a plausible twist at an older stamp is indistinguishable from the stream's
            # real start (the first twist is the initial position); a far-future first message is covered by
            # test_stream_hygiene (the clock-reset rule)
            if kind in ("far_future", "older_stamp") and k == 0:
                continue
            _bad(asm, kind, stream, k)
        for stream in order[k]:
            _good(asm, stream, k)
            while (x := asm.pop_window()) is not None:
                wins.append(x)
    asm.flush()
    while (x := asm.pop_window()) is not None:
        wins.append(x)
    assert asm.accepted == N_SAMPLES  # good data never lost
    index = {s: k for k, s in enumerate(STAMPS)}
    assert wins
    for x in wins:  # and every window exact
        k = [index[int(s)] for s in x.stamps_ns]
        assert k == list(range(k[0], k[0] + 10))
        np.testing.assert_allclose(x.p1_m, SC.p1_m[k], atol=1e-9)
        np.testing.assert_allclose(x.p2_m, SC.p2_m[k], atol=1e-9)
        np.testing.assert_allclose(x.u, W.u[k], atol=1e-12)


STATUSES = {"ok", "ambiguous", "unobservable", "inconsistent", "failed"}


@settings(max_examples=25, deadline=None)
@given(name=st.sampled_from(["s1", "s2", "s3", "s4"]), method=st.sampled_from(["sdr_toa_aoa", "sdr_toa"]),
       seed=st.integers(0, 10_000), level_db=st.sampled_from([-30.0, -20.0, -10.0]),
       nlos=st.lists(st.tuples(st.integers(0, 24), st.floats(0.2, 5.0)), max_size=5),
       wild=st.lists(st.integers(0, 24), max_size=3), n=st.integers(8, 25))
def test_solve_window_returns_a_finite_symmetric_psd_answer_for_any_contamination(name, method, seed, level_db,
                                                                                   nlos, wild, n):
    noise = NoiseModel.from_db(level_db, eta=0.3)
    rng = np.random.default_rng(seed)
    w = simulate(make_scenario(name), noise, rng).head(n)
    d, u = w.d_m.copy(), w.u.copy()
    for i, b in nlos:
        if i < n:
            d[i] += b
    for i in wild:
        if i < n:
            g = rng.normal(size=3)
            u[i] = g / np.linalg.norm(g)
    bw = method == "sdr_toa_aoa"
    r = solve_window(method, Window(w.p1_m, w.p2_m, d, u if bw else None, w.stamps_s), noise)
    assert r.status in STATUSES
    assert np.all(np.isfinite(r.pose.t_m)) and np.all(np.isfinite(r.pose.R))
    c = r.cov_ros
    if r.status != "unobservable" or np.all(np.isfinite(c)):
        assert np.all(np.isfinite(c)) and np.allclose(c, c.T, rtol=0, atol=1e-12 * np.abs(c).max())
        assert np.linalg.eigvalsh(c).min() >= -1e-9 * np.abs(c).max()
    assert len(r.outlier_stamps_ns) == len(set(r.range_outliers) | set(r.bearing_outliers))


@settings(max_examples=12, deadline=None)
@given(name=st.sampled_from(["s2", "s3"]), start=st.integers(0, 25), n=st.integers(10, 25),
       b2=st.tuples(*[st.floats(-1e5, 1e5)] * 3))
def test_noise_free_windows_are_recovered_exactly_anywhere(name, start, n, b2):
    sc = make_scenario(name)
    w = simulate(sc, None)
    sub = Window(w.p1_m[start:start + n], w.p2_m[start:start + n] + np.array(b2), w.d_m[start:start + n],
                 w.u[start:start + n], w.stamps_s[start:start + n])
    r = solve_window("sdr_toa_aoa", sub, NoiseModel.from_db(-20, eta=0.3))
    t_true = sc.pose.t_m - sc.pose.R @ np.array(b2)
    # a short window far from UAV 2's origin may be withheld (its published Gaussian bends); the pose is exact
    assert r.status in ("ok", "ambiguous") and (r.status == "ok" or n < 25 or np.linalg.norm(b2) > 10.0)
    np.testing.assert_allclose(r.pose.R, sc.pose.R, atol=1e-7)
    np.testing.assert_allclose(r.pose.t_m, t_true, atol=1e-6 * (1 + np.linalg.norm(b2)))


# ------------------------------------------------------------------ the odometry assembler
from relloc_ros.io.odometry import OdomAssembler, OdomAssemblerConfig  # noqa: E402
from relloc_ros.sim.ground import GroundConfig, ground_run, yaw_quat  # noqa: E402

N_ODOM = 60
GROUND = ground_run(GroundConfig(duration_s=N_ODOM / 10.0, seed=5, range_std_m=0.0, scale_error=(0.0, 0.0),
                                 heading_drift_rad_per_s=(0.0, 0.0)))
ODOM_STREAMS = ("odom1", "odom2", "range")
ODOM_BAD = ("replay", "zero_stamp", "far_future", "spike", "nan", "quaternion", "older_stamp", "negative_range")


def _good_odom(asm: OdomAssembler, stream: str, k: int) -> None:
    s = int(GROUND.stamps_ns[k])
    if stream == "range":
        asm.add_range(s, float(GROUND.d_m[k]), 0.1, 500.0)
    else:
        u = int(stream[-1])
        asm.add_odom(u, s, GROUND.odom_p_m[u - 1][k], yaw_quat(GROUND.odom_yaw_rad[u - 1][k]))


def _bad_odom(asm: OdomAssembler, kind: str, stream: str, k: int, j: int) -> None:
    """The ``j``-th bad message near sample ``k`` (never at a good message's stamp)."""
    if kind == "replay":
        if k > 0:
            _good_odom(asm, stream, k - 1)
        return
    s = int(GROUND.stamps_ns[k])
    stamp = {"zero_stamp": 0, "far_future": s + 86_400 * NS_PER_S,
             "older_stamp": int(GROUND.stamps_ns[max(k - 1, 0)]) - 30_000_000}.get(kind, s + 50_000_000)
    if stream == "range":  # a well-formed range is bad only by its stamp
        asm.add_range(stamp, 5.0 if kind in ("zero_stamp", "far_future", "older_stamp") else
                      (np.nan if kind == "nan" else -1.0))
        return
    u = int(stream[-1])
    # 1 km off (scattered: no bad pose continues another); a plausible pose between the samples would be a good one
    p = np.array(GROUND.odom_p_m[u - 1][k], float) + 1000.0 * np.array([np.cos(j + k), np.sin(j + k), 0.0])
    q = yaw_quat(0.3)
    if kind == "nan":
        p = p + np.array([np.nan, 0.0, 0.0])
    elif kind == "quaternion":
        q = 2.0 * q
    asm.add_odom(u, stamp, p, q)


odom_events = st.lists(st.tuples(st.integers(1, N_ODOM - 1), st.sampled_from(ODOM_BAD),
                                 st.sampled_from(ODOM_STREAMS)), max_size=25)
odom_orders = st.lists(st.permutations(ODOM_STREAMS), min_size=N_ODOM, max_size=N_ODOM)


@settings(max_examples=40, deadline=None)
@given(bad=odom_events, order=odom_orders, stride=st.sampled_from([0, 1, 4]))
def test_odometry_assembler_keeps_every_good_sample_exact_whatever_comes_between(bad, order, stride):
    """Random bad odometry and ranges (replays, zero / far-future / older stamps, poses 1 km off, NaN, non-unit
    quaternions, negative ranges) between the samples of a clean run, any arrival order: every good sample is
    accepted, nothing breaks the track, every window holds the odometry poses."""
    # a well-formed range between the samples matches no pose within 20 ms: it is rejected, not a sample
    asm = OdomAssembler(OdomAssemblerConfig(window_size=15, window_stride=stride, sync_tolerance_ns=20_000_000))
    wins = []
    by_k: dict[int, list] = {}
    for k, kind, stream in bad:
        by_k.setdefault(k, []).append((kind, stream))
    for k in range(N_ODOM):
        for j, (kind, stream) in enumerate(by_k.get(k, [])):
            _bad_odom(asm, kind, stream, k, j)
        for stream in order[k]:
            _good_odom(asm, stream, k)
            while (x := asm.pop_window()) is not None:
                wins.append(x)
    asm.flush()
    while (x := asm.pop_window()) is not None:
        wins.append(x)
    assert asm.accepted == N_ODOM and asm.track_breaks == 0
    assert wins
    for x in wins:
        k = np.searchsorted(GROUND.stamps_ns, x.stamps_ns)
        assert list(k) == list(range(k[0], k[0] + 15))
        np.testing.assert_allclose(x.p1_m, GROUND.odom_p_m[0][k], atol=1e-12)
        np.testing.assert_allclose(x.p2_m, GROUND.odom_p_m[1][k], atol=1e-12)
