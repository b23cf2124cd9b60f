"""Odometry input: per-UAV pose tracks (nav_msgs/Odometry poses), matched to ranges, with an uncertainty model.

Each UAV publishes its pose in its own odometry frame (REP-105 ``odom``: gravity-aligned, z up). The
estimator needs, for every range, both UAVs' positions and attitudes at the range's stamp:
:class:`OdomTrack` keeps one UAV's stamped poses and interpolates them (position linearly, attitude by
quaternion slerp) between the two poses that bracket the stamp, provided the nearer one is within
``sync_tolerance_ns`` (no extrapolation beyond the ends but for that tolerance).
:class:`OdomAssembler` pairs ranges with both tracks and cuts windows of :class:`OdomWindow`.

Stream hygiene (docs/robustness.md), the twist path's rules
(:class:`relloc_ros.io.assembler.StampedStreams`) plus one of its own: stamps ``<= 0`` (``stamp_invalid``)
or far ahead of the other streams (``stamp_far_future``) are rejected, a stamp far behind its stream's last
one is a clock reset (``stamp_jump_back``), repeated and older stamps are ``duplicate_stamp`` /
``out_of_order_stamp``. A pose that moved more than ``max_speed_mps * dt + jump_tolerance_m`` from the
previous one of its track, or turned more than ``max_rate_rad_s * dt + ATTITUDE_JITTER_RAD``, is a **pose
jump**: rejected (``odom_pose_jump``) unless the next pose continues from it (then the odometry was reset: a
new segment starts there). A stamp gap beyond ``max_gap_ns`` also starts a new segment. Poses are never
interpolated across segments, and a window never holds samples of two segments (``track_breaks``).

Odometry is not exact, and its error within a window is what limits the accuracy on slow ground robots.
The estimated transform absorbs a constant offset, so what matters is each sample's position error
*relative to the window's anchor* (its middle sample), and it is correlated from sample to sample (a
scale error is one number per window). Two sources, in this order:

* the messages' pose covariance when filled (``diag > 0``): ``|Sigma_n - Sigma_anchor|`` (the covariance the
  odometry accumulated between the two stamps, clipped to PSD), kept in :class:`OdomWindow` and added
  to each range's variance projected on its direction;
* else :class:`OdomErrorModel`: per UAV and window a distance scale error ``k`` and a heading drift rate
  ``w`` with Gaussian priors, estimated with the pose by :func:`relloc_ros.estimation.dof4.solve_window_4dof` and
  marginalised out of its covariance, plus an independent per-sample floor.
"""

from __future__ import annotations

import bisect
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from relloc_ros.core.so3 import matrix_xyzw, rotation_angle_rad, slerp_xyzw
from relloc_ros.core.types import NS_PER_S
from relloc_ros.io.assembler import (
    AssemblerError,
    Rejection,
    StampedStreams,
    StampedWindow,
    check_bearing,
    check_config,
    first_of_one_segment,
)

__all__ = [
    "OdomErrorModel",
    "OdomWindow",
    "OdomTrack",
    "OdomAssembler",
    "OdomAssemblerConfig",
    "ODOM_REASONS",
]

ODOM_REASONS = (
    "nonfinite",
    "range_nonpositive",
    "range_outside_limits",
    "quaternion_not_unit",
    "duplicate_stamp",
    "out_of_order_stamp",
    "range_without_odom",
    "bearing_not_unit",
    "missing_bearing",
    "stamp_invalid",
    "stamp_far_future",
    "stamp_jump_back",
    "odom_pose_jump",
)
QUAT_UNIT_TOL = 1e-3
#: The turn (rad) any odometry step may add to the rate bound of a pose jump (attitude jitter).
ATTITUDE_JITTER_RAD = 0.05


