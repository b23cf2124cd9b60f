"""A small cached SDP of the form ``min tr(D X) s.t. <C_k, X> = c_k, X >= 0``, solved by Clarabel.

The constraints of the lifted pose problems do not depend on the data, so the
Clarabel problem (A, b, cones, KKT sparsity) is built once per structure and
only the cost vector is updated per solve.

Variables are the upper triangle of ``X`` stacked column by column (Clarabel's
``PSDTriangleConeT`` order); off-diagonal entries are the plain ``X_ij``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import clarabel
import numpy as np
from scipy import sparse

from relloc_ros.core.errors import RellocError

__all__ = ["Monomials", "SdpStructure", "SdpSolution", "SdpError"]

#: A quadratic constraint ``sum coeff * y_i y_j = rhs`` as ({(i, j): coeff}, rhs).
Monomials = tuple[dict[tuple[int, int], float], float]


class SdpError(RellocError, RuntimeError):
    """The SDP solver failed (status other than Solved / AlmostSolved)."""


@dataclass(frozen=True)
class SdpSolution:
    """Solution of one SDP: the matrix, solver status, Clarabel's time, dual of the equalities."""

    X: np.ndarray
    status: str
    solve_time_s: float
    iterations: int
    dual_eq: np.ndarray
    cost: float


def _triu_index(n: int) -> np.ndarray:
    """Map (i, j) with i <= j to the column-major upper-triangle position."""
    idx = -np.ones((n, n), dtype=int)
    k = 0
    for j in range(n):
        for i in range(j + 1):
            idx[i, j] = idx[j, i] = k
            k += 1
    return idx


class SdpStructure:
    """Fixed constraint set on an ``n x n`` PSD matrix with a cached Clarabel solver.

    Args:
        n: matrix size.
        constraints: equality constraints as :data:`Monomials`.
        tol: Clarabel's gap and feasibility tolerances.
    """

    def __init__(self, n: int, constraints: list[Monomials], tol: float = 1e-9) -> None:
        self.n = n
        self.m_eq = len(constraints)
        self._idx = _triu_index(n)
        nv = n * (n + 1) // 2
        self.nv = nv
        iu, ju = np.triu_indices(n)
        order = np.argsort(self._idx[iu, ju])
        self._iu, self._ju = iu[order], ju[order]
        self._offdiag = self._iu != self._ju
        rows, cols, vals, rhs = [], [], [], []
        for k, (terms, c) in enumerate(constraints):
            acc: dict[int, float] = {}
            for (i, j), v in terms.items():
                p = int(self._idx[i, j])
                acc[p] = acc.get(p, 0.0) + float(v)
            for p, v in acc.items():
                rows.append(k)
                cols.append(p)
                vals.append(v)
            rhs.append(float(c))
        a_eq = sparse.csc_matrix((vals, (rows, cols)), shape=(self.m_eq, nv))
        w = np.where(self._offdiag, np.sqrt(2.0), 1.0)
        a_psd = sparse.diags(-w).tocsc()
        self._A = sparse.vstack([a_eq, a_psd]).tocsc()
        self._b = np.concatenate([np.asarray(rhs), np.zeros(nv)])
        self._cones = [clarabel.ZeroConeT(self.m_eq), clarabel.PSDTriangleConeT(n)]
        self._P = sparse.csc_matrix((nv, nv))
        self._tol = tol
        self._local = threading.local()

    def _settings(self, tol: float, precise: bool) -> clarabel.DefaultSettings:
        s = clarabel.DefaultSettings()
        s.verbose = False
        s.presolve_enable = False
        s.chordal_decomposition_enable = False
        s.tol_gap_abs = tol
        s.tol_gap_rel = tol
        s.tol_feas = tol
        s.max_iter = 100
        # Iterative refinement of the KKT solves: off halves the time of the 17 x 17 TOA SDP.
        # Measured over 80 windows x {-40, -20} dB on s2/s3 with the polish: same answers (same basin
        # in 94-100 %, identical RMSE and median error), noise-free recovery unchanged (~1e-15 rad).
        # Unpolished answers (the paper's algorithm) sit on the solver's precision: keep it on there.
        s.iterative_refinement_enable = precise
        return s

    def cost_vector(self, D: np.ndarray) -> np.ndarray:
        """Clarabel's ``q`` for ``tr(D X)`` with symmetric ``D``."""
        q = D[self._iu, self._ju].astype(float)
        q[self._offdiag] *= 2.0
        return q

    def unpack(self, z: np.ndarray) -> np.ndarray:
        """Symmetric matrix from the upper-triangle vector."""
        X = np.zeros((self.n, self.n))
        X[self._iu, self._ju] = z
        X[self._ju, self._iu] = z
        return X

    def solve(
        self, D: np.ndarray, cached: bool = True, tol: float | None = None, precise: bool = True
    ) -> SdpSolution:
        """Solve for symmetric cost ``D``.

        Args:
            D: symmetric ``n x n`` cost (scaled internally to max |D| = 1).
            cached: reuse this thread's solver for this tolerance, updating only
                the cost; ``False`` builds a new Clarabel solver (the baseline).
            tol: gap and feasibility tolerance (default: the structure's).
            precise: iterative refinement of the KKT solves (slower; off when the caller polishes).

        Raises:
            SdpError: when Clarabel does not report Solved or AlmostSolved.
        """
        tol = self._tol if tol is None else float(tol)
        scale = float(np.max(np.abs(D))) or 1.0
        q = self.cost_vector(D / scale)
        solvers = self._local.__dict__.setdefault("solvers", {})
        key = (tol, precise)
        solver = solvers.get(key) if cached else None
        if solver is None:
            solver = clarabel.DefaultSolver(self._P, q, self._A, self._b, self._cones, self._settings(tol, precise))
            if cached:
                solvers[key] = solver
        else:
            solver.update(q=q)
        t0 = time.perf_counter()
        sol = solver.solve()
        elapsed = time.perf_counter() - t0
        status = str(sol.status)
        if "Solved" not in status:
            raise SdpError(f"SDP solver status {status} after {sol.iterations} iterations")
        z = np.asarray(sol.x)
        return SdpSolution(
            self.unpack(z),
            status.split(".")[-1],
            elapsed,
            int(sol.iterations),
            np.asarray(sol.z)[: self.m_eq].copy(),
            float(sol.obj_val) * scale,
        )
