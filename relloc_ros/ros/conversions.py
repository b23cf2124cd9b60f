"""Messages <-> arrays (stamps, vectors, poses, the covariance ordering); QoS and validated parameters.

Covariance convention (one place for it): ``PoseWithCovariance.covariance`` is
row-major 6 x 6 over ``(x, y, z, rot X, rot Y, rot Z)``. The translation part is
the error of ``t`` (m, global frame). The rotation part is a left perturbation,
``R = exp([dtheta]x) R_hat``: ``dtheta`` (rad) is about the axes of the global
frame (``header.frame_id``). :func:`pose_error_ros` computes the error vector in
exactly that order and convention.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import (
    Point,
    PoseStamped,
    PoseWithCovarianceStamped,
    Quaternion,
    TwistStamped,
    Vector3,
    Vector3Stamped,
)
from geometry_msgs.msg import Pose as PoseMsg
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Range

from relloc_ros.core.errors import RellocError
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import matrix_from_quat, project_to_so3, quat_from_matrix, so3_log
from relloc_ros.core.types import NS_PER_S, Pose

__all__ = [
    "ConversionError",
    "spin_until_done",
    "NOISE_PARAMS",
    "noise_from_params",
    "stamp_to_ns",
    "ns_to_stamp",
    "shutdown",
    "stamped",
    "vector3_to_array",
    "array_to_vector3",
    "pose_to_msg",
    "pose_from_msg",
    "covariance_to_msg",
    "covariance_from_msg",
    "pose_with_covariance_msg",
    "pose_stamped_msg",
    "range_msg",
    "bearing_msg",
    "twist_msg",
    "pose_error_ros",
    "qos_profile",
    "QOS_RELIABILITY",
    "QOS_HISTORY",
    "ParamSpec",
    "one_of",
    "in_range",
    "vec3",
    "declare_validated",
    "param_values",
]


class ConversionError(RellocError, ValueError):
    """A message that cannot be converted (the message names the value)."""


def stamp_to_ns(stamp: Time) -> int:
    """``builtin_interfaces/Time`` -> integer nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(stamp_ns: int) -> Time:
    """Integer nanoseconds (>= 0) -> ``builtin_interfaces/Time``."""
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise ConversionError(f"stamp must be >= 0 ns, got {stamp_ns}")
    sec, nanosec = divmod(stamp_ns, NS_PER_S)
    return Time(sec=sec, nanosec=nanosec)


def stamped(msg: Any, stamp_ns: int, frame_id: str) -> Any:
    """``msg`` with its header's stamp (ns since the epoch) and frame id set."""
    msg.header.frame_id = frame_id
    msg.header.stamp = ns_to_stamp(stamp_ns)
    return msg


def vector3_to_array(v: Vector3 | Point) -> np.ndarray:
    """``Vector3`` / ``Point`` -> float (3,) array (NaN and inf pass through: the assembler rejects them)."""
    return np.array([v.x, v.y, v.z], dtype=float)


def array_to_vector3(a: Sequence[float] | np.ndarray) -> Vector3:
    """(3,) -> ``Vector3``."""
    x, y, z = (float(c) for c in np.asarray(a, dtype=float).reshape(3))
    return Vector3(x=x, y=y, z=z)


def pose_to_msg(pose: Pose, quat_xyzw: np.ndarray | None = None) -> PoseMsg:
    """:class:`~relloc_ros.core.types.Pose` -> ``geometry_msgs/Pose`` (position = t, orientation = R, or
    ``quat_xyzw`` when the caller has it: ``quat_from_matrix(pose.R)`` computed elsewhere)."""
    q = quat_from_matrix(pose.R) if quat_xyzw is None else quat_xyzw
    t = np.asarray(pose.t_m, dtype=float)
    return PoseMsg(
        position=Point(x=float(t[0]), y=float(t[1]), z=float(t[2])),
        orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
    )


