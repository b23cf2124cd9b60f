"""Reading and writing rosbag2 bags (MCAP or sqlite3) in pure Python, with rosbags; no rclpy.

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
:class:`BagTypeError` (a contract topic carries another type).
"""

from __future__ import annotations

import json
import shutil
import struct
import zlib
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "BagError",
    "BagFormatError",
    "BagTopicError",
    "BagTypeError",
    "BagMessage",
    "BagReader",
    "BagWriter",
    "CONTRACT_TYPES",
    "INPUT_TOPICS",
    "REQUIRED_INPUTS",
    "CONFIG_KEY",
    "CONFIG_TOPIC",
    "resolve_topic",
    "stamp_ns_of",
    "typestore",
    "read_config",
]

#: Relative topic name -> message type (the topic contract).
CONTRACT_TYPES: dict[str, str] = {
    "range": "sensor_msgs/msg/Range",
    "bearing": "geometry_msgs/msg/Vector3Stamped",
    "uav1/twist": "geometry_msgs/msg/TwistStamped",
    "uav2/twist": "geometry_msgs/msg/TwistStamped",
    "relative_pose": "geometry_msgs/msg/PoseWithCovarianceStamped",
    "ground_truth": "geometry_msgs/msg/PoseStamped",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
    "relloc/config": "std_msgs/msg/String",
}
#: The estimator's inputs; :data:`REQUIRED_INPUTS` must be present in any bag the estimator runs on.
INPUT_TOPICS = ("range", "bearing", "uav1/twist", "uav2/twist")
REQUIRED_INPUTS = ("range", "uav1/twist", "uav2/twist")
#: custom_data key (metadata.yaml) holding the JSON run configuration.
CONFIG_KEY = "relloc.config"
CONFIG_TOPIC = "relloc/config"

_STORAGES = ("mcap", "sqlite3")
_TYPESTORE: Any = None


class BagError(Exception):
    """A bag that cannot be used (base class)."""


class BagFormatError(BagError):
    """A missing, truncated or corrupt bag."""


class BagTopicError(BagError):
    """A required topic is missing from a bag."""


class BagTypeError(BagError):
    """A topic carries a message type other than the contract's."""


class BagMessage(NamedTuple):
    """One message: full topic name, type, log time (ns) and the message (rosbags dataclass or CDR bytes)."""

    topic: str
    msgtype: str
    stamp_ns: int
    msg: Any


def typestore() -> Any:
    """The shared rosbags typestore (ROS 2 Jazzy message definitions)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def resolve_topic(name: str, namespace: str = "/") -> str:
    """Full topic name of a relative ``name`` in ``namespace`` (absolute names are kept).

    Raises:
        ValueError: empty name, or a namespace that does not start with ``/``.
    """
    if not name:
        raise ValueError("empty topic name")
    if name.startswith("/"):
        return name
    if not namespace.startswith("/"):
        raise ValueError(f"namespace must start with '/', got {namespace!r}")
    return namespace.rstrip("/") + "/" + name


def stamp_ns_of(header: Any) -> int:
    """``header.stamp`` in integer nanoseconds."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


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
    try:
        cfg = json.loads(text)
    except json.JSONDecodeError as err:
        raise BagFormatError(f"bag {str(reader.path)!r}: {where} is not JSON: {err}") from err
    if not isinstance(cfg, dict):
        raise BagFormatError(f"bag {str(reader.path)!r}: {where} must be a JSON object, got {type(cfg).__name__}")
    return cfg


