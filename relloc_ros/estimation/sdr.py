"""The lifted SDPs of the paper: SDR-TOA-RAW, SDR-TOA (Algorithm 1) and SDR-TOA-AOA (Algorithm 2).

TOA lifting (docs/design.md): ``x = [vec(R); t; s = R^T t; tau = |t|^2]`` (16), with
``X = [x; 1][x; 1]^T`` (17 x 17) and per sample the squared-range row
``-2 (p2 kron p1)^T vec(R) - 2 p1^T t + 2 p2^T s + tau = d^2 - |p1|^2 - |p2|^2``.

TOA-AOA lifting: ``x_H = [vec(R); t]`` (12), ``X_H`` 13 x 13, per sample the
three rows ``((d u - p2)^T kron I3) vec(R) - t = -p1``. ``t`` is unconstrained,
so it is eliminated exactly (Schur complement of the cost): the SDP solved is
10 x 10 over ``[vec(R); 1]`` and ``t`` follows from ``R`` in closed form.

``vec`` is column-major. Constraint sets: ``"tight"`` (default: ``R^T R = I``,
``R R^T = I``, the det = +1 cross products for columns and rows, and for TOA
``t = R s``, ``s = R^T t``, ``tau = t^T t = s^T s``) and ``"paper"`` (``R^T R = I``
and for TOA ``s = R^T t``, ``tau = t^T t``: the ten constraints as we read them).

Data are centred and scaled to O(1) before solving; results are in metres.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from functools import cache

import numpy as np

from relloc_ros import kernels
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import exp_left, hat_batch, project_to_so3, so3_log
from relloc_ros.core.types import Window, validate_window
from relloc_ros.kernels.polish import polish_toa_gn
from relloc_ros.solvers.ipm import DenseSdp
from relloc_ros.solvers.sdp import Monomials, SdpError, SdpSolution, SdpStructure

__all__ = [
    "Estimate",
    "METHODS",
    "CONSTRAINT_SETS",
    "SOLVERS",
    "ScaledWindow",
    "sdr_toa_raw",
    "sdr_toa",
    "sdr_toa_aoa",
    "estimate",
    "toa_structure",
    "aoa_structure",
    "solve_sdp",
    "rotation_constraints",
    "toa_lifting_constraints",
    "length_scale_m",
    "scale_window",
    "lift_jacobian",
    "toa_weights",
    "aoa_weights",
]

CONSTRAINT_SETS = ("tight", "paper")
MIN_SAMPLES = 6
#: SDP tolerances (weight pass, polished final pass, unpolished final pass). The TOA
#: problem is ill-conditioned (the lifted rows of a 5 s smooth window span few directions):
#: a loose tolerance there lands the polish in another basin, so TOA stays tight.
TOA_TOLS = (1e-4, 1e-9, 1e-9)
#: The reduced 10 x 10 TOA-AOA problem is well conditioned: the polish absorbs 1e-6.
AOA_TOLS = (1e-3, 1e-5, 1e-9)


def _pass_tol(tols: tuple[float, float, float], final: bool, polish: bool) -> float:
    """Loose for passes that only set weights, tight for the answer."""
    if not final:
        return tols[0]
    return tols[1] if polish else tols[2]

# index layout of the lifted vectors
_R = np.arange(9).reshape(3, 3, order="F")  # _R[i, j] = index of R_ij in vec(R)
_T = np.arange(9, 12)
_S = np.arange(12, 15)
_TAU = 15


@dataclass(frozen=True)
class Estimate:
    """A pose estimate with the solver's facts.

    Attributes:
        method: estimator name.
        R: rotation UAV 2 local -> global.
        t_m: translation (m), global frame.
        phi_rad: rotation vector of ``R`` (rad).
        status: solver status of the last SDP.
        eig_ratio: second / first eigenvalue of the last ``X`` (0 = rank one, tight).
        solve_time_s: total wall time of the estimate (s).
        solver_time_s: time inside the SDP solver (s), summed over passes.
        passes: number of SDPs solved.
    """

    method: str
    R: np.ndarray
    t_m: np.ndarray
    phi_rad: np.ndarray
    status: str
    eig_ratio: float
    solve_time_s: float
    solver_time_s: float
    passes: int

    @property
    def tight(self) -> bool:
        """True when the relaxation returned (numerically) a rank-one matrix."""
        return self.eig_ratio < 1e-3


# ---------------------------------------------------------------- constraints
def rotation_constraints(one: int, kind: str = "tight") -> list[Monomials]:
    """Rotation constraints on ``vec(R)`` (indices 0-8) with the homogenising index ``one``."""
    cons: list[Monomials] = []
    for a in range(3):
        for b in range(a, 3):
            cons.append(({(_R[i, a], _R[i, b]): 1.0 for i in range(3)}, float(a == b)))
    if kind == "paper":
        return cons
    for a in range(3):
        for b in range(a, 3):
            cons.append(({(_R[a, j], _R[b, j]): 1.0 for j in range(3)}, float(a == b)))
    for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        for k in range(3):
            i, j = (k + 1) % 3, (k + 2) % 3
            # columns: (c_a x c_b)_k = R_ia R_jb - R_ja R_ib = R_kc
            cons.append(({(_R[i, a], _R[j, b]): 1.0, (_R[j, a], _R[i, b]): -1.0, (_R[k, c], one): -1.0}, 0.0))
            # rows: (r_a x r_b)_k = R_ai R_bj - R_aj R_bi = R_ck
            cons.append(({(_R[a, i], _R[b, j]): 1.0, (_R[a, j], _R[b, i]): -1.0, (_R[c, k], one): -1.0}, 0.0))
    return cons


def toa_lifting_constraints(kind: str = "tight") -> list[Monomials]:
    """Ties of ``t`` (9-11), ``s = R^T t`` (12-14) and ``tau`` (15) in the 17-dim TOA lifting."""
    one = 16
    cons: list[Monomials] = []
    for j in range(3):  # s_j = sum_i R_ij t_i
        terms = {(_R[i, j], _T[i]): -1.0 for i in range(3)}
        terms[(_S[j], one)] = 1.0
        cons.append((terms, 0.0))
    tt = {(_T[i], _T[i]): 1.0 for i in range(3)}
    tt[(_TAU, one)] = -1.0
    cons.append((tt, 0.0))
    if kind == "paper":
        return cons
    for i in range(3):  # t_i = sum_j R_ij s_j
        terms = {(_R[i, j], _S[j]): -1.0 for j in range(3)}
        terms[(_T[i], one)] = 1.0
        cons.append((terms, 0.0))
    ss = {(_S[i], _S[i]): 1.0 for i in range(3)}
    ss[(_TAU, one)] = -1.0
    cons.append((ss, 0.0))
    return cons


def _check_kind(kind: str) -> None:
    if kind not in CONSTRAINT_SETS:
        raise ValueError(f"constraints must be one of {CONSTRAINT_SETS}, got {kind!r}")


#: SDP back ends: the dense interior-point method (default) and Clarabel (the reference).
SOLVERS = ("dense", "clarabel")


def _check_solver(solver: str) -> None:
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")


@cache
def toa_structure(kind: str = "tight", solver: str = "dense") -> DenseSdp | SdpStructure:
    """The cached 17 x 17 TOA SDP for a constraint set.

    ``solver="dense"``: :class:`relloc_ros.solvers.ipm.DenseSdp` (5-6x faster than Clarabel on this
    problem, ``benchmarks/bench_ipm.py``); ``"clarabel"``: :class:`relloc_ros.solvers.sdp.SdpStructure`.
    """
    _check_kind(kind)
    _check_solver(solver)
    one = 16
    cons = rotation_constraints(one, kind) + toa_lifting_constraints(kind)
    cons.append(({(one, one): 1.0}, 1.0))
    return DenseSdp(17, cons) if solver == "dense" else SdpStructure(17, cons)


@cache
def aoa_structure(kind: str = "tight", solver: str = "dense") -> DenseSdp | SdpStructure:
    """The cached 10 x 10 rotation SDP of TOA-AOA (``t`` eliminated) for a constraint set; see :func:`toa_structure`."""
    _check_kind(kind)
    _check_solver(solver)
    one = 9
    cons = rotation_constraints(one, kind)
    cons.append(({(one, one): 1.0}, 1.0))
    if solver == "dense":
        return DenseSdp(10, cons, start=1.0, step_fraction=0.98)
    return SdpStructure(10, cons)


def eliminate_translation(D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reduce the 13 x 13 cost over ``[r; t; 1]`` to 10 x 10 over ``[r; 1]``.

    Returns the reduced cost and ``G`` (3 x 10) with ``t*(r) = G @ [r; 1]``.
    """
    keep = np.r_[0:9, 12]
    Dtt = D[9:12, 9:12]
    Dtz = D[9:12][:, keep]
    G = -np.linalg.solve(Dtt, Dtz)
    Dzz = D[np.ix_(keep, keep)]
    return Dzz + Dtz.T @ G, G


