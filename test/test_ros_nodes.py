"""Estimator and simulator nodes over DDS, in-process (rclpy executors, no launch).

Every test has its own ROS domain (conftest) and namespace. Chi-square gate: the
6-dof error in ROS order (t error; rotation error log(R R_hat^T) in global axes,
the covariance's left perturbation) must satisfy e^T C^-1 e < chi2.ppf(0.999, 6).
The runs are seeded, so each test is deterministic; a correct estimator at the
bound would exceed the gate by chance in 1 of 1000 windows.
"""

from __future__ import annotations

import itertools
import math
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, TwistStamped, Vector3Stamped  # noqa: E402
from rclpy.exceptions import InvalidParameterValueException  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from scipy.stats import chi2  # noqa: E402
from sensor_msgs.msg import Range  # noqa: E402

from relloc_ros import kernels  # noqa: E402
from relloc_ros.core.types import NS_PER_S  # noqa: E402
from relloc_ros.estimation import pipeline  # noqa: E402
from relloc_ros.ros.conversions import (  # noqa: E402
    bearing_msg,
    covariance_from_msg,
    pose_error_ros,
    pose_from_msg,
    qos_profile,
    range_msg,
    stamp_to_ns,
    twist_msg,
)
from relloc_ros.ros.estimator import EstimatorNode  # noqa: E402
from relloc_ros.ros.simulator import SimulatorNode  # noqa: E402
from relloc_ros.sim.scenario import make_scenario  # noqa: E402

pytestmark = pytest.mark.ros
GATE = chi2.ppf(0.999, 6)
BASE_NS = 1_000 * NS_PER_S
RELIABLE = qos_profile("reliable", "keep_all", 1000)
_ns = itertools.count()


def _namespace() -> str:
    return f"/relloc_test_{next(_ns)}"


def _params(**kw) -> list[Parameter]:
    return [Parameter(k, value=v) for k, v in kw.items()]


def _sim_and_estimator(make, ns: str, sim: dict, est: dict):
    """A simulator and an estimator in ``ns``, the estimator started at the simulator's initial positions."""
    sim_node = make(SimulatorNode, namespace=ns, parameter_overrides=_params(**sim))
    p1_0, p2_0 = sim_node.initial_positions_m
    est_node = make(EstimatorNode, namespace=ns, parameter_overrides=_params(
        **est, p1_initial_m=[float(x) for x in p1_0], p2_initial_m=[float(x) for x in p2_0]))
    return sim_node, est_node


class Collector(Node):
    """Subscribes to relative_pose, ground_truth and /diagnostics."""

    def __init__(self, ctx, ns: str):
        super().__init__("collector", context=ctx, namespace=ns)
        self.poses: list[PoseWithCovarianceStamped] = []
        self.truth: dict[int, PoseStamped] = {}
        self.diags: list[DiagnosticStatus] = []
        self.create_subscription(PoseWithCovarianceStamped, "relative_pose", self.poses.append, 100)
        self.create_subscription(PoseStamped, "ground_truth", self._truth, RELIABLE)
        self.create_subscription(DiagnosticArray, "/diagnostics", self._diag, 100)

    def _truth(self, m: PoseStamped) -> None:
        self.truth[stamp_to_ns(m.header.stamp)] = m

    def _diag(self, m: DiagnosticArray) -> None:
        self.diags.extend(s for s in m.status if s.name.startswith(self.get_namespace()))


class Feeder(Node):
    """Publishes hand-made input messages (reliable, keep all)."""

    def __init__(self, ctx, ns: str):
        super().__init__("feeder", context=ctx, namespace=ns)
        self.range = self.create_publisher(Range, "range", RELIABLE)
        self.bearing = self.create_publisher(Vector3Stamped, "bearing", RELIABLE)
        self.tw1 = self.create_publisher(TwistStamped, "uav1/twist", RELIABLE)
        self.tw2 = self.create_publisher(TwistStamped, "uav2/twist", RELIABLE)

    def matched(self, with_bearing: bool) -> bool:
        pubs = [self.range, self.tw1, self.tw2] + ([self.bearing] if with_bearing else [])
        return all(p.get_subscription_count() >= 1 for p in pubs)

    def sample(self, stamp_ns: int, v1, v2, u, d, with_bearing: bool = True, with_range: bool = True) -> None:
        self.tw1.publish(twist_msg(stamp_ns, v1, "map"))
        self.tw2.publish(twist_msg(stamp_ns, v2, "uav2"))
        if with_bearing:
            self.bearing.publish(bearing_msg(stamp_ns, u, "uav2"))
        if with_range:
            self.range.publish(range_msg(stamp_ns, d, "uav1", 0.1, 500.0))


