"""The simulator node: trajectories s1-s4 with the paper's noise model, on the estimator's input topics.

Publishes, one sample per tick (relative names): ``uav1/twist`` (UAV 1 velocity,
global frame), ``uav2/twist`` (UAV 2 velocity, its local frame), ``bearing``
(when ``with_bearings``), ``range`` and the truth on ``ground_truth``
(geometry_msgs/PoseStamped, UAV 2 local -> global). All five carry the same
stamp, ``base + n / rate_hz`` (``base`` = ``start_stamp_ns``, or the node clock
at the first sample when 0). Twists follow ``p_{n+1} = p_n + v_n dt``, so the
estimator's dead reckoning reproduces the tracks exactly.

Reproducibility: the measurements are :func:`relloc_ros.sim.scenario.simulate` of
the scenario with ``numpy.random.default_rng(seed)``; :class:`SimulatedRun`
gives the same arrays without ROS (chunk 0 = the first ``samples`` samples;
with ``loop`` the trajectory continues in chunks of ``samples`` with the same
generator, so the tracks stay continuous).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np
from geometry_msgs.msg import PoseStamped, TwistStamped, Vector3Stamped
from rclpy.node import Node
from sensor_msgs.msg import Range

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.types import Pose
from relloc_ros.ros.conversions import (
    QOS_HISTORY,
    QOS_RELIABILITY,
    ParamSpec,
    bearing_msg,
    declare_validated,
    in_range,
    int_at_least,
    is_bool,
    noise_from_params,
    one_of,
    param_values,
    pose_stamped_msg,
    qos_profile,
    range_msg,
    run_node,
    spin_until_done,
    twist_msg,
    vec3,
)
from relloc_ros.ros.params import SIMULATOR_PARAMS
from relloc_ros.ros.sample_clock import SampleClock
from relloc_ros.sim.scenario import DEFAULT_PHI_RAD, TRAJECTORIES, make_scenario, simulate

__all__ = ["SimulatorNode", "SimulatedRun", "SimChunk", "SIMULATOR_PARAMS", "main"]


def _frame(v: object) -> str | None:
    return None if isinstance(v, str) and v.strip() and " " not in v else f"{v!r} must be a non-empty frame id"


SIMULATOR_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("trajectory", "s2", "trajectory s1..s4 (see relloc_ros.sim.scenario.TRAJECTORIES)",
              one_of(tuple(TRAJECTORIES))),
    *SIMULATOR_PARAMS,
    ParamSpec("seed", 0, "seed of numpy.random.default_rng", int_at_least(0)),
    ParamSpec("phi_rad", [float(x) for x in DEFAULT_PHI_RAD], "truth rotation vector (rad)", vec3()),
    ParamSpec("t_m", [float("nan")] * 3, "truth translation (m); NaN = UAV 2's global start", vec3(allow_nan=True)),
    ParamSpec("with_bearings", True, "publish bearings", is_bool),
    ParamSpec("start_stamp_ns", 0, "stamp of sample 0 (ns); 0 = the node clock at the first sample", int_at_least(0)),
    ParamSpec("wait_for_subscribers", 0, "hold sample 0 until range and both twists have this many subscribers",
              int_at_least(0)),
    ParamSpec("global_frame", "map", "frame_id of UAV 1's twist and of ground_truth", _frame),
    ParamSpec("uav2_frame", "uav2", "frame_id of UAV 2's twist and of the bearing", _frame),
    ParamSpec("range_frame", "uav1", "frame_id of the range", _frame),
    ParamSpec("min_range_m", 0.1, "Range.min_range (m)", in_range(0.0)),
    ParamSpec("max_range_m", 500.0, "Range.max_range (m)", in_range(0.0, lo_open=True)),
    ParamSpec("qos_reliability", "reliable", "publisher QoS reliability", one_of(QOS_RELIABILITY[:2])),
    ParamSpec("qos_history", "keep_last", "publisher QoS history", one_of(QOS_HISTORY)),
    ParamSpec("qos_depth", 200, "publisher QoS depth", int_at_least(1)),
)


@dataclass(frozen=True)
class SimChunk:
    """``samples`` consecutive samples: truth, tracks, velocities and measurements.

    Attributes:
        index: sample numbers (sample n is stamped ``base + n / rate_hz``).
        pose: truth pose (UAV 2 local -> global).
        p1_m, p2_m: tracks (UAV 1 global, UAV 2 local), (n, 3).
        v1_mps, v2_mps: velocities with ``p_{n+1} = p_n + v_n dt`` (same frames), (n, 3).
        d_m: ranges (n,); u: bearings (n, 3) or None.
    """

    index: np.ndarray
    pose: Pose
    p1_m: np.ndarray
    p2_m: np.ndarray
    v1_mps: np.ndarray
    v2_mps: np.ndarray
    d_m: np.ndarray
    u: np.ndarray | None


class SimulatedRun:
    """The simulator's data without ROS: chunk k = samples [k S, (k + 1) S) with one seeded generator."""

    def __init__(
        self,
        trajectory: str = "s2",
        samples: int = 50,
        rate_hz: float = 5.0,
        phi_rad: np.ndarray = DEFAULT_PHI_RAD,
        t_m: np.ndarray | None = None,
        noise: NoiseModel | None = None,
        seed: int = 0,
        with_bearings: bool = True,
    ):
        self.trajectory, self.samples, self.rate_hz = trajectory, int(samples), float(rate_hz)
        self.phi_rad = np.asarray(phi_rad, float)
        self.t_m = None if t_m is None else np.asarray(t_m, float)
        self.noise, self.with_bearings = noise, with_bearings
        self.rng = np.random.default_rng(seed)
        make_scenario(trajectory, self.phi_rad, self.t_m, self.samples, self.rate_hz)  # validates the arguments

    def chunk(self, k: int) -> SimChunk:
        """Chunk ``k``; call in order 0, 1, 2... (the generator advances)."""
        s = self.samples
        big = make_scenario(self.trajectory, self.phi_rad, self.t_m, (k + 1) * s + 1, self.rate_hz)
        sl = slice(k * s, (k + 1) * s)
        sub = big.samples(k * s, (k + 1) * s)
        w = simulate(sub, self.noise, self.rng, with_bearings=self.with_bearings)
        return SimChunk(np.arange(k * s, (k + 1) * s), big.pose, sub.p1_m, sub.p2_m,
                        big.v1_mps[sl], big.v2_mps[sl], w.d_m, w.u)


