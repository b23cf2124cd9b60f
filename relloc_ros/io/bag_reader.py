"""Reading rosbag2 bags (MCAP or sqlite3) in pure Python with rosbags, no rclpy (writing: ``io.bag_writer``).

A bag holds the topic contract of the package (relative names, resolved
against a namespace, ``/`` by default):

===================  ==========================================
``range``            ``sensor_msgs/msg/Range``
``bearing``          ``geometry_msgs/msg/Vector3Stamped`` (unit vector UAV 1 -> UAV 2, UAV 2's axes)
``uav1/twist``       ``geometry_msgs/msg/TwistStamped`` (UAV 1, global frame)
``uav2/twist``       ``geometry_msgs/msg/TwistStamped`` (UAV 2, its local frame)
``relative_pose``    ``geometry_msgs/msg/PoseWithCovarianceStamped``
``ground_truth``     ``geometry_msgs/msg/PoseStamped``
``/diagnostics``     ``diagnostic_msgs/msg/DiagnosticArray``
``relloc/config``    ``std_msgs/msg/String`` (JSON run configuration, see :data:`CONFIG_KEY`)
===================  ==========================================

The run configuration (initial positions of both UAVs, noise model, trajectory,
seed...) travels as a JSON object in the bag's ``metadata.yaml``
``custom_data[CONFIG_KEY]`` and/or as messages on ``relloc/config``.

Every failure is raised as a :class:`BagError` subclass whose message names the
offending path, topic or type: :class:`BagFormatError` (missing, truncated or
corrupt file), :class:`BagTopicError` (a required topic is absent),
:class:`BagTypeError` (a contract topic carries another type)."""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

from relloc_ros.io.bag_errors import BagError, BagFormatError, BagTopicError, BagTypeError
from relloc_ros.io.topics import CONFIG_KEY, CONFIG_TOPIC, CONTRACT_TYPES, REQUIRED_INPUTS, resolve_topic, typestore

__all__ = [
    "parse_config",
    "BagMessage",
    "BagReader",
    "read_config",
]


class BagMessage(NamedTuple):
    """One message: full topic name, type, log time (ns) and the message (rosbags dataclass or CDR bytes)."""

    topic: str
    msgtype: str
    stamp_ns: int
    msg: Any

def _fail(path: Path, err: BaseException) -> BagFormatError:
    return BagFormatError(f"cannot read bag {str(path)!r}: truncated or corrupt? {type(err).__name__}: {err}")

