"""Odometry calibration learned across windows: each UAV's persistent distance-scale error and heading-drift rate.

A window estimates its own odometry parameters ``(k1, w1, k2, w2)`` (:class:`relloc_ros.io.odometry.OdomErrorModel`)
with the pose, but weakly: on slow robots with a short baseline their posterior std is 0.03-0.09 against a prior
of 0.1, so a window's prior pulls them towards its mean. When the odometry over-reads distances by 10 % in every
window (a wheel-radius or VIO-scale calibration), a prior centred at 0 biases each window the same way, and
fusion over windows cannot average that out. The calibration here splits each parameter into a persistent part
``K`` (per UAV, the state) and a per-window variation ``delta ~ N(0, window_std^2)``:

1. **prior for the next window:** ``N(K_hat, diag(P) + window_std^2)`` (:meth:`OdomCalibration.prior`). The state
   starts at the model's prior with ``P0 = model_std^2 - window_std^2``, so the first window is solved exactly as
   without calibration;
2. **what a window measured:** its posterior ``N(mu, S)`` over the four parameters (widened by the odometry walk
   like its pose covariance) divided by the prior it was solved with, ``Pi``: information ``I = S^-1 - Pi^-1``
   (clipped to its positive part, times ``information_scale`` for overlapping windows), ``I z = S^-1 mu - Pi^-1 m``;
3. **update:** in the directions ``I`` informs, ``z ~ N(K, I^-1 + window_std^2)``: a Kalman update of ``K``,
   gated at the chi^2 99.9 % point of its innovation (counted). The caller passes only confident windows
   whose odometry glitches (steps beyond the platform's top speed) are small (:meth:`OdomCalibration.accepts`):
   a glitch reads as a scale error of its excess distance over the path length.

What is observable: within a window the ranges see a scale error only through the displacements relative to
the middle sample, so ``k_i`` is informed in proportion to how far UAV i moves and how much of that motion lies
along the range direction; heading drift ``w_i`` needs motion *across* the range direction, late and early in
the window (it turns the displacement by ``w_i tau``). Both correlate with yaw and translation, which is why the
window alone cannot pin them. Over windows whose geometry changes, the persistent parts are observable; a run
of windows with the same geometry informs only their combination with the pose.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.types import Window
from relloc_ros.estimation.dof4 import Dof4Config, OdomPosterior, OdomPrior, solve_window_4dof, solve_window_4dof_odom
from relloc_ros.estimation.dof4_walk import excess_steps_m
from relloc_ros.io.odometry import OdomErrorModel

__all__ = ["OdomCalibConfig", "OdomCalibration", "CHI2_999", "solve_window_calibrated"]

#: chi^2 99.9 % points by degrees of freedom 1..4.
CHI2_999 = (10.828, 13.816, 16.266, 18.467)


@dataclass(frozen=True)
class OdomCalibConfig:
    """Options of :class:`OdomCalibration`.

    Attributes:
        scale_window_std: std of a window's scale error about the persistent scale (0 < it < the model's
            ``scale_error``).
        drift_window_std_rad_per_s: the same for the heading-drift rate (rad/s); None = the drift rates are not
            calibrated (each window keeps the model's prior on them).
        information_scale: weight of a window's information (``stride / window`` for overlapping windows).
    """

    scale_window_std: float = 0.05
    drift_window_std_rad_per_s: float | None = None
    information_scale: float = 1.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.scale_window_std) and self.scale_window_std > 0):
            raise ValueError(f"scale_window_std must be > 0, got {self.scale_window_std!r}")
        d = self.drift_window_std_rad_per_s
        if d is not None and not (np.isfinite(d) and d > 0):
            raise ValueError(f"drift_window_std_rad_per_s must be > 0 or None, got {d!r}")
        if not 0 < self.information_scale <= 1:
            raise ValueError(f"information_scale must be in (0, 1], got {self.information_scale!r}")


class OdomCalibration:
    """Persistent odometry parameters ``K = (k1, w1, k2, w2)`` across windows (see the module docstring).

    Attributes:
        K: (4,) estimate; P: (4, 4) its covariance; updates, gated: counters.
    """

    def __init__(self, model: OdomErrorModel, config: OdomCalibConfig | None = None) -> None:
        self.config = c = config or OdomCalibConfig()
        if c.scale_window_std >= model.scale_error:
            raise ValueError(f"scale_window_std {c.scale_window_std} must be below the model's scale_error "
                             f"{model.scale_error}")
        if c.drift_window_std_rad_per_s is not None and c.drift_window_std_rad_per_s >= model.heading_drift_rad_per_s:
            raise ValueError(f"drift_window_std_rad_per_s {c.drift_window_std_rad_per_s} must be below the model's "
                             f"heading_drift_rad_per_s {model.heading_drift_rad_per_s}")
        self.model = model
        d_win = c.drift_window_std_rad_per_s if c.drift_window_std_rad_per_s is not None else 0.0
        self.window_var = np.array([c.scale_window_std, d_win] * 2) ** 2
        self.K = np.array([model.scale_mean, 0.0] * 2)
        self.P = np.diag(np.array([model.scale_error, model.heading_drift_rad_per_s] * 2) ** 2 - self.window_var)
        #: parameters the calibration learns (the drift rates only with a drift window std)
        self.learn = np.array([True, c.drift_window_std_rad_per_s is not None] * 2)
        self.updates = self.gated = 0

    def prior(self) -> OdomPrior:
        """The prior of the next window's odometry parameters."""
        std = np.sqrt(np.diag(self.P) + self.window_var)
        return OdomPrior(tuple(float(v) for v in self.K), tuple(float(v) for v in std))

    def accepts(self, stamps_s: np.ndarray, p1_m: np.ndarray, p2_m: np.ndarray) -> bool:
        """Whether a window's odometry may teach the calibration: for each UAV the distance its steps travel beyond
        the model's top speed (``max_speed_mps``; 0 = no check) stays below half a window's scale spread of its
        path length (the scale error such a glitch fakes)."""
        if self.model.max_speed_mps <= 0:
            return True
        st = np.asarray(stamps_s, float)
        for p in (p1_m, p2_m):
            p = np.asarray(p, float)
            path = float(np.sum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)))
            excess = float(np.sum(excess_steps_m(p, st, self.model.max_speed_mps)))
            if excess > 0.5 * self.config.scale_window_std * path:
                return False
        return True

    def update(self, post: OdomPosterior) -> bool:
        """Learn from one window's posterior (solved with :meth:`prior`); False when it informs nothing or is gated.

        Raises:
            ValueError: a non-finite posterior.
        """
        mu, S = np.asarray(post.mean, float), np.asarray(post.cov, float)
        if mu.shape != (4,) or S.shape != (4, 4) or not (np.all(np.isfinite(mu)) and np.all(np.isfinite(S))):
            raise ValueError("odometry posterior must be 4 finite numbers with a finite 4x4 covariance")
        # the learnt parameters' marginal posterior over their (independent) prior marginal: what the data said
        sel = np.flatnonzero(self.learn)
        Sm = np.linalg.inv(0.5 * (S + S.T)[np.ix_(sel, sel)])
        pri = 1.0 / np.asarray(post.prior_var, float)[sel]
        info_s = Sm - np.diag(pri)
        y_s = Sm @ mu[sel] - pri * np.asarray(post.prior_mean, float)[sel]
        ev, U = np.linalg.eigh(0.5 * (info_s + info_s.T))
        keep = ev > 1e-9 * max(float(ev.max()), 1e-300)
        if not np.any(keep):
            return False
        U, lam = U[:, keep], ev[keep] * self.config.information_scale
        z = U.T @ y_s / ev[keep]  # the measurement in the informed directions (H K = U^T K)
        H = np.zeros((U.shape[1], 4))
        H[:, sel] = U.T
        R = np.diag(1.0 / lam) + U.T @ np.diag(self.window_var[sel]) @ U
        Sinn = H @ self.P @ H.T + R
        e = z - H @ self.K
        if float(e @ np.linalg.solve(Sinn, e)) > CHI2_999[min(e.size, 4) - 1]:
            self.gated += 1
            return False
        Kg = self.P @ H.T @ np.linalg.inv(Sinn)
        self.K = self.K + Kg @ e
        Pn = (np.eye(4) - Kg @ H) @ self.P
        self.P = 0.5 * (Pn + Pn.T)
        self.updates += 1
        return True


def solve_window_calibrated(w: Window, noise: NoiseModel, cfg: Dof4Config, calibration: OdomCalibration | None):
    """:func:`relloc_ros.estimation.dof4.solve_window_4dof` under the calibration's prior, learning from the window
    when it is ``ok`` and its odometry glitches are small (:meth:`OdomCalibration.accepts`); without a calibration
    or an odometry model, the plain solve. Returns the :class:`~relloc_ros.estimation.pipeline.WindowResult`."""
    if calibration is None or cfg.odom_model is None:
        return solve_window_4dof(w, noise, cfg)
    res, post = solve_window_4dof_odom(w, noise, replace(cfg, odom_prior=calibration.prior()))
    if res.status == "ok" and post is not None and calibration.accepts(w.stamps_s, w.p1_m, w.p2_m):
        calibration.update(post)
    return res
