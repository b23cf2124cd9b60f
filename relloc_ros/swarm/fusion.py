"""Fuse the pairwise estimates of a swarm into one consistent set of frames (weighted least squares on SE(3)).

Unknowns: the pose ``X_k`` of every UAV k's local frame in the anchor's frame (``X_anchor = I``).
Each directed estimate ``Z_ij`` (frame j in frame i, covariance ``C_ij``) predicts
``X_i^-1 X_j``; the cost is ``sum r_ij^T C_ij^-1 r_ij`` with ``r_ij = err(Z_ij, X_i^-1 X_j)``
(:func:`relloc_ros.swarm.frames.pose_error`), minimised by Gauss-Newton with left perturbations
of the ``X_k``. Edges are gated: while the worst edge's ``r^T C^-1 r`` exceeds ``gate_chi2``, it is
dropped and the fit repeated, so one UAV with corrupt data does not pull the others' frames. The
fused relative pose of every pair is ``X_i^-1 X_j`` with the covariance propagated from the joint
covariance ``(J^T W J)^-1`` of the frames.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from relloc_ros.core.so3 import hat
from relloc_ros.core.types import Pose
from relloc_ros.swarm.consistency import CHI2_999_6DOF
from relloc_ros.swarm.frames import PoseEstimate, compose, invert, perturb, pose_error

__all__ = ["FusionResult", "fuse"]


@dataclass(frozen=True)
class FusionResult:
    """Fused frames and pairs.

    Attributes:
        anchor: the UAV whose frame is the reference.
        frames: UAV k -> its frame in the anchor's frame (``X_k``) with its covariance.
        relative: every directed pair of the input -> the fused ``X_i^-1 X_j`` with its covariance.
        rejected: directed pairs dropped by the gate, in the order they were dropped.
        edge_chi2: each kept edge's ``r^T C^-1 r`` at the solution.
        iterations: Gauss-Newton iterations of the last fit.
    """

    anchor: int
    frames: dict[int, PoseEstimate]
    relative: dict[tuple[int, int], PoseEstimate]
    rejected: tuple[tuple[int, int], ...]
    edge_chi2: dict[tuple[int, int], float]
    iterations: int


def _usable(book: Mapping[tuple[int, int], PoseEstimate]) -> dict[tuple[int, int], PoseEstimate]:
    out = {}
    for e, z in book.items():
        c = np.asarray(z.cov_ros, float)
        if e[0] != e[1] and c.shape == (6, 6) and np.all(np.isfinite(c)) and np.all(np.linalg.eigvalsh(c) > 0):
            out[e] = z
    return out


def _initial_frames(edges: Mapping[tuple[int, int], PoseEstimate], anchor: int) -> dict[int, Pose]:
    """Frames along a breadth-first spanning tree from the anchor (most certain edges first)."""
    frames = {anchor: Pose(np.eye(3), np.zeros(3))}
    order = sorted(edges, key=lambda e: float(np.trace(edges[e].cov_ros)))
    queue = deque([anchor])
    while queue:
        k = queue.popleft()
        for i, j in order:
            for src, dst, z in ((i, j, edges[(i, j)]), (j, i, None)):
                if src == k and dst not in frames:
                    rel = z if z is not None else invert(edges[(i, j)])
                    x = compose(PoseEstimate(frames[k], np.zeros((6, 6))), rel).pose
                    frames[dst] = x
                    queue.append(dst)
    return frames


def _predict(xi: Pose, xj: Pose) -> Pose:
    return Pose(xi.R.T @ xj.R, xi.R.T @ (np.asarray(xj.t_m) - np.asarray(xi.t_m)))


def _edge_jacobian(xi: Pose, xj: Pose) -> tuple[np.ndarray, np.ndarray]:
    """d err(P(delta), P) / d (delta_i, delta_j) for ``P = X_i^-1 X_j`` (left perturbations, ROS order), 6 x 6 each.

    ``X_j -> (exp(th) R_j, t_j + tau)``: ``dt_P = R_i^T tau``, ``dth_P = R_i^T th``;
    ``X_i -> (exp(th) R_i, t_i + tau)``: ``dt_P = -R_i^T tau + R_i^T [t_j - t_i]x th``, ``dth_P = -R_i^T th``.
    """
    RiT = xi.R.T
    Jj = np.zeros((6, 6))
    Jj[:3, :3], Jj[3:, 3:] = RiT, RiT
    Ji = -Jj
    Ji[:3, 3:] = RiT @ hat(np.asarray(xj.t_m, float) - np.asarray(xi.t_m, float))
    return Ji, Jj


def _gauss_newton(edges: Mapping[tuple[int, int], PoseEstimate], frames: dict[int, Pose], anchor: int,
                  max_iter: int, tol: float) -> tuple[dict[int, Pose], np.ndarray, dict[int, int], int]:
    """Minimise the weighted cost; returns the frames, the joint covariance, the unknowns' index, iterations."""
    idx = {k: n for n, k in enumerate(sorted(k for k in frames if k != anchor))}
    dim = 6 * len(idx)
    info = {e: np.linalg.inv(z.cov_ros) for e, z in edges.items()}
    H = np.zeros((dim, dim))
    iterations = 0
    for _ in range(max_iter):
        iterations += 1
        H, g = np.zeros((dim, dim)), np.zeros(dim)
        for (i, j), z in edges.items():
            r = pose_error(z.pose, _predict(frames[i], frames[j]))
            Ji, Jj = _edge_jacobian(frames[i], frames[j])
            # r(delta) = err(Z, P(delta)) = -err(P(delta), P) - ... : to first order r + dr with dr = -J delta
            blocks = [(idx[i], -Ji)] if i in idx else []
            if j in idx:
                blocks.append((idx[j], -Jj))
            W = info[(i, j)]
            for a, Ja in blocks:
                g[6 * a:6 * a + 6] += Ja.T @ W @ r
                for b, Jb in blocks:
                    H[6 * a:6 * a + 6, 6 * b:6 * b + 6] += Ja.T @ W @ Jb
        if dim == 0:
            break
        step = np.linalg.solve(H, -g)
        for k, n in idx.items():
            frames[k] = perturb(frames[k], step[6 * n:6 * n + 6])
        if np.max(np.abs(step)) < tol:
            break
    cov = np.linalg.inv(H) if dim else np.zeros((0, 0))
    return frames, 0.5 * (cov + cov.T), idx, iterations


