"""Swarm simulator and estimator nodes over DDS on loopback (one ROS domain per test, conftest)."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: E402
from rclpy.exceptions import InvalidParameterValueException  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import Range  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402

from relloc_ros.core.noise import NoiseModel  # noqa: E402
from relloc_ros.core.so3 import rotation_angle_rad, so3_log  # noqa: E402
from relloc_ros.core.types import Pose  # noqa: E402
from relloc_ros.estimation.pipeline import solve_window  # noqa: E402
from relloc_ros.ros.conversions import qos_profile  # noqa: E402
from relloc_ros.ros.swarm_estimator import PIPELINE_DEPTH, SwarmEstimatorNode  # noqa: E402
from relloc_ros.ros.swarm_simulator import SwarmRun, SwarmSimulatorNode  # noqa: E402
from relloc_ros.swarm import SwarmTopics  # noqa: E402
from relloc_ros.swarm.solver import SolveOutcome, window_phase  # noqa: E402

pytestmark = pytest.mark.ros
RELIABLE = qos_profile("reliable", "keep_all", 1000)
_ns = itertools.count()
N = 20


def _params(**kw) -> list[Parameter]:
    return [Parameter(k, value=v) for k, v in kw.items()]


@pytest.fixture
def rig(ros_context):
    """``make(cls, **kw)`` builds a node in this test's context and namespace; an executor spins them all."""
    ns = f"/relloc_swarm_test_{next(_ns)}"
    nodes: list[Node] = []
    executor = SingleThreadedExecutor(context=ros_context)

    def make(cls, **kw):
        node = cls(context=ros_context, namespace=ns, **kw)
        nodes.append(node)
        executor.add_node(node)
        return node

    yield make, executor
    for n in reversed(nodes):
        executor.remove_node(n)
        n.destroy_node()


def _estimator(make, spin_until, executor, **kw) -> SwarmEstimatorNode:
    est = make(SwarmEstimatorNode, parameter_overrides=_params(
        method="sdr_toa_aoa", window_size=N, qos_reliability="reliable", qos_history="keep_all", **kw))
    assert spin_until(executor, est.ready.is_set, 120.0), "solver kernels not ready"
    return est


def _error(sim: SwarmSimulatorNode, est: SwarmEstimatorNode, key) -> tuple[float, float]:
    truth, e = sim.run.swarm.relative_pose(*key), est.pairs[key].estimate.pose
    return rotation_angle_rad(truth.R, e.R), float(np.linalg.norm(truth.t_m - e.t_m))


