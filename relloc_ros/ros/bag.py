"""Record the contract topics into a rosbag2 MCAP bag, and replay a bag with its original stamps.

``record`` (``ros2 run relloc_ros record -o run1``) subscribes to the contract
topics (``range``, ``bearing``, ``uav1/twist``, ``uav2/twist``,
``relative_pose``, ``ground_truth``, ``/diagnostics``, ``relloc/config``)
and writes each message as received (CDR bytes, no decode) with its receive
time as log time. SIGINT or SIGTERM stop it; the bag is then closed cleanly
(index, metadata.yaml) and holds every message received. The run configuration
(initial positions, noise...) is stored as JSON in ``custom_data['relloc.config']``
from ``--config``/``--config-file`` or else from the last ``relloc/config`` message.

``replay`` (``ros2 run relloc_ros replay run1 --rate 0``) checks and decodes the
whole bag first (a corrupt bag, a missing required topic or a wrong type: an
error, nothing published), then publishes the raw messages, header stamps
untouched, at ``--rate`` times real time (log-time spacing); ``--rate 0``
publishes as fast as reliable delivery allows, after waiting for subscribers,
and waits for every message to be acknowledged before exiting.
"""

from __future__ import annotations

import argparse
import importlib
import struct
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import rclpy
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from relloc_ros.io.bag_errors import BagError
from relloc_ros.io.bag_reader import BagReader, parse_config
from relloc_ros.io.bag_writer import BagWriter
from relloc_ros.io.topics import (
    CONFIG_KEY,
    CONFIG_TOPIC,
    CONTRACT_TYPES,
    INPUT_TOPICS,
    REQUIRED_INPUTS,
    resolve_topic,
    typestore,
)
from relloc_ros.ros.conversions import StopSignals

__all__ = ["Recorder", "Replayer", "record_main", "replay_main", "main", "msg_class", "ReplayError"]

EXIT_OK, EXIT_ERROR, EXIT_INTERRUPTED = 0, 1, 130


class ReplayError(BagError):
    """Replay cannot start or complete (no subscribers in time, publish failure...)."""


def msg_class(msgtype: str) -> type:
    """The rclpy message class of ``pkg/msg/Name``.

    Raises:
        BagError: malformed name or a package that is not installed.
    """
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise BagError(f"message type {msgtype!r} is not of the form pkg/msg/Name")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.msg"), parts[2])
    except (ImportError, AttributeError) as err:
        raise BagError(f"message type {msgtype!r} is not available in this ROS installation: {err}") from err


