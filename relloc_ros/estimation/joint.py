"""Joint TOA+AOA: squared-range rows beside the angular part of the AOA rows, each noise counted once.

Lifted ``y = [vec R; t; s = R^T t; tau = |t|^2; 1]`` (17, the TOA lifting of
``relloc_ros.estimation.sdr``). Per sample:

* the squared-range row of SDR-TOA, ``a_n^T y = d_n^2 - |p1_n|^2 - |p2_n|^2``,
  residual ``-2 d_n dd_n`` (variance ``4 d^2 s_d^2``): it carries the range noise;
* the angular rows ``u_n x (s - R^T p1_n + p2_n) = 0``: ``s - R^T p1 + p2`` is
  UAV 1 -> UAV 2 in UAV 2's axes (``d0 u0``), so the residual is
  ``-d0 P(u0) dq`` (covariance ``d^2 s_q^2 (I - u u^T)``, rank 2) and carries only
  the bearing noise. No radial bias (unlike the AOA rows ``d_n u_n``).

The constrained weighted least squares (CWLS) is solved by a fast certifiable
path: a linear start (unconstrained least squares of the AOA rows, projected
onto SO(3)), Gauss-Newton on the CWLS cost over SO(3) x R^3, and the Lagrangian
dual certificate (:func:`relloc_ros.estimation.ambiguity.dual_certificate`); only when the
certificate fails is the 17 x 17 SDP solved (:func:`relloc_ros.estimation.lifting.toa_structure`). Weights
use the measured ranges (one pass); bearings noisier than
``refine.BEARING_STD_LIMIT_RAD`` are left out, as in the likelihood. The result then goes to the ML refinement.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import cache

import numpy as np

from relloc_ros import kernels
from relloc_ros.core.likelihood import BEARING_STD_LIMIT_RAD
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import exp_left, hat_batch, hat_rows, log_of_rotation, project_to_so3, so3_log
from relloc_ros.core.types import Window, validate_window
from relloc_ros.estimation import lifting
from relloc_ros.estimation.ambiguity import (
    CERT_ITER,
    CERT_RES_TOL,
    CERT_TOL,
    Certificate,
    certify,
    rotation_constraint_matrices,
    stack_constraints,
    toa_lifting_constraint_matrices,
)
from relloc_ros.estimation.sdr import Estimate
from relloc_ros.kernels.certified import certified_aoa
from relloc_ros.kernels.polish import polish_cwls

__all__ = ["JointCwls", "joint_cwls", "linear_aoa_start", "lift", "lift_aoa", "CertifiedSdr", "certified_sdr",
           "JOINT_METHOD"]

JOINT_METHOD = "joint_toa_aoa"
MIN_SAMPLES = 6


@cache
def _constraint_stack() -> np.ndarray:
    """The TOA lifting's constraints (17 x 17), stacked with the homogeniser, for :func:`certify`."""
    rot, _ = rotation_constraint_matrices(17, 16)
    lif, _ = toa_lifting_constraint_matrices()
    return stack_constraints(rot + lif)


