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

from relloc_ros import kernels
from relloc_ros.core.so3 import hat_batch, so3_log_batch
from relloc_ros.core.types import Pose
from relloc_ros.kernels.routes import route_chi2
from relloc_ros.swarm.frames import PoseEstimate, compose, invert, pose_error

__all__ = ["CycleTest", "cycle_test", "triangle_tests", "reverse_tests", "edge_estimate", "CHI2_999_6DOF",
           "RouteTest", "routes", "route_test"]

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


@dataclass(frozen=True)
class RouteTest:
    """An estimate of (i, j) against every other route the swarm knows from i to j (:func:`route_test`)."""

    pair: tuple[int, int]
    chi2: float
    threshold: float
    routes: int

    @property
    def consistent(self) -> bool:
        """The statistic is finite and below the threshold."""
        return bool(np.isfinite(self.chi2) and self.chi2 <= self.threshold)


def routes(book: Mapping[tuple[int, int], PoseEstimate], i: int, j: int) -> list[PoseEstimate]:
    """Every estimate of frame j in frame i that does not use the edge i-j's own estimate: the inverse of
    (j, i), and ``T_ik T_kj`` through every UAV k with both edges known (directly or inverted)."""
    out = [invert(book[(j, i)])] if (j, i) in book else []
    for k in sorted({u for e in book for u in e} - {i, j}):
        a, b = edge_estimate(book, i, k), edge_estimate(book, k, j)
        if a is not None and b is not None:
            out.append(compose(a, b))
    return out