def _truth_samples(traj: str, n: int):
    """Noise-free samples (stamp, v1, v2, u, d) of a scenario and its truth pose."""
    sc = make_scenario(traj, n_samples=n)
    rel = sc.pose.apply(sc.p2_m) - sc.p1_m
    d = np.linalg.norm(rel, axis=1)
    u = (rel @ sc.pose.R) / d[:, None]
    stamps = [BASE_NS + int(round(s * NS_PER_S)) for s in sc.stamps_s]
    return sc, list(zip(stamps, sc.v1_mps, sc.v2_mps, u, d, strict=True))


@pytest.fixture
def rig(ros_context):
    """Factory: (executor, nodes...) in one namespace; everything destroyed afterwards."""
    made: list[Node] = []
    executor = SingleThreadedExecutor(context=ros_context)

    def _make(cls, **kw):
        node = cls(context=ros_context, **kw)
        made.append(node)
        executor.add_node(node)
        return node

    yield executor, _make
    for n in reversed(made):
        executor.remove_node(n)
        n.destroy_node()
    executor.shutdown()


def _estimator(make, ns: str, sc, **kw) -> EstimatorNode:
    base = {
        "p1_initial_m": [float(x) for x in sc.p1_m[0]],
        "p2_initial_m": [float(x) for x in sc.p2_m[0]],
        "noise_db": -60.0,  # noise-free input (float32 ranges): a small model noise
    }
    base.update(kw)
    return make(EstimatorNode, namespace=ns, parameter_overrides=_params(**base))


def _check_pose(msg: PoseWithCovarianceStamped, truth_pose, frame: str = "map") -> float:
    """Frame, SPD symmetric covariance; returns the chi-square statistic of the error."""
    assert msg.header.frame_id == frame
    cov = covariance_from_msg(msg.pose.covariance)
    np.testing.assert_allclose(cov, cov.T, rtol=0, atol=1e-12 * np.abs(cov).max())
    assert np.all(np.linalg.eigvalsh(cov) > 0), "covariance not positive definite"
    e = pose_error_ros(truth_pose, pose_from_msg(msg.pose.pose))
    return float(e @ np.linalg.solve(cov, e))


# ------------------------------------------------------------------------------------------------ end to end
@pytest.mark.parametrize(
    ("traj", "method", "qos"),
    [("s2", "sdr_toa", "reliable"), ("s2", "sdr_toa_aoa", "best_effort"),
     ("s3", "sdr_toa", "best_effort"), ("s3", "sdr_toa_aoa", "reliable")],
)
def test_simulator_to_estimator_pose_within_covariance(rig, spin_until, traj, method, qos):
    executor, make = rig
    ns, n_win, windows = _namespace(), 50, 2
    sim, est = _sim_and_estimator(
        make, ns, dict(trajectory=traj, samples=n_win * windows, speedup=20.0, seed=3, wait_for_subscribers=1,
                       with_bearings=method == "sdr_toa_aoa"),
        dict(method=method, window_size=n_win, qos_reliability=qos, queue_size=4))
    col = Collector(executor.context, ns)
    executor.add_node(col)

    def finished() -> bool:
        return len(col.poses) >= windows and sim.done and all(
            stamp_to_ns(p.header.stamp) in col.truth for p in col.poses)

    try:
        assert spin_until(executor, finished, 40.0), est.stats
        assert est.assembler.rejections == {}
        assert est.stats["windows_published"] == windows and est.stats["windows_dropped"] == 0
        stamps = [stamp_to_ns(p.header.stamp) for p in col.poses]
        assert stamps == [sim.stamp_ns(n_win * (k + 1) - 1) for k in range(windows)]
        for msg in col.poses:
            truth = col.truth[stamp_to_ns(msg.header.stamp)]
            assert truth.header.frame_id == "map"
            stat = _check_pose(msg, pose_from_msg(truth.pose))
            assert stat < GATE, f"chi2 {stat:.1f} >= {GATE:.1f} for {traj} {method}"
    finally:
        executor.remove_node(col)
        col.destroy_node()


