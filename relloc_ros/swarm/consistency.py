"""Cycle consistency of a triangle a-b-c: ``T_ab T_bc`` against ``T_ac``, chi-square with the covariances.

The residual ``r = [t_abc - t_ac; log(R_abc R_ac^T)]`` (ROS order, left perturbation) of
independent estimates has covariance ``C_abc + C_ac`` with ``C_abc`` the propagated
covariance of the composition (:func:`relloc_ros.swarm.frames.compose`); the test statistic
``r^T (C_abc + C_ac)^-1 r`` is chi-square with 6 degrees of freedom when the three estimates
are consistent with their published covariances.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from itertools import combinations

import numpy as np
from scipy.stats import chi2

from relloc_ros.core.types import Pose
from relloc_ros.swarm.frames import PoseEstimate, compose, invert, pose_error

__all__ = ["CycleTest", "cycle_test", "triangle_tests", "reverse_tests", "edge_estimate", "CHI2_999_6DOF"]

#: 99.9 % quantile of chi-square with 6 degrees of freedom (22.46).
CHI2_999_6DOF = float(chi2.ppf(0.999, 6))


@dataclass(frozen=True)
class CycleTest:
    """One cycle's test: the UAVs (a, b, c) of a triangle, or (i, j, i) for the two directions of a pair."""

    triangle: tuple[int, int, int]
    chi2: float
    threshold: float
    residual_ros: np.ndarray

    @property
    def consistent(self) -> bool:
        """The statistic is finite and below the threshold."""
        return bool(np.isfinite(self.chi2) and self.chi2 <= self.threshold)


def cycle_test(t_ab: PoseEstimate, t_bc: PoseEstimate, t_ac: PoseEstimate,
               triangle: tuple[int, int, int] = (0, 1, 2), threshold: float = CHI2_999_6DOF) -> CycleTest:
    """Test ``T_ab T_bc = T_ac`` (chi-square, 6 dof); a non-finite or singular covariance gives chi2 = inf."""
    abc = compose(t_ab, t_bc)
    r = pose_error(abc.pose, t_ac.pose)
    cov = abc.cov_ros + t_ac.cov_ros
    try:
        stat = float(r @ np.linalg.solve(cov, r)) if np.all(np.isfinite(cov)) else float("inf")
    except np.linalg.LinAlgError:
        stat = float("inf")
    return CycleTest(tuple(int(x) for x in triangle), stat, float(threshold), r)


def edge_estimate(book: Mapping[tuple[int, int], PoseEstimate], i: int, j: int) -> PoseEstimate | None:
    """The estimate of (i, j): the direct one, else the inverse of (j, i), else None."""
    if (i, j) in book:
        return book[(i, j)]
    if (j, i) in book:
        return invert(book[(j, i)])
    return None


def triangle_tests(book: Mapping[tuple[int, int], PoseEstimate],
                   threshold: float = CHI2_999_6DOF) -> list[CycleTest]:
    """Every triangle a < b < c whose three edges are known (directly or inverted), tested once.

    ``book`` maps a directed pair (i, j) to the estimate of frame j in frame i.
    """
    uavs = sorted({k for e in book for k in e})
    out = []
    for a, b, c in combinations(uavs, 3):
        ab, bc, ac = edge_estimate(book, a, b), edge_estimate(book, b, c), edge_estimate(book, a, c)
        if ab is not None and bc is not None and ac is not None:
            out.append(cycle_test(ab, bc, ac, (a, b, c), threshold))
    return out


def reverse_tests(book: Mapping[tuple[int, int], PoseEstimate],
                  threshold: float = CHI2_999_6DOF) -> list[CycleTest]:
    """The two directions of every pair i < j estimated both ways: ``T_ij T_ji`` against the identity.

    Each ego estimates the pair from its own bearings (the ranges are shared), so a confident wrong pose
    of one direction shows here even when every triangle through the other direction passes. The
    test's ``triangle`` is ``(i, j, i)``. The shared ranges make the two directions correlated; the
    statistic treats them as independent (it is then conservative for range-dominated errors).
    """
    identity = PoseEstimate(Pose(np.eye(3), np.zeros(3)), np.zeros((6, 6)))
    return [cycle_test(book[(i, j)], book[(j, i)], identity, (i, j, i), threshold)
            for i, j in sorted(book) if i < j and (j, i) in book]
