"""The topic contract of the package's bags: input topics, message types, the run configuration
topic, the typestore and topic resolution."""

from __future__ import annotations

from typing import Any

__all__ = [
    "CONTRACT_TYPES",
    "INPUT_TOPICS",
    "REQUIRED_INPUTS",
    "CONFIG_KEY",
    "CONFIG_TOPIC",
    "resolve_topic",
    "stamp_ns_of",
    "typestore",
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