# ------------------------------------------------------------------------------------------------ hand-made
@pytest.mark.parametrize("method", ["sdr_toa", "sdr_toa_aoa"])
def test_noise_free_messages_give_the_exact_pose(rig, spin_until, method):
    executor, make = rig
    ns = _namespace()
    sc, samples = _truth_samples("s3", 20)
    est = _estimator(make, ns, sc, method=method, window_size=20, qos_reliability="reliable", global_frame="world")
    feed = Feeder(executor.context, ns)
    col = Collector(executor.context, ns)
    for n in (feed, col):
        executor.add_node(n)
    try:
        aoa = method == "sdr_toa_aoa"
        assert spin_until(executor, lambda: feed.matched(aoa), 10.0)
        for s, v1, v2, u, d in samples:
            feed.sample(s, v1, v2, u, d, with_bearing=aoa)
        assert spin_until(executor, lambda: len(col.poses) >= 1, 20.0), est.stats
        msg = col.poses[0]
        assert msg.header.frame_id == "world" and stamp_to_ns(msg.header.stamp) == samples[-1][0]
        got = pose_from_msg(msg.pose.pose)
        # ranges travel as float32 (sensor_msgs/Range): ~1e-6 relative
        np.testing.assert_allclose(got.t_m, sc.pose.t_m, atol=2e-3)
        np.testing.assert_allclose(pose_error_ros(sc.pose, got)[3:], 0.0, atol=2e-4)
    finally:
        for n in (feed, col):
            executor.remove_node(n)
            n.destroy_node()


