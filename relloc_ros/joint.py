"""Joint TOA+AOA: squared-range rows beside the angular part of the AOA rows, each noise counted once.

Lifted ``y = [vec R; t; s = R^T t; tau = |t|^2; 1]`` (17, the TOA lifting of
``relloc_ros.sdr``). Per sample:

* the squared-range row of SDR-TOA, ``a_n^T y = d_n^2 - |p1_n|^2 - |p2_n|^2``,
  residual ``-2 d_n dd_n`` (variance ``4 d^2 s_d^2``): it carries the range noise;
* the angular rows ``u_n x (s - R^T p1_n + p2_n) = 0``: ``s - R^T p1 + p2`` is
  UAV 1 -> UAV 2 in UAV 2's axes (``d0 u0``), so the residual is
  ``-d0 P(u0) dq`` (covariance ``d^2 s_q^2 (I - u u^T)``, rank 2) and carries only
  the bearing noise. No radial bias (unlike the AOA rows ``d_n u_n``).

The constrained weighted least squares (CWLS) is solved by a fast certifiable
path: a linear start (unconstrained least squares of the AOA rows, projected
onto SO(3)), Gauss-Newton on the CWLS cost over SO(3) x R^3, and the Lagrangian
dual certificate (:func:`relloc_ros.ambiguity.dual_certificate`); only when the
certificate fails is the 17 x 17 SDP solved (``sdr.toa_structure``). Weights
use the measured ranges (one pass). The result then goes to the ML refinement.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import cache

import numpy as np

from .ambiguity import (
    Certificate,
    dual_certificate,
    length_scale_m,
    rotation_constraint_matrices,
    toa_lifting_constraint_matrices,
)
from .geometry import project_to_so3, so3_log
from .noise import NoiseModel
from .refine import exp_left, hat_rows
from .scenario import Window, validate_window
from .sdr import Estimate, toa_rows, toa_structure

__all__ = ["JointCwls", "joint_cwls", "linear_aoa_start", "lift", "JOINT_METHOD"]

JOINT_METHOD = "joint_toa_aoa"
MIN_SAMPLES = 6


@cache
def _constraint_mats() -> tuple[np.ndarray, ...]:
    rot, _ = rotation_constraint_matrices(17, 16)
    lif, _ = toa_lifting_constraint_matrices()
    return tuple(rot + lif)


def lift(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``y = [vec R (column-major); t; R^T t; |t|^2; 1]`` (17)."""
    return np.concatenate([R.flatten(order="F"), t, R.T @ t, [t @ t, 1.0]])


def _lift_jacobian(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """d y / d(dtheta, dt) for the left perturbation ``R <- exp([dtheta]x) R`` (17, 6)."""
    J = np.zeros((17, 6))
    for j in range(3):
        J[3 * j : 3 * j + 3, :3] = -hat_rows(R[:, j][None])[0]
    J[9:12, 3:] = np.eye(3)
    J[12:15, :3] = R.T @ hat_rows(t[None])[0]
    J[12:15, 3:] = R.T
    J[15, 3:] = 2.0 * t
    return J


@dataclass(frozen=True)
class _Problem:
    D: np.ndarray  # 17 x 17 cost matrix (scaled units), y^T D y
    L: np.ndarray  # factor with D = L^T L (rows of weighted residuals)
    c1: np.ndarray
    c2: np.ndarray
    length_m: float

    def pose_m(self, R: np.ndarray, t_scaled: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
    L_m = length_scale_m(w.p1_m, w.p2_m, w.d_m)
    c1, c2 = w.p1_m.mean(0), w.p2_m.mean(0)
    p1, p2, d = (w.p1_m - c1) / L_m, (w.p2_m - c2) / L_m, w.d_m / L_m
    u = np.asarray(w.u, float)
    A, b = toa_rows(p1, p2, d)
    var_d = noise.range_var_m2(w.d_m) / L_m**2
    var_q = np.maximum(noise.bearing_var_rad2(w.d_m), 1e-300)
    rows_toa = np.hstack([A, -b[:, None]]) / np.sqrt(4.0 * d**2 * var_d)[:, None]
    H = _angular_rows(p1, p2, u)
    # |u x h|^2 = h^T [u]x^T [u]x h: the rows [u]x H / (d s_q) carry exactly the tangent residual
    rows_ang = (hat_rows(u) @ H) / (d * np.sqrt(var_q))[:, None, None]
    Lrows = np.vstack([rows_toa, rows_ang.reshape(-1, 17)])
    scale = float(np.max(np.abs(Lrows))) or 1.0
    Lrows = Lrows / scale
    return _Problem(Lrows.T @ Lrows, Lrows, c1, c2, L_m)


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


def _polish(prob: _Problem, R: np.ndarray, t: np.ndarray, iters: int = 30) -> tuple[np.ndarray, np.ndarray, float]:
    """Gauss-Newton (damped) on ``|L y(R, t)|^2`` over SO(3) x R^3 (scaled units)."""
    r = prob.L @ lift(R, t)
    cost = float(r @ r)
    lam = 1e-9
    for _ in range(iters):
        J = prob.L @ _lift_jacobian(R, t)
        H = J.T @ J
        g = J.T @ r
        step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-15), g)
        R_new, t_new = exp_left(step[:3]) @ R, t + step[3:]
        r_new = prob.L @ lift(R_new, t_new)
        cost_new = float(r_new @ r_new)
        if cost_new <= cost:
            done = cost - cost_new <= 1e-14 * max(cost, 1e-300)
            R, t, r, cost = R_new, t_new, r_new, cost_new
            lam = max(lam / 10, 1e-12)
            if done or np.linalg.norm(step) < 1e-10:
                break
        else:
            lam *= 100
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
    mats = list(_constraint_mats())
    if not force_sdp:
        R0, t0_m = linear_aoa_start(w)
        R, t, _ = _polish(prob, R0, prob.scaled_t(R0, t0_m))
        cert = dual_certificate(prob.D, lift(R, t), mats)
        if cert.certified:
            R_m, t_m = prob.pose_m(R, t)
            e = Estimate(JOINT_METHOD, R_m, t_m, so3_log(R_m), "certified", 0.0, time.perf_counter() - t0, 0.0, 0)
            return JointCwls(e, cert, "certified")
    sol = toa_structure("tight").solve(prob.D)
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