def pose_from_msg(msg: PoseMsg) -> Pose:
    """``geometry_msgs/Pose`` -> :class:`~relloc_ros.core.types.Pose` (the quaternion is normalised)."""
    q = np.array([msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w], dtype=float)
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or n < 1e-9:
        raise ConversionError(f"orientation quaternion {q.tolist()} is not a rotation")
    return Pose(project_to_so3(matrix_from_quat(q / n)), vector3_to_array(msg.position))


def covariance_to_msg(cov_ros: np.ndarray) -> list[float]:
    """6 x 6 covariance (ROS order) -> row-major list of 36 floats."""
    c = np.asarray(cov_ros, dtype=float)
    if c.shape != (6, 6):
        raise ConversionError(f"covariance must be 6 x 6, got shape {c.shape}")
    return [float(x) for x in c.reshape(-1)]


def covariance_from_msg(cov: Sequence[float]) -> np.ndarray:
    """Row-major 36 floats -> 6 x 6 array (ROS order)."""
    c = np.asarray(cov, dtype=float)
    if c.size != 36:
        raise ConversionError(f"covariance must have 36 entries, got {c.size}")
    return c.reshape(6, 6)


def pose_with_covariance_msg(
    pose: Pose, cov_ros: np.ndarray, frame_id: str, stamp_ns: int, quat_xyzw: np.ndarray | None = None
) -> PoseWithCovarianceStamped:
    """The estimator's output message (``quat_xyzw``: as :func:`pose_to_msg`)."""
    msg = stamped(PoseWithCovarianceStamped(), stamp_ns, frame_id)
    msg.pose.pose = pose_to_msg(pose, quat_xyzw)
    msg.pose.covariance = covariance_to_msg(cov_ros)
    return msg


def pose_stamped_msg(pose: Pose, frame_id: str, stamp_ns: int) -> PoseStamped:
    """The simulator's ground truth message."""
    msg = stamped(PoseStamped(), stamp_ns, frame_id)
    msg.pose = pose_to_msg(pose)
    return msg


def range_msg(
    stamp_ns: int,
    d_m: float,
    frame_id: str,
    min_range_m: float = 0.1,
    max_range_m: float = 500.0,
    field_of_view_rad: float = 2 * np.pi,
) -> Range:
    """A ``sensor_msgs/Range`` carrying a UAV-to-UAV distance (m)."""
    msg = stamped(Range(), stamp_ns, frame_id)
    msg.radiation_type = Range.INFRARED
    msg.field_of_view = float(field_of_view_rad)
    msg.min_range = float(min_range_m)
    msg.max_range = float(max_range_m)
    msg.range = float(d_m)
    return msg


def bearing_msg(stamp_ns: int, u: Sequence[float] | np.ndarray, frame_id: str) -> Vector3Stamped:
    """A bearing (unit vector UAV 1 -> UAV 2 in UAV 2's axes) as ``Vector3Stamped``."""
    msg = stamped(Vector3Stamped(), stamp_ns, frame_id)
    msg.vector = array_to_vector3(u)
    return msg


def twist_msg(stamp_ns: int, v_mps: Sequence[float] | np.ndarray, frame_id: str) -> TwistStamped:
    """A linear velocity (m/s) as ``TwistStamped`` (angular part zero)."""
    msg = stamped(TwistStamped(), stamp_ns, frame_id)
    msg.twist.linear = array_to_vector3(v_mps)
    return msg


def pose_error_ros(truth: Pose, estimate: Pose) -> np.ndarray:
    """6-dof error in ROS covariance order: ``[t - t_hat; log(R R_hat^T)]`` (left perturbation, global axes)."""
    e_t = np.asarray(truth.t_m, float) - np.asarray(estimate.t_m, float)
    e_r = so3_log(project_to_so3(truth.R @ estimate.R.T))
    return np.concatenate([e_t, e_r])


# ------------------------------------------------------------------ QoS and parameters
QOS_RELIABILITY = ("best_effort", "reliable", "best_available")
QOS_HISTORY = ("keep_last", "keep_all")