def _qos(reliability: str, depth: int, latched: bool = False) -> QoSProfile:
    if reliability not in ("reliable", "best_effort"):
        raise ValueError(f"reliability must be 'reliable' or 'best_effort', got {reliability!r}")
    rel = ReliabilityPolicy.RELIABLE if reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
    hist = HistoryPolicy.KEEP_ALL if depth <= 0 else HistoryPolicy.KEEP_LAST
    return QoSProfile(
        history=hist,
        depth=max(depth, 1),
        reliability=rel,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


# ------------------------------------------------------------------ record
class Recorder(Node):
    """Subscribe to topics (raw CDR) and write them into a :class:`~relloc_ros.io.bag_writer.BagWriter`.

    Args:
        output: bag directory to create (must not exist).
        topics: relative or absolute topic name -> message type; default the contract.
        storage: ``"mcap"`` or ``"sqlite3"``.
        config: run configuration JSON text for ``custom_data`` (else taken from ``relloc/config``).
        reliability: subscription reliability (``reliable`` matches reliable publishers only).
        depth: subscription queue depth (0 = keep all).
        log_time: ``"receive"`` (the node clock at reception, as rosbag2) or ``"header"``
            (the message's ``header.stamp`` where it has one: the bag then replays at the
            sample rate even when recorded from a sped-up simulator, and is reproducible).

    Raises:
        BagError: the output exists, or an unknown message type.
    """

    def __init__(
        self,
        output: str | Path,
        topics: Mapping[str, str] | None = None,
        storage: str = "mcap",
        config: str | None = None,
        reliability: str = "reliable",
        depth: int = 1000,
        log_time: str = "receive",
        node_name: str = "relloc_record",
        **node_kw: Any,
    ) -> None:
        topics = dict(CONTRACT_TYPES if topics is None else topics)
        classes = {name: msg_class(t) for name, t in topics.items()}
        if config is not None:
            parse_config(config)
        if log_time not in ("receive", "header"):
            raise BagError(f"log_time must be 'receive' or 'header', got {log_time!r}")
        super().__init__(node_name, **node_kw)
        self._header_time = log_time == "header"
        self._config_arg = config
        self._config_seen: str | None = None
        self.counts: dict[str, int] = {}
        self.last_msg_time = 0.0
        self.writer = BagWriter(output, storage, {CONFIG_KEY: config} if config else None).open()
        self._types: dict[str, str] = {}
        for name, msgtype in topics.items():
            full = self.resolve_topic_name(name)
            self.writer.add_topic(full, msgtype)
            self._types[full] = msgtype
            self.counts[full] = 0
            latched = name in (CONFIG_TOPIC, "/" + CONFIG_TOPIC)
            self.create_subscription(
                classes[name], name, self._callback(full, latched), _qos(reliability, depth, latched), raw=True
            )
        self.get_logger().info(f"recording {sorted(self._types)} into {self.writer.path}")

    def _callback(self, topic: str, is_config: bool) -> Any:
        has_header = self._header_time and "header" in typestore().types[self._types[topic]].__dataclass_fields__

        def cb(data: bytes) -> None:
            stamp_ns = header_stamp_ns(data) if has_header else None
            if stamp_ns is None:
                stamp_ns = self.get_clock().now().nanoseconds
            self.writer.write(topic, stamp_ns, data)
            self.counts[topic] += 1
            self.last_msg_time = time.monotonic()
            if is_config:
                self._config_seen = _config_text(data, self._types[topic])

        return cb

    @property
    def total(self) -> int:
        """Messages written so far."""
        return sum(self.counts.values())

    def close(self) -> Path:
        """Close the bag (metadata.yaml, index); returns its path."""
        if self._config_arg is None and self._config_seen is not None:
            self.writer.set_custom_data(CONFIG_KEY, self._config_seen)
        self.writer.close()
        self.get_logger().info(f"closed {self.writer.path}: {self.total} messages {self.counts}")
        return self.writer.path


def header_stamp_ns(cdr: bytes) -> int | None:
    """``header.stamp`` (ns) of a CDR message whose first field is a ``std_msgs/Header``; None if too short."""
    if len(cdr) < 12:
        return None
    fmt = "<iI" if cdr[1] & 1 else ">iI"
    sec, nanosec = struct.unpack(fmt, cdr[4:12])
    return sec * 1_000_000_000 + nanosec


def _config_text(data: bytes, msgtype: str) -> str | None:
    try:
        text = typestore().deserialize_cdr(data, msgtype).data
        parse_config(text)
        return text
    except Exception:  # a bad config message is recorded as is, but not promoted to custom_data
        return None


def _record_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="record", description="Record the relloc_ros contract topics into an MCAP bag.")
    ap.add_argument("-o", "--output", required=True, help="bag directory to create (must not exist)")
    ap.add_argument("--storage", default="mcap", choices=("mcap", "sqlite3"))
    ap.add_argument(
        "--topics", nargs="+", metavar="NAME[:TYPE]", help="record only these (contract names, or NAME:pkg/msg/Type)"
    )
    ap.add_argument("--config", help="run configuration JSON (initial positions...) for custom_data")
    ap.add_argument("--config-file", type=Path, help="file with the run configuration JSON")
    ap.add_argument("--reliability", default="reliable", choices=("reliable", "best_effort"))
    ap.add_argument("--depth", type=int, default=1000, help="subscription depth (0 = keep all)")
    ap.add_argument(
        "--log-time", default="receive", choices=("receive", "header"), help="bag time: reception or header.stamp"
    )
    ap.add_argument("--max-messages", type=int, default=0, help="stop after this many messages (0 = no limit)")
    ap.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0 = no limit)")
    ap.add_argument(
        "--idle-timeout", type=float, default=0.0, help="stop when nothing arrived for this many s after a message"
    )
    return ap


def _parse_topics(items: Sequence[str] | None) -> dict[str, str] | None:
    if not items:
        return None
    out: dict[str, str] = {}
    for item in items:
        name, _, msgtype = item.partition(":")
        if not msgtype:
            if name not in CONTRACT_TYPES:
                raise BagError(
                    f"topic {name!r} is not a contract topic {sorted(CONTRACT_TYPES)}; give NAME:pkg/msg/Type"
                )
            msgtype = CONTRACT_TYPES[name]
        out[name] = msgtype
    return out


