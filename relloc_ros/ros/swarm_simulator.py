"""The swarm simulator node: K UAVs on seeded curved paths, ranges and bearings of every pair in range.

Publishes, per sample (topic patterns of :class:`relloc_ros.swarm.SwarmTopics`): every UAV's velocity
in its own local frame on ``uav_{k}/twist`` (or ``nav_msgs/Odometry`` on ``uav_{k}/odom`` with
``velocity_output:=odom``: pose = the UAV's local position with identity orientation, twist in those
axes), and for every directed pair (i, j) of the neighbour graph that is within ``max_range_m``:
``uwb/uav_{i}/uav_{j}/range`` and, with bearings, ``uwb/uav_{i}/uav_{j}/bearing``. All messages of a
sample share its stamp ``base + n / rate_hz``. The truth (UAV j's local frame in UAV i's) goes to a
separate namespace, ``truth/uav_{i}/neighbours/uav_{j}/relative_pose`` (geometry_msgs/PoseStamped),
every ``truth_every`` samples, with truth markers (ns "truth") on ``relative_pose_markers``.

Measurements are :func:`relloc_ros.swarm.simulate_swarm` of :func:`relloc_ros.swarm.make_swarm` with
``numpy.random.default_rng(seed)``, chunk after chunk of ``samples`` samples (``loop``), so
:class:`SwarmRun` reproduces every number without ROS.
"""

from __future__ import annotations

import sys

import numpy as np
from geometry_msgs.msg import PoseStamped, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import Range
from visualization_msgs.msg import MarkerArray

from relloc_ros.core.noise import NoiseModel
from relloc_ros.ros.conversions import (
    QOS_HISTORY,
    QOS_RELIABILITY,
    ParamSpec,
    array_to_vector3,
    bearing_msg,
    declare_validated,
    in_range,
    int_at_least,
    is_bool,
    noise_from_params,
    ns_to_stamp,
    one_of,
    param_values,
    pose_stamped_msg,
    qos_profile,
    range_msg,
    twist_msg,
)
from relloc_ros.ros.params import SIMULATOR_PARAMS
from relloc_ros.ros.sample_clock import SampleClock
from relloc_ros.ros.swarm_estimator import TOPIC_PARAMS, _int_list
from relloc_ros.ros.swarm_markers import pair_markers
from relloc_ros.swarm import SwarmMeasurements, SwarmScenario, SwarmTopics, make_swarm, simulate_swarm
from relloc_ros.swarm.frames import PoseEstimate

__all__ = ["SwarmSimulatorNode", "SwarmRun", "SWARM_SIMULATOR_PARAMS", "main"]

SWARM_SIMULATOR_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("num_uavs", 6, "UAVs in the swarm (ids 0 .. num_uavs - 1)", int_at_least(2)),
    ParamSpec("seed", 0, "seed of the paths, frames and noise (numpy.random.default_rng)", int_at_least(0)),
    ParamSpec("graph", [-1], "neighbour graph as a flat list of undirected pairs [a, b, c, d, ...]; [-1] = all",
              lambda v: None if list(v) == [-1] or len(v) % 2 == 0 and not _int_list(v)
              else f"{list(v)!r} must be an even number of ids >= 0, or [-1]"),
    ParamSpec("max_range_m", 1000.0, "no range / bearing between UAVs farther apart (m)", in_range(0.0, lo_open=True)),
    *SIMULATOR_PARAMS,
    ParamSpec("with_bearings", True, "publish bearings", is_bool),
    ParamSpec("velocity_output", "twist", "twist (TwistStamped) or odom (nav_msgs/Odometry)",
              one_of(("twist", "odom"))),
    ParamSpec("truth_every", 5, "publish the truth every this many samples", int_at_least(1)),
    ParamSpec("start_stamp_ns", 0, "stamp of sample 0 (ns); 0 = the node clock at the first sample", int_at_least(0)),
    ParamSpec("wait_for_subscribers", 0, "hold sample 0 until every range topic has this many subscribers",
              int_at_least(0)),
    ParamSpec("qos_reliability", "reliable", "publisher QoS reliability", one_of(QOS_RELIABILITY[:2])),
    ParamSpec("qos_history", "keep_last", "publisher QoS history", one_of(QOS_HISTORY)),
    ParamSpec("qos_depth", 200, "publisher QoS depth", int_at_least(1)),
    *TOPIC_PARAMS,
)


class SwarmRun:
    """The simulator's data without ROS: chunk k = samples [k S, (k + 1) S) with one seeded generator."""

    def __init__(self, num_uavs: int = 6, seed: int = 0, graph=None, max_range_m: float = 1000.0,
                 samples: int = 50, rate_hz: float = 5.0, noise: NoiseModel | None = None, with_bearings: bool = True):
        self.swarm: SwarmScenario = make_swarm(num_uavs, seed, graph, max_range_m, rate_hz=rate_hz)
        self.samples, self.noise, self.with_bearings = int(samples), noise, bool(with_bearings)
        self.rng = np.random.default_rng(seed + 1)

    def chunk(self, k: int) -> SwarmMeasurements:
        """Chunk ``k``; call in order 0, 1, 2... (the generator advances)."""
        s = self.samples
        return simulate_swarm(self.swarm, self.noise, self.rng, k * s, (k + 1) * s, self.with_bearings)