@dataclass
class DenseBook:
    """The estimates of a K-UAV swarm as arrays (cheap to copy and to send to a worker process).

    Attributes:
        known: (K, K) bool, estimate of (i, j) present; R: (K, K, 3, 3); t_m: (K, K, 3); cov_ros: (K, K, 6, 6).
    """

    known: np.ndarray
    R: np.ndarray
    t_m: np.ndarray
    cov_ros: np.ndarray

    @classmethod
    def empty(cls, num_uavs: int) -> DenseBook:
        """No estimate of a ``num_uavs`` swarm."""
        k = int(num_uavs)
        return cls(np.zeros((k, k), bool), np.zeros((k, k, 3, 3)), np.zeros((k, k, 3)), np.zeros((k, k, 6, 6)))

    @classmethod
    def of(cls, book: Mapping[tuple[int, int], PoseEstimate], num_uavs: int | None = None) -> DenseBook:
        """The arrays of ``book`` (ids below ``num_uavs``, default the largest id + 1)."""
        k = num_uavs if num_uavs is not None else 1 + max((u for e in book for u in e), default=0)
        out = cls.empty(k)
        for e, z in book.items():
            out.set(e, z)
        return out

    def set(self, e: tuple[int, int], z: PoseEstimate) -> None:
        """Store the estimate of ``e``."""
        self.known[e], self.R[e], self.t_m[e], self.cov_ros[e] = True, z.pose.R, z.pose.t_m, z.cov_ros

    def copy(self) -> DenseBook:
        """An independent copy."""
        return DenseBook(self.known.copy(), self.R.copy(), self.t_m.copy(), self.cov_ros.copy())

    def edges(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Edges (a_n, b_n): the direct estimate, or the inverse of (b_n, a_n) where only that one is known
        (first order, as :func:`relloc_ros.swarm.frames.invert`); (n, 3, 3), (n, 3), (n, 6, 6)."""
        R, t, C = self.R[a, b].copy(), self.t_m[a, b].copy(), self.cov_ros[a, b].copy()
        inv = ~self.known[a, b]
        if inv.any():
            R[inv], t[inv], C[inv] = _invert_batch(self.R[b[inv], a[inv]], self.t_m[b[inv], a[inv]],
                                                   self.cov_ros[b[inv], a[inv]])
        return R, t, C

    def route_test(self, i: int, j: int, estimate: PoseEstimate,
                   threshold: float = CHI2_999_6DOF) -> RouteTest | None:
        """:func:`route_test` on these arrays (through the compiled twin
        :func:`relloc_ros.kernels.routes.route_chi2` when the kernels are on)."""
        if kernels.use_compiled():
            c = np.ascontiguousarray
            stat, n = route_chi2(c(self.known, dtype=bool), c(self.R, dtype=float), c(self.t_m, dtype=float),
                                 c(self.cov_ros, dtype=float), int(i), int(j), c(estimate.pose.R, dtype=float),
                                 c(estimate.pose.t_m, dtype=float), c(estimate.cov_ros, dtype=float))
            return RouteTest((int(i), int(j)), float(stat), float(threshold), int(n)) if n else None
        k_all = np.arange(len(self.known))
        either = self.known | self.known.T
        ks = k_all[either[i] & either[:, j] & (k_all != i) & (k_all != j)]
        parts = []
        if self.known[j, i]:  # the reverse direction, inverted (never the pair's own estimate)
            parts.append(_invert_batch(self.R[j, i][None], self.t_m[j, i][None], self.cov_ros[j, i][None]))
        if len(ks):
            ii, jj = np.full(len(ks), i), np.full(len(ks), j)
            Ra, ta, Ca = self.edges(ii, ks)
            Rb, tb, Cb = self.edges(ks, jj)
            Ja = np.broadcast_to(np.eye(6), (len(ks), 6, 6)).copy()
            rtb = np.einsum("nij,nj->ni", Ra, tb)
            Ja[:, :3, 3:] = -hat_batch(rtb)
            Jb = np.zeros((len(ks), 6, 6))
            Jb[:, :3, :3] = Jb[:, 3:, 3:] = Ra
            C = Ja @ Ca @ Ja.transpose(0, 2, 1) + Jb @ Cb @ Jb.transpose(0, 2, 1)
            parts.append((Ra @ Rb, rtb + ta, 0.5 * (C + C.transpose(0, 2, 1))))
        if not parts:
            return None
        R = np.concatenate([q[0] for q in parts])
        t = np.concatenate([q[1] for q in parts])
        C = np.concatenate([q[2] for q in parts])
        r = np.concatenate([t - np.asarray(estimate.pose.t_m, float), so3_log_batch(R @ estimate.pose.R.T)], axis=1)
        try:
            W = np.linalg.inv(C)
            m_cov = np.linalg.inv(W.sum(axis=0))
            m = m_cov @ np.einsum("nij,nj->i", W, r)
            cov = m_cov + estimate.cov_ros
            stat = float(m @ np.linalg.solve(cov, m)) if np.all(np.isfinite(cov)) else float("inf")
        except np.linalg.LinAlgError:
            stat = float("inf")
        return RouteTest((int(i), int(j)), stat if np.isfinite(stat) else float("inf"), float(threshold), len(R))


def _invert_batch(R: np.ndarray, t: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`relloc_ros.swarm.frames.invert` of (n, 3, 3), (n, 3), (n, 6, 6) arrays."""
    Ri = R.transpose(0, 2, 1)
    J = np.zeros((len(Ri), 6, 6))
    J[:, :3, :3] = J[:, 3:, 3:] = -Ri
    J[:, :3, 3:] = -Ri @ hat_batch(t)
    C = J @ C @ J.transpose(0, 2, 1)
    return Ri, -np.einsum("nij,nj->ni", Ri, t), 0.5 * (C + C.transpose(0, 2, 1))


def route_test(book: Mapping[tuple[int, int], PoseEstimate], i: int, j: int, estimate: PoseEstimate,
               threshold: float = CHI2_999_6DOF) -> RouteTest | None:
    """``estimate`` of (i, j) against the information-weighted mean of its other routes (:func:`routes`).

    Each route ``z_k`` gives the residual ``r_k = err(z_k, estimate)`` (ROS order, left perturbation at the
    estimate) with covariance ``C_k``; their weighted mean ``m = (sum C_k^-1)^-1 sum C_k^-1 r_k`` has
    covariance ``M = (sum C_k^-1)^-1``, and ``m^T (M + C)^-1 m`` is chi-square with 6 dof when the routes
    and the estimate are consistent and independent. One route through two far pairs rarely shows a
    4-sigma error of the estimate; the mean of several does. The reverse direction shares the pair's
    ranges (the statistic treats it as independent). None when no other route is known. The routes are
    composed in one batch (:class:`DenseBook`; the same first-order propagation as :func:`routes`).
    """
    book = {e: z for e, z in book.items() if e != (i, j)}
    if not book:
        return None
    k = 1 + max(max(u for e in book for u in e), i, j)
    return DenseBook.of(book, k).route_test(i, j, estimate, threshold)