def _ros_args(argv: Sequence[str] | None) -> tuple[list[str], list[str]]:
    """Split ``argv`` into our arguments and the ``--ros-args ...`` tail."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        return argv[:i], argv[i:]
    return argv, []


def record_main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``record``; returns the exit code (0 after a clean stop)."""
    ours, ros_args = _ros_args(argv)
    a = _record_parser().parse_args(ours)
    try:
        config = a.config
        if a.config_file is not None:
            config = a.config_file.read_text()
        topics = _parse_topics(a.topics)
    except (OSError, BagError) as err:
        print(f"record: error: {err}", file=sys.stderr)
        return EXIT_ERROR
    def spin(node: Recorder, stop: StopSignals) -> int:
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        t0 = time.monotonic()
        while stop.signum is None and rclpy.ok():
            ex.spin_once(timeout_sec=0.05)
            now = time.monotonic()
            if a.max_messages and node.total >= a.max_messages:
                break
            if a.duration and now - t0 >= a.duration:
                break
            if a.idle_timeout and node.total and now - node.last_msg_time >= a.idle_timeout:
                break
        for _ in range(20):  # take what DDS already delivered
            ex.spin_once(timeout_sec=0.0)
        return EXIT_OK

    return _run_tool("record", ros_args,
                     lambda: Recorder(a.output, topics, a.storage, config, a.reliability, a.depth, a.log_time), spin)


def _run_tool(name: str, ros_args: list[str], make_node: Callable[[], Node],
              body: Callable[[Any, StopSignals], int]) -> int:
    """Init rclpy (our own SIGINT / SIGTERM handling), build the node, run ``body``, then close and shut down
    in order; a :class:`BagError` becomes ``EXIT_ERROR`` with the reason on stderr."""
    stop = StopSignals()
    rclpy.init(args=[name, *ros_args], signal_handler_options=SignalHandlerOptions.NO)
    node: Node | None = None
    try:
        node = make_node()
        return body(node, stop)
    except BagError as err:
        print(f"{name}: error: {err}", file=sys.stderr)
        return EXIT_ERROR
    finally:
        if node is not None:
            close = getattr(node, "close", None)  # the recorder finishes its bag
            if callable(close):
                close()
            node.destroy_node()
        stop.restore()
        if rclpy.ok():
            rclpy.shutdown()


# ------------------------------------------------------------------ replay
def plan_replay(
    path: str | Path, topics: Sequence[str] | None = None, namespace: str = "/", require: Sequence[str] | None = None
) -> tuple[dict[str, str], int]:
    """Check a bag before replaying it: readable, contract types, required topics, every message decodes.

    Args:
        path: bag directory, bare ``.mcap`` or ``.db3``.
        topics: topic filter (full or relative names); None = all topics.
        namespace: namespace of relative names.
        require: topics that must hold messages; default the filter, or the estimator's inputs.

    Returns:
        (full topic -> type of the topics to publish, number of messages).

    Raises:
        BagError: the first problem found.
    """
    with BagReader(path) as r:
        wanted = None if topics is None else [resolve_topic(t, namespace) for t in topics]
        req = list(require) if require is not None else (list(topics) if topics is not None else list(REQUIRED_INPUTS))
        r.check_topics(req, namespace)
        count = r.verify(wanted)
        have = r.topics
        return ({t: have[t] for t in (wanted if wanted is not None else have)}, count)