@dataclass(frozen=True)
class OdomErrorModel:
    """Odometry error within one window (see the module docstring): per UAV one scale and one heading-drift error.

    Attributes:
        scale_error: std of the relative error of the distance travelled (0.1 = 10 %).
        heading_drift_rad_per_s: std of the heading drift rate (rad/s) turning the displacement.
        floor_std_m: independent per-sample position std (m): jitter, quantisation, unmodelled slip.
        scale_mean: prior mean of the scale error (a known calibration: -0.09 when the odometry over-reads
            distances by 10 %, i.e. true = odometry / 1.1); 0 = unbiased odometry.
        walk_std_m_per_sqrt_s: rate of the residual position error left after the scale / drift terms, a
            horizontal random walk per UAV pinned at the window's anchor (m / sqrt(s)); it widens the
            published covariance (:mod:`relloc_ros.estimation.dof4_walk`), not the estimate. 0 = none.
        max_speed_mps: the platform's top speed (m/s); odometry steps beyond it are glitches whose excess
            distance widens the covariance the same way. 0 = no limit.
    """

    scale_error: float = 0.05
    heading_drift_rad_per_s: float = 0.0035
    floor_std_m: float = 0.02
    scale_mean: float = 0.0
    walk_std_m_per_sqrt_s: float = 0.0
    max_speed_mps: float = 0.0

    def __post_init__(self) -> None:
        for name in ("scale_error", "heading_drift_rad_per_s", "floor_std_m", "walk_std_m_per_sqrt_s",
                     "max_speed_mps"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"OdomErrorModel.{name} must be finite and >= 0, got {v!r}")
        if not (np.isfinite(self.scale_mean) and -0.5 < self.scale_mean < 0.5):
            raise ValueError(f"OdomErrorModel.scale_mean must be in (-0.5, 0.5), got {self.scale_mean!r}")


@dataclass(frozen=True)
class OdomWindow(StampedWindow):
    """A window with odometry: positions ``p1_m`` / ``p2_m`` in each UAV's odometry frame, and more.

    Attributes:
        R1: (N, 3, 3) UAV 1's body attitude in its odometry frame.
        R2: (N, 3, 3) UAV 2's body attitude in its odometry frame.
        cov1_m2: (N, 3, 3) UAV 1's position covariance relative to the window's anchor (its frame), or None.
        cov2_m2: (N, 3, 3) the same for UAV 2 (in UAV 2's odometry frame), or None.
    """

    R1: np.ndarray | None = None
    R2: np.ndarray | None = None
    cov1_m2: np.ndarray | None = None
    cov2_m2: np.ndarray | None = None


@dataclass
class OdomTrack:
    """One UAV's stamped odometry poses (ascending stamps) in segments, interpolated at range stamps."""

    stamps: list[int] = field(default_factory=list)
    p_m: list[np.ndarray] = field(default_factory=list)
    q_xyzw: list[np.ndarray] = field(default_factory=list)
    cov_m2: list[np.ndarray | None] = field(default_factory=list)
    seg: list[int] = field(default_factory=list)
    segments: int = 0  # segments started after the first (track breaks)

    def append(self, stamp_ns: int, p_m: np.ndarray, q_xyzw: np.ndarray, cov_m2: np.ndarray | None,
               new_segment: bool = False) -> None:
        """Append a validated pose (the caller checks order, finiteness and the quaternion), optionally as the
        first pose of a new segment."""
        if new_segment and self.stamps:
            self.segments += 1
        self.stamps.append(int(stamp_ns))
        self.p_m.append(np.asarray(p_m, float))
        self.q_xyzw.append(np.asarray(q_xyzw, float))
        self.cov_m2.append(cov_m2)
        self.seg.append(self.segments)

    def at(self, stamp_ns: int, tol_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, int] | None:
        """Position, attitude matrix, position covariance and segment at ``stamp_ns``, or None when not covered.

        Interpolated between the bracketing poses when the nearer is within ``tol_ns`` and both are of one
        segment; at the ends the nearest pose within ``tol_ns`` is taken as it is.
        """
        st = self.stamps
        i = bisect.bisect_left(st, stamp_ns)
        if i < len(st) and st[i] == stamp_ns:
            return self.p_m[i], matrix_xyzw(self.q_xyzw[i]), self.cov_m2[i], self.seg[i]
        if 0 < i < len(st):
            a, b = i - 1, i
            if min(stamp_ns - st[a], st[b] - stamp_ns) > tol_ns or self.seg[a] != self.seg[b]:
                return None
            f = (stamp_ns - st[a]) / (st[b] - st[a])
            p = (1 - f) * self.p_m[a] + f * self.p_m[b]
            q = slerp_xyzw(self.q_xyzw[a], self.q_xyzw[b], f)
            ca, cb = self.cov_m2[a], self.cov_m2[b]
            cov = None if ca is None or cb is None else (1 - f) * ca + f * cb
            return p, matrix_xyzw(q), cov, self.seg[a]
        j = 0 if i == 0 else len(st) - 1
        if st and abs(st[j] - stamp_ns) <= tol_ns:
            return self.p_m[j], matrix_xyzw(self.q_xyzw[j]), self.cov_m2[j], self.seg[j]
        return None

    def discard_from(self, stamp_ns: int) -> int:
        """Drop the poses at or after ``stamp_ns`` (a clock reset); returns how many."""
        k = bisect.bisect_left(self.stamps, stamp_ns)
        n = len(self.stamps) - k
        del self.stamps[k:], self.p_m[k:], self.q_xyzw[k:], self.cov_m2[k:], self.seg[k:]
        return n

    def prune(self, keep: int) -> None:
        """Keep the newest ``keep`` poses."""
        if len(self.stamps) > keep:
            k = len(self.stamps) - keep
            del self.stamps[:k], self.p_m[:k], self.q_xyzw[:k], self.cov_m2[:k], self.seg[:k]