# ------------------------------------------------------------------ scaling
@dataclass(frozen=True)
class ScaledWindow:
    """A window centred (``c1``, ``c2``, m) and divided by its length scale ``length_m``: unitless tracks, ranges."""

    p1: np.ndarray
    p2: np.ndarray
    d: np.ndarray
    c1: np.ndarray
    c2: np.ndarray
    length_m: float

    def pose_m(self, R: np.ndarray, t_scaled: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Undo centring/scaling: ``t = L t' - R c2 + c1``."""
        return R, self.length_m * t_scaled - R @ self.c2 + self.c1


def length_scale_m(p1_m: np.ndarray, p2_m: np.ndarray, d_m: np.ndarray) -> float:
    """The window's length scale: the largest RMS of the ranges and of the centred tracks (m)."""
    q1 = p1_m - p1_m.mean(0)
    q2 = p2_m - p2_m.mean(0)
    return float(max(np.sqrt(np.mean(d_m**2)), np.sqrt(np.mean(np.sum(q1**2, 1))), np.sqrt(np.mean(np.sum(q2**2, 1)))))


def scale_window(w: Window) -> ScaledWindow:
    """Centre both tracks and divide positions and ranges by :func:`length_scale_m`."""
    c1, c2 = w.p1_m.mean(0), w.p2_m.mean(0)
    length = length_scale_m(w.p1_m, w.p2_m, w.d_m)
    return ScaledWindow((w.p1_m - c1) / length, (w.p2_m - c2) / length, w.d_m / length, c1, c2, length)


# --------------------------------------------------------------- data rows
def toa_rows(p1: np.ndarray, p2: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``A`` (N, 16) and ``b`` (N,) of the squared-range model ``A x = b``."""
    n = d.shape[0]
    A = np.zeros((n, 16))
    A[:, :9] = -2.0 * np.einsum("nj,ni->nji", p2, p1).reshape(n, 9)  # (p2 kron p1) in vec order
    A[:, 9:12] = -2.0 * p1
    A[:, 12:15] = 2.0 * p2
    A[:, 15] = 1.0
    b = d**2 - np.sum(p1**2, 1) - np.sum(p2**2, 1)
    return A, b


def aoa_rows(p1: np.ndarray, p2: np.ndarray, d: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Blocks ``A`` (N, 3, 12) and ``b`` (N, 3) of ``R (d u - p2) - t = -p1``."""
    n = d.shape[0]
    w = d[:, None] * u - p2
    A = np.zeros((n, 3, 12))
    for j in range(3):
        A[:, :, 3 * j : 3 * j + 3] = w[:, j, None, None] * np.eye(3)
    A[:, :, 9:12] = -np.eye(3)
    return A, -p1


def _cost_matrix_rows(A: np.ndarray, b: np.ndarray, weights: np.ndarray) -> np.ndarray:
    M = np.hstack([A, -b[:, None]])
    return (M * weights[:, None]).T @ M


def _cost_matrix_blocks(A: np.ndarray, b: np.ndarray, W: np.ndarray) -> np.ndarray:
    M = np.concatenate([A, -b[:, :, None]], axis=2)  # (N, 3, 13)
    WM = (W @ M).reshape(-1, M.shape[2])  # stacked W_n M_n
    return M.reshape(-1, M.shape[2]).T @ WM


def _extract(sol: SdpSolution) -> tuple[np.ndarray, np.ndarray, float]:
    """R (projected onto SO(3)), the entries 9:12 (scaled t for TOA) and the eigenvalue ratio of X."""
    evals, evecs = np.linalg.eigh(sol.X)
    v = evecs[:, -1]
    ratio = float(max(evals[-2], 0.0) / evals[-1]) if evals[-1] > 0 else 1.0
    if abs(v[-1]) > 1e-9:
        x = v / v[-1]
    else:  # degenerate: fall back to the last column
        x = sol.X[:, -1] / max(sol.X[-1, -1], 1e-12)
    R = project_to_so3(x[:9].reshape(3, 3, order="F"))
    return R, x[9:12].copy(), ratio


# ------------------------------------------------------------------ polish
def lift_jacobian(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lifted ``y = [vec R, t, R^T t, |t|^2]`` and dy/d(dtheta, dt) (left perturbation)."""
    y = np.concatenate([R.flatten(order="F"), t, R.T @ t, [t @ t]])
    J = np.zeros((16, 6))
    J[:9, :3] = -hat_batch(R.T).reshape(9, 3)  # column j of R moves by -[R_j]x dtheta
    J[9:12, 3:] = np.eye(3)
    J[12:15, :3] = R.T @ hat_batch(t)
    J[12:15, 3:] = R.T
    J[15, 3:] = 2 * t
    return y, J


#: Gauss-Newton iterations of the polishes (numpy and compiled alike).
POLISH_ITER = 15


def _gauss_newton(residual, R: np.ndarray, t: np.ndarray, iters: int = POLISH_ITER) -> tuple[np.ndarray, np.ndarray]:
    """Damped Gauss-Newton on SO(3) x R^3; ``residual(R, t) -> (r, J)`` with J over (dtheta, dt)."""
    r, J = residual(R, t)
    cost = float(r @ r)
    lam = 1e-9
    for _ in range(iters):
        H = J.T @ J
        g = J.T @ r
        step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
        R_new, t_new = exp_left(step[:3]) @ R, t + step[3:]
        r_new, J_new = residual(R_new, t_new)
        cost_new = float(r_new @ r_new)
        if cost_new <= cost:
            converged = cost - cost_new <= 1e-12 * cost or np.linalg.norm(step) < 1e-9
            R, t, r, J, cost = R_new, t_new, r_new, J_new, cost_new
            lam = max(lam / 10, 1e-12)
            if converged:
                break
        else:
            lam *= 100
            if lam > 1e6:
                break
    return R, t


def polish_toa(
    A: np.ndarray, b: np.ndarray, weights: np.ndarray, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Local minimum of the CWLS cost ``sum w (a^T y(R, t) - b)^2`` near ``(R, t)`` (scaled units).

    ``A`` (N, 16), ``b`` (N,): the lifted rows of :func:`toa_rows`; ``weights`` (N,). Runs the
    compiled twin :func:`relloc_ros.kernels.polish.polish_toa_gn` when numba is installed (same
    iteration, equal to rounding; ~10x faster), else (or when it reports a non-finite input or
    a singular step) the numpy reference :func:`_polish_toa_numpy`.
    """
    sw = np.sqrt(weights)
    if kernels.use_compiled():
        R_c, t_c, ok = polish_toa_gn(
            np.ascontiguousarray(A, float), np.ascontiguousarray(b, float), np.ascontiguousarray(sw, float),
            np.ascontiguousarray(R, float), np.ascontiguousarray(t, float), POLISH_ITER)
        if ok:
            return R_c, t_c
    return _polish_toa_numpy(A, b, sw, R, t)


def _polish_toa_numpy(
    A: np.ndarray, b: np.ndarray, sw: np.ndarray, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`polish_toa` in numpy (the reference): Gauss-Newton on ``sw (A y(R, t) - b)``, ``sw = sqrt(w)``."""

    def residual(R_: np.ndarray, t_: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y, Jy = lift_jacobian(R_, t_)
        return sw * (A @ y - b), (A @ Jy) * sw[:, None]

    return _gauss_newton(residual, R, t)


def polish_aoa(wv: np.ndarray, p1: np.ndarray, W: np.ndarray, R: np.ndarray, t: np.ndarray):
    """Local minimum of ``sum (R w_n - t + p1_n)^T W_n (...)`` with ``w_n = d_n u_n - p2_n``."""
    Lt = np.ascontiguousarray(np.transpose(np.linalg.cholesky(W), (0, 2, 1)))  # r^T W r = |L^T r|^2
    J = np.empty((wv.shape[0], 3, 6))
    J[:, :, 3:] = -Lt  # d/dt of L^T (R w - t + p1)

    def residual(R_: np.ndarray, t_: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Rw = wv @ R_.T
        J[:, :, :3] = Lt @ -hat_batch(Rw)
        return (Lt @ (Rw - t_ + p1)[:, :, None]).ravel(), J.reshape(-1, 6).copy()

    return _gauss_newton(residual, R, t)


# --------------------------------------------------------------- estimators
def toa_weights(
    p1: np.ndarray, p2: np.ndarray, R: np.ndarray, t: np.ndarray, noise: NoiseModel, length_m: float = 1.0
) -> np.ndarray:
    """``W = (B Sigma B)^-1``, ``B = 2 diag(d)``, at the distances of the estimate, scaled to max 1.

    Positions and ``t`` in units of ``length_m`` (1.0: metres).
    """
    dist = np.linalg.norm(p2 @ R.T + t - p1, axis=1)
    dist = np.maximum(dist, 1e-6)
    var = noise.range_var_m2(dist * length_m) / length_m**2
    w = 1.0 / (4.0 * dist**2 * var)
    return w / w.max()


def solve_sdp(
    structure_of, kind: str, solver: str, D: np.ndarray, cached: bool = True, tol: float | None = None,
    precise: bool = True,
) -> SdpSolution:
    """Solve one SDP of ``structure_of(kind, solver)``; if the dense solver fails, solve it with Clarabel.

    ``structure_of`` is :func:`toa_structure` or :func:`aoa_structure`. The dense solver raises
    :class:`relloc_ros.solvers.sdp.SdpError` when its iterates stall (degenerate windows); the answer then
    comes from Clarabel and its ``status`` says so (``"<status> (clarabel fallback)"``).
    """
    try:
        return structure_of(kind, solver).solve(D, cached=cached, tol=tol, precise=precise)
    except SdpError:
        if solver != "dense":
            raise
    sol = structure_of(kind, "clarabel").solve(D, cached=cached, tol=tol, precise=precise)
    return dataclasses.replace(sol, status=f"{sol.status} (clarabel fallback)")


def _solve_toa(
    w: Window, noise: NoiseModel | None, passes: int, kind: str, method: str, cached: bool, polish: bool,
    solver: str = "dense",
) -> Estimate:
    t_start = time.perf_counter()
    validate_window(w, MIN_SAMPLES)
    sc = scale_window(w)
    A, b = toa_rows(sc.p1, sc.p2, sc.d)
    _check_kind(kind)
    _check_solver(solver)
    weights = np.ones(w.n)
    solver_time = 0.0
    R, t = np.eye(3), np.zeros(3)
    for k in range(passes):
        if k > 0:
            weights = toa_weights(sc.p1, sc.p2, R, t, noise or NoiseModel(), sc.length_m)
        tol = _pass_tol(TOA_TOLS, k == passes - 1, polish)
        sol = solve_sdp(toa_structure, kind, solver, _cost_matrix_rows(A, b, weights), cached, tol, not polish)
        solver_time += sol.solve_time_s
        R, t, ratio = _extract(sol)
    if polish:  # on the last pass only: earlier passes only set the weights
        R, t = polish_toa(A, b, weights, R, t)
    R, t_m = sc.pose_m(R, t)
    return Estimate(method, R, t_m, so3_log(R), sol.status, ratio, time.perf_counter() - t_start, solver_time, passes)


def sdr_toa_raw(
    w: Window, constraints: str = "tight", cached: bool = True, polish: bool = True, solver: str = "dense"
) -> Estimate:
    """SDR-TOA-RAW: the TOA SDP with ``W = I``, one pass (the paper's baseline).

    ``polish`` runs Gauss-Newton on the same CWLS cost from the SDR answer (it
    removes the solver's precision floor; ``False`` is the paper's algorithm).
    """
    return _solve_toa(w, None, 1, constraints, "sdr_toa_raw", cached, polish, solver)


def sdr_toa(
    w: Window,
    noise: NoiseModel,
    constraints: str = "tight",
    cached: bool = True,
    polish: bool = True,
    solver: str = "dense",
) -> Estimate:
    """SDR-TOA (Algorithm 1): ``W = I``, then reweighted with distances of the first estimate."""
    return _solve_toa(w, noise, 2, constraints, "sdr_toa", cached, polish, solver)


def aoa_weights(sc_p1: np.ndarray, sc_p2: np.ndarray, u: np.ndarray, R: np.ndarray, t: np.ndarray,
                noise: NoiseModel, length_m: float) -> np.ndarray:
    """``W_n = (R Sigma_n R^T)^-1``, ``Sigma_n = s_d^2 u u^T + d^2 s_q^2 (I - u u^T)`` (scaled units)."""
    dist = np.maximum(np.linalg.norm(sc_p2 @ R.T + t - sc_p1, axis=1), 1e-6)
    var_d = noise.range_var_m2(dist * length_m) / length_m**2
    var_q = np.maximum(noise.bearing_var_rad2(dist * length_m), 1e-12)
    uu = np.einsum("ni,nj->nij", u, u)
    eye = np.eye(3)[None]
    # inverse of s_d^2 uu + d^2 s_q^2 (I - uu) is uu / s_d^2 + (I - uu) / (d^2 s_q^2)
    inv_local = uu / var_d[:, None, None] + (eye - uu) / (dist**2 * var_q)[:, None, None]
    W = R @ inv_local @ R.T
    return W / np.max(np.abs(W))


def sdr_toa_aoa(
    w: Window,
    noise: NoiseModel,
    constraints: str = "tight",
    cached: bool = True,
    polish: bool = True,
    solver: str = "dense",
) -> Estimate:
    """SDR-TOA-AOA (Algorithm 2): ``W_H = I``, then reweighted with the first estimate."""
    t_start = time.perf_counter()
    validate_window(w, MIN_SAMPLES, need_bearings=True)
    sc = scale_window(w)
    u = np.asarray(w.u, float)
    A, b = aoa_rows(sc.p1, sc.p2, sc.d, u)
    _check_kind(constraints)
    _check_solver(solver)
    W = np.broadcast_to(np.eye(3), (w.n, 3, 3))
    solver_time = 0.0
    R, t = np.eye(3), np.zeros(3)
    for k in range(2):
        if k > 0:
            W = aoa_weights(sc.p1, sc.p2, u, R, t, noise, sc.length_m)
        D_red, G = eliminate_translation(_cost_matrix_blocks(A, b, W))
        sol = solve_sdp(aoa_structure, constraints, solver, D_red, cached, _pass_tol(AOA_TOLS, k == 1, polish),
                        not polish)
        solver_time += sol.solve_time_s
        R, _, ratio = _extract(sol)
        t = G @ np.append(R.flatten(order="F"), 1.0)
    if polish:
        R, t = polish_aoa(sc.d[:, None] * u - sc.p2, sc.p1, np.ascontiguousarray(W), R, t)
    R, t_m = sc.pose_m(R, t)
    return Estimate("sdr_toa_aoa", R, t_m, so3_log(R), sol.status, ratio, time.perf_counter() - t_start, solver_time, 2)


METHODS = ("sdr_toa_raw", "sdr_toa", "sdr_toa_aoa")


def estimate(
    method: str,
    w: Window,
    noise: NoiseModel,
    constraints: str = "tight",
    cached: bool = True,
    polish: bool = True,
    solver: str = "dense",
) -> Estimate:
    """Dispatch by method name (one of :data:`METHODS`); see the functions for the options.

    ``solver``: the SDP back end, "dense" (:class:`relloc_ros.solvers.ipm.DenseSdp`) or "clarabel".
    """
    if method == "sdr_toa_raw":
        return sdr_toa_raw(w, constraints, cached, polish, solver)
    if method == "sdr_toa":
        return sdr_toa(w, noise, constraints, cached, polish, solver)
    if method == "sdr_toa_aoa":
        return sdr_toa_aoa(w, noise, constraints, cached, polish, solver)
    raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")



