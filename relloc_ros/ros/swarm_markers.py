"""visualization_msgs markers of a swarm: each neighbour's position with its 3-sigma ellipsoid, the range line.

Shared by the swarm estimator (``ns`` "estimate") and the swarm simulator (``ns`` "truth").
"""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point
from visualization_msgs.msg import Marker

from relloc_ros.core.so3 import project_to_so3, quat_from_matrix
from relloc_ros.swarm.frames import PoseEstimate, point_with_covariance

__all__ = ["pair_markers", "ellipsoid_axes"]

SIGMA = 3.0


def ellipsoid_axes(cov_m2: np.ndarray, sigma: float = SIGMA) -> tuple[np.ndarray, np.ndarray]:
    """Full lengths (m) of the ``sigma`` ellipsoid's axes and its orientation quaternion (x, y, z, w)."""
    ev, vec = np.linalg.eigh(0.5 * (cov_m2 + cov_m2.T))
    if np.linalg.det(vec) < 0:
        vec[:, 0] = -vec[:, 0]
    return 2.0 * sigma * np.sqrt(np.clip(ev, 0.0, None)), quat_from_matrix(project_to_so3(vec))


def _marker(ns: str, mid: int, frame: str, kind: int, rgba: tuple[float, float, float, float]) -> Marker:
    m = Marker()
    m.header.frame_id = frame
    m.ns, m.id, m.type, m.action = ns, int(mid), kind, Marker.ADD
    m.color.r, m.color.g, m.color.b, m.color.a = (float(c) for c in rgba)
    m.pose.orientation.w = 1.0
    return m


def pair_markers(n: int, key: tuple[int, int], est: PoseEstimate, p_ego_m: np.ndarray, p_nbr_local_m: np.ndarray,
                 frame: str, ns: str, rgb: tuple[float, float, float]) -> list[Marker]:
    """Markers of pair ``key`` (number ``n`` in the array): ellipsoid (``ns``), range line, label.

    The neighbour's position is ``R p_nbr_local + t`` in the ego's frame ``frame``; the line joins it to the
    ego's own position ``p_ego_m``. A zero covariance (the truth) draws a 0.5 m sphere.
    """
    p, cov = point_with_covariance(est, p_nbr_local_m)
    ell = _marker(ns, 3 * n, frame, Marker.SPHERE, (*rgb, 0.5))
    ell.pose.position = Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))
    if np.any(cov):
        size, q = ellipsoid_axes(cov)
        size = np.maximum(size, 0.05)
        ell.pose.orientation.x, ell.pose.orientation.y, ell.pose.orientation.z, ell.pose.orientation.w = (
            float(c) for c in q)
    else:
        size = np.full(3, 0.5)
    ell.scale.x, ell.scale.y, ell.scale.z = (float(s) for s in size)
    line = _marker(ns + "/range", 3 * n + 1, frame, Marker.LINE_STRIP, (*rgb, 0.8))
    line.scale.x = 0.1
    e = np.asarray(p_ego_m, float)
    line.points = [Point(x=float(e[0]), y=float(e[1]), z=float(e[2])), ell.pose.position]
    text = _marker(ns + "/label", 3 * n + 2, frame, Marker.TEXT_VIEW_FACING, (*rgb, 1.0))
    text.pose.position = Point(x=float(p[0]), y=float(p[1]), z=float(p[2]) + 1.5)
    text.scale.z = 1.0
    text.text = f"uav_{key[1]} ({ns}, {np.linalg.norm(p - e):.1f} m)"
    return [ell, line, text]