def _edge_chi2(edges: Mapping[tuple[int, int], PoseEstimate], frames: dict[int, Pose]) -> dict[tuple[int, int], float]:
    out = {}
    for (i, j), z in edges.items():
        r = pose_error(z.pose, _predict(frames[i], frames[j]))
        out[(i, j)] = float(r @ np.linalg.solve(z.cov_ros, r))
    return out


def _pair_covariance(frames: dict[int, Pose], cov: np.ndarray, idx: dict[int, int], i: int, j: int) -> np.ndarray:
    Ji, Jj = _edge_jacobian(frames[i], frames[j])
    G, cols = [], []
    for k, Jk in ((i, Ji), (j, Jj)):
        if k in idx:
            G.append(Jk)
            cols.extend(range(6 * idx[k], 6 * idx[k] + 6))
    if not G:
        return np.zeros((6, 6))
    Gm = np.hstack(G)
    c = Gm @ cov[np.ix_(cols, cols)] @ Gm.T
    return 0.5 * (c + c.T)


def fuse(book: Mapping[tuple[int, int], PoseEstimate], anchor: int | None = None,
         gate_chi2: float = CHI2_999_6DOF, max_iter: int = 30, tol: float = 1e-8) -> FusionResult:
    """Fuse the directed estimates in ``book`` ((i, j) -> frame j in frame i); see the module docstring.

    Only UAVs connected to the anchor (default: the smallest id) are fused; estimates with a
    non-finite or singular covariance are ignored.

    Raises:
        ValueError: no usable estimate, or the anchor is not in any.
    """
    edges = _usable(book)
    if not edges:
        raise ValueError("fuse: no estimate with a finite, positive definite covariance")
    uavs = sorted({k for e in edges for k in e})
    anchor = uavs[0] if anchor is None else int(anchor)
    if anchor not in uavs:
        raise ValueError(f"fuse: anchor {anchor} is in no usable estimate (UAVs {uavs})")
    rejected: list[tuple[int, int]] = []
    while True:
        frames0 = _initial_frames(edges, anchor)
        kept = {e: z for e, z in edges.items() if e[0] in frames0 and e[1] in frames0}
        frames, cov, idx, it = _gauss_newton(kept, frames0, anchor, max_iter, tol)
        chi = _edge_chi2(kept, frames)
        worst = max(chi, key=chi.get)
        if chi[worst] <= gate_chi2 or len(kept) <= 1:
            break
        rejected.append(worst)
        del edges[worst]
    frame_est = {k: PoseEstimate(frames[k], np.zeros((6, 6)) if k not in idx else
                                 cov[6 * idx[k]:6 * idx[k] + 6, 6 * idx[k]:6 * idx[k] + 6])
                 for k in frames}
    relative = {}
    for i, j in book:
        if i in frames and j in frames:
            relative[(i, j)] = PoseEstimate(_predict(frames[i], frames[j]), _pair_covariance(frames, cov, idx, i, j),
                                            book[(i, j)].stamp_ns)
    return FusionResult(anchor, frame_est, relative, tuple(rejected), chi, it)
