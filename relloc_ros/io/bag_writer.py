"""Writing rosbag2 MCAP bags of the topic contract: :class:`BagWriter`, chunk CRCs, message
builders and :func:`write_window_bag`."""

from __future__ import annotations

import json
import shutil
import struct
import zlib
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from relloc_ros.io.bag_errors import BagError, BagTypeError
from relloc_ros.io.topics import _STORAGES, CONFIG_KEY, resolve_topic, typestore

__all__ = [
    "BagWriter",
]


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
    from relloc_ros.core.so3 import quat_from_matrix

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
    """Write a simulated :class:`~relloc_ros.core.types.Window` as a contract bag, without ROS.

    One range, bearing (if ``window.u``), two twists and (if ``truth``) a ground
    truth per sample, stamped ``start_ns + stamps_s``; the configuration goes into
    ``custom_data[CONFIG_KEY]``. For tests and benchmarks; ``scripts/make_bags.py``
    records the real simulator instead.

    Args:
        path: bag directory to create.
        window: samples (``stamps_s`` required).
        v1_mps: (N, 3) UAV 1 velocities (global); v2_mps: (N, 3) UAV 2 velocities (local).
        truth: a :class:`~relloc_ros.core.types.Pose` for ``ground_truth``, or None.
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
