"""A dense primal-dual interior-point solver for small SDPs ``min tr(D X) s.t. tr(C_k X) = c_k, X >= 0``.

Alternative to :class:`relloc_ros.solvers.sdp.SdpStructure` (same ``solve`` interface) for the lifted
pose problems: ``n`` <= ~20 and a few dozen constraints, where Clarabel's sparse KKT system over
the ``n (n + 1) / 2`` matrix entries costs more than the whole dense method.

Method: infeasible primal-dual path following with the HKM direction and a predictor-corrector
step (Mehrotra's second-order correction ``dX_aff dZ_aff``). Each iteration forms the ``r x r``
Schur complement ``M_ij = tr(Q_i X Q_j Z^-1)`` with three dense products, factors it once
(Cholesky) for both the predictor and the corrector, and steps a fixed fraction of the way to the
PSD boundary, from the smallest eigenvalue of ``L^-1 dX L^-T`` (``X = L L^T``, LAPACK ``dsyevr``
for that eigenvalue only). The centering ``sigma`` comes from the previous step lengths,
``(1 - min(a_p, a_d))^2`` clipped to [:data:`SIGMA_MIN`, :data:`SIGMA_MAX`], rather than from the
predictor's step lengths: on the TOA SDP it needs the same number of iterations as Mehrotra's
``(mu_aff / mu)^3`` and saves two eigenvalue problems per iteration.

Constraints: the monomial constraints are stacked into an ``m x n^2`` matrix and replaced, once in
``__init__``, by an orthonormal basis ``Q`` (``tr(Q_i Q_j) = d_ij``) of their row space (SVD).
Dependent constraints (the tight rotation set is redundant) are dropped this way and the right
side is checked for consistency. The multipliers are mapped back to the original constraints
(minimum norm).

Accuracy floor: the normal equations lose accuracy as ``X`` becomes rank deficient (near the end
the corrector is refined once against ``A(X + dX) = b``); on the pose SDPs 1e-10 was reached in
all cases tried and 1e-11 in most. Below that, and on degenerate windows (s1, s4) at 1e-9 in a few
% of the cases (Clarabel: likewise), the iterates stall and the last positive definite iterate is
returned as "AlmostSolved" if within :data:`ALMOST_TOL`.

Speed: with numba the iterations run in the compiled twin :func:`relloc_ros.kernels.ipm.ipm_loop`
(when :func:`relloc_ros.kernels.use_compiled` says so); the numpy loop below stays the reference
and the path without numba.

Thread safety: ``solve`` only reads the precomputed arrays; instances can be shared.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.linalg import lapack

from relloc_ros import kernels
from relloc_ros.kernels import ipm as ipm_kernel
from relloc_ros.solvers.sdp import Monomials, SdpError, SdpSolution

__all__ = ["DenseSdp", "constraint_matrices", "reduce_constraints", "MAX_ITER", "ALMOST_TOL"]

#: Iteration limit (the pose SDPs need 6-17).
MAX_ITER = 60
#: Tolerance accepted as "AlmostSolved" when the iterates stall (as Clarabel's reduced tolerances).
ALMOST_TOL = 5e-5
#: Near the end (``tr(XZ)`` within this factor of the gap tolerance) the corrector is refined once
#: when ``|A(X + dX) - b|^2`` exceeds ``REFINE_FRACTION`` times the squared feasibility tolerance.
REFINE_GAP = 1e3
REFINE_FRACTION = 0.01
#: Iterations with the gap closed but not feasibility before giving up ("AlmostSolved" or error).
STUCK_ITERS = 5
#: Objective / complementarity magnitude (scaled D) taken as divergence.
DIVERGED = 1e12
#: Singular values below this fraction of the largest mark dependent constraints.
RANK_TOL = 1e-9
#: Default fraction of the step to the PSD boundary.
STEP_FRACTION = 0.95
#: Default starting point ``X = Z = START * I``, ``y = 0`` (``D`` is scaled to max |D| = 1).
START = 0.5
#: Centering ``sigma``: first iteration, and the clip of ``(1 - min(a_p, a_d))^2`` afterwards.
SIGMA_START = 0.1
SIGMA_MIN = 0.03
SIGMA_MAX = 0.5
#: Absolute accuracy of the smallest eigenvalue in the step length, as a fraction of
#: ``(1 - step_fraction) * step_fraction``: any value below 1 keeps the step inside the cone
#: (the bisection is faster when loose).
EIG_ABSTOL = 0.1


def constraint_matrices(n: int, constraints: list[Monomials]) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric ``(m, n, n)`` matrices and ``(m,)`` right sides; ``(i, j)`` off the diagonal puts ``v / 2`` at both."""
    C = np.zeros((len(constraints), n, n))
    rhs = np.zeros(len(constraints))
    for k, (terms, c) in enumerate(constraints):
        for (i, j), v in terms.items():
            if not (0 <= i < n and 0 <= j < n):
                raise ValueError(f"constraint {k}: index ({i}, {j}) outside a {n} x {n} matrix")
            if i == j:
                C[k, i, i] += v
            else:
                C[k, i, j] += 0.5 * v
                C[k, j, i] += 0.5 * v
        rhs[k] = float(c)
    return C, rhs


