"""Measurement windows, trajectories s1-s4 and the simulation of noisy windows.

Frames: UAV 1's frame is the global frame (``p1_m``); UAV 2's positions
``p2_m`` are in its own local frame. The unknown pose maps UAV 2 local -> global:
``p2_global = R @ p2_local + t``. Bearings ``u`` are unit vectors from UAV 1 to
UAV 2 expressed in UAV 2's local axes: ``u = R^T (R p2 + t - p1) / d``.

Trajectories are flown at 5 Hz in a 100 m cube with speed <= 10 m/s. UAV 2's
local frame is obtained from its global track through the truth pose."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.types import Pose, Window

__all__ = [
    "Scenario",
    "TRAJECTORIES",
    "DEFAULT_PHI_RAD",
    "DEFAULT_T_M",
    "RATE_HZ",
    "make_scenario",
    "true_ranges",
    "true_bearings",
    "simulate",
    "dead_reckon",
]


RATE_HZ = 5.0

DT_S = 1.0 / RATE_HZ

DEFAULT_PHI_RAD = np.array([0.1, 0.2, 0.3])

#: Default translation: None = UAV 2's global start, so its local track starts at
#: its origin like an odometry frame (s1 (10, 55, 50), s2 (56.20, 16.99, 61.80),
#: s3 (60.13, 56.09, 31.26), s4 (55.40, 58.41, 55) m).
DEFAULT_T_M = None

@dataclass(frozen=True)
class Scenario:
    """A truth pose and the two tracks (UAV 1 global, UAV 2 local) at ``RATE_HZ``."""

    name: str
    pose: Pose
    p1_m: np.ndarray
    p2_m: np.ndarray
    stamps_s: np.ndarray
    description: str = ""
    degenerate: str = field(default="")

    @property
    def p2_global_m(self) -> np.ndarray:
        """UAV 2's track in the global frame (m)."""
        return self.pose.apply(self.p2_m)

    @property
    def v1_mps(self) -> np.ndarray:
        """UAV 1 velocities (global, m/s) with ``p_{n+1} = p_n + v_n dt``; last repeats."""
        return _velocities(self.p1_m, self.stamps_s)

    @property
    def v2_mps(self) -> np.ndarray:
        """UAV 2 velocities (its local frame, m/s), same convention as ``v1_mps``."""
        return _velocities(self.p2_m, self.stamps_s)

    def samples(self, start: int, stop: int) -> Scenario:
        """The samples ``[start, stop)`` as a scenario (same pose): one window of a long run."""
        sl = slice(start, stop)
        return replace(self, p1_m=self.p1_m[sl], p2_m=self.p2_m[sl], stamps_s=self.stamps_s[sl])

def _velocities(p_m: np.ndarray, stamps_s: np.ndarray) -> np.ndarray:
    v = np.diff(p_m, axis=0) / np.diff(stamps_s)[:, None]
    return np.vstack([v, v[-1:]])

def dead_reckon(p0_m: np.ndarray, v_mps: np.ndarray, stamps_s: np.ndarray) -> np.ndarray:
    """Positions ``p_{n+1} = p_n + v_n (s_{n+1} - s_n)`` from ``p0_m``; (N, 3)."""
    dt = np.diff(np.asarray(stamps_s, float))
    steps = np.asarray(v_mps, float)[:-1] * dt[:, None]
    return np.vstack([p0_m, p0_m + np.cumsum(steps, axis=0)])

# ---------------------------------------------------------------- trajectories
# Each function maps times (s) to (UAV 1 global, UAV 2 global) tracks (m).
# A 5-s window of a smooth path spans few independent functions of time, and
# the lifted TOA relaxation then is not tight: the curved paths below carry a
# gentle weave (2-3 m, 0.2-0.4 Hz) so that every component is a distinct signal.
def _weave(ts: np.ndarray, amp_m: tuple, omega_radps: tuple, phase_rad: tuple) -> np.ndarray:
    return np.stack([a * np.sin(w * ts + p) for a, w, p in zip(amp_m, omega_radps, phase_rad, strict=True)], 1)