# ------------------------------------------------------------------ writing
class BagWriter:
    """Write a rosbag2 bag directory (MCAP by default, CDR, message definitions embedded).

    Use as a context manager: on a clean exit the bag is closed (index, chunk
    CRCs and metadata.yaml written); on an exception the partial directory is
    removed, so a failed run leaves nothing behind.

    Args:
        path: the bag directory to create (must not exist).
        storage: ``"mcap"`` or ``"sqlite3"``.
        custom_data: string key/values for metadata.yaml.

    Raises:
        BagError: the path exists, or an unknown storage.
    """

    def __init__(self, path: str | Path, storage: str = "mcap", custom_data: Mapping[str, str] | None = None) -> None:
        if storage not in _STORAGES:
            raise BagError(f"unknown storage {storage!r}; choose one of {_STORAGES}")
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"bag path {str(self.path)!r} exists already; not overwriting")
        self.storage = storage
        self.custom_data = dict(custom_data or {})
        self._writer: Any = None
        self._conns: dict[str, Any] = {}
        self.count = 0

    def open(self) -> BagWriter:
        """Create the directory and the storage file; returns ``self``."""
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
        self._writer = Writer(self.path, version=9, storage_plugin=plugin)
        for k, v in self.custom_data.items():
            self._writer.set_custom_data(k, v)
        self._writer.open()
        return self

    def set_custom_data(self, key: str, value: str) -> None:
        """Set a metadata.yaml custom_data entry (before ``close``)."""
        self.custom_data[key] = value
        if self._writer is not None:
            self._writer.set_custom_data(key, value)

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Register a topic (idempotent for the same type).

        Raises:
            BagTypeError: the topic exists with another type, or the type is unknown.
        """
        if topic in self._conns:
            if self._conns[topic].msgtype != msgtype:
                raise BagTypeError(f"topic {topic!r} already has type {self._conns[topic].msgtype!r}, not {msgtype!r}")
            return
        store = typestore()
        if msgtype not in store.types:
            raise BagTypeError(f"unknown message type {msgtype!r} for topic {topic!r}")
        self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=store)

    def write(self, topic: str, stamp_ns: int, data: bytes | Any, msgtype: str | None = None) -> None:
        """Write one message: CDR bytes, or a rosbags message (serialized here).

        The topic is registered on first use (``msgtype`` needed then, or taken from a rosbags message).
        """
        if topic not in self._conns:
            msgtype = msgtype or getattr(data, "__msgtype__", None)
            if msgtype is None:
                raise BagError(f"first message on {topic!r} needs a msgtype")
            self.add_topic(topic, msgtype)
        conn = self._conns[topic]
        if not isinstance(data, bytes | bytearray | memoryview):
            data = typestore().serialize_cdr(data, conn.msgtype)
        self._writer.write(conn, int(stamp_ns), bytes(data))
        self.count += 1

    def close(self) -> None:
        """Finish the bag: storage index, chunk CRCs (MCAP) and metadata.yaml."""
        writer, self._writer = self._writer, None
        if writer is None:
            return
        writer.close()
        if self.storage == "mcap":
            for f in self.path.glob("*.mcap"):
                add_chunk_crcs(f)

    def abort(self) -> None:
        """Drop the partial bag: close the storage without an index and remove the directory."""
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.abort()
        shutil.rmtree(self.path, ignore_errors=True)

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def add_chunk_crcs(path: Path) -> int:
    """Fill in the CRC-32 of every uncompressed MCAP chunk whose CRC is 0 (rosbags writes 0).

    With the CRC set, readers (rosbags, mcap) detect flipped bytes inside a chunk.

    Returns:
        The number of chunks updated.
    """
    n = 0
    with open(path, "r+b") as f:
        f.seek(8)
        while True:
            head = f.read(9)
            if len(head) < 9:
                break
            op, length = head[0], struct.unpack("<Q", head[1:])[0]
            start = f.tell()
            if op == 0x02:  # footer
                break
            if op == 0x06:  # chunk: start, end, usize (3 x u64), crc u32, compression str, csize u64, data
                f.seek(start + 24)
                crc_pos = f.tell()
                crc = struct.unpack("<I", f.read(4))[0]
                clen = struct.unpack("<I", f.read(4))[0]
                compression = f.read(clen)
                csize = struct.unpack("<Q", f.read(8))[0]
                if crc == 0 and compression == b"":
                    data = f.read(csize)
                    f.seek(crc_pos)
                    f.write(struct.pack("<I", zlib.crc32(data)))
                    n += 1
            f.seek(start + length)
    return n


# ------------------------------------------------------------------ message builders (rosbags types)
def _header(stamp_ns: int, frame_id: str) -> Any:
    t = typestore().types
    return t["std_msgs/msg/Header"](t["builtin_interfaces/msg/Time"](*divmod(int(stamp_ns), 1_000_000_000)), frame_id)


def _vec3(v: np.ndarray) -> Any:
    return typestore().types["geometry_msgs/msg/Vector3"](*(float(x) for x in v))


def range_msg(stamp_ns: int, d_m: float, variance_m2: float = 0.0, frame_id: str = "uav1") -> Any:
    """A ``sensor_msgs/msg/Range`` (rosbags type)."""
    return typestore().types["sensor_msgs/msg/Range"](
        _header(stamp_ns, frame_id), 0, 0.0, 0.0, float("inf"), float(d_m), float(variance_m2)
    )


def bearing_msg(stamp_ns: int, u: np.ndarray, frame_id: str = "uav2") -> Any:
    """A ``geometry_msgs/msg/Vector3Stamped`` (rosbags type)."""
    return typestore().types["geometry_msgs/msg/Vector3Stamped"](_header(stamp_ns, frame_id), _vec3(u))


def twist_msg(stamp_ns: int, v_mps: np.ndarray, frame_id: str) -> Any:
    """A ``geometry_msgs/msg/TwistStamped`` with linear velocity ``v_mps`` (rosbags type)."""
    t = typestore().types
    return t["geometry_msgs/msg/TwistStamped"](
        _header(stamp_ns, frame_id), t["geometry_msgs/msg/Twist"](_vec3(v_mps), _vec3(np.zeros(3)))
    )


def pose_msg(stamp_ns: int, R: np.ndarray, t_m: np.ndarray, frame_id: str = "world") -> Any:
    """A ``geometry_msgs/msg/PoseStamped`` of the pose (R, t) (rosbags type)."""
    from .geometry import quat_from_matrix

    t = typestore().types
    q = quat_from_matrix(np.asarray(R, float))
    point = t["geometry_msgs/msg/Point"](*(float(x) for x in t_m))
    pose = t["geometry_msgs/msg/Pose"](point, t["geometry_msgs/msg/Quaternion"](*(float(x) for x in q)))
    return t["geometry_msgs/msg/PoseStamped"](_header(stamp_ns, frame_id), pose)


def string_msg(text: str) -> Any:
    """A ``std_msgs/msg/String`` (rosbags type)."""
    return typestore().types["std_msgs/msg/String"](text)


def write_window_bag(
    path: str | Path,
    window: Any,
    v1_mps: np.ndarray,
    v2_mps: np.ndarray,
    truth: Any = None,
    config: Mapping[str, Any] | None = None,
    namespace: str = "/",
    storage: str = "mcap",
    start_ns: int = 1_700_000_000_000_000_000,
) -> Path:
    """Write a simulated :class:`~relloc_ros.scenario.Window` as a contract bag, without ROS.

    One range, bearing (if ``window.u``), two twists and (if ``truth``) a ground
    truth per sample, stamped ``start_ns + stamps_s``; the configuration goes into
    ``custom_data[CONFIG_KEY]``. For tests and benchmarks; ``scripts/make_bags.py``
    records the real simulator instead.

    Args:
        path: bag directory to create.
        window: samples (``stamps_s`` required).
        v1_mps: (N, 3) UAV 1 velocities (global); v2_mps: (N, 3) UAV 2 velocities (local).
        truth: a :class:`~relloc_ros.scenario.Pose` for ``ground_truth``, or None.
        config: JSON-able run configuration (``p1_0_m``, ``p2_0_m``...).

    Returns:
        The bag path.
    """
    stamps_ns = [start_ns + int(round(s * 1e9)) for s in np.asarray(window.stamps_s, float)]
    custom = {CONFIG_KEY: json.dumps(dict(config))} if config else {}
    r = lambda name: resolve_topic(name, namespace)  # noqa: E731
    with BagWriter(path, storage, custom) as w:
        for k, s in enumerate(stamps_ns):
            w.write(r("uav1/twist"), s, twist_msg(s, v1_mps[k], "world"))
            w.write(r("uav2/twist"), s, twist_msg(s, v2_mps[k], "uav2"))
            w.write(r("range"), s, range_msg(s, window.d_m[k]))
            if window.u is not None:
                w.write(r("bearing"), s, bearing_msg(s, window.u[k]))
            if truth is not None:
                w.write(r("ground_truth"), s, pose_msg(s, truth.R, truth.t_m))
    return Path(path)
