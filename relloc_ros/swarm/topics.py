"""Topic names of a K-UAV swarm; patterns with ``{i}`` (and ``{j}``) so a user can map a driver's names.

Defaults (relative names, ``i`` the ego / measuring UAV, ``j`` its neighbour):

- ``uav_{i}/twist`` (geometry_msgs/TwistStamped, UAV i's velocity in its own local frame) or
  ``uav_{i}/odom`` (nav_msgs/Odometry; ``twist`` is in ``child_frame_id`` axes and is rotated
  into the odometry frame with ``pose.orientation``);
- ``uwb/uav_{i}/uav_{j}/range`` (sensor_msgs/Range, the distance between i and j as i receives it);
- ``uwb/uav_{i}/uav_{j}/bearing`` (geometry_msgs/Vector3Stamped, unit vector from i to j in j's local axes:
  the paper's u_n with UAV 1 = i, UAV 2 = j);
- output ``uav_{i}/neighbours/uav_{j}/relative_pose`` (geometry_msgs/PoseWithCovarianceStamped: UAV j's
  local frame -> UAV i's local frame, ``frame_id`` = ``frame`` of i);
- truth (simulator) ``truth/uav_{i}/neighbours/uav_{j}/relative_pose`` (geometry_msgs/PoseStamped).
"""

from __future__ import annotations

import re
import string
from dataclasses import dataclass, fields

from relloc_ros.core.errors import RellocError

__all__ = ["SwarmTopics", "TopicError", "PAIR_FIELDS", "UAV_FIELDS"]

#: Patterns with both ``{i}`` and ``{j}``.
PAIR_FIELDS = ("range", "bearing", "pose", "truth_pose")
#: Patterns with ``{i}`` only.
UAV_FIELDS = ("twist", "odom", "frame")
_NAME = re.compile(r"^[~/]?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*$")


class TopicError(RellocError, ValueError):
    """A topic pattern that cannot give valid ROS names (the message names the pattern)."""


def _placeholders(pattern: str) -> set[str]:
    return {f for _, f, _, _ in string.Formatter().parse(pattern) if f is not None}


@dataclass(frozen=True)
class SwarmTopics:
    """The topic (and frame) name patterns; ``{i}``, ``{j}`` are UAV ids (integers >= 0)."""

    twist: str = "uav_{i}/twist"
    odom: str = "uav_{i}/odom"
    range: str = "uwb/uav_{i}/uav_{j}/range"
    bearing: str = "uwb/uav_{i}/uav_{j}/bearing"
    pose: str = "uav_{i}/neighbours/uav_{j}/relative_pose"
    truth_pose: str = "truth/uav_{i}/neighbours/uav_{j}/relative_pose"
    frame: str = "uav_{i}/odom"

    def __post_init__(self) -> None:
        for f in fields(self):
            pattern = getattr(self, f.name)
            if not isinstance(pattern, str):
                raise TopicError(f"topic pattern {f.name} must be a string, got {pattern!r}")
            want = {"i", "j"} if f.name in PAIR_FIELDS else {"i"}
            try:
                got = _placeholders(pattern)
            except ValueError as exc:
                raise TopicError(f"topic pattern {f.name}={pattern!r}: {exc}") from None
            if got != want:
                raise TopicError(f"topic pattern {f.name}={pattern!r} must use exactly the fields "
                                 f"{sorted('{' + w + '}' for w in want)}, uses {sorted(got)}")
            sample = pattern.format(i=0, j=1)
            name_ok = _NAME.match(sample) if f.name != "frame" else re.match(r"^[A-Za-z0-9_/]+$", sample)
            if not name_ok:
                raise TopicError(f"topic pattern {f.name}={pattern!r} gives the invalid name {sample!r}")
            if f.name in PAIR_FIELDS and pattern.format(i=1, j=11) == pattern.format(i=11, j=1):
                raise TopicError(f"topic pattern {f.name}={pattern!r} does not tell (1, 11) from (11, 1): "
                                 "separate {i} and {j}")

    def name(self, kind: str, i: int, j: int | None = None) -> str:
        """The name of ``kind`` (a field of this class) for UAV ``i`` (and neighbour ``j``)."""
        if kind not in {f.name for f in fields(self)}:
            raise TopicError(f"unknown topic kind {kind!r}")
        if kind in PAIR_FIELDS and j is None:
            raise TopicError(f"topic kind {kind!r} needs a neighbour id j")
        if int(i) < 0 or (j is not None and int(j) < 0) or i == j:
            raise TopicError(f"UAV ids must be distinct integers >= 0, got i={i!r}, j={j!r}")
        return getattr(self, kind).format(i=int(i), j=-1 if j is None else int(j))

    @classmethod
    def from_params(cls, params: dict[str, object], prefix: str = "topic_") -> SwarmTopics:
        """The patterns from node parameters named ``topic_<field>``."""
        return cls(**{f.name: str(params[prefix + f.name]) for f in fields(cls) if prefix + f.name in params})