def reduce_constraints(
    C: np.ndarray, rhs: np.ndarray, rank_tol: float = RANK_TOL
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orthonormal basis of the constraint span.

    Returns ``Q`` (r, n, n) with ``tr(Q_i Q_j) = d_ij``, ``b`` (r,) with ``tr(Q_i X) = b_i``
    equivalent to the original constraints, and ``back`` (m, r): multipliers ``y`` of
    ``Q`` map to the minimum-norm multipliers ``back @ y`` of ``C``.

    Raises:
        ValueError: no (nonzero) constraints, or dependent constraints with inconsistent right sides.
    """
    m, n, _ = C.shape
    if m == 0:
        raise ValueError("need at least one constraint")
    U, s, Vt = np.linalg.svd(C.reshape(m, n * n), full_matrices=False)
    if s[0] == 0:
        raise ValueError("all constraint matrices are zero")
    r = int(np.sum(s > rank_tol * s[0]))
    Ur = U[:, :r]
    proj = Ur.T @ rhs
    if np.linalg.norm(rhs - Ur @ proj) > 1e-9 * (1.0 + np.linalg.norm(rhs)):
        raise ValueError("dependent constraints have inconsistent right-hand sides (infeasible)")
    Q = Vt[:r].reshape(r, n, n)
    Q = 0.5 * (Q + Q.transpose(0, 2, 1))
    return Q, proj / s[:r], Ur / s[:r]


def _fraction(lam_min: float, fraction: float) -> float:
    """Step ``min(1, fraction * a_max)``, ``a_max = -1 / lam_min`` the step to the PSD boundary."""
    return 1.0 if lam_min >= -fraction else -fraction / lam_min


class DenseSdp:
    """Fixed constraint set on an ``n x n`` PSD matrix, solved by a dense primal-dual interior-point method.

    Args:
        n: matrix size.
        constraints: equality constraints as :data:`relloc_ros.solvers.sdp.Monomials`.
        tol: default relative tolerance on primal infeasibility, dual infeasibility and gap.
        start: starting point ``X = Z = start * I``, ``y = 0`` (``D`` is scaled to max |D| = 1).
        step_fraction: fraction of the step to the PSD boundary.
            The defaults (0.5, 0.95) are the fastest on the 17 x 17 TOA SDP; the 10 x 10 TOA-AOA
            SDP needs fewer iterations with (1.0, 0.98).
        compiled: True: the iterations in the numba kernel :func:`relloc_ros.kernels.ipm.ipm_loop` (numba needed);
            False: the numpy loop; None (default): as :func:`relloc_ros.kernels.use_compiled` says at each solve.

    Attributes:
        n: matrix size.
        m_eq: number of constraints given.
        rank: number of independent constraints (the size of the Schur complement).

    Raises:
        ValueError: bad ``n`` / ``tol``, an index outside the matrix, or inconsistent constraints.
    """

    def __init__(
        self,
        n: int,
        constraints: list[Monomials],
        tol: float = 1e-9,
        *,
        start: float = START,
        step_fraction: float = STEP_FRACTION,
        compiled: bool | None = None,
    ) -> None:
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        if not tol > 0:
            raise ValueError(f"tol must be > 0, got {tol}")
        if not start > 0:
            raise ValueError(f"start must be > 0, got {start}")
        if not 0 < step_fraction < 1:
            raise ValueError(f"step_fraction must be in (0, 1), got {step_fraction}")
        self._start = float(start)
        self._fraction = float(step_fraction)
        self._abstol = EIG_ABSTOL * (1.0 - step_fraction) * step_fraction
        self.n = n
        self.m_eq = len(constraints)
        self._tol = float(tol)
        C, rhs = constraint_matrices(n, constraints)
        Q, b, back = reduce_constraints(C, rhs)
        r = Q.shape[0]
        self.rank = r
        self._Q2 = np.ascontiguousarray(Q.reshape(r * n, n))  # vertical stack Q_1; Q_2; ...
        self._Qh = np.ascontiguousarray(Q.transpose(1, 0, 2).reshape(n, r * n))  # horizontal [Q_1 Q_2 ...]
        self._A = np.ascontiguousarray(Q.reshape(r, n * n))  # A(X) = A @ vec(X)
        self._At = np.ascontiguousarray(self._A.T)  # A^T(y) = At @ y
        self._b = b
        self._back = back
        self._eye = np.eye(n)
        lwork, liwork, _ = lapack.dsyevr_lwork(n)
        self._lwork = (int(lwork), int(liwork))
        self._cons = ipm_kernel.ConstraintBasis(self._A, self._At, self._Q2, self._Qh, np.ascontiguousarray(b, float))
        self._rule = ipm_kernel.IpmRule(
            self._start, self._fraction, int(MAX_ITER), float(SIGMA_START), float(SIGMA_MIN), float(SIGMA_MAX),
            float(DIVERGED), float(REFINE_GAP), float(REFINE_FRACTION), int(STUCK_ITERS), float(self._abstol),
            int(lwork), int(liwork))
        self.compiled = None if compiled is None else bool(compiled) and kernels.NUMBA

    # ------------------------------------------------------------ interface
    def solve(
        self, D: np.ndarray, cached: bool = True, tol: float | None = None, precise: bool = True
    ) -> SdpSolution:
        """Solve for the cost ``D`` (its symmetric part; scaled internally to max |D| = 1).

        Args:
            D: ``n x n`` cost.
            cached: ignored (everything data-independent is built in ``__init__``, nothing
                data-dependent is kept); accepted for :class:`relloc_ros.solvers.sdp.SdpStructure` compatibility.
            tol: relative tolerance (default: the instance's) on primal infeasibility
                ``|A(X) - b| / (1 + |b|)``, dual infeasibility ``|D - A^T y - Z|_F / (1 + |D|_F)``
                and the gaps ``|tr(DX) - b^T y|`` and ``tr(XZ)`` over ``1 + |tr(DX)| + |b^T y|``,
                all for the scaled ``D`` and the orthonormalised constraints.
            precise: ignored (no iterative refinement here); accepted for compatibility.

        Returns:
            :class:`relloc_ros.solvers.sdp.SdpSolution`: ``X`` (n x n); ``status`` "Solved" or
            "AlmostSolved" (stalled within :data:`ALMOST_TOL`); ``solve_time_s`` the time of the
            iterations; ``iterations``; ``cost = tr(D X)`` in the caller's scale; ``dual_eq`` the
            multipliers ``lambda`` of the given constraints in the caller's scale with
            ``D - sum_k lambda_k C_k = Z >= 0`` and ``cost ~ sum_k lambda_k c_k`` (minimum norm
            when the constraints are dependent). Note the convention differs from
            :class:`~relloc_ros.solvers.sdp.SdpStructure`, whose Clarabel ``dual_eq`` is
            ``-lambda / max|D|`` (up to the choice among dependent constraints).

        Raises:
            ValueError: ``D`` of the wrong shape or not finite, or ``tol`` not positive.
            SdpError: no convergence within :data:`MAX_ITER` iterations, or a breakdown.
        """
        del cached, precise
        tol = self._tol if tol is None else float(tol)
        if not tol > 0:
            raise ValueError(f"tol must be > 0, got {tol}")
        D = np.asarray(D, dtype=float)
        if D.shape != (self.n, self.n):
            raise ValueError(f"D must have shape ({self.n}, {self.n}), got {D.shape}")
        if not np.all(np.isfinite(D)):
            raise ValueError("D contains NaN or inf")
        scale = float(np.max(np.abs(D))) or 1.0
        Dn = 0.5 * (D + D.T) / scale
        t0 = time.perf_counter()
        compiled = kernels.use_compiled() if self.compiled is None else self.compiled
        X, y, iters, status = self._ipm_compiled(Dn, tol) if compiled else self._ipm(Dn, tol)
        elapsed = time.perf_counter() - t0
        return SdpSolution(X, status, elapsed, iters, (self._back @ y) * scale, float(np.vdot(D, X)))

    # ------------------------------------------------------------ algorithm
    def _measures(self, Dn: np.ndarray, X: np.ndarray, Z: np.ndarray, y: np.ndarray) -> tuple[float, ...]:
        """Relative primal infeasibility, dual infeasibility, objective gap and complementarity gap."""
        rp = self._b - self._A @ X.ravel()
        Rd = Dn - (self._At @ y).reshape(self.n, self.n) - Z
        pobj = float(np.vdot(Dn, X))
        dobj = float(self._b @ y)
        den = 1.0 + abs(pobj) + abs(dobj)
        return (
            float(np.sqrt(rp @ rp)) / (1.0 + float(np.sqrt(self._b @ self._b))),
            float(np.sqrt(np.vdot(Rd, Rd))) / (1.0 + float(np.sqrt(np.vdot(Dn, Dn)))),
            abs(pobj - dobj) / den,
            float(np.vdot(X, Z)) / den,
        )

    def _ipm_compiled(self, Dn: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray, int, str]:
        """:meth:`_ipm` through the compiled kernel :func:`relloc_ros.kernels.ipm.ipm_loop` (same algorithm)."""
        code, X, y, it, gX, gZ, gy, g_it = ipm_kernel.ipm_loop(np.ascontiguousarray(Dn), self._cons, float(tol),
                                                               self._rule)
        if code == ipm_kernel.SOLVED:
            return X, y, it, "Solved"
        return self._stalled(Dn, (gX, gZ, gy, g_it), tol, ipm_kernel.EXIT_MESSAGES[code])

    def _ipm(self, Dn: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray, int, str]:
        """Iterate from ``X = Z = start I``, ``y = 0``; returns ``(X, y, iterations, status)``.

        The loop body is written out (no helper calls): Python overhead is a large part of an
        iteration at this size.
        """
        n, r = self.n, self.rank
        A, At, Q2, b = self._A, self._At, self._Q2, self._b
        potrf, potrs, trtri, syevr = lapack.dpotrf, lapack.dpotrs, lapack.dtrtri, lapack.dsyevr
        lw, liw = self._lwork
        sf, abstol = self._fraction, self._abstol
        X = self._start * self._eye
        Z = self._start * self._eye
        y = np.zeros(r)
        S = Dn  # Dn - A^T y; Z is kept equal to it once a full dual step was taken
        dual_feasible = False
        good = (X, Z, y, 0)  # the last iterate with X, Z verified positive definite (updates are not in place)
        tol_p = (tol * (1.0 + float(np.sqrt(b @ b)))) ** 2
        tol_d = (tol * (1.0 + float(np.sqrt(np.vdot(Dn, Dn))))) ** 2
        ap = ad = 0.0
        stuck = 0
        for it in range(MAX_ITER + 1):
            # stopping test (the Newton systems aim at A(X) = b itself: rp is only needed here)
            pobj = float(np.vdot(Dn, X))
            dobj = float(b @ y)
            xz = float(np.vdot(X, Z))
            Rd = None if dual_feasible else S - Z
            if not abs(pobj) + abs(dobj) + xz < DIVERGED:  # also NaN
                return self._stalled(Dn, good, tol, "diverging iterates (infeasible or unbounded?)")
            gap_tol = tol * (1.0 + abs(pobj) + abs(dobj))
            if xz <= gap_tol:
                rp = b - A.dot(X.ravel())
                if (
                    abs(pobj - dobj) <= gap_tol
                    and float(rp @ rp) <= tol_p
                    and (Rd is None or float(np.vdot(Rd, Rd)) <= tol_d)
                ):
                    return X, y, it, "Solved"
                stuck += 1  # complementarity reached, feasibility not: the steps are blocked at the boundary
                if stuck == STUCK_ITERS:
                    return self._stalled(Dn, good, tol, "no progress on feasibility")
            near_end = xz <= REFINE_GAP * gap_tol
            if it == MAX_ITER:
                break
            Lx, info_x = potrf(X, lower=1, clean=1)
            Lz, info_z = potrf(Z, lower=1, clean=1)
            if info_x or info_z:
                return self._stalled(Dn, good, tol, "lost positive definiteness")
            good = (X, Z, y, it)
            Lxi = trtri(Lx, lower=1)[0]
            Lzi = trtri(Lz, lower=1)[0]
            Zi = Lzi.T.dot(Lzi)
            # Schur complement M_ij = tr(Q_i X Q_j Z^-1) = vec(Q_i X) . vec((Q_j Z^-1)^T); potrf reads one triangle
            M = (Q2 @ X).reshape(r, n * n).dot((Q2 @ Zi).reshape(r, n, n).transpose(0, 2, 1).reshape(r, n * n).T)
            Mc, info = potrf(M, lower=1)
            if info:  # numerically singular near the end: regularise once
                Mc, info = potrf(M + (1e-14 * float(np.trace(M)) + 1e-300) * np.eye(r), lower=1)
                if info:
                    return self._stalled(Dn, good, tol, "singular Schur complement")
            # X dZ + dX Z = sigma mu I - X Z - E Z, dZ = Rd - A^T dy, A(dX) = rp
            #   =>  M dy = b + A(X Rd Z^-1 + E)
            rhs = b if Rd is None else b + A.dot(X.dot(Rd).dot(Zi).ravel())
            # predictor (sigma = 0, E = 0)
            dy = potrs(Mc, rhs, lower=1)[0]
            Atdy = At.dot(dy).reshape(n, n)
            dZ = -Atdy if Rd is None else Rd - Atdy
            W = dZ.dot(Zi)
            dX = X.dot(W)
            dX = dX + dX.T
            dX *= -0.5
            dX -= X
            # corrector: E = (dX_aff dZ_aff - sigma mu I) Z^-1
            mu = xz / n
            sigma = SIGMA_START if it == 0 else min(SIGMA_MAX, max(SIGMA_MIN, (1.0 - min(ap, ad)) ** 2))
            E = dX.dot(W)
            E -= (sigma * mu) * Zi
            dy = potrs(Mc, rhs + A.dot(E.ravel()), lower=1)[0]
            Atdy = At.dot(dy).reshape(n, n)
            dZ = -Atdy if Rd is None else Rd - Atdy
            dX = X.dot(dZ).dot(Zi)
            dX += E
            dX = dX + dX.T
            dX *= -0.5
            dX -= X
            if near_end:  # one refinement of A(dX) = rp against the Schur solve's error (ill-conditioned M)
                res = b - A.dot((X + dX).ravel())
                if float(res @ res) > REFINE_FRACTION * tol_p:
                    ddy = potrs(Mc, res, lower=1)[0]
                    dAt = At.dot(ddy).reshape(n, n)
                    dy = dy + ddy
                    Atdy = Atdy + dAt
                    dZ = dZ - dAt
                    T = X.dot(dAt).dot(Zi)
                    dX = dX + 0.5 * (T + T.T)
            # step lengths from the smallest eigenvalues of L^-1 dX L^-T and L_z^-1 dZ L_z^-T
            ap = _fraction(syevr(Lxi.dot(dX).dot(Lxi.T), 0, "I", 0, 0.0, 1.0, 1, 1, abstol, lw, liw)[0][0], sf)
            ad = _fraction(syevr(Lzi.dot(dZ).dot(Lzi.T), 0, "I", 0, 0.0, 1.0, 1, 1, abstol, lw, liw)[0][0], sf)
            X = X + ap * dX
            y = y + ad * dy
            if dual_feasible:
                Z = Z - ad * Atdy
            else:
                S = S - ad * Atdy
                dual_feasible = ad == 1.0  # then A^T y + Z = Dn holds: keep it exactly from here on
                Z = S if dual_feasible else Z + ad * dZ
        return self._stalled(Dn, good, tol, "maximum iterations")

    def _stalled(
        self, Dn: np.ndarray, good: tuple[np.ndarray, np.ndarray, np.ndarray, int], tol: float, why: str
    ) -> tuple[np.ndarray, np.ndarray, int, str]:
        """Accept the last positive definite iterate ``(X, Z, y, it)`` within :data:`ALMOST_TOL`, or raise."""
        X, Z, y, it = good
        with np.errstate(all="ignore"):
            meas = self._measures(Dn, X, Z, y)
        if all(np.isfinite(meas)) and max(meas) <= max(tol, ALMOST_TOL):
            return X, y, it, "AlmostSolved"
        raise SdpError(
            f"dense SDP: {why} after {it} iterations "
            f"(pinf {meas[0]:.2e}, dinf {meas[1]:.2e}, gap {meas[2]:.2e}, xz {meas[3]:.2e})"
        )