def test_every_bad_input_is_counted_and_the_node_keeps_estimating(rig, spin_until):
    executor, make = rig
    ns = _namespace()
    sc, samples = _truth_samples("s3", 24)
    est = _estimator(make, ns, sc, method="sdr_toa_aoa", window_size=20, qos_reliability="reliable",
                     warn_throttle_s=0.0)
    feed = Feeder(executor.context, ns)
    col = Collector(executor.context, ns)
    for n in (feed, col):
        executor.add_node(n)
    nan, inf = float("nan"), float("inf")
    try:
        assert spin_until(executor, lambda: feed.matched(True), 10.0)
        for k, (s, v1, v2, u, d) in enumerate(samples):
            if k == 2:  # bad values: rejected before their stamp is looked at
                feed.range.publish(range_msg(s, nan, "uav1"))
                feed.range.publish(range_msg(s, inf, "uav1"))
                feed.range.publish(range_msg(s, 0.0, "uav1"))
                feed.range.publish(range_msg(s, -3.0, "uav1"))
                feed.range.publish(range_msg(s, 600.0, "uav1", 0.1, 500.0))
                feed.bearing.publish(bearing_msg(s, [nan, 0.0, 1.0], "uav2"))
                feed.bearing.publish(bearing_msg(s, 1.05 * np.asarray(u), "uav2"))
                feed.tw1.publish(twist_msg(s, [inf, 0.0, 0.0], "map"))
            feed.sample(s, v1, v2, u, d, with_bearing=k != 7)  # sample 7: missing bearing
            if k == 3:
                feed.range.publish(range_msg(s, d, "uav1"))  # duplicate stamp
                feed.range.publish(range_msg(s - 1000, d, "uav1"))  # out of order
                feed.tw2.publish(twist_msg(s, v2, "uav2"))  # duplicate twist
            if k == 5:
                feed.range.publish(range_msg(s + NS_PER_S // 10, d, "uav1"))  # between samples: no twists
        expected = {
            "nonfinite": 4, "range_nonpositive": 2, "range_outside_limits": 1, "bearing_not_unit": 1,
            "duplicate_stamp": 2, "out_of_order_stamp": 1, "range_without_twist": 1, "missing_bearing": 1,
        }
        # every good sample kept: 24 minus the one without bearing
        assert spin_until(executor, lambda: est.assembler.rejections == expected and col.poses
                          and est.assembler.accepted == 23, 20.0), (est.assembler.rejections, est.stats)
        got = pose_from_msg(col.poses[0].pose.pose)
        np.testing.assert_allclose(got.t_m, sc.pose.t_m, atol=2e-3)
        assert spin_until(executor, lambda: any(
            {kv.key: kv.value for kv in s.values}.get("samples_accepted") == "23" for s in col.diags), 5.0)
        diag = {kv.key: kv.value for kv in col.diags[-1].values}
        assert diag["rejected_total"] == "13"
        for reason, count in expected.items():
            assert diag[f"rejected.{reason}"] == str(count)
        assert diag["method"] == "sdr_toa_aoa" and diag["samples_used"] == "20" and diag["samples_accepted"] == "23"
        for key in ("solve_time_s", "tightness_eig_ratio", "fisher_cond", "latency_s"):
            assert math.isfinite(float(diag[key])), key
        # the raw SDR answer stays visible next to the refined, published pose
        sdr_t = np.array([float(x) for x in diag["sdr_t_m"].strip("[]").split(",")])
        np.testing.assert_allclose(sdr_t, sc.pose.t_m, atol=2e-2)
        assert diag["refined"] == "True" and diag["path"] in ("certified", "sdp") and diag["candidates"] == ""
        # a confident TOA-AOA answer: its 3-sigma Laplace ring passed; the 4-sigma ring is for range-only likelihoods
        assert float(diag["laplace_ratio"]) >= 0.5 and diag["laplace_ratio_outer"] == "nan"
        assert diag["covariance_inflation"] == "1"  # Gaussian profile: the CRLB is published
        # the compiled kernels' state: loading or compiling in the background, ready, or unavailable without numba
        assert diag["kernels"] in (("loading", "compiling", "ready") if kernels.NUMBA else ("unavailable",))
        assert any(s.level == DiagnosticStatus.WARN for s in col.diags)
    finally:
        for n in (feed, col):
            executor.remove_node(n)
            n.destroy_node()


def test_solver_exception_is_counted_and_survived(rig, spin_until, monkeypatch):
    executor, make = rig
    ns = _namespace()
    sc, samples = _truth_samples("s3", 40)
    real = pipeline.solve_window
    calls = []

    def flaky(*a, **kw):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("solver exploded")
        return real(*a, **kw)

    monkeypatch.setattr(pipeline, "solve_window", flaky)
    est = _estimator(make, ns, sc, window_size=20, qos_reliability="reliable")
    feed = Feeder(executor.context, ns)
    col = Collector(executor.context, ns)
    for n in (feed, col):
        executor.add_node(n)
    try:
        assert spin_until(executor, lambda: feed.matched(False), 10.0)
        for s, v1, v2, u, d in samples:
            feed.sample(s, v1, v2, u, d, with_bearing=False)
        assert spin_until(executor, lambda: len(col.poses) >= 1 and any(
            s.level == DiagnosticStatus.ERROR and "solver exploded" in s.message for s in col.diags), 20.0)
        assert est.stats["solver_errors"] == 1 and est.stats["windows_published"] == 1
        assert stamp_to_ns(col.poses[0].header.stamp) == samples[-1][0]  # the second window
    finally:
        for n in (feed, col):
            executor.remove_node(n)
            n.destroy_node()


def test_ambiguous_window_publishes_no_pose_and_lists_candidates(rig, spin_until):
    """s4 TOA-only is a mirror by nature: nothing on relative_pose, both candidates in diagnostics."""
    executor, make = rig
    ns = _namespace()
    _, est = _sim_and_estimator(
        make, ns, dict(trajectory="s4", samples=25, speedup=20.0, wait_for_subscribers=1, with_bearings=False),
        dict(window_size=25, method="sdr_toa"))
    col = Collector(executor.context, ns)
    executor.add_node(col)
    try:
        assert spin_until(executor, lambda: est.stats["windows_solved"] >= 1, 30.0), est.stats
        executor.spin_once(timeout_sec=0.2)
        assert col.poses == [] and est.stats["last_status"] == "ambiguous", est.stats
        diag = {kv.key: kv.value for kv in est.diagnostic_status().values}
        cands = diag["candidates"].split("; ")
        assert len(cands) >= 2 and all(c.startswith("phi_rad [") and " t_m [" in c for c in cands), cands
        assert float(diag["ambiguity_gap_nats"]) < 6.0
        assert diag["laplace_ratio"] == "nan"  # no Laplace check on an ambiguous answer
        assert diag["covariance_inflation"] == "nan"
    finally:
        executor.remove_node(col)
        col.destroy_node()


def test_unobservable_window_publishes_no_pose(rig, spin_until):
    executor, make = rig
    ns = _namespace()
    _, est = _sim_and_estimator(
        make, ns, dict(trajectory="s1", samples=20, speedup=20.0, wait_for_subscribers=1, with_bearings=False),
        dict(window_size=20))
    col = Collector(executor.context, ns)
    executor.add_node(col)
    try:
        assert spin_until(executor, lambda: est.stats["windows_solved"] >= 1, 30.0), est.stats
        executor.spin_once(timeout_sec=0.2)
        assert col.poses == [] and est.stats["windows_published"] == 0
        assert est.stats["windows_not_confident"] == 1
        st = est.diagnostic_status()
        assert st.level in (DiagnosticStatus.WARN, DiagnosticStatus.ERROR)
        assert est.stats["last_status"] in ("unobservable", "ambiguous", "failed")
    finally:
        executor.remove_node(col)
        col.destroy_node()


def test_slow_solver_never_blocks_reception_and_drops_oldest(rig, spin_until, monkeypatch):
    executor, make = rig
    ns = _namespace()
    sc, samples = _truth_samples("s3", 60)
    real = pipeline.solve_window
    solved_last = []

    def slow(method, w, *a, **kw):
        time.sleep(0.3)
        solved_last.append(int(w.stamps_ns[-1]))
        return real(method, w, *a, **kw)

    monkeypatch.setattr(pipeline, "solve_window", slow)
    est = _estimator(make, ns, sc, window_size=20, window_stride=1, queue_size=1, qos_reliability="reliable")
    feed = Feeder(executor.context, ns)
    executor.add_node(feed)
    try:
        assert spin_until(executor, lambda: feed.matched(False), 10.0)
        for s, v1, v2, u, d in samples:
            feed.sample(s, v1, v2, u, d, with_bearing=False)
        assert spin_until(executor, lambda: est.assembler.accepted == 60, 10.0), est.assembler.accepted
        queued = est.stats["windows_queued"]
        assert queued == 41  # sliding window: one per sample from the 20th on
        assert spin_until(executor, lambda: samples[-1][0] in solved_last, 10.0)
        assert est.stats["windows_dropped"] > 0
        assert est.stats["windows_dropped"] + len(solved_last) == queued
    finally:
        executor.remove_node(feed)
        feed.destroy_node()


def test_reliable_qos_full_speed_loses_nothing(rig, spin_until):
    executor, make = rig
    ns = _namespace()
    sc, samples = _truth_samples("s3", 300)
    est = _estimator(make, ns, sc, window_size=25, qos_reliability="reliable", qos_history="keep_all",
                     queue_size=20)
    feed = Feeder(executor.context, ns)
    executor.add_node(feed)
    try:
        assert spin_until(executor, lambda: feed.matched(False), 10.0)
        for s, v1, v2, u, d in samples:  # as fast as publish() returns, no spinning in between
            feed.sample(s, v1, v2, u, d, with_bearing=False)
        assert spin_until(executor, lambda: est.stats["windows_solved"] == 12, 60.0), (
            est.assembler.received, est.stats)
        assert est.assembler.received == {"range": 300, "bearing": 0, "twist1": 300, "twist2": 300}
        assert est.assembler.rejections == {} and est.stats["windows_dropped"] == 0
    finally:
        executor.remove_node(feed)
        feed.destroy_node()


def test_default_qos_receives_reliable_and_best_effort_publishers(rig, spin_until):
    executor, make = rig
    ns = _namespace()
    sc, samples = _truth_samples("s3", 6)
    est = _estimator(make, ns, sc)
    assert est.get_parameter("qos_reliability").value == "best_effort"
    pub_node = Node("pubs", context=executor.context, namespace=ns)
    executor.add_node(pub_node)
    try:
        rel = pub_node.create_publisher(TwistStamped, "uav1/twist", qos_profile("reliable"))
        be = pub_node.create_publisher(TwistStamped, "uav2/twist", qos_profile("best_effort"))
        assert spin_until(executor, lambda: rel.get_subscription_count() and be.get_subscription_count(), 10.0)
        time.sleep(0.3)

        def sent() -> bool:
            s = samples[sent.k % 6][0] + (sent.k // 6) * 10 * NS_PER_S
            rel.publish(twist_msg(s, [1.0, 0, 0], "map"))
            be.publish(twist_msg(s, [1.0, 0, 0], "uav2"))
            sent.k += 1
            return est.assembler.received["twist1"] >= 3 and est.assembler.received["twist2"] >= 3

        sent.k = 0
        assert spin_until(executor, sent, 10.0), est.assembler.received
    finally:
        executor.remove_node(pub_node)
        pub_node.destroy_node()


# ------------------------------------------------------------------------------------------------ parameters
@pytest.mark.parametrize(
    ("name", "value", "why"),
    [("method", "sdr_magic", "not one of"), ("window_size", 3, ">= 6"), ("window_stride", -2, ">= 0"),
     ("qos_reliability", "sometimes", "not one of"), ("noise_db", math.nan, "not finite"),
     ("sync_tolerance_s", -0.1, ">= 0"), ("p1_initial_m", [1.0, 2.0], "3 elements"), ("eta", -1.0, ">= 0")],
)
def test_bad_parameter_is_refused_with_a_reason(ros_context, name, value, why):
    with pytest.raises(InvalidParameterValueException) as exc:
        EstimatorNode(context=ros_context, namespace=_namespace(), parameter_overrides=_params(**{name: value}))
    assert name in str(exc.value) and why in str(exc.value)


def test_runtime_parameter_changes_are_validated(ros_context):
    node = EstimatorNode(context=ros_context, namespace=_namespace())
    try:
        bad = node.set_parameters([Parameter("noise_db", value=math.inf)])[0]
        assert not bad.successful and "noise_db" in bad.reason
        ro = node.set_parameters([Parameter("method", value="sdr_toa_raw")])[0]
        assert not ro.successful  # read-only: the window layout depends on it
        ok = node.set_parameters([Parameter("noise_db", value=-30.0)])[0]
        assert ok.successful and node.get_parameter("noise_db").value == -30.0
    finally:
        node.destroy_node()


def test_warnings_are_throttled_per_reason(ros_context):
    node = EstimatorNode(context=ros_context, namespace=_namespace(), parameter_overrides=_params(warn_throttle_s=60.0))
    try:
        for _ in range(5):
            node.assembler.add_range(BASE_NS, float("nan"))
        node.assembler.add_range(BASE_NS, -1.0)
        assert node.assembler.rejections == {"nonfinite": 5, "range_nonpositive": 1}
        assert node._unwarned == {"nonfinite": 4}  # one warning per reason, the rest held back and counted
    finally:
        node.destroy_node()


# ------------------------------------------------------------------------------------------------ simulator data
def test_simulated_run_is_reproducible_and_loops_continuously():
    from relloc_ros.core.noise import NoiseModel
    from relloc_ros.io.assembler import AssemblerConfig, SampleAssembler
    from relloc_ros.ros.simulator import SimulatedRun
    from relloc_ros.sim.scenario import simulate

    noise = NoiseModel.from_db(-20.0, eta=0.3)
    run = SimulatedRun("s3", 20, 5.0, noise=noise, seed=11)
    c0, c1 = run.chunk(0), run.chunk(1)
    ref = simulate(make_scenario("s3", n_samples=20), noise, np.random.default_rng(11))
    np.testing.assert_array_equal(c0.d_m, ref.d_m)
    np.testing.assert_array_equal(c0.u, ref.u)
    long = make_scenario("s3", n_samples=40)
    np.testing.assert_allclose(np.vstack([c0.p1_m, c1.p1_m]), long.p1_m, atol=1e-12)
    asm = SampleAssembler(AssemblerConfig(window_size=40, p1_initial_m=c0.p1_m[0], p2_initial_m=c0.p2_m[0]))
    for c in (c0, c1):
        for i, n in enumerate(c.index):
            s = BASE_NS + int(n) * NS_PER_S // 5
            asm.add_twist1(s, c.v1_mps[i])
            asm.add_twist2(s, c.v2_mps[i])
            asm.add_range(s, c.d_m[i])
    w = asm.pop_window()
    np.testing.assert_allclose(w.p1_m, long.p1_m, atol=1e-9)
    np.testing.assert_allclose(w.p2_m, long.p2_m, atol=1e-9)
