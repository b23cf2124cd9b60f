"""The swarm estimator node: one or more ego UAVs, each estimating every neighbour it hears.

Per ego UAV ``i`` and neighbour ``j`` (topic patterns of :class:`relloc_ros.swarm.SwarmTopics`):
subscribes ``uav_{i}/twist`` and ``uav_{j}/twist`` (or ``uav_{k}/odom``), ``uwb/uav_{i}/uav_{j}/range``
and, for the methods with bearings, ``uwb/uav_{i}/uav_{j}/bearing``; publishes
``uav_{i}/neighbours/uav_{j}/relative_pose`` (geometry_msgs/PoseWithCovarianceStamped, UAV j's local
frame -> UAV i's, ``frame_id`` = ``uav_{i}/odom``), ``relative_pose_markers``
(visualization_msgs/MarkerArray) and ``/diagnostics`` (one status per pair, with the cycle
consistency of the triangles the pair belongs to, and one per ego).

Each directed pair is the single-pair problem of :mod:`relloc_ros.ros.estimator`: its own
:class:`~relloc_ros.io.assembler.SampleAssembler` (UAV 1 = ego, UAV 2 = neighbour) and
:func:`relloc_ros.estimation.pipeline.solve_window` on its windows, so the numbers are those of the single-pair
estimator. A topic is subscribed once per node and fanned out to every pair that needs it (UAV k's twist
feeds all pairs with k as ego or neighbour), so a composed node (``composed:=true``, every UAV an ego)
pays the middleware once per message.

Solver queue, fair across pairs: a pair holds at most ``queue_per_pair`` complete windows (when full the
oldest is dropped and counted); pairs with work wait in one round-robin line served by one solver
thread (or, with ``solver_processes:=n``, one dispatcher thread feeding n worker processes over pipes,
:mod:`relloc_ros.swarm.pool`: the same ``solve_window``, past the GIL, with the next windows already queued
in each pipe while its worker solves), so a pair that produces windows fast cannot starve the others.
"""

from __future__ import annotations

import itertools
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace
from multiprocessing.connection import wait as wait_for

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import Range
from visualization_msgs.msg import MarkerArray

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import matrix_from_quat
from relloc_ros.core.types import NS_PER_S
from relloc_ros.estimation import pipeline
from relloc_ros.io.assembler import REASONS, AssemblerConfig, SampleAssembler, StampedWindow
from relloc_ros.ros.conversions import (
    ParamSpec,
    covariance_from_msg,
    declare_validated,
    in_range,
    int_at_least,
    is_bool,
    noise_from_params,
    one_of,
    param_values,
    pose_from_msg,
    pose_with_covariance_msg,
    qos_profile,
    run_node,
    stamp_to_ns,
    vector3_to_array,
)
from relloc_ros.ros.params import ESTIMATOR_PARAMS, diagnostic_level
from relloc_ros.ros.swarm_markers import pair_markers
from relloc_ros.swarm import CHI2_999_6DOF, PoseEstimate, SwarmTopics, reverse_tests, triangle_tests
from relloc_ros.swarm.consistency import DenseBook
from relloc_ros.swarm.pool import SolverWorker, WorkerDied
from relloc_ros.swarm.scenario import directed_edges
from relloc_ros.swarm.solver import SolveOutcome, route_checked, solve_outcome, start_kernels, window_phase

__all__ = ["SwarmEstimatorNode", "SWARM_ESTIMATOR_PARAMS", "TOPIC_PARAMS", "PairState", "main"]

#: Windows the dispatcher keeps in each worker's pipe: enough for the workers to stay busy while the node's
#: thread takes a sample's burst of messages (the dispatcher waits for the GIL meanwhile).
PIPELINE_DEPTH = 8
#: Statuses of confident answers the swarm gate withholds (``swarm_gate``).
GATE_STATUSES = ("contradicted", "unchecked")

_SHARED = ("method", "window_size", "window_stride", "noise_db", "kappa_m2", "mu", "d_ref_m", "eta",
           "sync_tolerance_s", "match_timeout_s", "max_waiting_ranges", "bearing_unit_tolerance", "constraints",
           "refine", "qos_reliability", "qos_history", "qos_depth", "diagnostics_period_s", "warn_throttle_s")


def _int_list(v: object) -> str | None:
    ok = all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in v)
    return None if ok else f"{list(v)!r} must be integers >= 0"


def _topic_check(field_name: str):
    def _check(v: object) -> str | None:
        try:
            SwarmTopics(**{field_name: v})
        except ValueError as exc:
            return str(exc)
        return None

    return _check