class SimulatorNode(SampleClock, Node):
    """Publishes a simulated UAV pair (see the module docstring).

    Attributes:
        run: the :class:`SimulatedRun` behind the messages.
        published: samples published so far.
        done: True once the last sample of a ``loop=False`` run is out.
    """

    def __init__(self, node_name: str = "relloc_simulator", **kwargs):
        super().__init__(node_name, **kwargs)
        declare_validated(self, SIMULATOR_PARAMS)
        p = param_values(self, SIMULATOR_PARAMS)
        self._p = p
        noise = None if p["noise_free"] else noise_from_params(p.__getitem__)
        t_m = None if np.all(np.isnan(np.asarray(p["t_m"], float))) else np.asarray(p["t_m"], float)
        self.run = SimulatedRun(str(p["trajectory"]), int(p["samples"]), float(p["rate_hz"]), p["phi_rad"], t_m,
                                noise, int(p["seed"]), bool(p["with_bearings"]))
        qos = qos_profile(str(p["qos_reliability"]), str(p["qos_history"]), int(p["qos_depth"]))
        self._pubs = {
            "twist1": self.create_publisher(TwistStamped, "uav1/twist", qos),
            "twist2": self.create_publisher(TwistStamped, "uav2/twist", qos),
            "range": self.create_publisher(Range, "range", qos),
            "truth": self.create_publisher(PoseStamped, "ground_truth", qos),
        }
        if p["with_bearings"]:
            self._pubs["bearing"] = self.create_publisher(Vector3Stamped, "bearing", qos)
        self._start_clock()
        period_s = 1.0 / (float(p["rate_hz"]) * float(p["speedup"]))
        self._timer = self.create_timer(period_s, self._tick)
        self.get_logger().info(
            f"{p['trajectory']}: {p['samples']} samples at {p['rate_hz']} Hz x{p['speedup']}, "
            f"{'noise-free' if noise is None else f'{noise.level_db:.1f} dB, eta {noise.eta}'}, seed {p['seed']}; "
            f"estimator start positions p1_initial_m:={np.round(self.initial_positions_m[0], 6).tolist()} "
            f"p2_initial_m:={np.round(self.initial_positions_m[1], 6).tolist()}"
        )

    @property
    def initial_positions_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(UAV 1 global, UAV 2 local) positions at sample 0: the estimator's ``p1_initial_m``, ``p2_initial_m``."""
        sc = make_scenario(self.run.trajectory, self.run.phi_rad, self.run.t_m, 2, self.run.rate_hz)
        return sc.p1_m[0], sc.p2_m[0]

    def _ready(self) -> bool:
        need = int(self._p["wait_for_subscribers"])
        return all(self._pubs[k].get_subscription_count() >= need for k in ("range", "twist1", "twist2"))

    def _publish(self, c: SimChunk, i: int, n: int) -> None:
        p = self._p
        stamp = self.stamp_ns(int(c.index[i]))
        self._pubs["twist1"].publish(twist_msg(stamp, c.v1_mps[i], str(p["global_frame"])))
        self._pubs["twist2"].publish(twist_msg(stamp, c.v2_mps[i], str(p["uav2_frame"])))
        if c.u is not None and "bearing" in self._pubs:
            self._pubs["bearing"].publish(bearing_msg(stamp, c.u[i], str(p["uav2_frame"])))
        self._pubs["range"].publish(range_msg(stamp, float(c.d_m[i]), str(p["range_frame"]),
                                              float(p["min_range_m"]), float(p["max_range_m"])))
        self._pubs["truth"].publish(pose_stamped_msg(c.pose, str(p["global_frame"]), stamp))


def main(args: list[str] | None = None) -> int:
    """``ros2 run relloc_ros simulator [--ros-args -p trajectory:=s3 ...]``; exits after a ``loop=False`` run."""
    return run_node("simulator", SimulatorNode, spin_until_done, args)


if __name__ == "__main__":
    sys.exit(main())