@dataclass(frozen=True)
class OdomAssemblerConfig:
    """How ranges are matched with both odometry tracks and cut into windows.

    Attributes:
        window_size: samples per window (>= 6).
        window_stride: samples between window starts; 0 = ``window_size``.
        sync_tolerance_ns: max distance (ns) from a range's stamp to the nearer odometry pose.
        max_waiting: decide the oldest waiting range once more than this many wait.
        history: odometry poses kept per track.
        need_bearing: a sample needs a bearing (the nearest within ``sync_tolerance_ns``).
        bearing_unit_tol: max | |u| - 1 | of an accepted bearing.
        max_speed_mps: a pose farther than ``max_speed_mps * dt + jump_tolerance_m`` from the previous one of its
            track is a pose jump.
        jump_tolerance_m: the distance any step may add to the speed bound (jitter of the odometry).
        max_rate_rad_s: a pose turned more than ``max_rate_rad_s * dt + ATTITUDE_JITTER_RAD`` from the previous one
            of its track is a pose jump.
        max_gap_ns: a gap beyond this between two poses of a track starts a new segment; a stamp this far
            behind its stream's last one is a clock reset.
        max_stamp_lead_ns: a stamp this far ahead of the other streams is rejected (unless confirmed).
    """

    window_size: int = 200
    window_stride: int = 0
    sync_tolerance_ns: int = 60_000_000
    max_waiting: int = 400
    history: int = 5000
    need_bearing: bool = False
    bearing_unit_tol: float = 1e-3
    max_speed_mps: float = 100.0
    jump_tolerance_m: float = 0.5
    max_rate_rad_s: float = 30.0
    max_gap_ns: int = 1_000_000_000
    max_stamp_lead_ns: int = 300 * 1_000_000_000

    def __post_init__(self) -> None:
        check_config(self, ("max_speed_mps", "max_rate_rad_s", "max_gap_ns", "max_stamp_lead_ns"))
        if not (np.isfinite(self.jump_tolerance_m) and self.jump_tolerance_m >= 0):
            raise AssemblerError(f"jump_tolerance_m must be finite and >= 0, got {self.jump_tolerance_m!r}")

    def step_bound_m(self, dt_ns: int) -> float:
        """The largest plausible distance (m) between two poses ``dt_ns`` apart."""
        return self.max_speed_mps * dt_ns / NS_PER_S + self.jump_tolerance_m

    def turn_bound_rad(self, dt_ns: int) -> float:
        """The largest plausible turn (rad) between two poses ``dt_ns`` apart."""
        return self.max_rate_rad_s * dt_ns / NS_PER_S + ATTITUDE_JITTER_RAD

    @property
    def stride(self) -> int:
        """The effective stride."""
        return int(self.window_stride) or int(self.window_size)


def _covariance_from_msg(cov36: Sequence[float] | np.ndarray | None) -> np.ndarray | None:
    """The 3x3 position block of a row-major 6x6 pose covariance, or None when unfilled (zero diagonal)."""
    if cov36 is None:
        return None
    c = np.asarray(cov36, float).reshape(-1)
    if c.shape != (36,) or not np.all(np.isfinite(c)):
        return None
    P = c.reshape(6, 6)[:3, :3]
    if np.all(np.diag(P) <= 0):
        return None
    return 0.5 * (P + P.T)


def _psd(m: np.ndarray) -> np.ndarray:
    ev, V = np.linalg.eigh(0.5 * (m + m.T))
    return (V * np.maximum(ev, 0.0)) @ V.T