def qos_profile(reliability: str, history: str = "keep_last", depth: int = 100) -> QoSProfile:
    """A QoS profile from parameter strings (see ``QOS_RELIABILITY`` and ``QOS_HISTORY``).

    Raises:
        ConversionError: unknown reliability or history, or ``depth < 1``.
    """
    rel = {
        "best_effort": ReliabilityPolicy.BEST_EFFORT,
        "reliable": ReliabilityPolicy.RELIABLE,
        "best_available": ReliabilityPolicy.BEST_AVAILABLE,
    }
    hist = {"keep_last": HistoryPolicy.KEEP_LAST, "keep_all": HistoryPolicy.KEEP_ALL}
    if reliability not in rel:
        raise ConversionError(f"qos reliability {reliability!r} is not one of {QOS_RELIABILITY}")
    if history not in hist:
        raise ConversionError(f"qos history {history!r} is not one of {QOS_HISTORY}")
    if int(depth) < 1:
        raise ConversionError(f"qos depth must be >= 1, got {depth}")
    return QoSProfile(
        reliability=rel[reliability], history=hist[history], depth=int(depth), durability=DurabilityPolicy.VOLATILE
    )


NOISE_PARAMS = ("kappa_m2", "noise_db", "mu", "d_ref_m", "eta")


def noise_from_params(value: Callable[[str], object]) -> NoiseModel:
    """The noise model of the parameters :data:`NOISE_PARAMS` (``value(name)`` reads one).

    ``kappa_m2`` (m^2) when > 0, else ``10^(noise_db/10)``.
    """
    kappa_m2, noise_db, mu, d_ref_m, eta = (float(value(name)) for name in NOISE_PARAMS)
    if kappa_m2 > 0:
        return NoiseModel(kappa_m2, mu, d_ref_m, eta)
    return NoiseModel.from_db(noise_db, mu, d_ref_m, eta)


@dataclass(frozen=True)
class ParamSpec:
    """One node parameter: default, description, a check returning an error text (or None), read-only flag."""

    name: str
    default: object
    description: str
    check: Callable[[object], str | None] | None = None
    read_only: bool = True


def int_at_least(lo: int) -> Callable[[object], str | None]:
    """Validator: an integer >= ``lo`` (bools are not integers here)."""

    def _check(v: object) -> str | None:
        ok = isinstance(v, int) and not isinstance(v, bool) and v >= lo
        return None if ok else f"{v!r} must be an integer >= {lo}"

    return _check


def is_bool(v: object) -> str | None:
    """Validator: a bool."""
    return None if isinstance(v, bool) else f"{v!r} must be a bool"


def one_of(choices: Sequence[str] | Callable[[], Sequence[str]]) -> Callable[[object], str | None]:
    """Check: the value is one of ``choices`` (a sequence, or a callable giving it at run time)."""

    def _check(v: object) -> str | None:
        allowed = tuple(choices() if callable(choices) else choices)
        return None if v in allowed else f"{v!r} is not one of {allowed}"

    return _check


def in_range(lo: float | None = None, hi: float | None = None, lo_open: bool = False) -> Callable[[object], str | None]:
    """Check: a finite number in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``)."""

    def _check(v: object) -> str | None:
        x = float(v)
        if not np.isfinite(x):
            return f"{v!r} is not finite"
        if lo is not None and (x <= lo if lo_open else x < lo):
            return f"{v!r} must be {'>' if lo_open else '>='} {lo}"
        if hi is not None and x > hi:
            return f"{v!r} must be <= {hi}"
        return None

    return _check


def vec3(allow_nan: bool = False) -> Callable[[object], str | None]:
    """Check: 3 finite numbers (or all NaN when ``allow_nan``: 'not given')."""

    def _check(v: object) -> str | None:
        a = np.asarray(list(v), dtype=float)
        if a.shape != (3,):
            return f"{list(v)!r} must have 3 elements"
        if allow_nan and np.all(np.isnan(a)):
            return None
        return None if np.all(np.isfinite(a)) else f"{list(v)!r} must be 3 finite numbers"

    return _check


