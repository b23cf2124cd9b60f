"""A PNG of a swarm seen from one ego: estimated neighbours with 3-sigma ellipses, truth, range lines.

For machines without RViz / Foxglove; the same content as the ``relative_pose_markers`` topic.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from relloc_ros.core.types import Pose
from relloc_ros.swarm.frames import PoseEstimate, point_with_covariance

__all__ = ["snapshot_png"]


def _ellipse(ax, centre: np.ndarray, cov2: np.ndarray, sigma: float, **kw) -> None:
    from matplotlib.patches import Ellipse

    ev, vec = np.linalg.eigh(0.5 * (cov2 + cov2.T))
    ev = np.clip(ev, 0.0, None)
    ang = np.degrees(np.arctan2(vec[1, 1], vec[0, 1]))
    ax.add_patch(Ellipse(tuple(centre), 2 * sigma * np.sqrt(ev[1]), 2 * sigma * np.sqrt(ev[0]), angle=ang,
                         fill=False, **kw))


def snapshot_png(path: str, ego: int, estimates: Mapping[int, PoseEstimate], ego_position_m: np.ndarray,
                 neighbour_local_m: Mapping[int, np.ndarray], truth: Mapping[int, Pose] | None = None,
                 sigma: float = 3.0, title: str = "") -> None:
    """Write ``path``: top (x-y) and side (x-z) views in the ego's local frame.

    Args:
        ego: the ego's id; ``estimates``: neighbour id -> its estimated frame in the ego's frame.
        ego_position_m: the ego's position in its frame; ``neighbour_local_m``: each neighbour's position in
            its own frame (mapped through the estimate / the truth).
        truth: neighbour id -> its true frame in the ego's frame (simulator), drawn as crosses.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5.5))
    e = np.asarray(ego_position_m, float)
    for ax, (a, b), name in zip(axes, ((0, 1), (0, 2)), ("top view x-y", "side view x-z"), strict=True):
        ax.plot(e[a], e[b], "k^", ms=10, label=f"uav_{ego} (ego)")
        for n, (j, est) in enumerate(sorted(estimates.items())):
            p, cov = point_with_covariance(est, neighbour_local_m[j])
            colour = f"C{n % 10}"
            ax.plot([e[a], p[a]], [e[b], p[b]], "-", color=colour, lw=0.8, alpha=0.6)
            ax.plot(p[a], p[b], "o", color=colour, ms=5, label=f"uav_{j} estimate" if a == 0 and b == 1 else None)
            _ellipse(ax, p[[a, b]], cov[np.ix_([a, b], [a, b])], sigma, color=colour, lw=1.2)
            ax.annotate(f"uav_{j} {np.linalg.norm(p - e):.1f} m", (p[a], p[b]), fontsize=7,
                        xytext=(4, 4), textcoords="offset points")
            if truth is not None and j in truth:
                q = truth[j].apply(neighbour_local_m[j])
                ax.plot(q[a], q[b], "x", color="k", ms=7, label="truth" if n == 0 and b == 1 else None)
        ax.set_xlabel("xyz"[a] + " (m)")
        ax.set_ylabel("xyz"[b] + " (m)")
        ax.set_title(f"{name}, frame uav_{ego}/odom, {sigma:g}-sigma ellipses")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
