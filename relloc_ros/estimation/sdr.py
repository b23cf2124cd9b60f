"""The paper's estimators: SDR-TOA-RAW, SDR-TOA (Algorithm 1) and SDR-TOA-AOA (Algorithm 2).

Each solves the lifted SDP of :mod:`relloc_ros.estimation.lifting` once (RAW) or twice (the
second pass reweighted with the first estimate), extracts ``R`` (and ``t``), and by default
polishes the answer by Gauss-Newton on the same cost (removing the SDP solver's precision
floor; ``polish=False`` is the paper's algorithm). Results are in metres.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from relloc_ros import kernels
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import exp_left, hat_batch, so3_log
from relloc_ros.core.types import Window, validate_window
from relloc_ros.estimation.lifting import (
    aoa_rows,
    aoa_structure,
    aoa_weights,
    check_constraint_set,
    check_solver,
    cost_matrix_blocks,
    cost_matrix_rows,
    eliminate_translation,
    extract_solution,
    lift_jacobian,
    scale_window,
    solve_sdp,
    toa_rows,
    toa_structure,
    toa_weights,
)
from relloc_ros.kernels.polish import polish_toa_gn

__all__ = [
    "Estimate",
    "METHODS",
    "SdrOptions",
    "estimate",
    "polish_aoa",
    "polish_toa",
    "sdr_toa",
    "sdr_toa_aoa",
    "sdr_toa_raw",
]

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


@dataclass(frozen=True)
class SdrOptions:
    """How the paper's estimators solve.

    Attributes:
        constraints: the constraint set, ``"tight"`` or ``"paper"`` (see :mod:`relloc_ros.estimation.lifting`).
        cached: reuse the SDP structures' factorisations across windows.
        polish: Gauss-Newton on the same cost from the SDP's answer (``False``: the paper's algorithm).
        solver: the SDP back end, ``"dense"`` (:class:`relloc_ros.solvers.ipm.DenseSdp`) or ``"clarabel"``.

    Raises:
        ValueError: an unknown constraint set or solver.
    """

    constraints: str = "tight"
    cached: bool = True
    polish: bool = True
    solver: str = "dense"

    def __post_init__(self) -> None:
        check_constraint_set(self.constraints)
        check_solver(self.solver)


DEFAULT_OPTIONS = SdrOptions()


def _solve_toa(w: Window, noise: NoiseModel | None, passes: int, method: str, opt: SdrOptions) -> Estimate:
    t_start = time.perf_counter()
    validate_window(w, MIN_SAMPLES)
    sc = scale_window(w)
    A, b = toa_rows(sc.p1, sc.p2, sc.d)
    weights = np.ones(w.n)
    solver_time = 0.0
    R, t = np.eye(3), np.zeros(3)
    for k in range(passes):
        if k > 0:
            weights = toa_weights(sc.p1, sc.p2, R, t, noise or NoiseModel(), sc.length_m)
        tol = _pass_tol(TOA_TOLS, k == passes - 1, opt.polish)
        sol = solve_sdp(toa_structure, opt.constraints, opt.solver, cost_matrix_rows(A, b, weights), opt.cached, tol,
                        not opt.polish)
        solver_time += sol.solve_time_s
        R, t, ratio = extract_solution(sol)
    if opt.polish:  # on the last pass only: earlier passes only set the weights
        R, t = polish_toa(A, b, weights, R, t)
    R, t_m = sc.pose_m(R, t)
    return Estimate(method, R, t_m, so3_log(R), sol.status, ratio, time.perf_counter() - t_start, solver_time, passes)


def sdr_toa_raw(w: Window, options: SdrOptions = DEFAULT_OPTIONS) -> Estimate:
    """SDR-TOA-RAW: the TOA SDP with ``W = I``, one pass (the paper's baseline)."""
    return _solve_toa(w, None, 1, "sdr_toa_raw", options)


def sdr_toa(w: Window, noise: NoiseModel, options: SdrOptions = DEFAULT_OPTIONS) -> Estimate:
    """SDR-TOA (Algorithm 1): ``W = I``, then reweighted with distances of the first estimate."""
    return _solve_toa(w, noise, 2, "sdr_toa", options)


def sdr_toa_aoa(w: Window, noise: NoiseModel, options: SdrOptions = DEFAULT_OPTIONS) -> Estimate:
    """SDR-TOA-AOA (Algorithm 2): ``W_H = I``, then reweighted with the first estimate."""
    t_start = time.perf_counter()
    validate_window(w, MIN_SAMPLES, need_bearings=True)
    sc = scale_window(w)
    u = np.asarray(w.u, float)
    A, b = aoa_rows(sc.p1, sc.p2, sc.d, u)
    W = np.broadcast_to(np.eye(3), (w.n, 3, 3))
    solver_time = 0.0
    R, t = np.eye(3), np.zeros(3)
    for k in range(2):
        if k > 0:
            W = aoa_weights(sc.p1, sc.p2, u, R, t, noise, sc.length_m)
        D_red, G = eliminate_translation(cost_matrix_blocks(A, b, W))
        sol = solve_sdp(aoa_structure, options.constraints, options.solver, D_red, options.cached,
                        _pass_tol(AOA_TOLS, k == 1, options.polish), not options.polish)
        solver_time += sol.solve_time_s
        R, _, ratio = extract_solution(sol)
        t = G @ np.append(R.flatten(order="F"), 1.0)
    if options.polish:
        R, t = polish_aoa(sc.d[:, None] * u - sc.p2, sc.p1, np.ascontiguousarray(W), R, t)
    R, t_m = sc.pose_m(R, t)
    return Estimate("sdr_toa_aoa", R, t_m, so3_log(R), sol.status, ratio, time.perf_counter() - t_start, solver_time, 2)


METHODS = ("sdr_toa_raw", "sdr_toa", "sdr_toa_aoa")


def estimate(method: str, w: Window, noise: NoiseModel, constraints: str = "tight", cached: bool = True,
             polish: bool = True, solver: str = "dense") -> Estimate:
    """Dispatch by method name (one of :data:`METHODS`); the keywords are those of :class:`SdrOptions`."""
    options = SdrOptions(constraints, cached, polish, solver)
    if method == "sdr_toa_raw":
        return sdr_toa_raw(w, options)
    if method == "sdr_toa":
        return sdr_toa(w, noise, options)
    if method == "sdr_toa_aoa":
        return sdr_toa_aoa(w, noise, options)
    raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