def declare_validated(node: Node, specs: Sequence[ParamSpec]) -> None:
    """Declare ``specs`` with descriptors; every value (overrides at start, sets at run time) is checked.

    A bad value is refused with a reason naming the parameter, its value and why
    (at start: ``InvalidParameterValueException``; at run time: a failed SetParametersResult).
    """
    by_name = {s.name: s for s in specs}

    def _on_set(params: list[Parameter]) -> SetParametersResult:
        for p in params:
            spec = by_name.get(p.name)
            if spec is None or spec.check is None:
                continue
            try:
                why = spec.check(p.value)
            except (TypeError, ValueError) as exc:
                why = f"{p.value!r}: {exc}"
            if why:
                return SetParametersResult(successful=False, reason=f"parameter {p.name}: {why}")
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(_on_set)
    for s in specs:
        node.declare_parameter(s.name, s.default, ParameterDescriptor(description=s.description, read_only=s.read_only))


def param_values(node: Node, specs: Sequence[ParamSpec]) -> dict[str, object]:
    """Current values of ``specs`` as plain Python (arrays as lists)."""
    out: dict[str, object] = {}
    for s in specs:
        v = node.get_parameter(s.name).value
        out[s.name] = list(v) if isinstance(v, (list, tuple)) or hasattr(v, "tolist") else v
    return out


class StopSignals:
    """SIGINT / SIGTERM -> a flag (instead of rclpy's shutdown from the signal handler), so a spin loop ends and
    the node is destroyed and the context shut down in order."""

    def __init__(self) -> None:
        import signal

        self.signum: int | None = None
        self._old = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}

    def _handle(self, signum: int, frame: object) -> None:
        self.signum = signum

    def restore(self) -> None:
        """Put the previous handlers back."""
        import signal

        for s, h in self._old.items():
            signal.signal(s, h)


def spin_until_done(executor, node) -> None:
    """Spin until ``node.done`` (a finished simulator run), then half a second more so the last messages go out."""
    import rclpy

    while rclpy.ok() and not node.done:
        executor.spin_once(timeout_sec=0.1)
    linger_end = node.get_clock().now().nanoseconds + 500_000_000
    while rclpy.ok() and node.get_clock().now().nanoseconds < linger_end:
        executor.spin_once(timeout_sec=0.1)


def shutdown(nodes: Sequence[Node]) -> None:
    """Destroy ``nodes`` in reverse order of creation, then shut rclpy down (if it still runs)."""
    import rclpy

    for n in reversed(nodes):
        n.destroy_node()
    rclpy.try_shutdown()


def run_node(name: str, make_node: Callable[[], Node], spin: Callable[[object, Node], None] | None,
             args: list[str] | None = None, make_executor: Callable[[], object] | None = None) -> int:
    """The ``main`` of a node executable: init, build, spin, clean shutdown.

    ``spin``: how to spin (rclpy's signal handling shuts the context down on SIGINT); None: spin here until
    SIGINT / SIGTERM with :class:`StopSignals`, then destroy the node and shut down in order (for executors
    whose wait does not end cleanly on rclpy's asynchronous shutdown, e.g. the EventsExecutor).
    ``make_executor``: the executor to spin (default a SingleThreadedExecutor).
    Returns 0, or 2 with the reason on stderr when the node refuses its parameters.
    """
    import sys

    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    stop = StopSignals() if spin is None else None
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO if stop is not None else None)
    node = None
    try:
        node = make_node()
        executor = SingleThreadedExecutor() if make_executor is None else make_executor()
        executor.add_node(node)
        if stop is None:
            spin(executor, node)
        else:
            while stop.signum is None and rclpy.ok():
                executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ParameterException, ValueError) as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        if stop is not None:
            stop.restore()
    return 0