_DEFAULT_TOPICS = SwarmTopics()
TOPIC_PARAMS: tuple[ParamSpec, ...] = tuple(
    ParamSpec(f"topic_{name}", getattr(_DEFAULT_TOPICS, name), f"name pattern of {what} ({{i}} ego, {{j}} neighbour)",
              _topic_check(name))
    for name, what in (("twist", "UAV i's TwistStamped (velocity in its local frame)"),
                       ("odom", "UAV i's nav_msgs/Odometry"),
                       ("range", "the range i-j (sensor_msgs/Range)"),
                       ("bearing", "the bearing i -> j in j's axes (Vector3Stamped)"),
                       ("pose", "the estimate of j in i's frame (PoseWithCovarianceStamped)"),
                       ("truth_pose", "the simulator's truth of j in i's frame (PoseStamped)"),
                       ("frame", "UAV i's local frame id"))
)

SWARM_ESTIMATOR_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("num_uavs", 6, "UAVs in the swarm, ids 0 .. num_uavs - 1", int_at_least(2)),
    ParamSpec("ego_id", 0, "the UAV this node runs on (ignored when composed)", int_at_least(0)),
    ParamSpec("composed", False, "every UAV is an ego in this one node (tests, one-machine set-ups)", is_bool),
    ParamSpec("neighbours", [-1], "neighbour ids of the ego; [-1] = every other UAV", lambda v: None if list(v) == [-1]
              else _int_list(v)),
    ParamSpec("graph", [-1], "neighbour graph as a flat list of undirected pairs [a, b, c, d, ...]; [-1] = all "
              "pairs (used when composed)", lambda v: None if list(v) == [-1] or len(v) % 2 == 0 and not _int_list(v)
              else f"{list(v)!r} must be an even number of ids >= 0, or [-1]"),
    ParamSpec("velocity_source", "twist", "twist (TwistStamped on topic_twist) or odom (Odometry on topic_odom)",
              one_of(("twist", "odom"))),
    ParamSpec("initial_positions_m", [0.0], "each UAV's position in its own local frame at its first twist, "
              "3 per UAV; [0.0] = all at their origin", lambda v: None if len(v) == 1 and float(v[0]) == 0.0
              or (len(v) % 3 == 0 and np.all(np.isfinite(np.asarray(v, float)))) else "3 finite numbers per UAV"),
    ParamSpec("solver_processes", 0, "0: solve in the node's solver thread; n > 0: n worker processes (fed by "
              "one dispatcher thread over pipes) solve, past the GIL, same solve_window", int_at_least(0)),
    ParamSpec("queue_per_pair", 1, "complete windows a pair may hold for the solver; when full the oldest is "
              "dropped and counted", int_at_least(1)),
    ParamSpec("cycle_threshold_chi2", CHI2_999_6DOF, "chi-square (6 dof) above which a triangle is inconsistent",
              in_range(0.0, lo_open=True), read_only=False),
    ParamSpec("swarm_gate", True, "withhold a confident answer that the swarm's other routes to the neighbour "
              "contradict (route test above cycle_threshold_chi2: contradicted), or that no route can check while "
              "its own residuals needed outliers removed or exceed their 99.9 % point (unchecked)", is_bool),
    ParamSpec("subscribe_peer_poses", False, "also subscribe to the other UAVs' relative_pose outputs for the "
              "cycle tests (per-ego nodes in a swarm)", is_bool),
    ParamSpec("stagger_windows", True, "with a window_stride > 1, each pair's windows (its first included) complete "
              "at its own phase of the stride (swarm.solver.window_phase) instead of every pair's at the same sample",
              is_bool),
    ParamSpec("markers_period_s", 1.0, "period of relative_pose_markers (s); 0 = off", in_range(0.0, 3600.0)),
    *[s for s in ESTIMATOR_PARAMS if s.name in _SHARED],
    *TOPIC_PARAMS,
)


@dataclass
class PairState:
    """One directed pair (ego, neighbour): its assembler, pending windows, counters and last answer."""

    ego: int
    nbr: int
    assembler: SampleAssembler
    pending: deque = field(default_factory=deque)
    stats: dict = field(default_factory=lambda: {
        "windows_solved": 0, "windows_published": 0, "windows_not_confident": 0, "windows_dropped": 0,
        "solver_errors": 0, "windows_contradicted": 0, "windows_unchecked": 0,
        "route_chi2": float("nan"), "routes": 0, "residual_chi2": float("nan"), "residual_dof": 0,
        "last_stamp_ns": 0, "last_status": "waiting", "last_message": "no window yet",
        "samples_used": 0,
        "solve_time_s": float("nan"), "latency_s": float("nan"), "age_s": float("nan")})
    estimate: PoseEstimate | None = None
    last_positions_m: tuple[np.ndarray, np.ndarray] | None = None
    latencies_s: deque = field(default_factory=lambda: deque(maxlen=10_000))
    held: tuple | None = None
    reported: dict = field(default_factory=lambda: {"rejected": 0, "dropped": 0, "errors": 0})

    @property
    def key(self) -> tuple[int, int]:
        """(ego, neighbour)."""
        return self.ego, self.nbr