class SwarmSimulatorNode(SampleClock, Node):
    """Publishes a simulated swarm (see the module docstring).

    Attributes:
        run: the :class:`SwarmRun` behind the messages.
        topics: the topic patterns.
        published: samples published so far; done: a ``loop=False`` run is out.
    """

    def __init__(self, node_name: str = "relloc_swarm_simulator", **kwargs):
        super().__init__(node_name, **kwargs)
        declare_validated(self, SWARM_SIMULATOR_PARAMS)
        p = param_values(self, SWARM_SIMULATOR_PARAMS)
        self._p = p
        noise = None if p["noise_free"] else noise_from_params(p.__getitem__)
        g = list(p["graph"])
        graph = None if g == [-1] else [g[n:n + 2] for n in range(0, len(g), 2)]
        self.run = SwarmRun(int(p["num_uavs"]), int(p["seed"]), graph, float(p["max_range_m"]), int(p["samples"]),
                            float(p["rate_hz"]), noise, bool(p["with_bearings"]))
        self.topics = SwarmTopics.from_params(p)
        qos = qos_profile(str(p["qos_reliability"]), str(p["qos_history"]), int(p["qos_depth"]))
        k = int(p["num_uavs"])
        odom = p["velocity_output"] == "odom"
        self._vel = [self.create_publisher(Odometry if odom else TwistStamped,
                                           self.topics.name("odom" if odom else "twist", u), qos) for u in range(k)]
        edges = self.run.swarm.edges
        self._range = {e: self.create_publisher(Range, self.topics.name("range", *e), qos) for e in edges}
        self._bearing = ({e: self.create_publisher(Vector3Stamped, self.topics.name("bearing", *e), qos)
                          for e in edges} if p["with_bearings"] else {})
        self._truth = {e: self.create_publisher(PoseStamped, self.topics.name("truth_pose", *e), qos) for e in edges}
        self._markers = self.create_publisher(MarkerArray, "relative_pose_markers", 10)
        self._start_clock()
        self._timer = self.create_timer(1.0 / (float(p["rate_hz"]) * float(p["speedup"])), self._tick)
        self.get_logger().info(f"{k} UAVs, {len(edges)} directed pairs, seed {p['seed']}, "
                               f"{'noise-free' if noise is None else f'{noise.level_db:.1f} dB, eta {noise.eta}'}")

    def _ready(self) -> bool:
        need = int(self._p["wait_for_subscribers"])
        return all(pub.get_subscription_count() >= need for pub in self._range.values())

    def _publish(self, c: SwarmMeasurements, i: int, n: int) -> None:
        stamp = self.stamp_ns(n)
        for u, pub in enumerate(self._vel):
            frame = self.topics.name("frame", u)
            if self._p["velocity_output"] == "odom":
                pub.publish(_odom_msg(stamp, c.local_m[u, i], c.v_mps[u, i], frame))
            else:
                pub.publish(twist_msg(stamp, c.v_mps[u, i], frame))
        for e, pub in self._range.items():
            d = float(c.d_m[e][i])
            if not np.isfinite(d):
                continue  # out of range: no measurement
            if e in self._bearing:
                self._bearing[e].publish(bearing_msg(stamp, c.u[e][i], self.topics.name("frame", e[1])))
            pub.publish(range_msg(stamp, d, self.topics.name("frame", e[0]), 0.1, float(self._p["max_range_m"])))
        if n % int(self._p["truth_every"]) == 0:
            self._publish_truth(c, i, stamp)

    def _publish_truth(self, c: SwarmMeasurements, i: int, stamp: int) -> None:
        sw = self.run.swarm
        arr = MarkerArray()
        for n, (e, pub) in enumerate(self._truth.items()):
            truth = sw.relative_pose(*e)
            frame = self.topics.name("frame", e[0])
            pub.publish(pose_stamped_msg(truth, frame, stamp))
            arr.markers.extend(pair_markers(n, e, PoseEstimate(truth, np.zeros((6, 6))), c.local_m[e[0], i],
                                            c.local_m[e[1], i], frame, "truth", (0.1, 0.8, 0.2)))
        self._markers.publish(arr)


def _odom_msg(stamp_ns: int, p_m: np.ndarray, v_mps: np.ndarray, frame: str) -> Odometry:
    msg = Odometry()
    msg.header.frame_id = frame
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.child_frame_id = frame + "/base_link"
    msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.position.z = (float(x) for x in p_m)
    msg.pose.pose.orientation.w = 1.0
    msg.twist.twist.linear = array_to_vector3(v_mps)
    return msg


def main(args: list[str] | None = None) -> int:
    """``ros2 run relloc_ros swarm_simulator [--ros-args -p num_uavs:=6 -p loop:=true ...]``."""
    from relloc_ros.ros.conversions import run_node, spin_until_done

    return run_node("swarm_simulator", SwarmSimulatorNode, spin_until_done, args)


if __name__ == "__main__":
    sys.exit(main())
