"""A fused track of the 4-DoF transform between two odometry frames, and the peer's pose composed from it.

The transform ``odom1_T_odom2`` is nearly constant: it changes only as the odometries drift. The track
keeps ``x = (yaw, tx, ty, tz)`` and its covariance ``P`` and, per window estimate ``(z, C)`` at stamp s:

1. predicts with the odometries' drift, a random walk: each UAV's heading drifts (rate ``yaw_rate_std_rad``,
   rad / sqrt(s)) about the UAV's *current* position, which turns the transform about that point:
   UAV 2's drift ``dpsi2`` moves ``(yaw, t)`` by ``(1, -ez x (Rz p2))`` per radian, UAV 1's ``dpsi1`` by
   ``(-1, -ez x (t - p1))``; positions drift by ``t_rate_std_m`` (m / sqrt(s)) in each axis (scale errors):
   ``P += dt (q_psi (j1 j1^T + j2 j2^T) + q_t diag(0, 1, 1, 1))`` with ``q_t = t_rate^2 + 2 walk^2`` (the
   odometry position walk of both UAVs), the mean unchanged. Far from its origin an
   odometry frame's small heading drift is a large translation drift: the model says so. Odometry glitches
   (steps beyond the platform's top speed ``max_speed_mps``, seen by :meth:`FusedTrack.observe_odometry`)
   move the transform by about their summed excess distance: its square is added to the tx, ty variances;
2. gates: an innovation whose Mahalanobis norm exceeds the chi^2(4) 99.9 % point (18.5) is rejected and
   counted; after ``reset_after`` consecutive rejections the track restarts from the window (a jump the
   drift model cannot explain: a relocalised odometry, a wrong window);
3. fuses information-weighted: ``P+ = (P^-1 + w C^-1)^-1``, ``x+ = x + P+ w C^-1 (z - x)`` (yaw innovation
   wrapped to (-pi, pi]) with ``w = information_scale``: overlapping windows share samples, so their
   information is counted with the fraction they do not share (``stride / window``).

:func:`peer_pose` composes the fused transform with UAV 2's latest odometry pose: UAV 2 in UAV 1's
odometry frame, ``(Rz(yaw) R2, Rz(yaw) p2 + t)``, with the transform's covariance carried to the point
(ROS order, left perturbation; roll / pitch at the 4-DoF fixed variance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relloc_ros.core.so3 import rot_z
from relloc_ros.core.types import Pose
from relloc_ros.estimation.dof4 import ROLL_PITCH_VAR_RAD2, cov4_to_ros
from relloc_ros.estimation.dof4_walk import excess_steps_m

__all__ = ["TrackConfig", "FusedTrack", "peer_pose", "CHI2_4_999"]

CHI2_4_999 = 18.467


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


@dataclass(frozen=True)
class TrackConfig:
    """Drift model and fusion options.

    Attributes:
        yaw_rate_std_rad: random-walk rate of each UAV's odometry heading (rad / sqrt(s)).
        t_rate_std_m: random-walk rate of each translation component (m / sqrt(s)).
        information_scale: weight of a window's information (``stride / window`` for overlapping windows).
        gate_chi2: Mahalanobis gate of an innovation (4 DoF).
        reset_after: consecutive gated windows that restart the track.
        max_speed_mps: the platforms' top speed (m/s); odometry steps beyond it are glitches (0 = no limit).
        odom_walk_std_m_per_sqrt_s: each UAV's odometry position random walk (the window model's,
            :class:`relloc_ros.io.odometry.OdomErrorModel`); both UAVs' walks move ``t``, so ``2 walk^2`` is added to
            ``t_rate_std_m^2``.
    """

    yaw_rate_std_rad: float = 0.015
    t_rate_std_m: float = 0.02
    information_scale: float = 1.0
    gate_chi2: float = CHI2_4_999
    reset_after: int = 3
    max_speed_mps: float = 0.0
    odom_walk_std_m_per_sqrt_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("yaw_rate_std_rad", "t_rate_std_m", "information_scale", "gate_chi2", "max_speed_mps",
                     "odom_walk_std_m_per_sqrt_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"TrackConfig.{name} must be finite and >= 0, got {v!r}")
        if not 0 < self.information_scale <= 1:
            raise ValueError(f"information_scale must be in (0, 1], got {self.information_scale!r}")
        if int(self.reset_after) != self.reset_after or self.reset_after < 1:
            raise ValueError(f"reset_after must be an integer >= 1, got {self.reset_after!r}")


class FusedTrack:
    """The fused 4-DoF transform (see the module docstring).

    Attributes:
        x: (yaw rad, tx, ty, tz m), or None before the first window.
        P: its 4x4 covariance.
        stamp_ns: stamp of the last update.
        updates, gated, resets: counters.
    """

    def __init__(self, config: TrackConfig | None = None) -> None:
        self.config = config or TrackConfig()
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.stamp_ns: int | None = None
        self.updates = self.gated = self.resets = 0
        self._gated_run = 0
        self.p1_m, self.p2_m = np.zeros(3), np.zeros(3)
        self.jump_var_m2 = 0.0
        self._seen_ns: int | None = None

    def observe_odometry(self, stamps_ns: np.ndarray, p1_m: np.ndarray, p2_m: np.ndarray) -> float:
        """Both UAVs' odometry positions over a window (every window, published or not): per UAV the square of
        the distance its steps since the last call travel beyond ``max_speed_mps`` (taken as one coherent jump)
        is added to the translation variance of the next prediction. Returns the variance added (m^2)."""
        st = np.asarray(stamps_ns, np.int64)
        if self.config.max_speed_mps <= 0 or st.size < 2:
            return 0.0
        i0 = 0 if self._seen_ns is None else max(int(np.searchsorted(st, self._seen_ns)) - 1, 0)
        self._seen_ns = int(st[-1]) if self._seen_ns is None else max(self._seen_ns, int(st[-1]))
        ts = st[i0:] / 1e9
        add = sum(float(np.sum(excess_steps_m(np.asarray(p, float)[i0:], ts, self.config.max_speed_mps))) ** 2
                  for p in (p1_m, p2_m))
        self.jump_var_m2 += add
        return add

    def _q(self, dt_s: float) -> np.ndarray:
        c = self.config
        R = rot_z(self.x[0])
        a2 = R @ self.p2_m
        j2 = np.array([1.0, a2[1], -a2[0], 0.0])  # -ez x (R p2)
        b1 = self.x[1:] - self.p1_m
        j1 = np.array([-1.0, b1[1], -b1[0], 0.0])  # -ez x (t - p1)
        qt = c.t_rate_std_m**2 + 2.0 * c.odom_walk_std_m_per_sqrt_s**2
        Q = c.yaw_rate_std_rad**2 * (np.outer(j1, j1) + np.outer(j2, j2)) + np.diag([0.0, qt, qt, qt])
        return Q * max(dt_s, 0.0) + np.diag([0.0, self.jump_var_m2, self.jump_var_m2, 0.0])

    def predicted(self, stamp_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Mean and covariance carried to ``stamp_ns`` by the drift model (no data)."""
        if self.x is None:
            raise ValueError("the track has no estimate yet")
        return self.x.copy(), self.P + self._q((stamp_ns - self.stamp_ns) / 1e9)

    def set_positions(self, p1_m: np.ndarray, p2_m: np.ndarray) -> None:
        """Both UAVs' current odometry positions (m), the points their heading drifts turn about."""
        self.p1_m, self.p2_m = np.asarray(p1_m, float).copy(), np.asarray(p2_m, float).copy()

    def update(self, stamp_ns: int, yaw_rad: float, t_m: np.ndarray, cov4: np.ndarray) -> bool:
        """Fuse one window estimate (covariance over yaw, tx, ty, tz); returns False when gated out.

        Call :meth:`set_positions` first with the UAVs' positions (else their odometry origins are used).

        Raises:
            ValueError: a non-finite estimate or a covariance that is not positive definite.
        """
        z = np.r_[yaw_rad, np.asarray(t_m, float)]
        C = 0.5 * (np.asarray(cov4, float) + np.asarray(cov4, float).T)
        if z.shape != (4,) or C.shape != (4, 4) or not (np.all(np.isfinite(z)) and np.all(np.isfinite(C))):
            raise ValueError("window estimate must be 4 finite numbers with a finite 4x4 covariance")
        Ci = np.linalg.inv(np.linalg.cholesky(C)) if np.all(np.linalg.eigvalsh(C) > 0) else None
        if Ci is None:
            raise ValueError("window covariance is not positive definite")
        Cinv = Ci.T @ Ci * self.config.information_scale
        if self.x is None or (stamp_ns <= self.stamp_ns):
            if self.x is not None:
                return False  # out of order: ignored
            self._reset(stamp_ns, z, C / self.config.information_scale)
            return True
        x, P = self.predicted(stamp_ns)
        e = z - x
        e[0] = _wrap(e[0])
        S = P + C
        m2 = float(e @ np.linalg.solve(S, e))
        if m2 > self.config.gate_chi2:
            self.gated += 1
            self._gated_run += 1
            if self._gated_run >= self.config.reset_after:
                self.resets += 1
                self._reset(stamp_ns, z, C / self.config.information_scale)
                return True
            self.P, self.stamp_ns, self.jump_var_m2 = P, stamp_ns, 0.0
            return False
        Pn = np.linalg.inv(np.linalg.inv(P) + Cinv)
        xn = x + Pn @ (Cinv @ e)
        xn[0] = _wrap(xn[0])
        self.x, self.P, self.stamp_ns = xn, 0.5 * (Pn + Pn.T), stamp_ns
        self.jump_var_m2 = 0.0
        self.updates += 1
        self._gated_run = 0
        return True

    def _reset(self, stamp_ns: int, z: np.ndarray, C: np.ndarray) -> None:
        self.x, self.P, self.stamp_ns = z.copy(), C.copy(), stamp_ns
        self.jump_var_m2 = 0.0
        self.updates += 1
        self._gated_run = 0

    def pose(self) -> Pose:
        """The fused transform as a :class:`Pose` (UAV 2's odometry frame -> UAV 1's)."""
        return Pose(rot_z(self.x[0]), self.x[1:].copy())

    def cov_ros(self, stamp_ns: int | None = None) -> np.ndarray:
        """ROS 6x6 covariance of the fused transform (predicted to ``stamp_ns`` when given)."""
        P = self.P if stamp_ns is None else self.predicted(stamp_ns)[1]
        return cov4_to_ros(P)


def peer_pose(x: np.ndarray, P: np.ndarray, p2_m: np.ndarray, R2: np.ndarray) -> tuple[Pose, np.ndarray]:
    """UAV 2's pose in UAV 1's odometry frame and its ROS 6x6 covariance, from the transform ``(x, P)``.

    ``P`` over (yaw, tx, ty, tz); the position varies as ``dp = dt + dyaw ez x (Rz p2)``, the heading as dyaw.
    """
    R = rot_z(x[0])
    rp = R @ np.asarray(p2_m, float)
    J = np.zeros((6, 4))  # ROS (x, y, z, rx, ry, rz) from (yaw, tx, ty, tz)
    J[0:3, 1:4] = np.eye(3)
    J[0:3, 0] = np.array([-rp[1], rp[0], 0.0])
    J[5, 0] = 1.0
    cov = J @ P @ J.T
    cov[3, 3] += ROLL_PITCH_VAR_RAD2
    cov[4, 4] += ROLL_PITCH_VAR_RAD2
    return Pose(R @ np.asarray(R2, float), rp + x[1:]), 0.5 * (cov + cov.T)