class OdomAssembler(StampedStreams):
    """Match ranges with both UAVs' odometry and window them (see the module docstring).

    Attributes:
        rejections: counts by reason (:data:`ODOM_REASONS`).
        reasons: every reason it can count (:data:`ODOM_REASONS`).
        accepted: samples accepted.
        track_breaks: samples that start a new segment (a pose jump, a gap, a clock reset).
    """

    reasons = ODOM_REASONS

    def __init__(self, config: OdomAssemblerConfig | None = None,
                 on_reject: Callable[[Rejection], None] | None = None) -> None:
        self.config = config or OdomAssemblerConfig()
        super().__init__(("range", "odom1", "odom2", "bearing"), self.config.max_gap_ns,
                         self.config.max_stamp_lead_ns, on_reject)
        self.accepted = 0
        self.tracks = (OdomTrack(), OdomTrack())
        self._samples: deque[tuple] = deque()
        self._jump_candidate: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}

    # ---------------------------------------------------------------- inputs
    def add_odom(self, uav: int, stamp_ns: int, p_m: Sequence[float], q_xyzw: Sequence[float],
                 cov36: Sequence[float] | None = None) -> str | None:
        """Add UAV ``uav`` (1 or 2)'s pose in its odometry frame; returns the rejection reason or None."""
        stream = f"odom{uav}"
        stamp_ns = int(stamp_ns)
        p, q = np.asarray(p_m, float).reshape(-1), np.asarray(q_xyzw, float).reshape(-1)
        if p.shape != (3,) or q.shape != (4,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            return self._reject(stream, "nonfinite", stamp_ns, "odometry pose is not finite")
        nq = float(np.linalg.norm(q))
        if abs(nq - 1.0) > QUAT_UNIT_TOL:
            return self._reject(stream, "quaternion_not_unit", stamp_ns, f"|q| = {nq:.6g}")
        bad = self._check_stamp(stream, stamp_ns)
        if bad:
            return bad
        track = self.tracks[uav - 1]
        q = q / nq
        jump = self._pose_jump(track, stamp_ns, p, q)
        reset = False
        if jump:
            cand = self._jump_candidate.get(uav)
            self._jump_candidate[uav] = (stamp_ns, p, q)
            reset = cand is not None and not self._pose_jump_from(cand, stamp_ns, p, q)
            if not reset:
                return self._reject(stream, "odom_pose_jump", stamp_ns, f"{stream} {jump}")
        self._jump_candidate.pop(uav, None)
        self._commit_stamp(stream, stamp_ns)
        gap = bool(track.stamps) and stamp_ns - track.stamps[-1] > self.config.max_gap_ns
        track.append(stamp_ns, p, q, _covariance_from_msg(cov36), new_segment=reset or gap)
        self._resolve()
        return None

    def _pose_jump(self, track: OdomTrack, stamp_ns: int, p: np.ndarray, q: np.ndarray) -> str:
        """Why the pose ``(p, q)`` at ``stamp_ns`` cannot follow the track's last one ("" when it can, or after a
        gap)."""
        if not track.stamps or not 0 < stamp_ns - track.stamps[-1] <= self.config.max_gap_ns:
            return ""
        return self._pose_jump_from((track.stamps[-1], track.p_m[-1], track.q_xyzw[-1]), stamp_ns, p, q)

    def _pose_jump_from(self, prev: tuple[int, np.ndarray, np.ndarray], stamp_ns: int, p: np.ndarray,
                        q: np.ndarray) -> str:
        cfg = self.config
        dt_ns = stamp_ns - prev[0]
        dist = float(np.linalg.norm(p - prev[1]))
        if not 0 < dt_ns or dist > cfg.step_bound_m(dt_ns):
            return (f"pose jumped {dist:.6g} m in {dt_ns / NS_PER_S:.6g} s (bound {cfg.max_speed_mps:.6g} m/s"
                    f" + {cfg.jump_tolerance_m:.6g} m)")
        turn = rotation_angle_rad(matrix_xyzw(prev[2]), matrix_xyzw(q))
        if turn > cfg.turn_bound_rad(dt_ns):
            return (f"pose turned {turn:.6g} rad in {dt_ns / NS_PER_S:.6g} s (bound {cfg.max_rate_rad_s:.6g} rad/s"
                    f" + {ATTITUDE_JITTER_RAD:g} rad)")
        return ""

    def add_bearing(self, stamp_ns: int, u: Sequence[float], frame_id: str | None = None) -> str | None:
        """Add a unit bearing (the frame is given by ``bearing_frame_mode``); returns the rejection reason or None."""
        del frame_id  # accepted for the estimator node's bearing callback; the mode says which axes
        stamp_ns = int(stamp_ns)
        a, reason, detail = check_bearing(u, self.config.bearing_unit_tol)
        if a is None:
            return self._reject("bearing", reason, stamp_ns, detail)
        return self._add_unit_bearing(stamp_ns, a)

    def _bearing_at(self, stamp_ns: int) -> np.ndarray | None:
        st = self._bearing_stamps
        i = bisect.bisect_left(st, stamp_ns)
        best = min((j for j in (i - 1, i) if 0 <= j < len(st)), key=lambda j: abs(st[j] - stamp_ns), default=None)
        if best is None or abs(st[best] - stamp_ns) > self.config.sync_tolerance_ns:
            return None
        return self._bearings[best]

    def flush(self) -> None:
        """Decide every waiting range now (end of a recording)."""
        self._resolve(final=True)

    # --------------------------------------------------------------- outputs
    def pop_window(self) -> OdomWindow | None:
        """The next complete window (with the odometry covariances relative to its middle sample), or None."""
        n = self.config.window_size
        s = first_of_one_segment(self._samples, n, lambda x: x[9])
        if s is None:
            return None
        stamps_ns = np.array([x[0] for x in s], dtype=np.int64)
        stamps_s = (stamps_ns - stamps_ns[0]).astype(float) / NS_PER_S + stamps_ns[0] / NS_PER_S
        p1, p2 = np.array([x[1] for x in s]), np.array([x[2] for x in s])
        cov1 = self._window_cov([x[5] for x in s])
        cov2 = self._window_cov([x[6] for x in s])
        u = np.array([x[8] for x in s]) if self.config.need_bearing else None
        w = OdomWindow(p1_m=p1, p2_m=p2, d_m=np.array([x[7] for x in s]), u=u, stamps_s=stamps_s,
                       stamps_ns=stamps_ns, R1=np.array([x[3] for x in s]), R2=np.array([x[4] for x in s]),
                       cov1_m2=cov1, cov2_m2=cov2)
        drop = min(self.config.stride, len(self._samples))
        for _ in range(drop):
            self._samples.popleft()
        self._skip = self.config.stride - drop
        return w

    @staticmethod
    def _window_cov(covs: list[np.ndarray | None]) -> np.ndarray | None:
        """Message covariances relative to the middle sample, or None when any sample has none."""
        if any(c is None for c in covs):
            return None
        a = len(covs) // 2
        return np.array([_psd(c - covs[a]) if i >= a else _psd(covs[a] - c) for i, c in enumerate(covs)])

    @property
    def pending(self) -> int:
        """Ranges waiting for odometry."""
        return len(self._pending)

    # -------------------------------------------------------------- internal
    def _discard_track(self, stream: str, stamp_ns: int) -> int:
        self._jump_candidate.pop(int(stream[-1]), None)
        return self.tracks[int(stream[-1]) - 1].discard_from(stamp_ns)

    def _resolve(self, final: bool = False) -> None:
        tol = self.config.sync_tolerance_ns
        while self._pending:
            stamp_ns, d = self._pending[0]
            timed_out = len(self._pending) > self.config.max_waiting
            ready = all(t.stamps and t.stamps[-1] >= stamp_ns for t in self.tracks)
            if self.config.need_bearing:
                ready = ready and bool(self._bearing_stamps) and self._bearing_stamps[-1] >= stamp_ns
            if not (ready or final or timed_out):
                break
            self._pending.popleft()
            a, b = self.tracks[0].at(stamp_ns, tol), self.tracks[1].at(stamp_ns, tol)
            if a is None or b is None:
                which = " and ".join(n for n, x in (("UAV 1", a), ("UAV 2", b)) if x is None)
                self._reject("range", "range_without_odom", stamp_ns, f"range at {stamp_ns} ns has no {which} odometry")
                continue
            u = self._bearing_at(stamp_ns) if self.config.need_bearing else None
            if self.config.need_bearing and u is None:
                self._reject("range", "missing_bearing", stamp_ns, f"range at {stamp_ns} ns has no bearing")
                continue
            self.accepted += 1
            seg = (a[3], b[3], self._epoch)
            if not self._enter_segment(seg):
                self._samples.append((stamp_ns, a[0], b[0], a[1], b[1], a[2], b[2], d, u, seg))
        for t in self.tracks:
            t.prune(self.config.history)
        if len(self._bearing_stamps) > self.config.history:
            k = len(self._bearing_stamps) - self.config.history
            del self._bearing_stamps[:k], self._bearings[:k]