@pytest.mark.parametrize("solver_processes", [0, 2])
def test_composed_swarm_over_dds_every_pair_exact_and_equal_to_solve_window(rig, spin_until, solver_processes):
    make, executor = rig
    # room for every window while worker processes start (this test is about the numbers, not the queue)
    est = _estimator(make, spin_until, executor, num_uavs=3, composed=True, solver_processes=solver_processes,
                     queue_per_pair=4)
    got = {"pose": [], "diag": [], "markers": []}
    listener = make(Node, node_name="listener")
    listener.create_subscription(PoseWithCovarianceStamped, "uav_0/neighbours/uav_1/relative_pose",
                                 got["pose"].append, 10)
    listener.create_subscription(DiagnosticArray, "/diagnostics", got["diag"].append, 50)
    listener.create_subscription(MarkerArray, "relative_pose_markers", got["markers"].append, 50)
    sim = make(SwarmSimulatorNode, parameter_overrides=_params(
        num_uavs=3, seed=2, samples=2 * N + 2, speedup=20.0, noise_free=True, wait_for_subscribers=1, truth_every=10))
    assert spin_until(executor, lambda: all(st.stats["windows_published"] >= 2 for st in est.pairs.values())
                      and got["pose"], 60.0), {k: st.stats for k, st in est.pairs.items()}
    assert sorted(est.pairs) == [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)]
    run = SwarmRun(3, seed=2, samples=2 * N + 2)  # the same swarm without ROS
    chunk = run.chunk(0)
    noise = NoiseModel.from_db(-20.0, eta=0.3)
    for key, st in est.pairs.items():
        rot, t = _error(sim, est, key)
        assert rot <= 1e-4 and t <= 1e-3, (key, rot, t)
        start = window_phase(*key, 3, N) + N  # the second window, staggered by the pair's phase (0, 1, 2)
        w = chunk.window(*key, start, N)  # sensor_msgs/Range carries float32
        w = replace(w, d_m=w.d_m.astype(np.float32).astype(float))
        ref = solve_window("sdr_toa_aoa", w, noise)
        # the same solve_window; worker processes may answer on the numpy path while their kernels load, and
        # the two back ends agree to 1e-3 standard deviations (docs/design.md, benchmarks/bench_backends.py)
        e = np.concatenate([st.estimate.pose.t_m - ref.pose.t_m, so3_log(st.estimate.pose.R @ ref.pose.R.T)])
        assert float(np.sqrt(e @ np.linalg.solve(ref.cov_ros, e))) < 1e-3, key
        assert np.allclose(ref.cov_ros, st.estimate.cov_ros, rtol=1e-4, atol=1e-12)
    # every pair's last answer was route-tested (by the node, against the book at its finish) and passed
    assert all(st.stats["routes"] >= 1 and st.stats["route_chi2"] <= 22.46 for st in est.pairs.values()), \
        {k: (st.stats["routes"], st.stats["route_chi2"]) for k, st in est.pairs.items()}
    assert got["pose"][0].header.frame_id == "uav_0/odom"
    got["diag"].clear()
    est.publish_diagnostics()  # now, after every pair's second window
    assert spin_until(executor, lambda: any(len(a.status) == 9 for a in got["diag"])
                      and {m.ns for a in got["markers"] for m in a.markers} >= {"estimate", "truth"}, 10.0)
    diag = next(a for a in reversed(got["diag"]) if len(a.status) == 9)  # 6 pairs + 3 egos
    pair = next(s for s in diag.status if s.name.endswith("uav_0/uav_1 relative pose"))
    values = {kv.key: kv.value for kv in pair.values}
    assert values["cycle_tests"] == "1" and values["cycle_failures"] == "0" and values["status"] == "ok"
    assert values["reverse_consistent"] == "True"  # uav_0 -> uav_1 against uav_1 -> uav_0
    assert int(values["windows_published"]) >= 2 and values["rejected_total"] == "0"
    assert np.isfinite(float(values["latency_s"])) and np.isfinite(float(values["age_s"]))  # both set on publish


def test_a_solver_process_that_dies_is_replaced_and_the_node_goes_on(rig, spin_until):
    make, executor = rig
    est = _estimator(make, spin_until, executor, num_uavs=3, composed=True, solver_processes=1, queue_per_pair=4)
    first = est.solver_workers[0].pid
    est.solver_workers[0].process.kill()  # before any window: the dispatcher finds it dead at its first send/recv
    sim = make(SwarmSimulatorNode, parameter_overrides=_params(
        num_uavs=3, seed=2, samples=3 * N, speedup=10.0, noise_free=True, wait_for_subscribers=1))
    assert spin_until(executor, lambda: all(st.stats["windows_published"] >= 1 for st in est.pairs.values()), 90.0), \
        {k: st.stats for k, st in est.pairs.items()}
    assert est.solver_workers[0].pid != first and est.solver_workers[0].process.is_alive()
    for key in est.pairs:
        rot, t = _error(sim, est, key)
        assert rot <= 1e-4 and t <= 1e-3, (key, rot, t)
    errors = sum(st.stats["solver_errors"] for st in est.pairs.values())
    assert errors <= PIPELINE_DEPTH  # at most the windows in the dead worker's pipe


class _CorruptRelay(Node):
    """Forwards the simulator's ranges; UAV 3's are scaled by 1.3 and a NaN burst hits (1, 3)."""

    def __init__(self, context, namespace: str, num_uavs: int):
        super().__init__("relay", context=context, namespace=namespace)
        t = SwarmTopics()
        raw = SwarmTopics(range="raw/uwb/uav_{i}/uav_{j}/range")
        self.nan_sent = 0
        for i, j in itertools.permutations(range(num_uavs), 2):
            pub = self.create_publisher(Range, t.name("range", i, j), RELIABLE)
            self.create_subscription(Range, raw.name("range", i, j),
                                     lambda m, pub=pub, e=(i, j): self._forward(pub, e, m), RELIABLE)

    def _forward(self, pub, e, msg: Range) -> None:
        if 3 in e:
            msg.range *= 1.3
        if e == (1, 3):
            bad = Range()
            bad.header = msg.header
            bad.range = float("nan")
            pub.publish(bad)
            self.nan_sent += 1
        pub.publish(msg)