def _s1(ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Parallel straight tracks, same velocity, same altitude: degenerate by nature."""
    v = np.array([8.0, 2.0, 0.0])
    p1 = np.array([10.0, 30.0, 50.0]) + ts[:, None] * v
    p2 = np.array([10.0, 55.0, 50.0]) + ts[:, None] * v
    return p1, p2

def _s2(ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Intersecting paths: UAV 1 flies east, UAV 2 north, crossing in plan view 15 m apart in height."""
    p1 = np.stack([15 + 4.3 * ts, 40 + 12 * np.sin(0.25 * ts), np.full_like(ts, 45.0)], 1)
    p2 = np.stack([55 - 8 * np.sin(0.25 * ts), 15 + 4.3 * ts, np.full_like(ts, 60.0)], 1)
    p1 = p1 + _weave(ts, (2.0, 2.5, 3.0), (1.9, 1.3, 1.6), (0.0, 1.0, 2.0))
    p2 = p2 + _weave(ts, (2.5, 2.0, 3.0), (1.4, 2.1, 1.1), (0.5, 1.5, 2.5))
    return p1, p2

def _s3(ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Climbing spirals: two helices about axes 27 m apart, different radii, turn and climb rates."""
    w1, w2 = 0.9, 1.4
    p1 = np.stack([35 + 8 * np.cos(w1 * ts), 50 + 8 * np.sin(w1 * ts), 20 + 2.5 * ts + 2 * np.sin(1.6 * ts)], 1)
    p2 = np.stack(
        [62 + 4.5 * np.cos(w2 * ts + 2), 52 + 4.5 * np.sin(w2 * ts + 2), 30 + 3.5 * ts + 1.5 * np.sin(2.4 * ts + 1)], 1
    )
    return p1, p2

def _s4(ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Circles in opposite directions about one vertical axis, in planes 10 m apart (TOA-only mirror)."""
    w1, w2 = 0.6, -0.8
    p1 = np.stack([50 + 15 * np.cos(w1 * ts), 50 + 15 * np.sin(w1 * ts), np.full_like(ts, 45.0)], 1)
    p2 = np.stack([50 + 10 * np.cos(w2 * ts + 1.0), 50 + 10 * np.sin(w2 * ts + 1.0), np.full_like(ts, 55.0)], 1)
    return p1, p2

TRAJECTORIES: dict[str, Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]] = {
    "s1": _s1,
    "s2": _s2,
    "s3": _s3,
    "s4": _s4,
}

_DEGENERATE = {
    "s1": "unobservable: constant relative position, constant ranges (singular Fisher information)",
    "s4": "TOA-only mirror ambiguity: each track is planar; the pose reflected in UAV 1's plane gives the same ranges",
}

def make_scenario(
    name: str = "s2",
    phi_rad: np.ndarray = DEFAULT_PHI_RAD,
    t_m: np.ndarray | None = DEFAULT_T_M,
    n_samples: int = 50,
    rate_hz: float = RATE_HZ,
) -> Scenario:
    """Scenario ``s1``..``s4`` with the given truth pose, ``n_samples`` at ``rate_hz``.

    ``t_m=None`` puts UAV 2's local origin at its global start position.

    Raises:
        ValueError: unknown name, ``n_samples < 2`` or ``rate_hz <= 0``.
    """
    if name not in TRAJECTORIES:
        raise ValueError(f"unknown trajectory {name!r}; choose one of {sorted(TRAJECTORIES)}")
    if n_samples < 2:
        raise ValueError(f"n_samples must be >= 2, got {n_samples}")
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    ts = np.arange(n_samples) / rate_hz
    p1, p2g = TRAJECTORIES[name](ts)
    pose = Pose.from_phi(phi_rad, p2g[0] if t_m is None else t_m)
    fn = TRAJECTORIES[name]
    return Scenario(name, pose, p1, pose.inverse_apply(p2g), ts, (fn.__doc__ or "").strip(), _DEGENERATE.get(name, ""))

# ------------------------------------------------------------- measurements
def true_ranges(pose: Pose, p1_m: np.ndarray, p2_m: np.ndarray) -> np.ndarray:
    """Noise-free ranges ``|R p2 + t - p1|`` (m)."""
    return np.linalg.norm(pose.apply(p2_m) - p1_m, axis=1)

def true_bearings(pose: Pose, p1_m: np.ndarray, p2_m: np.ndarray) -> np.ndarray:
    """Noise-free bearings ``R^T (R p2 + t - p1) / d`` in UAV 2's axes, (N, 3)."""
    rel = (pose.apply(p2_m) - p1_m) @ pose.R
    return rel / np.linalg.norm(rel, axis=1, keepdims=True)

def _rotate_each(dq_rad: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Apply ``exp([dq_n]x)`` to ``u_n`` for each row (Rodrigues)."""
    ang = np.linalg.norm(dq_rad, axis=1, keepdims=True)
    axis = np.divide(dq_rad, ang, out=np.zeros_like(dq_rad), where=ang > 0)
    cross = np.cross(axis, u)
    dot = np.sum(axis * u, axis=1, keepdims=True)
    return u * np.cos(ang) + cross * np.sin(ang) + axis * dot * (1 - np.cos(ang))

def simulate(
    scenario: Scenario,
    noise: NoiseModel | None,
    rng: np.random.Generator | None = None,
    n_samples: int | None = None,
    with_bearings: bool = True,
) -> Window:
    """A measurement window of the scenario; ``noise=None`` gives noise-free data.

    Every random draw comes from ``rng`` (required when ``noise`` is given).
    """
    n = scenario.p1_m.shape[0] if n_samples is None else int(n_samples)
    if not 1 <= n <= scenario.p1_m.shape[0]:
        raise ValueError(f"n_samples must be in [1, {scenario.p1_m.shape[0]}], got {n}")
    p1, p2 = scenario.p1_m[:n], scenario.p2_m[:n]
    d0 = true_ranges(scenario.pose, p1, p2)
    u0 = true_bearings(scenario.pose, p1, p2)
    if noise is None:
        return Window(p1.copy(), p2.copy(), d0, u0 if with_bearings else None, scenario.stamps_s[:n].copy())
    if rng is None:
        raise ValueError("simulate() with noise needs a numpy Generator rng")
    d = d0 + rng.standard_normal(n) * noise.range_std_m(d0)
    u = None
    if with_bearings:
        dq = rng.standard_normal((n, 3)) * noise.bearing_std_rad(d0)[:, None]
        u = _rotate_each(dq, u0)
    return Window(p1.copy(), p2.copy(), d, u, scenario.stamps_s[:n].copy())