class SwarmEstimatorNode(Node):
    """Swarm estimator (see the module docstring).

    Attributes:
        pairs: (ego, neighbour) -> :class:`PairState`.
        book: (i, j) -> the last published estimate of every pair known here (own and, with
            ``subscribe_peer_poses``, the peers').
        cycle_tests: the last triangle tests (:func:`relloc_ros.swarm.triangle_tests`).
        reverse_tests: the last tests of the pairs estimated both ways (:func:`relloc_ros.swarm.reverse_tests`).
        latencies_s: every published pose's latency, last sample's arrival -> published (s).
        solve_log: (pair, solve_time_s, solver thread CPU s in solve_window, latency_s, CPU s of the route test
            and the quaternion, age_s) of every solved window (bounded); ``age_s``: this machine's clock at the
            answer less the window's last stamp (transport and intake included; meaningful when the stamps come
            from a clock synchronised with this machine's, as the simulator's).
        solver_idle_s: time the solver thread waited for a window (s).
        messages_received: input messages taken by the callbacks (each counted once, however many pairs it feeds).
        ready: set once the solver thread has compiled (or loaded) its kernels.
    """

    def __init__(self, node_name: str = "relloc_swarm_estimator", **kwargs):
        super().__init__(node_name, **kwargs)
        declare_validated(self, SWARM_ESTIMATOR_PARAMS)
        p = param_values(self, SWARM_ESTIMATOR_PARAMS)
        self._p = p
        self._method = str(p["method"])
        self._need_bearing = self._method in pipeline.BEARING_METHODS
        self.topics = SwarmTopics.from_params(p)
        k = int(p["num_uavs"])
        self._edges = self._own_edges(p, k)
        init = np.asarray(p["initial_positions_m"], float)
        if init.size == 1:
            init = np.zeros(3 * k)
        if init.size != 3 * k:
            raise ValueError(f"parameter initial_positions_m: {init.size} numbers for {k} UAVs (need {3 * k})")
        self._init_m = init.reshape(k, 3)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._stop = False
        self.ready = threading.Event()
        self._ready: deque[tuple[int, int]] = deque()
        self._in_line: set[tuple[int, int]] = set()
        self._job_ids = itertools.count()
        self._settings: tuple | None = None
        self._last_warn_s: dict[str, float] = {}
        self.pairs: dict[tuple[int, int], PairState] = {e: self._make_pair(e) for e in self._edges}
        self.book: dict[tuple[int, int], PoseEstimate] = {}
        self._dense = DenseBook.empty(k)
        self.cycle_tests: list = []
        self.reverse_tests: list = []
        self.latencies_s: deque[float] = deque(maxlen=100_000)
        self.solve_log: deque[tuple[tuple[int, int], float, float, float, float, float]] = deque(maxlen=100_000)
        self.messages_received = 0
        self.solver_idle_s = 0.0
        self._ego_reported: dict[int, int] = {}
        self._subscribe(p)
        self._pose_pubs = {e: self.create_publisher(PoseWithCovarianceStamped, self.topics.name("pose", *e), 10)
                           for e in self._edges}
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._marker_pub = self.create_publisher(MarkerArray, "relative_pose_markers", 10)
        self.create_timer(float(p["diagnostics_period_s"]), self.publish_diagnostics)
        if float(p["markers_period_s"]) > 0:
            self.create_timer(float(p["markers_period_s"]), self.publish_markers)
        self.add_post_set_parameters_callback(self._settings_changed)
        n_proc = int(p["solver_processes"])
        self.solver_workers = [SolverWorker(f"{node_name}_solver{k}") for k in range(n_proc)]
        if n_proc:
            self._workers = [threading.Thread(target=self._dispatch, name=f"{node_name}_dispatch", daemon=True)]
        else:
            self._workers = [threading.Thread(target=self._work, name=f"{node_name}_solver", daemon=True)]
        for t in self._workers:
            t.start()
        egos = sorted({e[0] for e in self._edges})
        self.get_logger().info(f"egos {egos}, {len(self._edges)} pairs, method {self._method}, "
                               f"N = {p['window_size']}, stride {p['window_stride'] or p['window_size']}")

    # ------------------------------------------------------------------ set-up
    @staticmethod
    def _own_edges(p: dict, k: int) -> tuple[tuple[int, int], ...]:
        if p["composed"]:
            g = list(p["graph"])
            graph = None if g == [-1] else [g[n:n + 2] for n in range(0, len(g), 2)]
            return directed_edges(k, graph)
        ego = int(p["ego_id"])
        if ego >= k:
            raise ValueError(f"parameter ego_id: {ego} is not below num_uavs {k}")
        nbrs = [j for j in range(k) if j != ego] if list(p["neighbours"]) == [-1] else [int(j) for j in p["neighbours"]]
        bad = [j for j in nbrs if j == ego or j >= k]
        if bad:
            raise ValueError(f"parameter neighbours: {bad} must be ids below {k} other than the ego {ego}")
        return tuple((ego, j) for j in sorted(set(nbrs)))

    def _make_pair(self, e: tuple[int, int]) -> PairState:
        p = self._p
        cfg = AssemblerConfig(
            window_size=int(p["window_size"]), window_stride=int(p["window_stride"]), need_bearing=self._need_bearing,
            p1_initial_m=tuple(self._init_m[e[0]]), p2_initial_m=tuple(self._init_m[e[1]]),
            sync_tolerance_ns=int(round(float(p["sync_tolerance_s"]) * NS_PER_S)),
            match_timeout_ns=int(round(float(p["match_timeout_s"]) * NS_PER_S)),
            max_waiting=int(p["max_waiting_ranges"]), bearing_unit_tol=float(p["bearing_unit_tolerance"]))
        if p["stagger_windows"]:
            cfg = replace(cfg, window_phase=window_phase(*e, int(p["num_uavs"]), cfg.stride))
        return PairState(e[0], e[1], SampleAssembler(cfg, on_reject=lambda r, e=e: self._warn(
            f"{e}:{r.reason}", f"uav_{e[0]} -> uav_{e[1]}: rejected {r.stream} at {r.stamp_ns} ns: {r.detail}")))

    def _subscribe(self, p: dict) -> None:
        qos = qos_profile(str(p["qos_reliability"]), str(p["qos_history"]), int(p["qos_depth"]))
        as_ego: dict[int, list[PairState]] = {}
        as_nbr: dict[int, list[PairState]] = {}
        for st in self.pairs.values():
            as_ego.setdefault(st.ego, []).append(st)
            as_nbr.setdefault(st.nbr, []).append(st)
        odom = p["velocity_source"] == "odom"
        for uav in sorted(set(as_ego) | set(as_nbr)):
            cb = self._velocity_callback(as_ego.get(uav, []), as_nbr.get(uav, []), odom)
            if odom:
                self.create_subscription(Odometry, self.topics.name("odom", uav), cb, qos)
            else:
                self.create_subscription(TwistStamped, self.topics.name("twist", uav), cb, qos)
        for e, st in self.pairs.items():
            self.create_subscription(Range, self.topics.name("range", *e), lambda m, st=st: self._on_range(st, m), qos)
            if self._need_bearing:
                self.create_subscription(Vector3Stamped, self.topics.name("bearing", *e),
                                         lambda m, st=st: self._on_bearing(st, m), qos)
        if p["subscribe_peer_poses"]:
            k = int(p["num_uavs"])
            for e in directed_edges(k, None):
                if e not in self.pairs:
                    self.create_subscription(PoseWithCovarianceStamped, self.topics.name("pose", *e),
                                             lambda m, e=e: self._on_peer_pose(e, m), 10)

    # ------------------------------------------------------------------ inputs
    def _velocity_callback(self, egos: list[PairState], nbrs: list[PairState], odom: bool):
        def _cb(msg) -> None:
            stamp = stamp_to_ns(msg.header.stamp)
            if odom:
                v = _odom_velocity(msg)
            else:
                v = vector3_to_array(msg.twist.linear)
            with self._lock:
                self.messages_received += 1
                for st in egos:
                    st.assembler.add_twist1(stamp, v)
                    self._collect(st)
                for st in nbrs:
                    st.assembler.add_twist2(stamp, v)
                    self._collect(st)

        return _cb

    def _on_range(self, st: PairState, msg: Range) -> None:
        with self._lock:
            self.messages_received += 1
            st.assembler.add_range(stamp_to_ns(msg.header.stamp), msg.range, msg.min_range, msg.max_range)
            self._collect(st)

    def _on_bearing(self, st: PairState, msg: Vector3Stamped) -> None:
        with self._lock:
            self.messages_received += 1
            st.assembler.add_bearing(stamp_to_ns(msg.header.stamp), vector3_to_array(msg.vector), msg.header.frame_id)
            self._collect(st)

    def _on_peer_pose(self, e: tuple[int, int], msg: PoseWithCovarianceStamped) -> None:
        try:
            est = PoseEstimate(pose_from_msg(msg.pose.pose), covariance_from_msg(msg.pose.covariance),
                               stamp_to_ns(msg.header.stamp))
        except ValueError as exc:
            self._warn(f"peer:{e}", f"peer pose uav_{e[0]} -> uav_{e[1]} ignored: {exc}")
            return
        with self._lock:
            self.book[e] = est
            self._dense.set(e, est)

    def _collect(self, st: PairState) -> None:
        """Move the pair's complete windows to its pending list (lock held); line the pair up for the solver."""
        while (w := st.assembler.pop_window()) is not None:
            if len(st.pending) >= int(self._p["queue_per_pair"]):
                old, _ = st.pending.popleft()
                st.stats["windows_dropped"] += 1
                self._warn(f"{st.key}:dropped", f"uav_{st.ego} -> uav_{st.nbr}: solver busy, dropped the window "
                                                f"ending at {old.last_stamp_ns} ns")
            st.pending.append((w, time.perf_counter()))
            if st.key not in self._in_line:
                self._in_line.add(st.key)
                self._ready.append(st.key)
            self._wake.notify()

    def _warn(self, key: str, text: str) -> None:
        now = time.monotonic()
        last = self._last_warn_s.get(key)
        if last is not None and now - last < float(self.get_parameter("warn_throttle_s").value):
            return
        self._last_warn_s[key] = now
        self.get_logger().warning(text)

    # ----------------------------------------------------------------- solver
    def _settings_changed(self, _params) -> None:
        with self._lock:
            self._settings = None

    def _solve_settings(self) -> tuple[NoiseModel, str, bool]:
        """The noise model, constraint set and refine flag (read again after a parameter change)."""
        settings = self._settings
        if settings is None:
            g = self.get_parameter
            noise = noise_from_params(lambda name: g(name).value)
            settings = self._settings = (noise, str(g("constraints").value), bool(g("refine").value))
        return settings

    def _solve_args(self, st: PairState, w: StampedWindow) -> tuple:
        noise, constraints, refine = self._solve_settings()
        return self._method, w, noise, constraints, refine

    def _next_job(self) -> tuple[PairState, StampedWindow, float]:
        """The first pair of the line's oldest window (lock held); the pair goes to the back if it has more."""
        key = self._ready.popleft()
        st = self.pairs[key]
        w, arrival = st.pending.popleft()
        if st.pending:
            self._ready.append(key)  # round robin: back of the line
        else:
            self._in_line.discard(key)
        return st, w, arrival

    def _wait_for_work(self, busy: bool) -> bool:
        """Wait (lock held) until a window is in line or the node stops; False when stopping."""
        while not busy and not self._ready and not self._stop:
            t_idle = time.perf_counter()
            self._wake.wait(0.5)
            self.solver_idle_s += time.perf_counter() - t_idle
        return not self._stop

    def _work(self) -> None:
        """The solver thread (``solver_processes:=0``): solve the line's windows here."""
        start_kernels()
        self.ready.set()
        while True:
            with self._wake:
                if not self._wait_for_work(False):
                    return
                st, w, arrival = self._next_job()
            try:
                out = solve_outcome(*self._solve_args(st, w))
            except Exception as exc:  # noqa: BLE001 - one pair's failure must not stop the others
                self._solver_error(st, f"{type(exc).__name__}: {exc}")
                continue
            self._finish(st, w, arrival, out)

    def _dispatch(self) -> None:
        """The dispatcher thread (``solver_processes:=n``): keep every worker's pipe fed with the line's windows
        (up to ``PIPELINE_DEPTH`` each, the least loaded first), publish what comes back."""
        live = [wk for wk in self.solver_workers if self._worker_started(wk)]
        if not live:
            return
        if self._p["swarm_gate"]:
            start_kernels()  # the route tests run here (numpy path while the kernels load)
        self.ready.set()
        inflight: dict[SolverWorker, dict[int, tuple[PairState, StampedWindow, float]]] = {wk: {} for wk in live}
        while True:
            new: dict[SolverWorker, list] = {wk: [] for wk in live}
            with self._wake:
                if not self._wait_for_work(any(inflight.values())):
                    return
                for depth in range(1, PIPELINE_DEPTH + 1):
                    for wk in live:
                        if len(inflight[wk]) + len(new[wk]) < depth and self._ready:
                            new[wk].append((next(self._job_ids), *self._next_job()))
            for wk in live:
                try:
                    for jid, st, w, arrival in new[wk]:
                        inflight[wk][jid] = (st, w, arrival)
                        wk.send(jid, self._solve_args(st, w))
                except WorkerDied as exc:
                    if not self._replace(wk, inflight[wk], exc):
                        return
            waiting = [wk for wk in live if inflight[wk]]
            if not waiting:
                continue
            for conn in wait_for([wk.conn for wk in waiting]):
                wk = next(x for x in waiting if x.conn is conn)
                try:
                    jid, out = wk.recv()
                except WorkerDied as exc:
                    if not self._replace(wk, inflight[wk], exc):
                        return
                    continue
                st, w, arrival = inflight[wk].pop(jid)
                if isinstance(out, str):
                    self._solver_error(st, out)
                else:
                    self._finish(st, w, arrival, out)

    def _replace(self, wk: SolverWorker, inflight: dict, exc: Exception) -> bool:
        """A worker died: count its windows as solver errors and start a new one; False when stopping."""
        for st, _, _ in inflight.values():
            self._solver_error(st, str(exc))
        inflight.clear()
        if self._stop:
            return False
        wk.restart()
        return self._worker_started(wk) or not self._stop

    def _worker_started(self, worker: SolverWorker) -> bool:
        """Wait for ``worker``'s first answer (it has imported the core and loaded or started its kernels);
        False when it died at start."""
        try:
            worker.wait_started()
        except WorkerDied as exc:
            self.get_logger().error(f"solver process failed to start: {exc}")
            return False
        return True

    def _solver_error(self, st: PairState, text: str) -> None:
        with self._lock:
            st.stats["solver_errors"] += 1
            st.stats["last_status"], st.stats["last_message"] = "error", text
        self._warn(f"{st.key}:error", f"uav_{st.ego} -> uav_{st.nbr}: solver raised {text}")

    @staticmethod
    def _gate(res: SolveOutcome, threshold: float, reverse_inconsistent: bool = False) -> tuple[str, str] | None:
        """(status, message) when the swarm gate withholds a confident answer, else None.

        ``contradicted``: the route test against the swarm's other routes fails. ``unchecked``: no route can
        check it, and its own residuals needed outliers removed or are in the 0.1 % tail, or its reverse
        direction's latest window (the same ranges, the other UAV's bearings) is ``inconsistent``.
        """
        if res.routes and not res.route_chi2 <= threshold:
            return "contradicted", (f"route test chi2 {res.route_chi2:.3g} > {threshold:.3g} against {res.routes} "
                                    f"other routes to the neighbour")
        if not res.routes and not res.residuals_clean:
            return "unchecked", "no other route to check it and its residuals needed outliers removed or are in " \
                                "the 0.1 % tail"
        if not res.routes and reverse_inconsistent:
            return "unchecked", "no other route to check it and its reverse direction (the same ranges) is inconsistent"
        return None

    def _reverse_inconsistent(self, st: PairState, stamp_ns: int) -> bool:
        """The pair's reverse direction, estimated here, found its window ending at ``stamp_ns`` or later
        ``inconsistent`` (lock held)."""
        rev = self.pairs.get((st.nbr, st.ego))
        return rev is not None and rev.stats["last_status"] == "inconsistent" and rev.stats["last_stamp_ns"] >= stamp_ns

    def _withdraw_unchecked_reverse(self, st: PairState, stamp_ns: int) -> None:
        """``st``'s window ending at ``stamp_ns`` is ``inconsistent``: a reverse estimate of the same window that was
        published with no route to check it is withdrawn from the book and marked ``unchecked`` (lock held)."""
        rev = self.pairs.get((st.nbr, st.ego))
        if rev is None or rev.estimate is None or rev.estimate.stamp_ns != stamp_ns or rev.stats["routes"]:
            return
        rev.estimate = None
        self.book.pop(rev.key, None)
        self._dense.known[rev.key] = False
        rev.stats["windows_unchecked"] += 1
        rev.stats["last_status"] = "unchecked"
        rev.stats["last_message"] = ("withdrawn: no other route checked it and its reverse direction (the same ranges) "
                                     "is inconsistent")

    def _reverse_pending(self, st: PairState, stamp_ns: int) -> bool:
        """The pair's reverse direction is estimated here and has not yet answered its window ending at
        ``stamp_ns`` (lock held); a confident answer of it held for this one counts as an answer."""
        rev = self.pairs.get((st.nbr, st.ego))
        return (rev is not None and rev.stats["last_stamp_ns"] < stamp_ns
                and (rev.held is None or rev.held[0].last_stamp_ns < stamp_ns))

    def _finish(self, st: PairState, w: StampedWindow, arrival_s: float, res: SolveOutcome,
                may_hold: bool = True) -> None:
        """Publish a confident answer the swarm gate lets through, count the window, keep the pair's newest
        estimate. An answer no route can check waits (``held``) for its reverse direction's verdict on the same
        window when this node estimates it; a newer answer of the pair decides the held one first."""
        published = False
        gated = None
        if self._p["swarm_gate"]:
            with self._lock:
                older, st.held = st.held, None
            if older is not None:
                self._finish(st, *older, may_hold=False)
        if res.confident and self._p["swarm_gate"]:
            threshold = float(self.get_parameter("cycle_threshold_chi2").value)
            with self._lock:
                if may_hold:  # a new answer: its route test against the swarm's estimates as they are now
                    res = route_checked(res, self._dense, st.key, threshold)
                rev_bad = self._reverse_inconsistent(st, w.last_stamp_ns)
                if (may_hold and not res.routes and res.residuals_clean and not rev_bad
                        and self._reverse_pending(st, w.last_stamp_ns)):
                    st.held = (w, arrival_s, res)
                    return
            gated = self._gate(res, threshold, rev_bad)
        if res.confident and gated is None:
            frame = self.topics.name("frame", st.ego)
            try:
                self._pose_pubs[st.key].publish(pose_with_covariance_msg(res.pose, res.cov_ros, frame, w.last_stamp_ns,
                                                                         res.quat_xyzw))
                published = True
            except Exception as exc:  # noqa: BLE001 - context shut down while solving
                self.get_logger().debug(f"publish failed: {exc}")
        latency = time.perf_counter() - arrival_s
        age = (time.time_ns() - w.last_stamp_ns) / NS_PER_S
        with self._lock:
            s = st.stats
            s["windows_solved"] += 1
            s["samples_used"], s["solve_time_s"] = w.n, res.solve_time_s
            s["route_chi2"], s["routes"] = res.route_chi2, res.routes
            s["residual_chi2"], s["residual_dof"] = res.residual_chi2, res.residual_dof
            s["last_stamp_ns"] = max(s["last_stamp_ns"], w.last_stamp_ns)
            self.solve_log.append((st.key, res.solve_time_s, res.cpu_s, latency, res.check_cpu_s, age))
            if published:
                s["windows_published"] += 1
                s["latency_s"], s["age_s"] = latency, age
                st.latencies_s.append(latency)
                self.latencies_s.append(latency)
                if st.estimate is None or w.last_stamp_ns >= st.estimate.stamp_ns:  # solver threads may finish
                    st.estimate = PoseEstimate(res.pose, res.cov_ros, w.last_stamp_ns)  # out of order: newest wins
                    st.last_positions_m = (w.p1_m[-1].copy(), w.p2_m[-1].copy())
                    self.book[st.key] = st.estimate
                    self._dense.set(st.key, st.estimate)
                s["last_status"], s["last_message"] = res.status, res.message
            elif gated is not None:
                s["windows_not_confident"] += 1
                s[f"windows_{gated[0]}"] += 1
                s["last_status"], s["last_message"] = gated
            else:
                s["windows_not_confident"] += 1
                s["last_status"] = res.status if res.status != "ok" else "failed"
                s["last_message"] = res.message or "covariance not finite"
                if res.status == "inconsistent" and self._p["swarm_gate"]:
                    self._withdraw_unchecked_reverse(st, w.last_stamp_ns)
        if self._p["swarm_gate"]:
            self._release_reverse(st)

    def _release_reverse(self, st: PairState) -> None:
        """Decide the reverse direction's held answer once ``st`` has answered the same window."""
        rev = self.pairs.get((st.nbr, st.ego))
        if rev is None:
            return
        with self._lock:
            held = rev.held
            if held is None or st.stats["last_stamp_ns"] < held[0].last_stamp_ns:
                return
            rev.held = None
        self._finish(rev, *held, may_hold=False)

    # ------------------------------------------------------------ diagnostics
    def run_cycle_tests(self) -> list:
        """Test every triangle of the known estimates (kept in ``cycle_tests``) and both directions of every
        pair estimated both ways (kept in ``reverse_tests``); returns the triangles' tests."""
        with self._lock:
            book = dict(self.book)
        gate = float(self.get_parameter("cycle_threshold_chi2").value)
        tests, rev = triangle_tests(book, gate), reverse_tests(book, gate)
        with self._lock:
            self.cycle_tests, self.reverse_tests = tests, rev
        return tests

    def diagnostic_statuses(self) -> list[DiagnosticStatus]:
        """One status per pair (with its triangles' cycle tests) and one per ego."""
        tests = self.run_cycle_tests()
        out = []
        fqn = self.get_fully_qualified_name()
        per_ego: dict[int, list[int]] = {}
        for _, st in sorted(self.pairs.items(), key=lambda kv: kv[0]):
            mine = [t for t in tests if st.ego in t.triangle and st.nbr in t.triangle]
            failed = [t for t in mine if not t.consistent]
            rev = next((t for t in self.reverse_tests if set(t.triangle) == {st.ego, st.nbr}), None)
            with self._lock:
                s = dict(st.stats)
                asm = st.assembler
                n_rej, rej = asm.rejected_total, dict(asm.rejections)
                new = {"rejected": n_rej - st.reported["rejected"], "dropped": s["windows_dropped"] -
                       st.reported["dropped"], "errors": s["solver_errors"] - st.reported["errors"]}
                st.reported = {"rejected": n_rej, "dropped": s["windows_dropped"], "errors": s["solver_errors"]}
                accepted, waiting = asm.accepted, asm.pending
            level, text = diagnostic_level(s["last_status"], s["last_message"], new["rejected"], new["dropped"],
                                           new["errors"])
            if s["last_status"] in GATE_STATUSES:
                level, text = DiagnosticStatus.WARN, f"{s['last_status']}: {s['last_message']} (pose not published)"
            if (failed or (rev is not None and not rev.consistent)) and level == DiagnosticStatus.OK:
                level = DiagnosticStatus.WARN
                text = f"{len(failed)} of {len(mine)} triangles inconsistent" + (
                    f"; the two directions disagree (chi2 {rev.chi2:.3g})" if rev is not None and not rev.consistent
                    else "")
            per_ego.setdefault(st.ego, []).append(len(failed))
            values = {
                "ego": st.ego, "neighbour": st.nbr, "method": self._method,
                "status": s["last_status"], "status_message": s["last_message"], "samples_used": s["samples_used"],
                "samples_accepted": accepted, "samples_waiting": waiting, "rejected_total": n_rej,
                **{f"rejected.{r}": rej.get(r, 0) for r in REASONS},
                **{k: s[k] for k in ("windows_solved", "windows_published", "windows_not_confident",
                                     "windows_contradicted", "windows_unchecked", "windows_dropped",
                                     "solver_errors")},
                "route_chi2": f"{s['route_chi2']:.3g}", "routes": s["routes"],
                "residual_chi2": f"{s['residual_chi2']:.3g}", "residual_dof": s["residual_dof"],
                "solve_time_s": f"{s['solve_time_s']:.6f}", "latency_s": f"{s['latency_s']:.6f}",
                "age_s": f"{s['age_s']:.6f}",
                "cycle_tests": len(mine), "cycle_failures": len(failed),
                "cycle_worst_chi2": f"{max((t.chi2 for t in mine), default=float('nan')):.3g}",
                "cycle_failed_triangles": " ".join("-".join(map(str, t.triangle)) for t in failed),
                "reverse_chi2": f"{rev.chi2:.3g}" if rev is not None else "nan",
                "reverse_consistent": rev.consistent if rev is not None else "",
            }
            ds = DiagnosticStatus(level=level, name=f"{fqn}: uav_{st.ego}/uav_{st.nbr} relative pose",
                                  message=text, hardware_id=f"uav_{st.ego}")
            ds.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
            out.append(ds)
        n_fail = sum(not t.consistent for t in tests)
        for ego in sorted(per_ego):
            level = DiagnosticStatus.WARN if n_fail else DiagnosticStatus.OK
            ds = DiagnosticStatus(level=level, name=f"{fqn}: uav_{ego} swarm",
                                  message=f"{n_fail} of {len(tests)} triangles inconsistent" if tests
                                  else "no triangle to test yet", hardware_id=f"uav_{ego}")
            ds.values = [KeyValue(key=k, value=str(v)) for k, v in {
                "pairs": len(per_ego[ego]),
                "pairs_estimated": sum(1 for st in self.pairs.values() if st.ego == ego and st.estimate is not None),
                "triangles_tested": len(tests), "triangles_inconsistent": n_fail,
                "inconsistent": " ".join("-".join(map(str, t.triangle)) for t in tests if not t.consistent),
            }.items()]
            out.append(ds)
        return out

    def publish_diagnostics(self) -> None:
        """Publish :meth:`diagnostic_statuses` on ``/diagnostics``."""
        arr = DiagnosticArray(status=self.diagnostic_statuses())
        arr.header.stamp = self.get_clock().now().to_msg()
        try:
            self._diag_pub.publish(arr)
        except Exception as exc:  # noqa: BLE001 - context shut down
            self.get_logger().debug(f"diagnostics publish failed: {exc}")

    def markers(self) -> MarkerArray:
        """Every estimated neighbour: its position (3-sigma ellipsoid) and the range line, in the ego's frame."""
        arr = MarkerArray()
        with self._lock:
            items = [(st.key, st.estimate, st.last_positions_m) for st in self.pairs.values()
                     if st.estimate is not None and st.last_positions_m is not None]
        for n, (key, est, (p_ego, p_nbr)) in enumerate(sorted(items)):
            arr.markers.extend(pair_markers(n, key, est, p_ego, p_nbr, self.topics.name("frame", key[0]),
                                            "estimate", (0.1, 0.4, 1.0)))
        return arr

    def publish_markers(self) -> None:
        """Publish :meth:`markers` on ``relative_pose_markers``."""
        try:
            self._marker_pub.publish(self.markers())
        except Exception as exc:  # noqa: BLE001 - context shut down
            self.get_logger().debug(f"markers publish failed: {exc}")

    def destroy_node(self) -> None:
        """Stop the solver thread, then destroy the node."""
        with self._wake:
            self._stop = True
            self._wake.notify_all()
        for t in self._workers:
            if t.is_alive() and threading.current_thread() is not t:
                t.join(timeout=30.0)
        for wk in self.solver_workers:
            wk.close()
        super().destroy_node()


