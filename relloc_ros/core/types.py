"""Core types: a pose (R, t), a measurement window, its validation and the window error; time units."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from relloc_ros.core.errors import RellocError
from relloc_ros.core.so3 import so3_exp, so3_log

__all__ = [
    "WindowError",
    "Pose",
    "Window",
    "validate_window",
]


UNIT_TOL = 1e-6

class WindowError(RellocError, ValueError):
    """A measurement window that cannot be estimated from (shape, NaN, range <= 0...)."""

@dataclass(frozen=True)
class Pose:
    """Transform UAV 2 local -> global: ``p_global = R_m @ p_local + t_m``."""

    R: np.ndarray
    t_m: np.ndarray

    @classmethod
    def from_phi(cls, phi_rad: np.ndarray, t_m: np.ndarray) -> Pose:
        """Pose from a rotation vector (rad) and a translation (m)."""
        return cls(so3_exp(np.asarray(phi_rad, float)), np.asarray(t_m, float).copy())

    @property
    def phi_rad(self) -> np.ndarray:
        """Rotation vector (rad) of ``R``."""
        return so3_log(self.R)

    def apply(self, p_local_m: np.ndarray) -> np.ndarray:
        """Map local points ``(..., 3)`` to the global frame."""
        return np.asarray(p_local_m) @ self.R.T + self.t_m

    def inverse_apply(self, p_global_m: np.ndarray) -> np.ndarray:
        """Map global points ``(..., 3)`` to UAV 2's local frame."""
        return (np.asarray(p_global_m) - self.t_m) @ self.R

    def inverse(self) -> Pose:
        """The inverse transform (global -> UAV 2 local): ``(R^T, -R^T t)``."""
        Rt = self.R.T
        return Pose(Rt, -(Rt @ np.asarray(self.t_m, float)))

@dataclass(frozen=True)
class Window:
    """N synchronous samples.

    Attributes:
        p1_m: (N, 3) UAV 1 positions, global frame (m).
        p2_m: (N, 3) UAV 2 positions, UAV 2 local frame (m).
        d_m: (N,) measured ranges (m).
        u: (N, 3) measured unit bearings in UAV 2's local axes, or None (TOA only).
        stamps_s: (N,) sample times (s), strictly increasing.
    """

    p1_m: np.ndarray
    p2_m: np.ndarray
    d_m: np.ndarray
    u: np.ndarray | None = None
    stamps_s: np.ndarray | None = None

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(self.d_m.shape[0])

    def head(self, n: int) -> Window:
        """The first ``n`` samples."""
        return Window(
            self.p1_m[:n],
            self.p2_m[:n],
            self.d_m[:n],
            None if self.u is None else self.u[:n],
            None if self.stamps_s is None else self.stamps_s[:n],
        )

def validate_window(w: Window, min_samples: int = 6, need_bearings: bool = False) -> None:
    """Raise :class:`WindowError` naming the first problem of ``w``.

    A window's values are checked once: the boundary that checks it (``solve_window``, the sample
    assembler's caller) marks the immutable window as checked, and the stages below only check what
    they need of it (the sample count, the presence of bearings). A window made from it (``head``,
    ``dataclasses.replace``) is a new object and is checked again.
    """
    d = np.asarray(w.d_m)
    if d.ndim != 1:
        raise WindowError(f"d_m must be 1-D, got shape {d.shape}")
    n = d.shape[0]
    if n < min_samples:
        raise WindowError(f"too few samples: {n} < {min_samples}")
    if need_bearings and w.u is None:
        raise WindowError("this method needs bearings u, got None")
    if getattr(w, "_values_checked", False):
        return
    _check_values(w, d, n)
    object.__setattr__(w, "_values_checked", True)  # frozen dataclass: a memo, not a field


def rigidly_moved(w: Window, **changes: object) -> Window:
    """``dataclasses.replace(w, **changes)`` for a re-expression of ``w``'s positions and bearings in other
    frames (rotations and translations of finite values): a checked ``w`` gives a checked window."""
    out = dataclasses.replace(w, **changes)
    if getattr(w, "_values_checked", False):
        object.__setattr__(out, "_values_checked", True)
    return out


def _check_values(w: Window, d: np.ndarray, n: int) -> None:
    """The finite, shape, range, unit-bearing and stamp checks of :func:`validate_window`."""
    for name, arr in (("p1_m", w.p1_m), ("p2_m", w.p2_m)):
        a = np.asarray(arr)
        if a.shape != (n, 3):
            raise WindowError(f"{name} must have shape ({n}, 3), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise WindowError(f"{name} contains NaN or inf")
    if not np.all(np.isfinite(d)):
        raise WindowError("d_m contains NaN or inf")
    if np.any(d <= 0):
        raise WindowError(f"ranges must be > 0 m; got min {d.min():.6g} m")
    if w.u is not None:
        u = np.asarray(w.u)
        if u.shape != (n, 3):
            raise WindowError(f"u must have shape ({n}, 3), got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise WindowError("u contains NaN or inf")
        err = np.abs(np.linalg.norm(u, axis=1) - 1.0)
        if np.any(err > 1e-3):
            raise WindowError(f"bearings must be unit vectors; worst | |u| - 1 | = {err.max():.3g}")
    if w.stamps_s is not None:
        s = np.asarray(w.stamps_s)
        if s.shape != (n,) or not np.all(np.isfinite(s)):
            raise WindowError(f"stamps_s must be {n} finite values")
        if np.any(np.diff(s) <= 0):
            raise WindowError("stamps_s must be strictly increasing (duplicate or out-of-order stamp)")


NS_PER_S = 1_000_000_000
