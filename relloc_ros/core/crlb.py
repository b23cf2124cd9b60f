"""Fisher information and the CRLB of the relative pose (TOA and TOA-AOA).

Parameters ``eps = [phi; t]`` with ``R = exp([phi]x)`` (the paper's). The
information is Slepian-Bangs for a Gaussian whose variance depends on the
parameters: ``J^T Sigma^-1 J + 1/2 tr(Sigma^-1 dSigma Sigma^-1 dSigma)``.
Bearings are isotropic on the tangent plane of the sphere (covariance
``sigma_q^2 (I - u u^T)``, rank 2): they are counted through the two tangent
directions only.

Besides ``phi``, the bound is given for the left perturbation used in ROS
covariances: ``R = exp([dtheta]x) R_hat``, i.e. small rotations about the
global frame's X, Y, Z axes; ``dtheta = J_l(phi) dphi``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relloc_ros.core.measurement import bearing_jacobian, range_jacobian
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import hat
from relloc_ros.core.types import Pose

__all__ = ["Crlb", "crlb", "fisher_information", "left_jacobian", "measurement_jacobians"]


def left_jacobian(phi_rad: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3): ``exp(phi + dphi) = exp([J_l dphi]x) exp(phi)``."""
    phi = np.asarray(phi_rad, float)
    th = float(np.linalg.norm(phi))
    K = hat(phi)
    if th < 1e-6:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    return np.eye(3) + (1 - np.cos(th)) / th**2 * K + (th - np.sin(th)) / th**3 * K @ K


def measurement_jacobians(pose: Pose, p1_m: np.ndarray, p2_m: np.ndarray) -> tuple[np.ndarray, ...]:
    """True ranges, bearings and their Jacobians w.r.t. ``(dtheta, t)`` (left perturbation).

    Returns:
        d (N,), u (N, 3), Jd (N, 6), Ju (N, 3, 6).
    """
    Rp2 = p2_m @ pose.R.T
    g = Rp2 + pose.t_m - p1_m
    d = np.linalg.norm(g, axis=1)
    gh = g / d[:, None]
    Jd = range_jacobian(Rp2, gh)
    Ju = np.einsum("ji,njk->nik", pose.R, bearing_jacobian(Rp2, gh, d))  # R^T (R du0 / dparam)
    u = gh @ pose.R
    return d, u, Jd, Ju


def fisher_information(
    pose: Pose, p1_m: np.ndarray, p2_m: np.ndarray, noise: NoiseModel, with_bearings: bool = False, param: str = "phi"
) -> np.ndarray:
    """6 x 6 Fisher information over ``(phi, t)`` (``param="phi"``) or ``(dtheta, t)`` (``"left"``)."""
    if param not in ("phi", "left"):
        raise ValueError(f"param must be 'phi' or 'left', got {param!r}")
    d, u, Jd, Ju = measurement_jacobians(pose, p1_m, p2_m)
    var_d = noise.range_var_m2(d)
    dvar_d = noise.range_var_deriv(d)
    # range: mean term and variance-dependence term 1/2 (dvar / var)^2
    w = 1.0 / var_d + 0.5 * (dvar_d / var_d) ** 2
    F = (Jd * w[:, None]).T @ Jd
    if with_bearings:
        var_q = noise.bearing_var_rad2(d)
        if np.any(var_q <= 0):
            raise ValueError("bearing noise must be > 0 for the TOA-AOA bound (eta > 0)")
        P = np.eye(3)[None] - np.einsum("ni,nj->nij", u, u)
        F += np.einsum("nia,nij,njb->ab", Ju, P / var_q[:, None, None], Ju)
        # two tangent directions, each with variance var_q(d): 2 * 1/2 (dvar_q / var_q)^2
        rel = dvar_d / var_d  # var_q = eta^2 var_d, so the relative derivative is the same
        F += (Jd * (rel**2)[:, None]).T @ Jd
    if param == "phi":
        T = np.eye(6)
        T[:3, :3] = left_jacobian(pose.phi_rad)
        F = T.T @ F @ T
    return 0.5 * (F + F.T)


@dataclass(frozen=True)
class Crlb:
    """The bound at a pose.

    Attributes:
        fisher: Fisher information over (phi, t).
        cov: its inverse (inf where rank-deficient), (phi rad, t m).
        cov_left: the bound over (dtheta about global X Y Z, t).
        rank: numerical rank of ``fisher`` (relative tol 1e-10).
        cond: condition number of ``fisher``.
    """

    fisher: np.ndarray
    cov: np.ndarray
    cov_left: np.ndarray
    rank: int
    cond: float

    @property
    def rmse_phi_rad(self) -> float:
        """sqrt(trace) of the rotation block: the RMSE bound of ``|phi_hat - phi|``."""
        return float(np.sqrt(np.trace(self.cov[:3, :3])))

    @property
    def rmse_t_m(self) -> float:
        """sqrt(trace) of the translation block: the RMSE bound of ``|t_hat - t|`` (m)."""
        return float(np.sqrt(np.trace(self.cov[3:, 3:])))

    @property
    def observable(self) -> bool:
        """Full rank and condition below 1e12."""
        return self.rank == 6 and self.cond < 1e12


def _inverse(F: np.ndarray, full_rank: bool) -> np.ndarray:
    if not full_rank:
        return np.full((6, 6), np.inf)
    return np.linalg.inv(F)


def crlb(pose: Pose, p1_m: np.ndarray, p2_m: np.ndarray, noise: NoiseModel, with_bearings: bool = False) -> Crlb:
    """The CRLB of ``(phi, t)`` for TOA (``with_bearings=False``) or TOA-AOA."""
    F = fisher_information(pose, p1_m, p2_m, noise, with_bearings, "phi")
    Fl = fisher_information(pose, p1_m, p2_m, noise, with_bearings, "left")
    ev = np.linalg.eigvalsh(F)
    rank = int(np.sum(ev > 1e-10 * ev[-1])) if ev[-1] > 0 else 0
    cond = float(ev[-1] / ev[0]) if ev[0] > 0 else float("inf")
    full = rank == 6
    return Crlb(F, _inverse(F, full), _inverse(Fl, full), rank, cond)