class BagReader:
    """Read a rosbag2 directory (MCAP or sqlite3), a bare ``.mcap`` or a bare ``.db3``.

    Use as a context manager. Messages come in log-time order.

    Raises:
        BagFormatError: from ``open`` or while iterating, naming the path and the cause.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._reader: Any = None

    # ------------------------------------------------------------ open/close
    def open(self) -> BagReader:
        """Open the bag and read its index; returns ``self``."""
        from rosbags.rosbag2 import Reader

        if not self.path.exists():
            raise BagFormatError(f"bag {str(self.path)!r} does not exist")
        if self.path.is_dir() and not (self.path / "metadata.yaml").exists():
            mcaps = sorted(self.path.glob("*.mcap")) + sorted(self.path.glob("*.db3"))
            hint = f"; it holds {mcaps[0].name!r}: pass that file" if mcaps else ""
            raise BagFormatError(f"bag directory {str(self.path)!r} has no metadata.yaml{hint}")
        try:
            reader = Reader(self.path)
            reader.open()
        except Exception as err:  # rosbags raises ReaderError, but also KeyError/struct.error on garbage
            raise _fail(self.path, err) from err
        self._reader = reader
        return self

    def close(self) -> None:
        """Close the bag (idempotent)."""
        reader, self._reader = self._reader, None
        if reader is not None:
            reader.close()

    def __enter__(self) -> BagReader:
        return self.open()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _r(self) -> Any:
        if self._reader is None:
            raise BagError(f"bag {str(self.path)!r} is not open")
        return self._reader

    # ------------------------------------------------------------ metadata
    @property
    def topics(self) -> dict[str, str]:
        """Full topic name -> message type."""
        return {c.topic: c.msgtype for c in self._r().connections}

    @property
    def counts(self) -> dict[str, int]:
        """Full topic name -> message count (from the index)."""
        out: dict[str, int] = {}
        for c in self._r().connections:
            out[c.topic] = out.get(c.topic, 0) + int(c.msgcount)
        return out

    @property
    def message_count(self) -> int:
        """Total number of messages (from the index)."""
        return int(self._r().message_count)

    @property
    def start_ns(self) -> int:
        """Log time of the first message (ns)."""
        return int(self._r().start_time)

    @property
    def duration_ns(self) -> int:
        """Log time span of the messages (ns)."""
        return max(0, int(self._r().duration) - 1)

    @property
    def custom_data(self) -> dict[str, str]:
        """``custom_data`` of metadata.yaml (empty for a bare file)."""
        meta = getattr(self._r().storage, "metadata", None)
        return dict(getattr(meta, "custom", None) or {})

    def msgdef(self, topic: str) -> str:
        """Embedded message definition text of ``topic`` ('' if none)."""
        for c in self._r().connections:
            if c.topic == topic:
                return c.msgdef.data
        raise BagTopicError(f"bag {str(self.path)!r} has no topic {topic!r}; it has {sorted(self.topics)}")

    # ------------------------------------------------------------ checks
    def check_topics(
        self, required: Iterable[str] = REQUIRED_INPUTS, namespace: str = "/", types: Mapping[str, str] = CONTRACT_TYPES
    ) -> None:
        """Check that every ``required`` topic exists and that every contract topic has its type.

        Raises:
            BagTopicError: a required topic is missing (or has no messages).
            BagTypeError: a contract topic with another type.
        """
        have = self.topics
        counts = self.counts
        for rel, msgtype in types.items():
            full = resolve_topic(rel, namespace)
            if full in have and have[full] != msgtype:
                raise BagTypeError(
                    f"bag {str(self.path)!r}: topic {full!r} has type {have[full]!r}, expected {msgtype!r}"
                )
        missing = [resolve_topic(r, namespace) for r in required if counts.get(resolve_topic(r, namespace), 0) == 0]
        if missing:
            raise BagTopicError(
                f"bag {str(self.path)!r} lacks required topic(s) {missing} (or they hold no messages);"
                f" it has {sorted(have)}"
            )

    # ------------------------------------------------------------ messages
    def _connections(self, topics: Iterable[str] | None) -> list[Any]:
        conns = self._r().connections
        if topics is None:
            return list(conns)
        wanted = set(topics)
        unknown = wanted - {c.topic for c in conns}
        if unknown:
            raise BagTopicError(
                f"bag {str(self.path)!r} has no topic(s) {sorted(unknown)}; it has {sorted(self.topics)}"
            )
        return [c for c in conns if c.topic in wanted]

    def raw_messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """Yield ``BagMessage(topic, msgtype, stamp_ns, cdr_bytes)`` in log-time order.

        Raises:
            BagTopicError: a topic of ``topics`` is not in the bag.
            BagFormatError: truncated or corrupt data, raised when it is reached.
        """
        conns = self._connections(topics)
        if not conns:
            return
        it = self._r().messages(conns)
        while True:
            try:
                conn, stamp_ns, data = next(it)
            except StopIteration:
                return
            except Exception as err:
                raise _fail(self.path, err) from err
            yield BagMessage(conn.topic, conn.msgtype, int(stamp_ns), bytes(data))

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """Like :meth:`raw_messages` with the message deserialized (a rosbags dataclass).

        Raises:
            BagFormatError: also for a message that does not deserialize as its type.
        """
        store = typestore()
        for m in self.raw_messages(topics):
            yield m._replace(msg=self.decode(m, store))

    def decode(self, m: BagMessage, store: Any = None) -> Any:
        """Deserialize the CDR bytes of ``m``.

        Raises:
            BagFormatError: unknown type, or bytes that are not a valid message of the type.
        """
        store = store or typestore()
        if m.msgtype not in store.types:
            raise BagFormatError(f"bag {str(self.path)!r}: topic {m.topic!r} has unknown type {m.msgtype!r}")
        try:
            return store.deserialize_cdr(m.msg, m.msgtype)
        except Exception as err:
            raise BagFormatError(
                f"bag {str(self.path)!r}: message on {m.topic!r} at {m.stamp_ns} ns does not decode as"
                f" {m.msgtype!r}: {type(err).__name__}: {err}"
            ) from err

    def verify(self, topics: Iterable[str] | None = None) -> int:
        """Read and decode every message once; return the count.

        Raises:
            BagFormatError: the first unreadable record or message.
        """
        return sum(1 for _ in self.messages(topics))

def read_config(reader: BagReader, namespace: str = "/") -> dict[str, Any]:
    """The run configuration of a bag: ``custom_data[CONFIG_KEY]``, else the last ``relloc/config`` message.

    Returns ``{}`` when the bag has neither.

    Raises:
        BagFormatError: the configuration is not a JSON object.
    """
    text = reader.custom_data.get(CONFIG_KEY)
    where = f"custom_data[{CONFIG_KEY!r}]"
    topic = resolve_topic(CONFIG_TOPIC, namespace)
    if text is None and topic in reader.topics:
        for m in reader.messages([topic]):
            text = m.msg.data
        where = f"topic {topic!r}"
    if text is None:
        return {}
    return parse_config(text, f"bag {str(reader.path)!r}: {where}", BagFormatError)


def parse_config(text: str, where: str = "run configuration", error: type[BagError] = BagError) -> dict[str, Any]:
    """A run configuration's JSON text as a dict.

    Raises:
        error: ``text`` is not JSON, or not a JSON object (``where`` names it in the message).
    """
    try:
        cfg = json.loads(text)
    except json.JSONDecodeError as err:
        raise error(f"{where} is not JSON: {err}: {text[:80]!r}") from err
    if not isinstance(cfg, dict):
        raise error(f"{where} must be a JSON object, got {type(cfg).__name__}")
    return cfg
