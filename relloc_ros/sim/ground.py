"""A synthetic ground-robot run: two level robots, slow (~0.15 m/s), 2-6 m apart, UWB ranges, drifting odometry.

Each robot follows a unicycle path (speed ``speed_mps``, a smooth yaw rate) in a world frame ``W`` at height
0. Its odometry integrates its true speed times ``1 + scale_error`` and its true yaw rate plus
``heading_drift_rad_per_s`` from the identity (REP-105 ``odom``: starts at the robot, z up), as a wheel or VIO
odometry does; ``odom_walk_std_m_per_sqrt_s`` adds a horizontal random walk to each odometry position (slip
and a wandering heading, which the per-window scale / drift model cannot remove).
The truth to estimate is UAV 2's odometry frame in UAV 1's,
``odom1_T_odom2(t) = inv(W_T_odom1(t)) W_T_odom2(t)`` with ``W_T_odomX(t) = W_T_X(t) inv(odomX_T_X(t))``;
it drifts with the odometry. Ranges are between the antennas (lever arms in each body frame) with
Gaussian noise ``range_std_m`` and a constant ``bias_m``.

:func:`ground_run` returns the stamped arrays; :func:`feed` pushes them into an
:class:`~relloc_ros.io.odometry.OdomAssembler` as a live run or a bag would.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relloc_ros.core.so3 import rot_z

__all__ = ["GroundConfig", "GroundRun", "ground_run", "feed", "yaw_quat"]


@dataclass(frozen=True)
class GroundConfig:
    """Parameters of the synthetic ground run (see the module docstring)."""

    duration_s: float = 120.0
    rate_hz: float = 10.0
    speed_mps: float = 0.15
    start2_m: tuple[float, float] = (3.0, 2.0)
    yaw0_rad: tuple[float, float] = (0.3, 2.2)
    scale_error: tuple[float, float] = (0.10, 0.08)
    heading_drift_rad_per_s: tuple[float, float] = (0.0035, -0.003)
    range_std_m: float = 0.1
    bias_m: float = 0.0
    lever1_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lever2_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    odom_walk_std_m_per_sqrt_s: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class GroundRun:
    """Stamps (ns), both odometry tracks (positions, yaws), ranges and the drifting truth at every stamp."""

    stamps_ns: np.ndarray
    odom_p_m: tuple[np.ndarray, np.ndarray]
    odom_yaw_rad: tuple[np.ndarray, np.ndarray]
    d_m: np.ndarray
    truth_yaw_rad: np.ndarray
    truth_t_m: np.ndarray
    world_p_m: tuple[np.ndarray, np.ndarray]
    world_yaw_rad: tuple[np.ndarray, np.ndarray]


def _unicycle(p0: np.ndarray, yaw0: float, v: np.ndarray, w: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    yaw = yaw0 + np.r_[0.0, np.cumsum(w[:-1] * dt)]
    step = np.column_stack([v * np.cos(yaw), v * np.sin(yaw)]) * dt
    p = p0 + np.vstack([np.zeros(2), np.cumsum(step[:-1], axis=0)])
    return p, yaw


def _yaw_rate(ts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    a, b = rng.uniform(0.25, 0.4), rng.uniform(0.1, 0.2)
    f1, f2 = rng.uniform(0.15, 0.3), rng.uniform(0.04, 0.08)
    ph = rng.uniform(0, 2 * np.pi, 2)
    return a * np.sin(f1 * ts + ph[0]) + b * np.sin(f2 * ts + ph[1])


def _keep_apart(p1: np.ndarray, p2: np.ndarray) -> bool:
    d = np.linalg.norm(p1 - p2, axis=1)
    return bool(d.min() > 1.5 and d.max() < 7.0)


def ground_run(cfg: GroundConfig | None = None) -> GroundRun:
    """Simulate the run (seeded by ``cfg.seed``); paths are redrawn until the robots stay 1.5-7 m apart."""
    cfg = cfg or GroundConfig()
    rng = np.random.default_rng(cfg.seed)
    dt = 1.0 / cfg.rate_hz
    n = int(round(cfg.duration_s * cfg.rate_hz))
    ts = np.arange(n) * dt
    starts = (np.zeros(2), np.asarray(cfg.start2_m, float))
    for _ in range(200):
        tracks = []
        for k in range(2):
            w = _yaw_rate(ts, rng)
            tracks.append((_unicycle(starts[k], cfg.yaw0_rad[k], np.full(n, cfg.speed_mps), w, dt), w))
        if _keep_apart(tracks[0][0][0], tracks[1][0][0]):
            break
    world_p, world_yaw, odom_p, odom_yaw = [], [], [], []
    for k, ((pw, yw), w) in enumerate(tracks):
        po, yo = _unicycle(np.zeros(2), 0.0, np.full(n, cfg.speed_mps * (1 + cfg.scale_error[k])),
                           w + cfg.heading_drift_rad_per_s[k], dt)
        if cfg.odom_walk_std_m_per_sqrt_s > 0:
            steps = cfg.odom_walk_std_m_per_sqrt_s * np.sqrt(dt) * rng.standard_normal((n, 2))
            po = po + np.cumsum(steps, axis=0) - steps[0]
        world_p.append(np.column_stack([pw, np.zeros(n)]))
        world_yaw.append(yw)
        odom_p.append(np.column_stack([po, np.zeros(n)]))
        odom_yaw.append(yo)
    # W_T_odomk = W_T_k inv(odomk_T_k): yaw_Wo = yaw_W - yaw_o, t_Wo = p_W - Rz(yaw_Wo) p_o
    yaw_wo = [world_yaw[k] - odom_yaw[k] for k in range(2)]
    t_wo = [world_p[k] - np.einsum("nij,nj->ni", np.array([rot_z(a) for a in yaw_wo[k]]), odom_p[k])
            for k in range(2)]
    truth_yaw = yaw_wo[1] - yaw_wo[0]
    R1T = np.array([rot_z(-a) for a in yaw_wo[0]])
    truth_t = np.einsum("nij,nj->ni", R1T, t_wo[1] - t_wo[0])
    a1 = world_p[0] + np.einsum("nij,j->ni", np.array([rot_z(a) for a in world_yaw[0]]), np.asarray(cfg.lever1_m))
    a2 = world_p[1] + np.einsum("nij,j->ni", np.array([rot_z(a) for a in world_yaw[1]]), np.asarray(cfg.lever2_m))
    d = np.linalg.norm(a2 - a1, axis=1) + cfg.bias_m + cfg.range_std_m * rng.standard_normal(n)
    stamps = (1_700_000_000 * 10**9 + np.round(ts * 1e9)).astype(np.int64)
    return GroundRun(stamps, (odom_p[0], odom_p[1]), (odom_yaw[0], odom_yaw[1]), d,
                     (truth_yaw + np.pi) % (2 * np.pi) - np.pi, truth_t, (world_p[0], world_p[1]),
                     (world_yaw[0], world_yaw[1]))


def yaw_quat(yaw_rad: float) -> np.ndarray:
    """Quaternion ``(x, y, z, w)`` of a yaw."""
    return np.array([0.0, 0.0, np.sin(0.5 * yaw_rad), np.cos(0.5 * yaw_rad)])


def feed(run: GroundRun, asm, on_window=None) -> list:
    """Push the run into ``asm`` (an :class:`~relloc_ros.io.odometry.OdomAssembler`) in stamp order (odometry first at
    each stamp); returns the windows."""
    out = []
    for i, s in enumerate(run.stamps_ns):
        for k in (1, 2):
            asm.add_odom(k, int(s), run.odom_p_m[k - 1][i], yaw_quat(run.odom_yaw_rad[k - 1][i]))
        asm.add_range(int(s), float(run.d_m[i]))
        while (w := asm.pop_window()) is not None:
            out.append(w if on_window is None else on_window(w))
    asm.flush()
    while (w := asm.pop_window()) is not None:
        out.append(w if on_window is None else on_window(w))
    return out
