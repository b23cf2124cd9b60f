"""Maximum-likelihood refinement of the relative pose on SO(3) x R^3.

The exact negative log-likelihood (NLL) of one window, up to constants, with
``g_n = R p2_n + t - p1_n``, the true distance ``r_n = |g_n|`` and the true
bearing ``u0_n = R^T g_n / r_n``:

* ranges: ``sum (d_n - r_n)^2 / (2 v(r_n)) + 1/2 log v(r_n)`` with the
  distance-dependent variance ``v(r) = kappa (r / d_ref)^mu`` of the *true*
  distance, i.e. the exact Gaussian NLL including its log-variance term (no
  IRLS): with ``mu != 0`` the minimiser is the exact ML estimate;
* bearings (``u = exp([dq]x) u0``, ``dq ~ N(0, s_q^2 I)``): the residual on the
  tangent plane of the sphere at ``u0``, ``c_n = u0_n x u_n`` (``|c| = sin`` of
  the angle between them, ``c = P(u0) dq`` to first order), Gaussian with
  covariance ``s_q^2 (I - u0 u0^T)`` (rank 2): ``sum |c_n|^2 / (2 s_q^2(r_n)) + log s_q^2(r_n)``.

Bearings with ``s_q`` above :data:`BEARING_STD_LIMIT_RAD` (at the measured
range) are left out: at such noise the rotation ``exp([dq]x)`` wraps round the
sphere, ``sin`` of the angle no longer grows with it and the tangent-plane
Gaussian would mislead the estimate; they carry little information anyway.

The minimiser is found by Levenberg-Marquardt with the Fisher information as
the (expected) Hessian (Fisher scoring), on the left perturbation
``R <- exp([dtheta]x) R``, ``t <- t + dt``: every step is accepted only if it
lowers the exact NLL, so the iteration cannot diverge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import hat_batch, project_to_so3
from .noise import NoiseModel
from .scenario import Pose, Window

__all__ = [
    "RefineError",
    "Refined",
    "Likelihood",
    "refine",
    "hat_rows",
    "exp_left",
    "BEARING_STD_LIMIT_RAD",
]

#: Bearings whose std (rad, at the measured range) exceeds this are left out of the likelihood: the
#: tangent-plane Gaussian of ``u = exp([dq]x) u0`` no longer describes them (the noise wraps round the sphere).
BEARING_STD_LIMIT_RAD = 0.5
#: LM stops when the Newton decrement ``g^T F^-1 g`` falls below this (nats): the remaining step is
#: then ~1e-3 standard deviations (measured: NLL within 1e-9 nats of the 1e-10 setting, one LM
#: iteration less, 0.2 ms less per window).
DECREMENT_TOL = 1e-6
MAX_ITER = 40


class RefineError(ValueError):
    """Invalid input to the refinement (window without bearings, bad start pose...)."""


hat_rows = hat_batch  # skew matrices of the rows of (N, 3): one implementation, in geometry


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays (faster than ``np.cross`` for small N)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def exp_left(w_rad: np.ndarray) -> np.ndarray:
    """Rodrigues ``exp([w]x)`` without input validation (inner loops)."""
    th = float(np.sqrt(w_rad @ w_rad))
    K = np.array([[0.0, -w_rad[2], w_rad[1]], [w_rad[2], 0.0, -w_rad[0]], [-w_rad[1], w_rad[0], 0.0]])
    if th < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + (np.sin(th) / th) * K + ((1.0 - np.cos(th)) / th**2) * (K @ K)


@dataclass(frozen=True)
class Refined:
    """Result of one refinement.

    Attributes:
        R: rotation UAV 2 local -> global.
        t_m: translation (m).
        nll: negative log-likelihood at the answer (nats, constants dropped).
        iterations: accepted LM steps.
        converged: the Newton decrement fell below :data:`DECREMENT_TOL`.
        decrement: final Newton decrement ``g^T F^-1 g``.
        fisher_left: Fisher information at the answer over ``(dtheta left, t)``.
    """

    R: np.ndarray
    t_m: np.ndarray
    nll: float
    iterations: int
    converged: bool
    decrement: float
    fisher_left: np.ndarray

    @property
    def pose(self) -> Pose:
        """The answer as a :class:`Pose`."""
        return Pose(self.R, self.t_m)


class Likelihood:
    """The exact NLL of a window, its gradient and Fisher information.

    Args:
        w: the measurement window (``u`` is used when ``with_bearings``).
        noise: the noise model.
        with_bearings: include the bearings (TOA-AOA); ``False`` is TOA only.

    Raises:
        RefineError: bearings requested but the window has none, or ``eta == 0`` with bearings.
    """

    def __init__(self, w: Window, noise: NoiseModel, with_bearings: bool) -> None:
        if with_bearings and w.u is None:
            raise RefineError("with_bearings=True but the window has no bearings (u is None)")
        if with_bearings and noise.eta <= 0:
            raise RefineError(f"bearing likelihood needs eta > 0, got eta = {noise.eta}")
        self.p1 = np.asarray(w.p1_m, float)
        self.p2 = np.asarray(w.p2_m, float)
        self.d = np.asarray(w.d_m, float)
        self.u = np.asarray(w.u, float) if with_bearings else None
        self.noise = noise
        self.with_bearings = with_bearings
        self.eta2 = noise.eta**2
        # bearings too noisy for the tangent-plane Gaussian are left out (weight 0)
        self.bw = (noise.bearing_std_rad(self.d) <= BEARING_STD_LIMIT_RAD).astype(float) if with_bearings else None

    # ------------------------------------------------------------ pieces
    def _var(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nz = self.noise
        v = nz.kappa_m2 * (r / nz.d_ref_m) ** nz.mu if nz.mu else np.full_like(r, nz.kappa_m2)
        rel = nz.mu / r  # v' / v
        return v, rel

    def nll(self, R: np.ndarray, t: np.ndarray) -> float:
        """Negative log-likelihood at ``(R, t)`` (constants dropped)."""
        g = self.p2 @ R.T + t - self.p1
        r = np.sqrt(np.einsum("ni,ni->n", g, g))
        v, _ = self._var(r)
        e = self.d - r
        total = 0.5 * np.sum(e * e / v) + 0.5 * np.sum(np.log(v))
        if self.with_bearings:
            c = _cross(g / r[:, None], self.u @ R.T)
            vq = self.eta2 * v
            total += np.sum(self.bw * (0.5 * np.einsum("ni,ni->n", c, c) / vq + np.log(vq)))
        return float(total)

    def evaluate(self, R: np.ndarray, t: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """NLL, its gradient (6,) and the Fisher information (6, 6) over ``(dtheta left, t)``."""
        Rp2 = self.p2 @ R.T
        g = Rp2 + t - self.p1
        r = np.sqrt(np.einsum("ni,ni->n", g, g))
        gh = g / r[:, None]
        v, rel = self._var(r)
        n = r.shape[0]
        Jd = np.empty((n, 6))
        Jd[:, :3] = _cross(Rp2, gh)  # gh^T (-[Rp2]x) = (Rp2 x gh)^T
        Jd[:, 3:] = gh
        e = self.d - r
        total = 0.5 * np.sum(e * e / v) + 0.5 * np.sum(np.log(v))
        dnll_dr = -e / v - 0.5 * e * e / v * rel + 0.5 * rel
        wd = 1.0 / v + 0.5 * rel * rel
        if not self.with_bearings:
            grad = Jd.T @ dnll_dr
            F = (Jd * wd[:, None]).T @ Jd
            return float(total), grad, 0.5 * (F + F.T)
        # bearing residual in global axes: c = gh x (R u) = R (u0 x u); |c| is the same
        ug = self.u @ R.T
        c = _cross(gh, ug)
        vq = self.eta2 * v
        cc = np.einsum("ni,ni->n", c, c)
        bw = self.bw
        total += np.sum(bw * (0.5 * cc / vq + np.log(vq)))
        # R du0 = J dparam with J = [[gh]x - P_g [Rp2]x / r, P_g / r], P_g = I - gh gh^T
        ghx = gh[:, :, None] * gh[:, None, :]
        J = np.empty((n, 3, 6))
        J[:, :, :3] = hat_rows(gh) - (hat_rows(Rp2) - gh[:, :, None] * _cross(gh, Rp2)[:, None, :]) / r[:, None, None]
        J[:, :, 3:] = (np.eye(3)[None] - ghx) / r[:, None, None]
        # d(|c|^2 / 2) = -(R (c_local x u))^T R du0 = -(c x ug)^T J
        grad = Jd.T @ (dnll_dr + bw * (1.0 - 0.5 * cc / vq) * rel)
        grad -= np.einsum("ni,nik->k", _cross(c, ug) * (bw / vq)[:, None], J)
        F = (Jd * (wd + bw * rel * rel)[:, None]).T @ Jd
        Js = (J * np.sqrt(bw / vq)[:, None, None]).reshape(3 * n, 6)
        F += Js.T @ Js  # J already lies in the tangent plane of gh: P J = J
        return float(total), grad, 0.5 * (F + F.T)


def refine(
    w: Window,
    noise: NoiseModel,
    R0: np.ndarray,
    t0_m: np.ndarray,
    with_bearings: bool,
    max_iter: int = MAX_ITER,
    likelihood: Likelihood | None = None,
) -> Refined:
    """Levenberg-Marquardt (Fisher scoring) on the exact NLL, started at ``(R0, t0_m)``.

    Args:
        w: the window.
        noise: the noise model.
        R0: start rotation (projected onto SO(3) if slightly off).
        t0_m: start translation (m).
        with_bearings: use the bearings too (TOA-AOA likelihood).
        max_iter: LM iterations (accepted or rejected steps).
        likelihood: a prebuilt :class:`Likelihood` of the same window (saves set-up).

    Raises:
        RefineError: non-finite start or bearings missing.
    """
    R = np.asarray(R0, float)
    t = np.asarray(t0_m, float).copy()
    if R.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise RefineError(f"start pose must be a finite 3x3 R and 3-vector t, got shapes {R.shape}, {t.shape}")
    R = project_to_so3(R)
    lik = likelihood or Likelihood(w, noise, with_bearings)
    f, g, F = lik.evaluate(R, t)
    lam = 1e-6
    accepted = 0
    dec = float("inf")
    for _ in range(max_iter):
        diag = np.diag(F).copy()
        try:
            dec = float(g @ np.linalg.solve(F + 1e-12 * np.max(diag) * np.eye(6), g))
        except np.linalg.LinAlgError:
            dec = float("inf")
        if dec < DECREMENT_TOL:
            break
        step = -np.linalg.solve(F + lam * np.diag(diag + 1e-12 * max(np.max(diag), 1.0)), g)
        R_new = exp_left(step[:3]) @ R
        t_new = t + step[3:]
        f_new = lik.nll(R_new, t_new)
        if f_new <= f:
            R, t = R_new, t_new
            f, g, F = lik.evaluate(R, t)
            accepted += 1
            lam = max(lam * 0.1, 1e-9)
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    return Refined(R, t, f, accepted, dec < DECREMENT_TOL, dec, F)