class Replayer(Node):
    """Publish the messages of a bag (raw CDR) at a rate factor.

    Args:
        path: bag directory, bare ``.mcap`` or ``.db3``.
        topics: full topic -> message type to publish (from :func:`plan_replay`).
        rate: 1.0 real time, 2.0 twice as fast, 0 as fast as reliable delivery allows.
        reliability: publisher reliability; depth: publisher history depth (0 = keep all).
    """

    def __init__(
        self,
        path: str | Path,
        topics: Mapping[str, str],
        rate: float = 1.0,
        reliability: str = "reliable",
        depth: int = 0,
        node_name: str = "relloc_replay",
        **node_kw: Any,
    ) -> None:
        if not rate >= 0:
            raise ValueError(f"rate must be >= 0, got {rate}")
        super().__init__(node_name, **node_kw)
        self.path = Path(path)
        self.rate = float(rate)
        self.topics = dict(topics)
        self.pubs = {
            t: self.create_publisher(msg_class(m), t, _qos(reliability, depth, latched=t.endswith("/" + CONFIG_TOPIC)))
            for t, m in self.topics.items()
        }
        self.published = 0

    def wait_for_subscribers(self, n: int, timeout_s: float, topics: Sequence[str] | None = None) -> None:
        """Block until each of ``topics`` (default: the estimator inputs present) has ``n`` subscribers.

        Raises:
            ReplayError: not matched within ``timeout_s``.
        """
        if n <= 0:
            return
        if topics is None:
            inputs = {resolve_topic(x, self.get_namespace()) for x in INPUT_TOPICS}
            topics = [t for t in self.pubs if t in inputs] or list(self.pubs)
        deadline = time.monotonic() + timeout_s
        while True:
            short = {t: self.pubs[t].get_subscription_count() for t in topics}
            short = {t: c for t, c in short.items() if c < n}
            if not short:
                return
            if time.monotonic() > deadline:
                raise ReplayError(f"no {n} subscriber(s) within {timeout_s} s on {short} (topic: subscribers)")
            time.sleep(0.02)

    def play(self, loops: int = 1, should_stop: Any = None) -> int:
        """Publish the bag ``loops`` times (0 = until stopped); returns the number of messages published.

        Raises:
            BagFormatError: the bag became unreadable during replay.
        """
        k = 0
        while loops <= 0 or k < loops:
            if self._play_once(should_stop):
                break
            k += 1
        return self.published

    def _play_once(self, should_stop: Any) -> bool:
        with BagReader(self.path) as r:
            t_wall0 = time.monotonic()
            t_bag0: int | None = None
            for m in r.raw_messages(list(self.topics)):
                if should_stop is not None and should_stop():
                    return True
                if t_bag0 is None:
                    t_bag0 = m.stamp_ns
                if self.rate > 0:
                    delay = t_wall0 + (m.stamp_ns - t_bag0) * 1e-9 / self.rate - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                self._publish(m.topic, m.msg)
        return False

    def _publish(self, topic: str, data: bytes) -> None:
        for attempt in range(50):  # a full reliable KEEP_ALL history blocks, then fails: retry
            try:
                self.pubs[topic].publish(data)
                self.published += 1
                return
            except Exception as err:  # rclpy raises RCLError (timeout) when the history is full
                if attempt == 49:
                    raise ReplayError(f"publishing on {topic!r} failed after {attempt + 1} attempts: {err}") from err
                time.sleep(0.01)

    def wait_acked(self, timeout_s: float) -> bool:
        """Wait until every reliable publisher's messages are acknowledged; False on timeout."""
        deadline = time.monotonic() + timeout_s
        ok = True
        for p in self.pubs.values():
            left = max(0.0, deadline - time.monotonic())
            ok = p.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))) and ok
        return ok


def _replay_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="replay", description="Replay a rosbag2 bag (MCAP dir, .mcap or .db3).")
    ap.add_argument("bag", type=Path)
    ap.add_argument("--rate", type=float, default=1.0, help="rate factor: 1 real time, 0 as fast as possible")
    ap.add_argument("--loop", nargs="?", type=int, const=0, default=1, metavar="N", help="play N times (no N: forever)")
    ap.add_argument("--topics", nargs="+", help="publish only these topics (full or relative names)")
    ap.add_argument("--namespace", default="/", help="namespace of relative names")
    ap.add_argument("--reliability", default="reliable", choices=("reliable", "best_effort"))
    ap.add_argument("--depth", type=int, default=0, help="publisher history depth (0 = keep all)")
    ap.add_argument(
        "--wait-subscribers",
        type=int,
        default=None,
        help="wait for N subscribers per input topic (default 1 at rate 0)",
    )
    ap.add_argument("--wait-timeout", type=float, default=10.0, help="s to wait for subscribers / acknowledgements")
    return ap


def replay_main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``replay``; returns the exit code."""
    ours, ros_args = _ros_args(argv)
    a = _replay_parser().parse_args(ours)
    if not a.rate >= 0:
        print(f"replay: error: --rate must be >= 0, got {a.rate}", file=sys.stderr)
        return EXIT_ERROR
    try:
        topics, count = plan_replay(a.bag, a.topics, a.namespace)
    except (BagError, ValueError) as err:
        print(f"replay: error: {err}", file=sys.stderr)
        return EXIT_ERROR
    def play(node: Replayer, stop: StopSignals) -> int:
        n_sub = a.wait_subscribers if a.wait_subscribers is not None else (1 if a.rate == 0 else 0)
        node.wait_for_subscribers(n_sub, a.wait_timeout)
        if n_sub:
            time.sleep(0.3)  # let the subscribers' side of discovery settle
        t0 = time.perf_counter()
        node.play(a.loop, lambda: stop.signum is not None)
        wall = time.perf_counter() - t0
        acked = node.wait_acked(a.wait_timeout)
        node.get_logger().info(
            f"replayed {node.published} messages ({count} per loop) in {wall:.3f} s"
            + ("" if acked else "; not all acknowledged")
        )
        return EXIT_INTERRUPTED if stop.signum is not None else EXIT_OK

    return _run_tool("replay", ros_args, lambda: Replayer(a.bag, topics, a.rate, a.reliability, a.depth), play)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m relloc_ros.ros.bag {record|replay} ...``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in ("record", "replay"):
        print("usage: python -m relloc_ros.ros.bag {record|replay} ...", file=sys.stderr)
        return 2
    return (record_main if argv[0] == "record" else replay_main)(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