def test_one_corrupt_uav_does_not_harm_the_other_pairs(rig, spin_until, ros_context):
    make, executor = rig
    # one window of N samples per pair: unstaggered, every pair's window starts at the first sample
    est = _estimator(make, spin_until, executor, num_uavs=4, composed=True, stagger_windows=False)
    relay = make(lambda **kw: _CorruptRelay(num_uavs=4, **kw))
    sim = make(SwarmSimulatorNode, parameter_overrides=_params(
        num_uavs=4, seed=5, samples=N, speedup=20.0, noise_free=True, wait_for_subscribers=1,
        topic_range="raw/uwb/uav_{i}/uav_{j}/range"))
    clean = [k for k in est.pairs if 3 not in k]
    assert spin_until(executor, lambda: sim.done and all(
        est.pairs[k].stats["windows_solved"] + est.pairs[k].stats["solver_errors"] >= 1 for k in est.pairs), 60.0)
    for key in clean:
        rot, t = _error(sim, est, key)
        assert est.pairs[key].stats["windows_published"] == 1 and rot <= 1e-4 and t <= 1e-3, (key, rot, t)
        assert est.pairs[key].assembler.rejected_total == 0
    assert relay.nan_sent == N and est.pairs[(1, 3)].assembler.rejections.get("nonfinite") == N
    statuses = {s.name.rsplit(": ", 1)[1]: s for s in est.diagnostic_statuses()}
    tests = est.cycle_tests
    assert all(t.consistent for t in tests if 3 not in t.triangle)
    # scaled ranges: a pair of UAV 3 is withheld as inconsistent (its residuals cannot be explained), contradicted
    # (the swarm's other routes to the neighbour disagree) or unchecked (no route to check it, and its residuals
    # needed outliers removed or its reverse direction, the same ranges, is inconsistent: an answer no route can
    # check waits for that verdict). None is published.
    corrupt = [k for k in est.pairs if 3 in k]
    for key in corrupt:
        st = est.pairs[key]
        assert st.stats["windows_published"] == 0 and st.estimate is None and key not in est.book, (key, st.stats)
        assert st.stats["last_status"] in ("inconsistent", "ambiguous", "contradicted", "unchecked"), (key, st.stats)
    assert not any(t.consistent for t in tests if 3 in t.triangle)
    level = {k: statuses[f"uav_{k[0]}/uav_{k[1]} relative pose"].level for k in corrupt}
    assert all(v == DiagnosticStatus.WARN for v in level.values()), level


def _outcome(**kw) -> SolveOutcome:
    base = dict(pose=Pose(np.eye(3), np.zeros(3)), cov_ros=np.eye(6), status="ok", message="", solve_time_s=0.0,
                cpu_s=0.0)
    return SolveOutcome(**{**base, **kw})


def test_swarm_gate_withholds_a_contradicted_or_unchecked_suspect_answer():
    gate = SwarmEstimatorNode._gate
    assert gate(_outcome(routes=3, route_chi2=5.0), 22.46) is None
    assert gate(_outcome(routes=3, route_chi2=40.0), 22.46)[0] == "contradicted"
    assert gate(_outcome(routes=3, route_chi2=float("inf"), residuals_clean=False), 22.46)[0] == "contradicted"
    assert gate(_outcome(routes=2, route_chi2=5.0, residuals_clean=False), 22.46) is None  # checked, and it agrees
    assert gate(_outcome(routes=0, residuals_clean=False), 22.46)[0] == "unchecked"
    assert gate(_outcome(routes=0), 22.46) is None  # nothing to check against, clean residuals: published


