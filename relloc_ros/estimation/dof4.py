"""Gravity-aligned (4-DoF) relative pose: yaw about the common z-axis, translation, optional range bias.

Both UAVs' odometry frames are gravity-aligned (REP-103/105: z up), so the transform from UAV 2's to
UAV 1's is ``p1 = Rz(yaw) p2 + t``. Unknowns ``x = (yaw, tx, ty, tz[, b])``: a range is
``d_n = |Rz(yaw) q2_n + t - q1_n| + b + e_n`` with the antenna positions ``q_i = p_i + R_i l_i`` (lever arm
``l_i`` in UAV i's body axes, ``R_i`` its attitude from odometry; ``l_i = 0`` without attitude) and
``e_n ~ N(0, v_n)``: ``v_n`` the radio's variance at the measured range plus the odometry position
covariances of both UAVs projected on the range direction (:mod:`relloc_ros.io.odometry`). With an odometry
model each UAV's scale and heading-drift errors in the window are estimated too (Gaussian priors) and
marginalised. Bearings (optional, ``Dof4Config.bearings``) enter as tangent-plane residuals of the measured
direction, measured by UAV 2 in its odometry axes (``peer``, the paper's) or by UAV 1 in its body axes
(``observer``, rotated with its odometry attitude), inside an AoA field of view.

Steps of :func:`solve_window_4dof`:

1. **closed form** (the relaxation): the squared ranges are linear in the lifted unknowns
   ``(tau', alpha, beta, tz, tx, ty[, b])`` and ``(c, s) = (cos yaw, sin yaw)``, with
   ``alpha, beta`` the horizontal components of ``Rz^T t`` and ``tau' = |t|^2 - b^2`` (their couplings
   relaxed); eliminating the linear unknowns leaves a quadratic in ``(c, s)`` on the unit circle, a
   trust-region problem whose global minimum is a root of a quartic (one quadratic constraint: the
   S-lemma makes this relaxation exact, no SDP needed). Exact on noise-free data.
2. **yaw profile**: for each of ``YAW_STARTS`` yaws the squared-range equations are linear in ``t``
   (and ``b``): their weighted least squares give starts around the circle, with their NLLs;
3. **ML refinement** (Levenberg-Marquardt, Fisher scoring) on the exact NLL from the closed form, the
   profile's local minima and its ``PROFILE_BEST`` lowest starts; distinct minima within ``AMBIGUITY_NATS``
   of the best make the window ``ambiguous``;
4. **observability**: Fisher information (yaw scaled by the length scale) of rank < p or condition
   > ``COND_LIMIT``: ``unobservable``. Planar motion is observable in (yaw, tx, ty); ``tz`` is not when
   both tracks are level at the same height (the range depends on tz only to second order): give it a
   prior (``tz_prior_m``, ``tz_prior_std_m``, e.g. the known mounting heights); a constant bias is not
   separable from the distance when the range barely varies (the condition test catches it);
5. **profile check**: NLL profiled at yaw +- 3 sigma (t, b re-optimised); a rise below half the
   Gaussian's 4.5 nats (the likelihood much flatter than the CRLB claims, e.g. short windows of
   slow robots) makes the window ``ambiguous``;
6. **residual check**: a residual chi-square beyond its ``RESIDUAL_P`` point makes it ``inconsistent``.

The covariance is the CRLB at the estimate (inverse Fisher information, with the tz prior when given)
over ``(yaw, t)`` with ``b`` marginalised, widened by the odometry's residual random walk and glitches when
the odometry model has them (:mod:`relloc_ros.estimation.dof4_walk`), published as the ROS 6x6
(x, y, z, rot X, rot Y, rot Z) with fixed roll / pitch variances :data:`ROLL_PITCH_VAR_RAD2` (the model holds
them at zero; the value says how well gravity alignment holds). Variances are taken at the measured ranges (a
weighted least squares); with ``mu = 0`` this is the exact Gaussian likelihood.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field, replace

import numpy as np

from relloc_ros import kernels
from relloc_ros.core.crlb import Crlb
from relloc_ros.core.likelihood import BEARING_STD_LIMIT_RAD
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import rot_z
from relloc_ros.core.types import Pose, Window, WindowError, validate_window
from relloc_ros.estimation.ambiguity import AMBIGUITY_NATS, COND_LIMIT, Certificate, Observability, length_scale_m
from relloc_ros.estimation.dof4_walk import excess_steps_m, walk_covariance
from relloc_ros.estimation.pipeline import UNINFORMATIVE_VAR, WindowResult
from relloc_ros.estimation.sdr import Estimate
from relloc_ros.io.odometry import OdomErrorModel
from relloc_ros.kernels import dof4 as fastdof4
from relloc_ros.kernels.inputs import lm_stop
from relloc_ros.solvers.lm import LmRule, LmRun, levenberg_marquardt

__all__ = [
    "Dof4Config",
    "Likelihood4",
    "closed_form_4dof",
    "fisher_4dof",
    "solve_window_4dof",
    "ROLL_PITCH_VAR_RAD2",
    "METHOD_4DOF",
    "cov4_to_ros",
    "OdomPrior",
    "OdomPosterior",
    "solve_window_4dof_odom",
]

METHOD_4DOF = "toa_4dof"
#: Variance (rad^2) published for roll and pitch of the relative pose: (0.01 rad)^2, ~0.6 deg std.
ROLL_PITCH_VAR_RAD2 = 1e-4
YAW_STARTS = 24
#: Stage 1 (every start, pose only): LM iterations and decrement tolerance (nats); its minima are refined again.
STAGE1_ITER = 20
STAGE1_TOL = 1e-4
#: Besides the local minima of the yaw profile, its lowest starts refined in stage 1.
PROFILE_BEST = 4
#: Distinct pose-only minima refined again with the odometry parameters.
STAGE2 = 4
#: LM stops when the Newton decrement falls below this (nats).
DECREMENT_TOL = 1e-10
MAX_ITER = 50
PROFILE_K = 3.0
#: A window whose residual chi-square exceeds this point of its distribution is ``inconsistent``.
RESIDUAL_P = 0.999
PROFILE_RATIO = 0.5


@dataclass(frozen=True)
class OdomPrior:
    """Gaussian prior of a window's odometry parameters ``(k1, w1, k2, w2)`` (scale errors, heading-drift rates
    rad/s), in place of the odometry model's: a calibration learned across windows
    (:class:`relloc_ros.estimation.odom_calib.OdomCalibration`)."""

    mean: tuple[float, float, float, float]
    std: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        m, s = np.asarray(self.mean, float), np.asarray(self.std, float)
        if m.shape != (4,) or s.shape != (4,) or not (np.all(np.isfinite(m)) and np.all(np.isfinite(s))):
            raise ValueError(f"OdomPrior needs 4 finite means and stds, got {self.mean!r}, {self.std!r}")
        if np.any(s <= 0) or np.any(np.abs(m[[0, 2]]) >= 0.5):
            raise ValueError(f"OdomPrior: stds must be > 0 and scale means in (-0.5, 0.5), got {self.mean!r}, "
                             f"{self.std!r}")


@dataclass(frozen=True)
class Dof4Config:
    """Options of the 4-DoF model.

    Attributes:
        bias: estimate a constant range bias ``b`` (m) with the pose.
        bias_prior_std_m: prior std of the bias about 0 (m); None = no prior.
        tz_prior_m: prior mean of tz (m), or None for tz free (a 3-D track is needed then).
        tz_prior_std_m: prior std of tz (m), > 0.
        lever1_m: UAV 1's antenna in its body axes (m).
        lever2_m: UAV 2's antenna in its body axes (m).
        odom_model: the odometry error model whose scale and heading-drift errors (one each per UAV and
            window, Gaussian priors) are estimated with the pose and marginalised out of its covariance;
            None = odometry taken as exact (or as the message covariances of an :class:`OdomWindow`).
        odom_prior: the odometry parameters' prior in place of the model's (needs ``odom_model``); None = the
            model's ``N(scale_mean, scale_error^2)``, ``N(0, heading_drift^2)`` for both UAVs.
        profile_check: run the yaw profile check.
        bearings: use the window's bearings ``u`` (AoA) too.
        bearing_frame_mode: ``"peer"`` (the paper's: the unit vector UAV 1 -> UAV 2 in UAV 2's odometry
            axes) or ``"observer"`` (UAV 1 measures it in its own body axes; rotated with its odometry attitude).
        aoa_fov_rad: full field of view of the AoA antenna about the measuring body's x axis (rad); bearings
            outside it are dropped (``2 pi`` = no limit; in ``peer`` mode the boresight is UAV 2's odometry x).
    """

    bias: bool = False
    bias_prior_std_m: float | None = None
    tz_prior_m: float | None = None
    tz_prior_std_m: float = 0.05
    lever1_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lever2_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    odom_model: OdomErrorModel | None = None
    profile_check: bool = True
    bearings: bool = False
    bearing_frame_mode: str = "peer"
    aoa_fov_rad: float = 2 * np.pi
    odom_prior: OdomPrior | None = None

    def __post_init__(self) -> None:
        if self.bearing_frame_mode not in ("peer", "observer"):
            raise ValueError(f"bearing_frame_mode must be 'peer' or 'observer', got {self.bearing_frame_mode!r}")
        if not (np.isfinite(self.aoa_fov_rad) and 0 < self.aoa_fov_rad <= 2 * np.pi):
            raise ValueError(f"aoa_fov_rad must be in (0, 2 pi], got {self.aoa_fov_rad!r}")
        if self.tz_prior_m is not None and not np.isfinite(self.tz_prior_m):
            raise ValueError(f"tz_prior_m must be finite or None, got {self.tz_prior_m!r}")
        if not (np.isfinite(self.tz_prior_std_m) and self.tz_prior_std_m > 0):
            raise ValueError(f"tz_prior_std_m must be > 0, got {self.tz_prior_std_m!r}")
        if self.bias_prior_std_m is not None and not (np.isfinite(self.bias_prior_std_m) and self.bias_prior_std_m > 0):
            raise ValueError(f"bias_prior_std_m must be > 0 or None, got {self.bias_prior_std_m!r}")
        for name in ("lever1_m", "lever2_m"):
            a = np.asarray(getattr(self, name), float)
            if a.shape != (3,) or not np.all(np.isfinite(a)):
                raise ValueError(f"{name} must be 3 finite numbers, got {getattr(self, name)!r}")

    @property
    def n_pose(self) -> int:
        """4 (yaw, t) or 5 (with the bias)."""
        return 5 if self.bias else 4


# ------------------------------------------------------------------ the model
def antenna_positions(w: Window, cfg: Dof4Config) -> tuple[np.ndarray, np.ndarray]:
    """``q_i = p_i + R_i l_i`` (each UAV's odometry frame); lever arms need the attitudes of an OdomWindow."""
    q1, q2 = np.asarray(w.p1_m, float), np.asarray(w.p2_m, float)
    l1, l2 = np.asarray(cfg.lever1_m, float), np.asarray(cfg.lever2_m, float)
    R1, R2 = getattr(w, "R1", None), getattr(w, "R2", None)
    if np.any(l1) or np.any(l2):
        if R1 is None or R2 is None:
            raise WindowError("lever arms need the UAVs' attitudes (an OdomWindow with R1, R2)")
        q1 = q1 + np.einsum("nij,j->ni", R1, l1)
        q2 = q2 + np.einsum("nij,j->ni", R2, l2)
    return q1, q2


@dataclass(frozen=True)
class BearingData:
    """The window's bearings prepared for the likelihood.

    Attributes:
        basis: (N, 3, 2) orthonormal tangent basis at each measured direction (observer: ``R1 u`` in UAV 1's
            odometry axes; peer: ``u`` in UAV 2's odometry axes).
        weight: (N,) ``1 / sigma_q^2``, 0 for dropped bearings (outside the field of view, too noisy).
        dropped_fov: bearings dropped by the field of view.
    """

    basis: np.ndarray
    weight: np.ndarray
    dropped_fov: int


def bearing_data(w: Window, noise: NoiseModel, cfg: Dof4Config) -> BearingData | None:
    """:class:`BearingData` of a window (None when bearings are not used).

    Raises:
        WindowError: bearings requested but the window has none, observer mode without UAV 1's attitudes, or
            ``eta = 0``.
    """
    if not cfg.bearings:
        return None
    if w.u is None:
        raise WindowError("bearings=True but the window has no bearings")
    if noise.eta <= 0:
        raise WindowError("the bearing likelihood needs eta > 0")
    u = np.asarray(w.u, float)
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    if cfg.bearing_frame_mode == "observer":
        R1 = getattr(w, "R1", None)
        if R1 is None:
            raise WindowError("bearing_frame_mode 'observer' needs UAV 1's attitudes (an OdomWindow)")
        m = np.einsum("nij,nj->ni", R1, u)
    else:
        m = u
    in_fov = np.arccos(np.clip(u[:, 0], -1.0, 1.0)) <= 0.5 * cfg.aoa_fov_rad + 1e-12
    var = noise.bearing_var_rad2(np.asarray(w.d_m, float))
    ok = in_fov & (np.sqrt(var) <= BEARING_STD_LIMIT_RAD)
    a = np.where(np.abs(m[:, 0:1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    b1 = np.cross(m, a)
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    b2 = np.cross(m, b1)
    return BearingData(np.stack([b1, b2], axis=2), np.where(ok, 1.0 / var, 0.0), int(np.sum(~in_fov)))


def _ez_cross(v: np.ndarray) -> np.ndarray:
    return np.column_stack([-v[:, 1], v[:, 0], np.zeros(v.shape[0])])


class Likelihood4:
    """NLL, gradient and Fisher information of the 4-DoF range model (weights fixed per sample).

    Parameters ``x = (yaw, tx, ty, tz[, b][, k1, w1, k2, w2])``: with an odometry model, UAV i's
    positions relative to the window's anchor ``a_i`` (middle sample) are stretched by ``k_i`` and turned
    by ``w_i (t_n - t_a)`` (small angles): ``q_i + k_i D + w_i tau_n ez x D``, ``D = q_i - a_i``, with priors
    ``k_i ~ N(scale_mean, scale_error^2)``, ``w_i ~ N(0, heading_drift^2)``.

    Args:
        q1, q2: (N, 3) antenna positions (UAV 1's / UAV 2's odometry frame).
        d_m: (N,) ranges.
        var_m2: (N,) range variances.
        cfg: the model options (bias, priors, odometry model).
        stamps_s: (N,) sample times (needed with an odometry model).
    """

    def __init__(self, q1: np.ndarray, q2: np.ndarray, d_m: np.ndarray, var_m2: np.ndarray, cfg: Dof4Config,
                 stamps_s: np.ndarray | None = None, bearings: BearingData | None = None):
        self.q1, self.q2, self.d = q1, q2, np.asarray(d_m, float)
        self.v = np.asarray(var_m2, float)
        self.cfg = cfg
        self.bear = bearings
        self.nuis = cfg.odom_model is not None
        self.p = cfg.n_pose + (4 if self.nuis else 0)
        if self.nuis:
            if stamps_s is None:
                raise WindowError("an odometry model needs the window's stamps")
            n = q1.shape[0]
            a = n // 2
            tau = np.asarray(stamps_s, float) - float(stamps_s[a])
            self.D1, self.D2 = q1 - q1[a], q2 - q2[a]
            self.E1, self.E2 = _ez_cross(self.D1) * tau[:, None], _ez_cross(self.D2) * tau[:, None]
            m = cfg.odom_model
            k0 = m.scale_mean
            self.prior_mean = np.array([k0, 0.0, k0, 0.0])
            self.prior_info = 1.0 / np.array([max(m.scale_error, 1e-9), max(m.heading_drift_rad_per_s, 1e-9)] * 2) ** 2
            if cfg.odom_prior is not None:
                self.prior_mean = np.asarray(cfg.odom_prior.mean, float).copy()
                self.prior_info = 1.0 / np.asarray(cfg.odom_prior.std, float) ** 2

    def kernel_model(self) -> fastdof4.Model4:
        """The model as :func:`relloc_ros.kernels.dof4.lm4` takes it, built once."""
        if getattr(self, "_kmodel", None) is None:
            z = np.zeros_like(self.q1)
            D1, E1, D2, E2 = (self.D1, self.E1, self.D2, self.E2) if self.nuis else (z, z, z, z)
            pri = self.pose_priors()
            if self.nuis:
                j = self.cfg.n_pose
                pri += [(j + i, self.prior_mean[i], self.prior_info[i]) for i in range(4)]
            idx, mean, info = (np.array([e[k] for e in pri], float) for k in range(3))
            self._kmodel = fastdof4.model4(self.q1, self.q2, D1, E1, D2, E2, self.d, 1.0 / self.v, self.cfg.bias,
                                           self.nuis, idx.astype(np.int64), mean, info)
        return self._kmodel

    def pose_priors(self) -> list[tuple[int, float, float]]:
        """The Gaussian priors on pose parameters: (index, mean, information)."""
        priors = []
        if self.cfg.tz_prior_m is not None:
            priors.append((3, self.cfg.tz_prior_m, 1.0 / self.cfg.tz_prior_std_m**2))
        if self.cfg.bias and self.cfg.bias_prior_std_m is not None:
            priors.append((4, 0.0, 1.0 / self.cfg.bias_prior_std_m**2))
        return priors

    def nuisance_start(self) -> np.ndarray:
        """The odometry parameters at their prior mean (empty without a model)."""
        return self.prior_mean.copy() if self.nuis else np.zeros(0)

    def positions(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Antenna positions with the odometry corrections of ``x`` applied."""
        if not self.nuis:
            return self.q1, self.q2
        k1, w1, k2, w2 = x[self.cfg.n_pose:]
        return self.q1 + k1 * self.D1 + w1 * self.E1, self.q2 + k2 * self.D2 + w2 * self.E2

    def residuals(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Range residuals ``d - r(x)`` (N,), their Jacobian ``dr/dx`` (N, p) and the unit directions (N, 3)."""
        c, s = np.cos(x[0]), np.sin(x[0])
        q1, q2 = self.positions(x)
        r, gh, J = _range_rows(x[None], q1, q2, self.p, self.cfg.bias)
        r, gh, J = r[0], gh[0], J[0]
        b = x[4] if self.cfg.bias else 0.0
        if self.nuis:
            R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            j = self.cfg.n_pose
            J[:, j] = -np.einsum("ni,ni->n", gh, self.D1)
            J[:, j + 1] = -np.einsum("ni,ni->n", gh, self.E1)
            J[:, j + 2] = np.einsum("ni,ni->n", gh, self.D2 @ R.T)
            J[:, j + 3] = np.einsum("ni,ni->n", gh, self.E2 @ R.T)
        return self.d - r - b, J, gh

    def bearing_residuals(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tangent-plane bearing residuals (N, 2) (0 at the model) and their Jacobians (N, 2, p).

        ``e = B^T g/|g|`` with ``B`` an orthonormal basis of the plane normal to the measured direction in
        UAV 1's odometry axes (observer: ``R1 u``; peer: ``Rz(yaw) u``, so ``B`` turns with yaw).
        """
        c, s = np.cos(x[0]), np.sin(x[0])
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        q1, q2 = self.positions(x)
        Rq2 = q2 @ R.T
        g = Rq2 + x[1:4] - q1
        r = np.linalg.norm(g, axis=1)
        gh = g / r[:, None]
        n = g.shape[0]
        dg = np.zeros((n, 3, self.p))
        dg[:, :, 0] = _ez_cross(Rq2)
        dg[:, :, 1:4] = np.eye(3)
        if self.nuis:
            j = self.cfg.n_pose
            dg[:, :, j], dg[:, :, j + 1] = -self.D1, -self.E1
            dg[:, :, j + 2], dg[:, :, j + 3] = self.D2 @ R.T, self.E2 @ R.T
        P = (np.eye(3)[None] - gh[:, :, None] * gh[:, None, :]) / r[:, None, None]
        dgh = P @ dg
        B = self.bear.basis  # (N, 3, 2)
        if self.cfg.bearing_frame_mode == "observer":
            return np.einsum("nia,ni->na", B, gh), np.einsum("nia,nip->nap", B, dgh)
        lg = gh @ R  # R^T gh
        e = np.einsum("nia,ni->na", B, lg)
        J = np.einsum("nia,ji,njp->nap", B, R, dgh)
        J[:, :, 0] -= np.einsum("nia,ni->na", B, _ez_cross(gh) @ R)
        return e, J

    def evaluate(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """NLL (constants dropped), gradient (p,) and Fisher information (p, p) at ``x`` (priors included)."""
        e, J, _ = self.residuals(x)
        wv = 1.0 / self.v
        f = 0.5 * float(np.sum(e * e * wv))
        grad = -(J * (e * wv)[:, None]).sum(0)
        F = (J * wv[:, None]).T @ J
        if self.bear is not None:
            eb, Jb = self.bearing_residuals(x)
            wb = self.bear.weight
            f += 0.5 * float(np.einsum("n,na,na->", wb, eb, eb))
            grad += np.einsum("n,na,nap->p", wb, eb, Jb)
            F += np.einsum("n,nap,naq->pq", wb, Jb, Jb)
        priors = self.pose_priors()
        if self.nuis:
            j = self.cfg.n_pose
            priors += [(j + i, self.prior_mean[i], self.prior_info[i]) for i in range(4)]
        for i, mean, info in priors:
            dz = x[i] - mean
            f += 0.5 * dz * dz * info
            grad[i] += dz * info
            F[i, i] += info
        return f, grad, F


def fisher_4dof(yaw_rad: float, t_m: np.ndarray, q1: np.ndarray, q2: np.ndarray, var_m2: np.ndarray,
                cfg: Dof4Config, bias_m: float = 0.0, stamps_s: np.ndarray | None = None) -> np.ndarray:
    """Fisher information over ``(yaw, tx, ty, tz[, b][, odometry])`` at a pose (priors included)."""
    lik = Likelihood4(q1, q2, np.zeros(q1.shape[0]), var_m2, cfg, stamps_s)
    x = np.r_[yaw_rad, t_m, [bias_m] if cfg.bias else [], lik.nuisance_start()]
    return lik.evaluate(x)[2]


def lm_4dof(lik: Likelihood4, x0: np.ndarray, max_iter: int = MAX_ITER,
            fixed_yaw: bool = False) -> tuple[np.ndarray, float, np.ndarray, bool]:
    """Levenberg-Marquardt (Fisher scoring, steps accepted only when the NLL drops) from ``x0``.

    The package's one loop (:func:`relloc_ros.solvers.lm.levenberg_marquardt`, a batch of one), or its
    compiled twin :func:`relloc_ros.kernels.dof4.lm4` for range-only likelihoods. ``fixed_yaw`` keeps yaw at
    ``x0[0]`` (profile). Returns ``x``, NLL, Fisher information, converged.
    """
    if kernels.use_compiled() and lik.bear is None:
        x, f, F, conv = fastdof4.lm4(np.array(x0, float), lik.kernel_model(), bool(fixed_yaw),
                                     lm_stop(max_iter, DECREMENT_TOL))
        return x, float(f), F, bool(conv)
    X = np.array(x0, float)[None]
    held = np.zeros(X.shape, dtype=bool)
    held[0, 0] = fixed_yaw
    run = _lm_rows(lik, X, LmRule(max_iter=max_iter, tol=DECREMENT_TOL), held if fixed_yaw else None)
    x = run.state[0][0]
    F = lik.evaluate(x)[2] if fixed_yaw else run.H[0]  # the held yaw's rows of run.H are inert
    x[0] = _wrap(x[0])
    return x, float(run.f[0]), F, bool(run.decrement[0] < DECREMENT_TOL)


def _lm_rows(lik: Likelihood4, X0: np.ndarray, rule: LmRule, held: np.ndarray | None = None) -> LmRun:
    """:func:`relloc_ros.solvers.lm.levenberg_marquardt` over the rows of ``X0`` (K, p) on ``lik``."""
    if lik.nuis or lik.bear is not None:
        def model(state: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            f, g, F = zip(*(lik.evaluate(x) for x in state[0]), strict=True)
            return np.array(f), np.stack(g), np.stack(F)
    else:
        def model(state: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            return _evaluate_batch(lik, state[0])
    return levenberg_marquardt((X0,), model, lambda state, step: (state[0] + step,), rule, held=held)


def _wrap(yaw_rad: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) into ``[-pi, pi)``."""
    return (yaw_rad + np.pi) % (2 * np.pi) - np.pi


# ------------------------------------------------------------- closed form
def _linear_columns(q1: np.ndarray, q2: np.ndarray, d: np.ndarray, cfg: Dof4Config
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Design of the lifted squared-range equations ``A z + B (c, s) = h`` and the names of ``z``."""
    one = np.ones_like(d)
    cols, names = [one, 2 * q2[:, 0], 2 * q2[:, 1]], ["tau", "alpha", "beta"]
    h = d * d - np.einsum("ni,ni->n", q1, q1) - np.einsum("ni,ni->n", q2, q2) + 2 * q1[:, 2] * q2[:, 2]
    dz = 2 * (q2[:, 2] - q1[:, 2])
    if cfg.tz_prior_m is None:
        cols.append(dz)
        names.append("tz")
    else:
        h = h - dz * cfg.tz_prior_m
    cols += [-2 * q1[:, 0], -2 * q1[:, 1]]
    names += ["tx", "ty"]
    if cfg.bias:
        cols.append(2 * d)
        names.append("b")
    m = q1[:, 0] * q2[:, 0] + q1[:, 1] * q2[:, 1]
    k = q1[:, 1] * q2[:, 0] - q1[:, 0] * q2[:, 1]
    return np.column_stack(cols), np.column_stack([-2 * m, -2 * k]), h, names


#: Angles of the hard-case fallback of :func:`_circle_min` (g orthogonal to an eigenvector of H).
_CIRCLE_GRID = np.linspace(-np.pi, np.pi, 72, endpoint=False)
_CIRCLE_GRID_CS = np.column_stack([np.cos(_CIRCLE_GRID), np.sin(_CIRCLE_GRID)])


def _circle_min(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Global minimiser of ``x^T H x - 2 g^T x`` on ``|x| = 1`` (2-D): the secular equation's quartic."""
    ev, V = np.linalg.eigh(0.5 * (H + H.T))
    h1, h2 = float(ev[0]), float(ev[1])
    a1 = float(V[0, 0] * g[0] + V[1, 0] * g[1])
    a2 = float(V[0, 1] * g[0] + V[1, 1] * g[1])
    A1, A2 = a1 * a1, a2 * a2
    # a1^2 (h2 - l)^2 + a2^2 (h1 - l)^2 - (h1 - l)^2 (h2 - l)^2 = 0, expanded (leading coefficient -1)
    c3 = 2.0 * (h1 + h2)
    c2 = A1 + A2 - h1 * h1 - h2 * h2 - 4.0 * h1 * h2
    c1 = -2.0 * (A1 * h2 + A2 * h1) + 2.0 * h1 * h2 * (h1 + h2)
    c0 = A1 * h2 * h2 + A2 * h1 * h1 - h1 * h1 * h2 * h2
    cands = [_CIRCLE_GRID_CS]
    if np.isfinite(c0 + c1 + c2 + c3):
        comp = np.array([[c3, c2, c1, c0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
        for lam in np.linalg.eigvals(comp).tolist():  # the companion matrix of l^4 - c3 l^3 - c2 l^2 - c1 l - c0
            lr = lam.real
            if abs(lam.imag) > 1e-9 * (1 + abs(lr)):
                continue
            y1 = a1 / (h1 - lr) if h1 != lr else 0.0
            y2 = a2 / (h2 - lr) if h2 != lr else 0.0
            ny = np.hypot(y1, y2)
            if ny > 0 and np.isfinite(ny):
                cands.append((V @ np.array([y1 / ny, y2 / ny]))[None])
    X = np.vstack(cands)
    costs = ((X @ H) * X).sum(1) - 2 * X @ g
    return X[int(np.argmin(costs))]


def closed_form_4dof(q1: np.ndarray, q2: np.ndarray, d: np.ndarray, var_m2: np.ndarray, cfg: Dof4Config,
                     length_m: float | None = None) -> tuple[np.ndarray, float]:
    """The relaxation's answer ``x = (yaw, t[, b])`` and its tightness ``| |(alpha, beta)| - |(tx, ty)| | / L``.

    Weighted by the squared ranges' variances ``4 d^2 v``; rank-deficient designs (e.g. tz free on a level
    run) are solved with the pseudo-inverse (the refinement and the observability test take over).
    """
    if length_m is not None and kernels.use_compiled():  # the compiled twin, kernels.dof4.closed_form4
        c = np.ascontiguousarray
        tz = cfg.tz_prior_m
        x, gap = fastdof4.closed_form4(c(q1, dtype=float), c(q2, dtype=float), c(d, dtype=float),
                                       c(var_m2, dtype=float), tz is None, 0.0 if tz is None else float(tz),
                                       bool(cfg.bias), float(length_m), _CIRCLE_GRID_CS)
        return x, float(gap)
    A, B, h, names = _linear_columns(q1, q2, d, cfg)
    sw = 1.0 / np.sqrt(4 * d * d * var_m2)
    A, B, h = A * sw[:, None], B * sw[:, None], h * sw
    scale = np.linalg.norm(A, axis=0)
    scale[scale == 0] = 1.0
    An = A / scale
    U, sv, Vt = np.linalg.svd(An, full_matrices=False)
    keep = sv > 1e-10 * sv[0]
    U, sv, Vt = U[:, keep], sv[keep], Vt[keep]
    M = B - U @ (U.T @ B)
    f = h - U @ (U.T @ h)
    cs = _circle_min(M.T @ M, M.T @ f)
    z = (Vt.T @ ((U.T @ (h - B @ cs)) / sv)) / scale  # the pseudo-inverse's least squares
    zz = dict(zip(names, z, strict=True))
    tz = zz.get("tz", cfg.tz_prior_m if cfg.tz_prior_m is not None else 0.0)
    x = np.array([np.arctan2(cs[1], cs[0]), zz["tx"], zz["ty"], tz] + ([zz["b"]] if cfg.bias else []), float)
    L = max(length_scale_m(q1, q2, d) if length_m is None else length_m, 1e-9)
    gap = abs(np.hypot(zz["alpha"], zz["beta"]) - np.hypot(zz["tx"], zz["ty"])) / L
    return x, float(gap)


def _profile_starts(q1: np.ndarray, q2: np.ndarray, d: np.ndarray, var_m2: np.ndarray, cfg: Dof4Config,
                    k: int = YAW_STARTS) -> np.ndarray:
    """Starts (k, n_pose) at ``k`` yaws round the circle, t (and b) from the squared-range least squares."""
    yaws = np.linspace(-np.pi, np.pi, k, endpoint=False)
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    q2z = np.broadcast_to(q2[:, 2], (k, q2.shape[0]))
    Rq2 = np.stack([c * q2[:, 0] - s * q2[:, 1], s * q2[:, 0] + c * q2[:, 1], q2z], -1)
    D = Rq2 - q1  # (k, N, 3)
    h = d * d - np.einsum("kni,kni->kn", D, D)
    cols = [2 * D[..., 0], 2 * D[..., 1]]
    if cfg.tz_prior_m is None:
        cols.append(2 * D[..., 2])
    else:
        h = h - 2 * D[..., 2] * cfg.tz_prior_m - cfg.tz_prior_m**2
    cols.append(np.ones_like(h))
    if cfg.bias:
        cols.append(np.broadcast_to(2 * d, h.shape))
    A = np.stack(cols, -1)
    wts = 1.0 / (4 * d * d * var_m2)
    N = np.einsum("kni,n,knj->kij", A, wts, A) + 1e-9 * np.eye(A.shape[-1])
    z = np.linalg.solve(N, np.einsum("kni,n,kn->ki", A, wts, h)[..., None])[..., 0]
    tz = z[:, 2] if cfg.tz_prior_m is None else np.full(k, cfg.tz_prior_m)
    cols = [yaws, z[:, 0], z[:, 1], tz] + ([z[:, -1]] if cfg.bias else [])
    return np.column_stack(cols)


def profile_starts_nll(lik: Likelihood4, var_m2: np.ndarray, k: int = YAW_STARTS) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_profile_starts` (squared-range weights from ``var_m2``) and their pose-only NLLs under ``lik``
    (compiled when the kernels are on)."""
    if kernels.use_compiled() and not lik.nuis and np.array_equal(var_m2, lik.v):
        tz = lik.cfg.tz_prior_m
        yaws = np.linspace(-np.pi, np.pi, k, endpoint=False)
        return fastdof4.profile_starts4(lik.kernel_model(), yaws, tz is None, 0.0 if tz is None else float(tz))
    X = _profile_starts(lik.q1, lik.q2, lik.d, var_m2, lik.cfg, k)
    return X, _evaluate_batch(lik, X)[0]


def _profile_minima(fp: np.ndarray) -> np.ndarray:
    """Rows worth refining among ``[closed form, profile starts round the circle]`` (``fp`` the profile starts'
    NLLs): the closed form, every start whose NLL is no larger than both circular neighbours' (one per basin of the yaw
    profile; a start in a basin's slope would descend into the same minimum) and the ``PROFILE_BEST`` lowest
    (flat profiles of short windows hide basins between the grid points)."""
    prev, nxt = np.empty_like(fp), np.empty_like(fp)  # circular neighbours (np.roll's result, fewer calls)
    prev[1:], prev[0], nxt[:-1], nxt[-1] = fp[:-1], fp[-1], fp[1:], fp[0]
    loc = (fp <= prev) & (fp <= nxt)
    loc[np.argsort(fp, kind="stable")[:PROFILE_BEST]] = True
    return np.concatenate(([0], 1 + np.flatnonzero(loc)))


def lm_batch_4dof(lik: Likelihood4, X0: np.ndarray, max_iter: int = 30,
                  tol: float = DECREMENT_TOL) -> tuple[np.ndarray, np.ndarray]:
    """:func:`lm_4dof` from K starts at once (pose parameters only, no odometry model): ``X`` (K, p), NLL (K,).

    A start stops when its Newton decrement falls below ``tol`` (nats).
    """
    if lik.nuis or lik.bear is not None:
        raise ValueError("lm_batch_4dof runs the pose-only range likelihood")
    if kernels.use_compiled():  # start by start in the compiled loop (the same iteration as lm_4dof)
        return fastdof4.lm4_batch(np.ascontiguousarray(X0, dtype=float), lik.kernel_model(), lm_stop(max_iter, tol))
    run = _lm_rows(lik, np.array(X0, float), LmRule(max_iter=max_iter, tol=tol))
    X = run.state[0]
    X[:, 0] = _wrap(X[:, 0])
    return X, run.f


def _range_rows(X: np.ndarray, q1: np.ndarray, q2: np.ndarray, p: int, bias: bool
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ranges ``r`` (K, N) m, unit directions ``gh`` (K, N, 3) and the pose columns of ``dr/dx`` (K, N, p) at K
    parameter rows ``X = (yaw, t[, b], ...)``: ``dr/dyaw = gh . (e_z x Rz(yaw) q2)``, ``dr/dt = gh``, ``dr/db = 1``
    (the remaining columns are left for the odometry terms)."""
    c, s = np.cos(X[:, 0])[:, None], np.sin(X[:, 0])[:, None]
    Rq2 = np.stack([c * q2[:, 0] - s * q2[:, 1], s * q2[:, 0] + c * q2[:, 1],
                    np.broadcast_to(q2[:, 2], c.shape[:1] + q2.shape[:1])], -1)
    g = Rq2 + X[:, None, 1:4] - q1
    r = np.sqrt(np.einsum("kni,kni->kn", g, g))
    gh = g / r[..., None]
    J = np.empty(r.shape + (p,))
    J[..., 0] = gh[..., 1] * Rq2[..., 0] - gh[..., 0] * Rq2[..., 1]
    J[..., 1:4] = gh
    if bias:
        J[..., 4] = 1.0
    return r, gh, J


def _evaluate_batch(lik: Likelihood4, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NLL, gradients and Fisher informations of the pose-only likelihood at K points (priors included)."""
    r, _, J = _range_rows(X, lik.q1, lik.q2, X.shape[1], lik.cfg.bias)
    e = lik.d - r
    if lik.cfg.bias:
        e = e - X[:, 4:5]
    wv = 1.0 / lik.v
    f = 0.5 * np.einsum("kn,n->k", e * e, wv)
    grad = -np.einsum("knp,kn->kp", J, e * wv)
    F = np.einsum("knp,n,knq->kpq", J, wv, J)
    for i, mean, info in lik.pose_priors():
        dz = X[:, i] - mean
        f = f + 0.5 * dz * dz * info
        grad[:, i] += dz * info
        F[:, i, i] += info
    return f, grad, F


# ------------------------------------------------------------------ the window
def range_variances(w: Window, noise: NoiseModel, q1: np.ndarray, q2: np.ndarray, x: np.ndarray | None,
                    cfg: Dof4Config) -> np.ndarray:
    """Radio variance at the measured ranges, the odometry model's per-sample floor (both UAVs) and the
    message covariances of an :class:`OdomWindow` (when filled) projected on the range direction.

    Without a pose (``x`` None) the direction is unknown and each covariance counts with its mean variance.
    """
    v = noise.range_var_m2(np.asarray(w.d_m, float)).astype(float)
    if cfg.odom_model is not None:
        v = v + 2.0 * cfg.odom_model.floor_std_m**2
    c1, c2 = getattr(w, "cov1_m2", None), getattr(w, "cov2_m2", None)
    if x is None:
        for C in (c1, c2):
            if C is not None:
                v = v + np.einsum("nii->n", C) / 3.0
        return v
    R = rot_z(x[0])
    g = q2 @ R.T + x[1:4] - q1
    gh = g / np.linalg.norm(g, axis=1, keepdims=True)
    if c1 is not None:
        v = v + np.einsum("ni,nij,nj->n", gh, c1, gh)
    if c2 is not None:
        v = v + np.einsum("ni,nij,nj->n", gh @ R, c2, gh @ R)
    return v


def _distinct_minima(X: np.ndarray, f: np.ndarray, F: np.ndarray) -> list[int]:
    """Indices of the distinct minima among refined starts, best first (Mahalanobis with ``F``)."""
    E = X[:, None, :] - X[None, :, :]
    E[..., 0] = (E[..., 0] + np.pi) % (2 * np.pi) - np.pi
    far = (np.sum((E @ F) * E, axis=-1) > 9.0 * F.shape[0]).tolist()
    keep: list[int] = []
    for i in np.argsort(f, kind="stable").tolist():
        if all(far[i][k] for k in keep):
            keep.append(i)
    return keep


def _distinct(a: np.ndarray, b: np.ndarray, F: np.ndarray) -> bool:
    e = a - b
    e[0] = (e[0] + np.pi) % (2 * np.pi) - np.pi
    return float(e @ F @ e) > 9.0 * F.shape[0]


def _observability4(F: np.ndarray, L_m: float) -> Observability:
    M = np.array(F, dtype=float)  # T F T with T = diag(L_m, 1, ...): yaw length-scaled
    M[0, :] *= L_m
    M[:, 0] *= L_m
    ev = np.linalg.eigvalsh(M)
    if not np.all(np.isfinite(ev)) or ev[-1] <= 0:
        return Observability(0, float("inf"), L_m)
    rank = int(np.sum(ev > 1e-12 * ev[-1]))
    cond = float(ev[-1] / ev[0]) if ev[0] > 0 else float("inf")
    # report the rank as out of 6 (4-DoF full rank counts as 6: roll / pitch are fixed by gravity)
    return Observability(rank + 6 - F.shape[0] if rank == F.shape[0] else rank, cond, L_m)


def cov4_to_ros(cov_yt: np.ndarray, roll_pitch_var_rad2: float = ROLL_PITCH_VAR_RAD2) -> np.ndarray:
    """ROS 6x6 (x, y, z, rot X, rot Y, rot Z) from a covariance over ``(yaw, tx, ty, tz)``."""
    out = np.zeros((6, 6))  # (yaw, t) -> rows / columns (5, 0, 1, 2)
    out[5, 5], out[5, :3], out[:3, 5], out[:3, :3] = cov_yt[0, 0], cov_yt[0, 1:], cov_yt[1:, 0], cov_yt[1:, 1:]
    out[3, 3] = out[4, 4] = roll_pitch_var_rad2
    return 0.5 * (out + out.T)


def _profile_ratio(lik: Likelihood4, x: np.ndarray, f: float, cov: np.ndarray) -> float:
    """Smallest NLL rise at yaw +- 3 sigma (the rest re-optimised) over the Gaussian's 4.5 nats."""
    sy = float(np.sqrt(cov[0, 0]))
    pred = 0.5 * PROFILE_K**2
    if not np.isfinite(sy) or sy > np.pi / PROFILE_K:
        return 0.0
    rises = []
    for sgn in (-1.0, 1.0):
        x0 = x.copy()
        x0[0] += sgn * PROFILE_K * sy
        # carry t along the conditional mean: t0 = t + cov_t,yaw / var_yaw * dyaw
        x0[1:] = x[1:] + cov[1:, 0] / cov[0, 0] * (sgn * PROFILE_K * sy)
        _, fp, _, _ = lm_4dof(lik, x0, max_iter=15, fixed_yaw=True)
        rises.append(fp - f)
    return float(min(rises) / pred)


def _published_covariance(lik: Likelihood4, x: np.ndarray, F: np.ndarray, stamps_s: np.ndarray,
                          cfg: Dof4Config) -> np.ndarray:
    """Pose block of the CRLB, widened by the odometry model's random walk when it has one (the sandwich of
    :func:`relloc_ros.estimation.dof4_walk.walk_covariance`)."""
    m = cfg.odom_model
    if m is None or (m.walk_std_m_per_sqrt_s <= 0 and m.max_speed_mps <= 0):
        return np.linalg.inv(_marginal_information(F, cfg.n_pose))
    _, J, gh = lik.residuals(x)
    st = np.asarray(stamps_s, float)
    tau = st - st[st.shape[0] // 2]
    ex = (excess_steps_m(lik.q1, st, m.max_speed_mps), excess_steps_m(lik.q2, st, m.max_speed_mps))
    return walk_covariance(F, J, 1.0 / lik.v, gh, tau, m.walk_std_m_per_sqrt_s, ex)[:cfg.n_pose, :cfg.n_pose]


def residual_chi2(lik: Likelihood4, x: np.ndarray) -> tuple[float, int, float]:
    """The window's residual chi-square against its own noise model (ranges and bearings, priors left out), its
    degrees of freedom (measurements minus all parameters) and the chi-square's ``RESIDUAL_P`` point."""
    e = lik.residuals(x)[0]
    val = float(np.sum(e * e / lik.v))
    m = e.shape[0]
    if lik.bear is not None:
        eb = lik.bearing_residuals(x)[0]
        val += float(np.einsum("n,na,na->", lik.bear.weight, eb, eb))
        m += 2 * int(np.sum(lik.bear.weight > 0))
    dof = max(m - lik.p, 1)
    return val, dof, _chi2_point(dof)


@functools.lru_cache(maxsize=256)
def _chi2_point(dof: int) -> float:
    from scipy.stats import chi2

    return float(chi2.ppf(RESIDUAL_P, dof))


def _marginal_information(F: np.ndarray, n_pose: int) -> np.ndarray:
    """Information of the pose parameters with the odometry parameters marginalised (Schur complement)."""
    if F.shape[0] == n_pose:
        return F
    A, B, C = F[:n_pose, :n_pose], F[:n_pose, n_pose:], F[n_pose:, n_pose:]
    return A - B @ np.linalg.solve(C, B.T)


def solve_window_4dof(w: Window, noise: NoiseModel, cfg: Dof4Config | None = None) -> WindowResult:
    """Estimate the gravity-aligned pose of one window (see the module docstring).

    Returns the same :class:`~relloc_ros.estimation.pipeline.WindowResult` as the 6-DoF pipeline: ``pose`` with
    ``R = Rz(yaw)``, ``cov_ros`` the ROS 6x6 (roll / pitch at :data:`ROLL_PITCH_VAR_RAD2`), ``sdr`` the
    closed-form answer; the bias (and its std) is in ``message`` when it is estimated.

    Raises:
        WindowError: an invalid window, or lever arms without attitudes.
    """
    return _solve_4dof(w, noise, cfg or Dof4Config())[0]


@dataclass(frozen=True)
class OdomPosterior:
    """A window's estimate of its odometry parameters ``(k1, w1, k2, w2)``: mean, covariance (widened like the
    pose's by the odometry walk and glitches) and the prior it was solved with (mean, variances)."""

    mean: np.ndarray
    cov: np.ndarray
    prior_mean: np.ndarray
    prior_var: np.ndarray


def solve_window_4dof_odom(w: Window, noise: NoiseModel, cfg: Dof4Config) -> tuple[WindowResult, OdomPosterior | None]:
    """:func:`solve_window_4dof` and the window's odometry-parameter posterior (None without an odometry model,
    or when the window's message covariances replace the model)."""
    res, lik, x, F = _solve_4dof(w, noise, cfg)
    if not lik.nuis:
        return res, None
    j = lik.cfg.n_pose
    C = _odometry_covariance(lik, x, F, w.stamps_s, lik.cfg)
    return res, OdomPosterior(x[j:].copy(), C, lik.prior_mean.copy(), 1.0 / lik.prior_info)


def _odometry_covariance(lik: Likelihood4, x: np.ndarray, F: np.ndarray, stamps_s: np.ndarray,
                         cfg: Dof4Config) -> np.ndarray:
    """Odometry-parameter block of the covariance: the inverse Fisher information, widened by the model's
    random walk and glitches (the sandwich of :func:`_published_covariance`)."""
    j, m = cfg.n_pose, cfg.odom_model
    if m.walk_std_m_per_sqrt_s <= 0 and m.max_speed_mps <= 0:
        return np.linalg.inv(F)[j:, j:]
    _, J, gh = lik.residuals(x)
    st = np.asarray(stamps_s, float)
    ex = (excess_steps_m(lik.q1, st, m.max_speed_mps), excess_steps_m(lik.q2, st, m.max_speed_mps))
    return walk_covariance(F, J, 1.0 / lik.v, gh, st - st[st.shape[0] // 2], m.walk_std_m_per_sqrt_s, ex)[j:, j:]


def _stage1_minima(lik0: Likelihood4, v0: np.ndarray, x_cf: np.ndarray) -> list[np.ndarray]:
    """Stage 1: the closed form and the yaw profile's local minima refined at once on a pose-only likelihood;
    its best ``STAGE2`` distinct minima."""
    prof, f_prof = profile_starts_nll(lik0, v0)
    starts = np.vstack([x_cf, prof])
    starts = starts[_profile_minima(f_prof)]
    X1, f1 = lm_batch_4dof(lik0, starts, max_iter=STAGE1_ITER, tol=STAGE1_TOL)
    best1 = int(np.argmin(f1))
    firsts = _distinct_minima(X1, f1, lm_4dof(lik0, X1[best1], max_iter=0)[2]) if len(f1) > 1 else [0]
    return [X1[i] for i in firsts[:STAGE2]]


def _solve_4dof(w: Window, noise: NoiseModel, cfg: Dof4Config
                ) -> tuple[WindowResult, Likelihood4, np.ndarray, np.ndarray]:
    """The body of :func:`solve_window_4dof`: the result, the final likelihood, its optimum and Fisher information."""
    t0 = time.perf_counter()
    validate_window(w, 6 + cfg.bias, need_bearings=cfg.bearings)
    bear = bearing_data(w, noise, cfg)
    if getattr(w, "cov1_m2", None) is not None and getattr(w, "cov2_m2", None) is not None:
        cfg = replace(cfg, odom_model=None)  # the odometry's own covariances take the model's place
    q1, q2 = antenna_positions(w, cfg)
    d = np.asarray(w.d_m, float)
    L_m = length_scale_m(q1, q2, d)
    v = range_variances(w, noise, q1, q2, None, cfg)
    lik = Likelihood4(q1, q2, d, v, cfg, w.stamps_s)
    nu0 = lik.nuisance_start()
    c1, c2 = lik.positions(np.concatenate((np.zeros(cfg.n_pose), nu0)))
    x_cf, gap = closed_form_4dof(c1, c2, d, v, cfg, L_m)
    v0 = v
    projected = getattr(w, "cov1_m2", None) is not None or getattr(w, "cov2_m2", None) is not None
    if projected:  # message covariances: their projection on the range direction depends on the pose
        v = range_variances(w, noise, q1, q2, x_cf, cfg)
    # stage 1: the closed form and the profile's local minima refined at once on the pose-only likelihood
    # (odometry at its prior mean)
    cfg0 = cfg if cfg.odom_model is None else replace(cfg, odom_model=None)
    stage2 = _stage1_minima(Likelihood4(c1, c2, d, v, cfg0), v0, x_cf)
    if np.any(nu0):  # a calibrated odometry prior: the uncorrected odometry's basins too (a prior mean a sigma off
        # can move the right basin out of the corrected profile's reach)
        stage2 += _stage1_minima(Likelihood4(q1, q2, d, v, cfg0), v0, x_cf)
    # stage 2: the best distinct minima to full precision, with the odometry parameters when modelled
    lik = Likelihood4(q1, q2, d, v, cfg, w.stamps_s, bear)
    found = sorted((lm_4dof(lik, np.concatenate((x1, nu0))) for x1 in stage2), key=lambda r: r[1])
    x, f, F, _ = found[0]
    v2 = range_variances(w, noise, q1, q2, x, cfg) if projected else v
    if projected and not np.allclose(v2, v):  # message covariances re-projected at the answer
        lik = Likelihood4(q1, q2, d, v2, cfg, w.stamps_s, bear)
        x, f, F, _ = lm_4dof(lik, x)
        found = [(x, f, F, True)] + [(r[0], lik.evaluate(r[0])[0], r[2], r[3]) for r in found[1:]]
    cert = Certificate("relaxation_gap", gap < 1e-6, float("nan"), float("nan"), gap)
    pose = Pose(rot_z(x[0]), x[1:4].copy())
    sdr = Estimate(METHOD_4DOF, rot_z(x_cf[0]), x_cf[1:4].copy(), np.array([0.0, 0.0, x_cf[0]]), "closed_form",
                   gap, 0.0, 0.0, 0)
    npose = cfg.n_pose
    Fm = _marginal_information(F, npose)
    obs = _observability4(Fm, L_m)
    others = [r for r in found[1:] if _distinct(r[0][:npose], x[:npose], Fm)]
    gap_nats = min((r[1] - f for r in others), default=float("inf"))
    status, message, candidates, ratio = "ok", "", (), float("nan")
    if obs.rank < 6 or obs.cond >= COND_LIMIT:
        status = "unobservable"
        message = (f"4-DoF Fisher information (yaw length-scaled) rank {min(obs.rank, npose)}/{npose}, condition"
                   f" {obs.cond:.2e}" + ("; tz needs a prior on level motion (tz_prior_m)"
                                         if cfg.tz_prior_m is None else ""))
        cov = np.linalg.inv(Fm + np.eye(npose) / UNINFORMATIVE_VAR)
    else:
        cov = _published_covariance(lik, x, F, w.stamps_s, cfg)
        if gap_nats < AMBIGUITY_NATS:
            status = "ambiguous"
            keep = [r for r in others if r[1] - f < AMBIGUITY_NATS]
            message = f"{1 + len(keep)} likelihood minima within {AMBIGUITY_NATS} nats (second-best gap {gap_nats:.3g})"
            candidates = (pose, *(Pose(rot_z(r[0][0]), r[0][1:4].copy()) for r in keep))
            wts = np.exp(-(np.array([r[1] for r in keep]) - f))
            mix = cov.copy()
            for wt, r in zip(wts / (1 + wts.sum()), keep, strict=True):
                e = r[0][:npose] - x[:npose]
                e[0] = (e[0] + np.pi) % (2 * np.pi) - np.pi
                mix += wt * np.outer(e, e)
            cov = mix
        elif cfg.profile_check:
            ratio = _profile_ratio(lik, x, f, np.linalg.inv(F))
            if ratio < PROFILE_RATIO:
                status = "ambiguous"
                message = (f"profile check failed: yaw +-{PROFILE_K:g} sigma raises the NLL {ratio * 4.5:.2f} nats"
                           f" where the CRLB's Gaussian predicts 4.5 (ratio {ratio:.2f})")
        if status == "ok":
            chi2, dof, limit = residual_chi2(lik, x)
            if chi2 > limit:
                status = "inconsistent"
                message = (f"residual chi-square {chi2:.1f} over {dof} degrees of freedom exceeds its"
                           f" {100 * RESIDUAL_P:g} % point {limit:.1f}: the noise model cannot explain the ranges")
    notes = []
    if cfg.bias:
        notes.append(f"bias {x[4]:+.3f} m (std {np.sqrt(cov[4, 4]):.3f} m)")
    if bear is not None and bear.dropped_fov:
        notes.append(f"{bear.dropped_fov} bearings outside the AoA field of view dropped")
    message = "; ".join([message, *notes] if message else notes)
    cov_ros = cov4_to_ros(cov[:4, :4])
    cov_left = _ros_to_left(cov_ros)
    bound = Crlb(np.linalg.inv(cov_left), cov_left, cov_left, 6 if status == "ok" else obs.rank, obs.cond)
    return WindowResult(
        method=METHOD_4DOF, pose=pose, cov_ros=cov_ros, bound=bound, sdr=sdr, status=status, message=message,
        candidates=candidates, solve_time_s=time.perf_counter() - t0, certificate=cert, path="closed_form",
        refined=True, nll=float(f), ambiguity_gap_nats=gap_nats, observability=obs, laplace_ratio=ratio,
        covariance_inflation=1.0 if status == "ok" else float("nan")), lik, x, F


def _ros_to_left(cov_ros: np.ndarray) -> np.ndarray:
    out = np.empty_like(cov_ros)  # blocks (t, rot) -> (rot, t)
    out[:3, :3], out[:3, 3:] = cov_ros[3:, 3:], cov_ros[3:, :3]
    out[3:, :3], out[3:, 3:] = cov_ros[:3, 3:], cov_ros[:3, :3]
    return out


@dataclass(frozen=True)
class Solution4:
    """The 4-DoF parameters of a result: yaw (rad), t (m), covariance over (yaw, tx, ty, tz)."""

    yaw_rad: float
    t_m: np.ndarray
    cov: np.ndarray = field(repr=False)

    @classmethod
    def of(cls, res: WindowResult) -> Solution4:
        """From a :func:`solve_window_4dof` result (its ROS covariance's yaw / t blocks)."""
        idx = [5, 0, 1, 2]
        return cls(float(np.arctan2(res.pose.R[1, 0], res.pose.R[0, 0])), res.pose.t_m.copy(),
                   res.cov_ros[np.ix_(idx, idx)].copy())