def _odom_velocity(msg: Odometry) -> np.ndarray:
    """``Odometry.twist`` (child frame axes) rotated into the odometry frame with ``pose.orientation``."""
    q = msg.pose.pose.orientation
    v = vector3_to_array(msg.twist.twist.linear)
    qa = np.array([q.x, q.y, q.z, q.w], float)
    n = float(np.linalg.norm(qa))
    if not np.isfinite(n) or abs(n - 1.0) > 1e-3:
        return np.full(3, np.nan)  # rejected by the assembler as nonfinite
    return matrix_from_quat(qa / n) @ v


def make_executor(kind: str, context=None):
    """``events`` (rclpy.experimental.EventsExecutor) or ``single`` (SingleThreadedExecutor)."""
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    from rclpy.executors import SingleThreadedExecutor

    return SingleThreadedExecutor(context=context)


def main(args: list[str] | None = None) -> int:
    """``ros2 run relloc_ros swarm_estimator --ros-args -p ego_id:=3 -p num_uavs:=6`` (or ``-p composed:=true``).

    ``RELLOC_ROS_EXECUTOR=single`` selects the SingleThreadedExecutor instead of the EventsExecutor.
    """
    import os

    return run_node("swarm_estimator", SwarmEstimatorNode, None, args,
                    make_executor=lambda: make_executor(os.environ.get("RELLOC_ROS_EXECUTOR", "events")))


if __name__ == "__main__":
    sys.exit(main())