def test_residuals_clean_needs_no_outlier_and_a_chi2_below_its_999_point():
    from relloc_ros.estimation.pipeline import WindowResult
    from relloc_ros.swarm.solver import residuals_clean

    def res(**kw):
        return WindowResult(method="sdr_toa_aoa", pose=Pose(np.eye(3), np.zeros(3)), cov_ros=np.eye(6),
                            bound=None, sdr=None, status="ok", **kw)

    assert residuals_clean(res(consistency_chi2=69.0, consistency_dof=69))
    assert not residuals_clean(res(consistency_chi2=112.0, consistency_dof=69))  # 99.9 % point: 111.1
    assert residuals_clean(res(consistency_chi2=110.0, consistency_dof=69))
    assert not residuals_clean(res(consistency_chi2=50.0, consistency_dof=63, range_outliers=(2, 7)))
    assert not residuals_clean(res(consistency_chi2=50.0, consistency_dof=67, bearing_outliers=(4,)))


def test_per_ego_nodes_with_odometry_exchange_poses_for_the_cycle_test(rig, spin_until):
    make, executor = rig
    egos = [_estimator(make, spin_until, executor, num_uavs=3, ego_id=k, velocity_source="odom",
                       subscribe_peer_poses=True, stagger_windows=False) for k in range(3)]  # one window per pair
    make(SwarmSimulatorNode, parameter_overrides=_params(
        num_uavs=3, seed=2, samples=N, speedup=20.0, noise_free=True, wait_for_subscribers=1,
        velocity_output="odom"))
    assert [sorted(e.pairs) for e in egos] == [[(0, 1), (0, 2)], [(1, 0), (1, 2)], [(2, 0), (2, 1)]]
    assert spin_until(executor, lambda: all(len(e.book) == 6 for e in egos), 60.0), [sorted(e.book) for e in egos]
    tests = egos[0].run_cycle_tests()  # (0, 1, 2) needs T_12, estimated by ego 1 in its own node
    assert [t.triangle for t in tests] == [(0, 1, 2)] and tests[0].consistent


@pytest.mark.parametrize("overrides, why", [
    ({"ego_id": 5, "num_uavs": 3}, "ego_id"),
    ({"neighbours": [0], "ego_id": 0}, "neighbours"),
    ({"initial_positions_m": [0.0, 0.0, 0.0], "num_uavs": 3}, "initial_positions_m"),
])
def test_bad_swarm_configuration_is_refused_with_a_reason(ros_context, overrides, why):
    with pytest.raises(ValueError, match=why):
        SwarmEstimatorNode(context=ros_context, parameter_overrides=_params(**overrides))


def test_bad_topic_pattern_parameter_is_refused(ros_context):
    with pytest.raises(InvalidParameterValueException, match="topic_range"):
        SwarmEstimatorNode(context=ros_context, parameter_overrides=_params(topic_range="uwb/uav_{i}/range"))


def test_ellipsoid_marker_axes_are_the_3_sigma_lengths():
    from relloc_ros.core.so3 import matrix_from_quat
    from relloc_ros.ros.swarm_markers import ellipsoid_axes

    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    cov = rot @ np.diag([1.0, 4.0, 9.0]) @ rot.T  # axes: y, -x, z
    size, q = ellipsoid_axes(cov)
    assert np.allclose(size, [6.0, 12.0, 18.0])
    axes = matrix_from_quat(q)  # the marker's local x, y, z are the covariance's eigenvectors
    assert np.allclose(axes @ np.diag((size / 6.0) ** 2) @ axes.T, cov)
    assert np.allclose(np.abs(axes), np.abs(rot))


def test_swarm_estimator_executable_exits_cleanly_on_sigint(ros_domain_id):
    import os
    import signal
    import subprocess
    import sys

    env = dict(os.environ, ROS_DOMAIN_ID=str(ros_domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    p = subprocess.Popen([sys.executable, "-m", "relloc_ros.ros.swarm_estimator", "--ros-args", "-p", "num_uavs:=3",
                          "-p", "ego_id:=1"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        for line in p.stderr:  # wait until the node is up
            if "pairs, method" in line:
                break
        p.send_signal(signal.SIGINT)
        _, rest = p.communicate(timeout=60)  # drained, and shown when the exit is not clean
        assert p.returncode == 0, rest[-3000:]
    finally:
        if p.poll() is None:
            p.kill()
