"""Compiled twins of the rotation-grid search: the range NLL of every grid pose and the greedy
diverse pick (:func:`relloc_ros.estimation.ambiguity.grid_starts_toa`)."""

from __future__ import annotations

import numpy as np

from relloc_ros.kernels.cache import NUMBA, kernel
from relloc_ros.kernels.lm import tiny_problem

__all__ = [
    "grid_range_cost",
    "diverse_picks",
]


@kernel
def grid_range_cost(Rs, T, p1, p2, d, var):  # pragma: no cover - compiled
    """``0.5 sum_n (d_n - |R_k p2_n + T_k - p1_n|)^2 / var_n`` for every grid rotation ``k`` (centred tracks)."""
    k = Rs.shape[0]
    out = np.zeros(k)
    for s in range(k):
        R = Rs[s]
        acc = 0.0
        for i in range(d.shape[0]):
            x, y, z = p2[i, 0], p2[i, 1], p2[i, 2]
            g0 = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + T[s, 0] - p1[i, 0]
            g1 = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + T[s, 1] - p1[i, 1]
            g2 = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + T[s, 2] - p1[i, 2]
            e = d[i] - np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
            acc += e * e / var[i]
        out[s] = 0.5 * acc
    return out

@kernel
def diverse_picks(Rs, order, top, cos_limit):  # pragma: no cover - compiled
    """Indices along ``order`` of up to ``top`` rotations with pairwise ``trace(Ra^T Rb) < cos_limit``, greedily.

    :func:`relloc_ros.estimation.ambiguity._diverse`: a rotation is kept when it is apart from every one kept before.
    """
    picked = np.empty(top, np.int64)
    flat = Rs.reshape(Rs.shape[0], 9)
    m = 0
    for idx in range(order.shape[0]):
        if m == top:
            break
        ri = flat[order[idx]]
        apart = True
        for q in range(m):
            rq = flat[picked[q]]
            tr = 0.0
            for j in range(9):
                tr += ri[j] * rq[j]
            if not tr < cos_limit:  # trace(R_q^T R_i)
                apart = False
                break
        if apart:
            picked[m] = order[idx]
            m += 1
    return picked[:m]


def warm_up() -> None:
    """Compile (or load from the cache) this module's kernels on a tiny problem; a no-op without numba."""
    if not NUMBA:
        return
    p, d, Rs, ts = tiny_problem()
    grid_range_cost(Rs, ts, p, p, d, np.full(4, 0.01))
    diverse_picks(Rs, np.zeros(1, np.int64), 1, 2.0)