def lift(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``y = [vec R (column-major); t; R^T t; |t|^2; 1]`` (17)."""
    return np.concatenate([R.flatten(order="F"), t, R.T @ t, [t @ t, 1.0]])


def _lift_jacobian(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """d y / d(dtheta, dt) for the left perturbation ``R <- exp([dtheta]x) R`` (17, 6; the last row is 0)."""
    J = np.zeros((17, 6))
    J[:16] = lifting.lift_jacobian(R, t)[1]
    return J


def lift_aoa(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``y = [vec R (column-major); t; 1]`` (13), the SDR-TOA-AOA lifting."""
    return np.concatenate([R.flatten(order="F"), t, [1.0]])


def _lift_jacobian_aoa(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    J = np.zeros((13, 6))
    J[:12] = _lift_jacobian(R, t)[:12]
    return J


def _rotation_jacobian(R: np.ndarray) -> np.ndarray:
    """d [vec R; 1] / d dtheta for the left perturbation (10, 3; the last row is 0): column j moves by ``-[R_j]x``."""
    J = np.zeros((10, 3))
    J[:9] = -hat_batch(R.T).reshape(9, 3)
    return J


@dataclass(frozen=True)
class _Problem:
    D: np.ndarray  # cost matrix (scaled units), y^T D y
    L: np.ndarray  # factor with D = L^T L (rows of weighted residuals)
    c1: np.ndarray
    c2: np.ndarray
    length_m: float
    size: int = 17  # 17: TOA lifting, 13: TOA-AOA lifting, 10: TOA-AOA with t eliminated
    G: np.ndarray | None = None  # size 10: t*(R) = G [vec R; 1] (scaled units)

    def lift(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        if self.size == 10:
            return np.append(R.flatten(order="F"), 1.0)
        return lift(R, t) if self.size == 17 else lift_aoa(R, t)

    def jac(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        if self.size == 10:
            return _rotation_jacobian(R)
        return _lift_jacobian(R, t) if self.size == 17 else _lift_jacobian_aoa(R, t)

    def pose_m(self, R: np.ndarray, t_scaled: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.G is not None:
            t_scaled = self.G @ np.append(R.flatten(order="F"), 1.0)
        return R, self.length_m * t_scaled - R @ self.c2 + self.c1

    def scaled_t(self, R: np.ndarray, t_m: np.ndarray) -> np.ndarray:
        return (t_m + R @ self.c2 - self.c1) / self.length_m


def _angular_rows(p1: np.ndarray, p2: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(N, 3, 17) rows ``H_n`` with ``H_n y = s - R^T p1_n + p2_n``."""
    n = p1.shape[0]
    H = np.zeros((n, 3, 17))
    for j in range(3):
        H[:, j, 3 * j : 3 * j + 3] = -p1
    H[:, :, 12:15] = np.eye(3)
    H[:, :, 16] = p2
    return H


def _problem(w: Window, noise: NoiseModel) -> _Problem:
    """The joint CWLS (17 x 17) in the scaled units of :func:`relloc_ros.estimation.lifting.scale_window`."""
    sc = lifting.scale_window(w)
    p1, p2, d, L_m = sc.p1, sc.p2, sc.d, sc.length_m
    u = np.asarray(w.u, float)
    var_d = noise.range_var_m2(w.d_m) / L_m**2
    var_q = np.maximum(noise.bearing_var_rad2(w.d_m), 1e-300)
    rows_toa = _toa_base_rows(sc) / np.sqrt(4.0 * d**2 * var_d)[:, None]
    H = _angular_rows(p1, p2, u)
    # |u x h|^2 = h^T [u]x^T [u]x h: the rows [u]x H / (d s_q) carry exactly the tangent residual
    keep = noise.bearing_std_rad(w.d_m) <= BEARING_STD_LIMIT_RAD  # as in the likelihood
    rows_ang = (hat_rows(u) @ H)[keep] / (d * np.sqrt(var_q))[keep, None, None]
    Lrows = np.vstack([rows_toa, rows_ang.reshape(-1, 17)])
    scale = float(np.max(np.abs(Lrows))) or 1.0
    Lrows = Lrows / scale
    return _Problem(Lrows.T @ Lrows, Lrows, sc.c1, sc.c2, L_m)


def linear_aoa_start(w: Window) -> tuple[np.ndarray, np.ndarray]:
    """Unconstrained least squares of ``R (d u - p2) - t = -p1`` (12 unknowns), ``R`` projected onto SO(3).

    Returns ``(R, t_m)``; ``t`` is re-solved for the projected ``R``.
    """
    c1, c2 = w.p1_m.mean(0), w.p2_m.mean(0)
    wv = w.d_m[:, None] * np.asarray(w.u, float) - (w.p2_m - c2)
    q1 = w.p1_m - c1
    # with T = t + R c2 - c1: R wv_n = T - q1_n; after removing the means, R wc_n = -qc_n
    wc = wv - wv.mean(0)
    Mt, *_ = np.linalg.lstsq(wc, -(q1 - q1.mean(0)), rcond=None)
    R = project_to_so3(Mt.T)
    t = np.mean(q1 + wv @ R.T, axis=0) - R @ c2 + c1
    return R, t


_EYE3 = np.eye(3)
#: Most Riemannian Newton steps of a CWLS polish (:func:`_polish`).
CWLS_POLISH_ITER = 30


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _curvature(R: np.ndarray, t: np.ndarray, z: np.ndarray) -> np.ndarray:
    """``sum_k z_k d^2 y_k`` over ``(dtheta, dt)`` (6 x 6), ``1/2 p^T H p`` convention.

    From ``exp([d]x) c = c + d x c + 1/2 d x (d x c)``: a column ``c`` paired with ``g``
    gives ``sym(g c^T) - (g.c) I``; ``s = R^T exp(-[d]x) (t + dt)`` adds the same form
    with ``h = R g_s`` and ``t``, plus the cross term ``-dt^T [h]x d``; ``tau`` adds ``2 z_tau I``.
    """
    G = z[:9].reshape(3, 3, order="F")  # column j pairs with R[:, j]
    A = G @ R.T  # sum_j g_j c_j^T
    H = np.zeros((6, 6) if z.shape[0] != 10 else (3, 3))
    H[:3, :3] = 0.5 * (A + A.T) - np.trace(A) * _EYE3
    if z.shape[0] == 17:
        h = R @ z[12:15]
        B = np.outer(h, t)
        H[:3, :3] += 0.5 * (B + B.T) - (h @ t) * _EYE3
        K = _skew(h)
        H[3:, :3] -= K
        H[:3, 3:] += K
        H[3:, 3:] += 2.0 * z[15] * _EYE3
    return H


def _polish(prob: _Problem, R: np.ndarray, t: np.ndarray, iters: int = CWLS_POLISH_ITER
            ) -> tuple[np.ndarray, np.ndarray, float]:
    """Riemannian Newton (Gauss-Newton + LM fallback) on ``y(R, t)^T D y(R, t)`` over SO(3) x R^3.

    Over SO(3) alone for the reduced problem (``size`` 10, ``t`` eliminated).

    Stops when the step is below 1e-10 (rad / scaled length): the first-order
    conditions then hold to the precision the certificate needs. Sizes 17 and 10 run the
    compiled twin :func:`relloc_ros.kernels.polish.polish_cwls` when numba is installed (equal to
    rounding: ~1e-8 in the pose; 0.14 vs 2.6 ms for size 17, 35 vs 350 us for size 10, means
    over s2-s4 windows), else :func:`_polish_numpy`.
    """
    if prob.size in (17, 10) and kernels.use_compiled():
        c = np.ascontiguousarray
        R_c, t_c, cost = polish_cwls(c(prob.D, dtype=float), c(R, dtype=float), c(t, dtype=float),
                                            prob.size, iters)
        return R_c, t_c, float(cost)
    return _polish_numpy(prob, R, t, iters)


def _polish_numpy(
    prob: _Problem, R: np.ndarray, t: np.ndarray, iters: int = CWLS_POLISH_ITER
) -> tuple[np.ndarray, np.ndarray, float]:
    """:func:`_polish` in numpy (the reference, and every size without numba)."""
    y = prob.lift(R, t)
    cost = float(y @ prob.D @ y)
    lam = 0.0
    for _ in range(iters):
        J = prob.jac(R, t)
        z = prob.D @ y
        g = J.T @ z
        H = J.T @ prob.D @ J + _curvature(R, t, z)
        Hgn = J.T @ prob.D @ J
        base = H if lam == 0.0 else Hgn + lam * np.diag(np.diag(Hgn) + 1e-15)
        try:
            step = -np.linalg.solve(base, g)
        except np.linalg.LinAlgError:
            lam = 1e-9
            continue
        size = float(np.linalg.norm(step))
        if size < 1e-10:
            break
        R_new, t_new = exp_left(step[:3]) @ R, (t + step[3:] if step.shape[0] == 6 else t)
        y_new = prob.lift(R_new, t_new)
        cost_new = float(y_new @ prob.D @ y_new)
        if cost_new <= cost * (1 + 1e-12):
            R, t, y, cost = R_new, t_new, y_new, cost_new
            if lam == 0.0 and size < 1e-7:
                break  # a Newton step this small leaves an error ~ size^2
            lam = 0.0 if lam < 1e-6 else lam / 10
        else:
            lam = max(lam * 100, 1e-9)
            if lam > 1e6:
                break
    return R, t, cost


@dataclass(frozen=True)
class JointCwls:
    """The joint CWLS answer with its certificate and which path produced it."""

    estimate: Estimate
    certificate: Certificate
    path: str  # "certified" (fast path) or "sdp"


def joint_cwls(w: Window, noise: NoiseModel, force_sdp: bool = False) -> JointCwls:
    """Solve the joint TOA+AOA CWLS (fast certified path, SDP fallback).

    Raises:
        WindowError: invalid window or no bearings.
        ValueError: ``noise.eta == 0`` (bearings without information).
    """
    t0 = time.perf_counter()
    validate_window(w, MIN_SAMPLES, need_bearings=True)
    if noise.eta <= 0:
        raise ValueError(f"the joint TOA+AOA method needs eta > 0, got {noise.eta}")
    prob = _problem(w, noise)
    if not force_sdp:
        R0, t0_m = linear_aoa_start(w)
        R, t, _ = _polish(prob, R0, prob.scaled_t(R0, t0_m))
        cert = certify(prob.D, lift(R, t), _constraint_stack())
        if cert.certified:
            R_m, t_m = prob.pose_m(R, t)
            e = Estimate(JOINT_METHOD, R_m, t_m, so3_log(R_m), "certified", 0.0, time.perf_counter() - t0, 0.0, 0)
            return JointCwls(e, cert, "certified")
    sol = lifting.solve_sdp(lifting.toa_structure, "tight", "dense", prob.D)
    evals, evecs = np.linalg.eigh(sol.X)
    v = evecs[:, -1]
    ratio = float(max(evals[-2], 0.0) / evals[-1]) if evals[-1] > 0 else 1.0
    x = v / v[-1] if abs(v[-1]) > 1e-9 else sol.X[:, -1] / max(sol.X[-1, -1], 1e-12)
    R = project_to_so3(x[:9].reshape(3, 3, order="F"))
    R, t, _ = _polish(prob, R, x[9:12].copy())
    R_m, t_m = prob.pose_m(R, t)
    cert = Certificate("eig_ratio", ratio < 1e-3, float("nan"), ratio, float("nan"))
    e = Estimate(JOINT_METHOD, R_m, t_m, so3_log(R_m), sol.status, ratio, time.perf_counter() - t0, sol.solve_time_s, 1)
    return JointCwls(e, cert, "sdp")


# ------------------------------------------------ the paper's CWLS, fast path
@cache
def _rotation_stack() -> np.ndarray:
    """The rotation constraints on ``[vec R; 1]`` (10 x 10), stacked with the homogeniser."""
    rot, _ = rotation_constraint_matrices(10, 9)
    return stack_constraints(rot)


def _toa_base_rows(sc: lifting.ScaledWindow) -> np.ndarray:
    """Rows ``[A, -b]`` (N, 17) of the squared-range model in scaled units."""
    A, b = lifting.toa_rows(sc.p1, sc.p2, sc.d)
    return np.hstack([A, -b[:, None]])


def _toa_problem(sc: lifting.ScaledWindow, base: np.ndarray, weights: np.ndarray) -> _Problem:
    """The SDR-TOA CWLS (17 x 17) with the pass weights."""
    rows = base * np.sqrt(weights / np.max(weights))[:, None]
    rows = rows / (float(np.max(np.abs(rows))) or 1.0)
    return _Problem(rows.T @ rows, rows, sc.c1, sc.c2, sc.length_m, 17)


def _aoa_base_rows(sc: lifting.ScaledWindow, u: np.ndarray) -> np.ndarray:
    """Blocks ``[A, -b]`` (N, 3, 13) of ``R (d u - p2) - t = -p1`` in scaled units."""
    A, b = lifting.aoa_rows(sc.p1, sc.p2, sc.d, u)
    return np.concatenate([A, -b[:, :, None]], axis=2)


def _aoa_problem(sc: lifting.ScaledWindow, base: np.ndarray, W: np.ndarray | None) -> _Problem:
    """The SDR-TOA-AOA CWLS with ``t`` eliminated: 10 x 10 over ``[vec R; 1]`` (the SDP's reduction).

    ``W`` (N, 3, 3) are the pass weights; ``None`` is ``W = I``.
    """
    if W is None:
        rows = base.reshape(-1, 13)
    else:
        Lc = np.linalg.cholesky(W)  # W = Lc Lc^T: r^T W r = |Lc^T r|^2
        rows = (np.transpose(Lc, (0, 2, 1)) @ base).reshape(-1, 13)
    rows = rows / (float(np.max(np.abs(rows))) or 1.0)
    D_red, G = lifting.eliminate_translation(rows.T @ rows)
    return _Problem(D_red, rows, sc.c1, sc.c2, sc.length_m, 10, G)


@dataclass(frozen=True)
class CertifiedSdr:
    """Result of the certified fast path for SDR-TOA(-RAW) / SDR-TOA-AOA; ``None`` fields when it failed."""

    estimate: Estimate | None
    certificate: Certificate


def certified_sdr(
    method: str, w: Window, noise: NoiseModel, start: tuple[np.ndarray, np.ndarray] | None = None,
) -> CertifiedSdr:
    """The paper's CWLS answer of ``method`` without an SDP, when a dual certificate proves it global.

    Each pass (``W = I``, then reweighted at the estimate; one pass for ``sdr_toa_raw``)
    is polished from the previous answer (first pass: ``start``, or for TOA-AOA the
    linear AOA start) and certified. A certified pass equals the SDR answer of a
    tight relaxation. Returns ``estimate=None`` as soon as one pass is not certified.
    """
    t0 = time.perf_counter()
    aoa = method == "sdr_toa_aoa"
    validate_window(w, MIN_SAMPLES, need_bearings=aoa)
    if aoa and start is None and kernels.use_compiled():
        return _certified_aoa_compiled(w, noise, t0)
    if start is None:
        if not aoa:
            raise ValueError("certified_sdr for TOA methods needs a start pose")
        start = linear_aoa_start(w)
    R_m, t_m = start
    passes = 1 if method == "sdr_toa_raw" else 2
    cert = Certificate("none", False)
    sc = lifting.scale_window(w)
    u = np.asarray(w.u, float) if aoa else None
    base = _aoa_base_rows(sc, u) if aoa else _toa_base_rows(sc)
    for k in range(passes):
        if aoa:
            W = None if k == 0 else lifting.aoa_weights(w.p1_m, w.p2_m, u, R_m, t_m, noise, 1.0)
            prob, Cs = _aoa_problem(sc, base, W), _rotation_stack()
        else:
            wts = np.ones(w.n) if k == 0 else lifting.toa_weights(w.p1_m, w.p2_m, R_m, t_m, noise)
            prob, Cs = _toa_problem(sc, base, wts), _constraint_stack()
        R, t, _ = _polish(prob, R_m, prob.scaled_t(R_m, t_m))
        cert = certify(prob.D, prob.lift(R, t), Cs)
        if not cert.certified:
            return CertifiedSdr(None, cert)
        R_m, t_m = prob.pose_m(R, t)
    e = Estimate(method, R_m, t_m, so3_log(R_m), "certified", 0.0, time.perf_counter() - t0, 0.0, 0)
    return CertifiedSdr(e, cert)


def _certified_aoa_compiled(w: Window, noise: NoiseModel, t0: float) -> CertifiedSdr:
    """:func:`certified_sdr` of ``sdr_toa_aoa`` from the linear AOA start in one compiled call
    (:func:`relloc_ros.kernels.certified.certified_aoa`)."""
    c = np.ascontiguousarray
    R_m, t_m, ok, min_rel, res = certified_aoa(
        c(w.p1_m, dtype=float), c(w.p2_m, dtype=float), c(w.d_m, dtype=float), c(w.u, dtype=float),
        float(noise.kappa_m2), float(noise.mu), float(noise.d_ref_m), float(noise.eta**2), _rotation_stack(),
        CERT_TOL, CERT_RES_TOL, CERT_ITER, CWLS_POLISH_ITER)
    cert = Certificate("dual", bool(ok), float(min_rel), float("nan"), float(res))
    if not ok:
        return CertifiedSdr(None, cert)
    e = Estimate("sdr_toa_aoa", R_m, t_m, log_of_rotation(R_m), "certified", 0.0, time.perf_counter() - t0, 0.0, 0)
    return CertifiedSdr(e, cert)
