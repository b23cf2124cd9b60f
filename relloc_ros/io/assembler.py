"""Turn asynchronous range, bearing and twist samples into measurement windows (no ROS).

The estimator node and the offline bag evaluation feed the same assembler, so a
live run and a replayed bag give the same windows. Stamps are integer
nanoseconds (``header.stamp`` as ``sec * 10**9 + nanosec``); vectors are plain
sequences of floats or numpy arrays.

Usage::

    asm = SampleAssembler(AssemblerConfig(window_size=25, need_bearing=True,
                                          p1_initial_m=(15, 40, 45), p2_initial_m=(0, 0, 0)))
    asm.add_twist1(stamp_ns, v1_global_mps)     # UAV 1 velocity, global frame
    asm.add_twist2(stamp_ns, v2_local_mps)      # UAV 2 velocity, its local frame
    asm.add_range(stamp_ns, d_m, min_range_m=0.1, max_range_m=200.0)
    asm.add_bearing(stamp_ns, u)                # unit vector UAV 1 -> UAV 2 in UAV 2's axes
    while (w := asm.pop_window()) is not None:  # a StampedWindow (a scenario.Window)
        ...
    asm.rejections                              # {"duplicate_stamp": 2, ...}

Rules:

- Dead reckoning (per UAV, from its twists alone): the first accepted twist of
  a UAV is at its initial position; each later twist at stamp ``s`` is at
  ``p_prev + v_prev (s - s_prev)``: ``p_{n+1} = p_n + v_n dt`` with ``v_n`` the
  twist of sample n. A lost range does not break the track.
- A sample is a range at stamp ``s`` with a twist of each UAV (and, when
  ``need_bearing``, a bearing) whose stamps lie within ``sync_tolerance_ns`` of
  ``s`` (the nearest is taken). Its positions are the dead-reckoned positions
  at the matched twists, carried to ``s`` with their velocity (exact when the
  stamps are equal, as from the simulator).
- A range waits until every stream it needs has a match or has moved past its
  stamp (streams are in order, so the nearest stamp is then known); then it is
  accepted or rejected (``range_without_twist``, ``missing_bearing``). This only
  looks at stamps' order, never at their pace, so a bag replayed at any speed
  gives the same samples. A stream that stops (a dead driver) cannot hold
  samples forever: once more than ``max_waiting`` ranges wait, the oldest is
  decided with what is there; ``match_timeout_ns`` > 0 also decides a range once
  a range that much newer (in stamp time) arrived (off by default: under fast
  replay stamp time runs ahead of delivery). Samples come out in stamp order.
  :meth:`flush` decides every waiting range at the end of a recording.
- Windows: ``window_size`` consecutive accepted samples; the next window starts
  ``window_stride`` samples later (= window_size: disjoint batches; 1: sliding).
- Stream hygiene (docs/robustness.md): a stamp <= 0 (``stamp_invalid``) or more
  than ``max_stamp_lead_ns`` ahead of the median of the other streams' last
  stamps (``stamp_far_future``, unless the stream's next stamp confirms it) is
  rejected; a twist faster than ``max_speed_mps`` (``twist_implausible_speed``)
  or changing faster than ``max_accel_mps2`` from the previous twist of its
  segment (``twist_implausible_accel``) is rejected.
  A stamp more than ``max_twist_gap_ns`` *behind* its stream's last stamp that
  agrees (within that gap) with the last stamp of another stream is a
  clock reset of that stream (its last stamp was the glitch): the stream's
  entries at or after it are discarded (``stamp_jump_back``) and it is
  accepted; otherwise (e.g. a looped bag) it is ``out_of_order_stamp``. A twist more than
  ``max_twist_gap_ns`` after the previous one starts a new segment of the
  dead-reckoned track (``track_breaks``): the new segment starts at the last
  position (the motion across the gap is unknown), and a window never holds
  samples of two segments (the buffered samples are dropped at a break).
- Buffers are bounded by stamp, not by arrival order: a stream's entries are
  dropped only once they are older than any range still to come can match
  (the oldest waiting range, else the newest range, minus ``sync_tolerance_ns``);
  ``history`` is only a memory cap per stream.

Rejection reasons (keys of :attr:`SampleAssembler.rejections`, see ``REASONS``):
``nonfinite`` (NaN or inf anywhere in a message), ``range_nonpositive``,
``range_outside_limits`` (outside the message's [min_range, max_range]; limits
apply only when ``max_range > min_range >= 0`` and both are finite),
``bearing_not_unit`` (| |u| - 1 | > ``bearing_unit_tol``; accepted bearings
are renormalised), ``bearing_wrong_frame`` (``expected_bearing_frame`` set and
the frame differs), ``duplicate_stamp`` and ``out_of_order_stamp`` (per stream),
``range_without_twist``, ``missing_bearing``. Every rejection is also reported
to the optional ``on_reject(Rejection)`` callback (the node logs it, throttled).
Nothing that was good is dropped because something else was bad."""

from __future__ import annotations

import bisect
import itertools
import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from relloc_ros.core.errors import RellocError
from relloc_ros.core.types import NS_PER_S, Window

__all__ = [
    "RejectionCounter",
    "StampedStreams",
    "check_bearing",
    "check_config",
    "check_range",
    "first_of_one_segment",
    "config_from_params",
    "AssemblerConfig",
    "AssemblerError",
    "Rejection",
    "SampleAssembler",
    "StampedWindow",
    "REASONS",
    "STREAMS",
]


STREAMS = ("range", "bearing", "twist1", "twist2")

REASONS = (
    "nonfinite",
    "range_nonpositive",
    "range_outside_limits",
    "bearing_not_unit",
    "bearing_wrong_frame",
    "duplicate_stamp",
    "out_of_order_stamp",
    "range_without_twist",
    "missing_bearing",
    "stamp_invalid",
    "stamp_far_future",
    "stamp_jump_back",
    "twist_implausible_speed",
    "twist_implausible_accel",
)

class AssemblerError(RellocError, ValueError):
    """An invalid assembler configuration (the message names the value)."""

def check_config(cfg: Any, positive: Sequence[str]) -> None:
    """The checks both assemblers' configurations share: window size and stride, sync tolerance, waiting bound,
    and the fields ``positive`` finite and > 0; raises :class:`AssemblerError` naming the value."""
    if int(cfg.window_size) != cfg.window_size or cfg.window_size < 6:
        raise AssemblerError(f"window_size must be an integer >= 6, got {cfg.window_size!r}")
    if int(cfg.window_stride) != cfg.window_stride or cfg.window_stride < 0:
        raise AssemblerError(f"window_stride must be an integer >= 0 (0 = window_size), got {cfg.window_stride!r}")
    if not cfg.sync_tolerance_ns >= 0:
        raise AssemblerError(f"sync_tolerance_ns must be >= 0, got {cfg.sync_tolerance_ns!r}")
    if int(cfg.max_waiting) != cfg.max_waiting or cfg.max_waiting < 1:
        raise AssemblerError(f"max_waiting must be an integer >= 1, got {cfg.max_waiting!r}")
    for name in positive:
        x = getattr(cfg, name)
        if not (isinstance(x, (int, float)) and np.isfinite(x) and x > 0):
            raise AssemblerError(f"{name} must be a finite number > 0, got {x!r}")


@dataclass(frozen=True)
class AssemblerConfig:
    """How samples are matched, checked and cut into windows.

    Attributes:
        window_size: samples per window (>= 6, the estimators' minimum).
        window_stride: samples between window starts; 0 means ``window_size``.
        window_phase: accepted samples left out before the first window (``0 .. stride - 1``): the windows
            then end a phase apart from those of an assembler with another phase, the first one included, so
            pairs that share every stamp do not all complete a window at the same sample.
        need_bearing: a sample needs a bearing (the AOA methods).
        p1_initial_m: UAV 1's position (global frame, m) at its first twist.
        p2_initial_m: UAV 2's position (its local frame, m) at its first twist.
        sync_tolerance_ns: max stamp difference between a range and its twists / bearing.
        match_timeout_ns: if > 0, decide a waiting range once a range this much newer (stamp time) arrived.
        max_waiting: decide the oldest waiting range once more than this many wait.
        bearing_unit_tol: max | |u| - 1 | of an accepted bearing.
        expected_bearing_frame: required ``frame_id`` of bearings ("" = any).
        history: memory cap per stream (entries kept for matching; pruning is by stamp, this is a last resort).
        max_speed_mps: a twist faster than this is rejected.
        max_accel_mps2: a twist whose velocity differs from the previous one of its segment by more than
            this times the stamp difference is rejected.
        max_twist_gap_ns: a twist gap beyond this breaks the track; a stamp this far behind its stream's
            last stamp is a clock reset.
        max_stamp_lead_ns: a stamp this far ahead of the newest stamp of every other stream is rejected.
    """

    window_size: int = 25
    window_stride: int = 0
    window_phase: int = 0
    need_bearing: bool = False
    p1_initial_m: Sequence[float] = (0.0, 0.0, 0.0)
    p2_initial_m: Sequence[float] = (0.0, 0.0, 0.0)
    sync_tolerance_ns: int = 20_000_000
    match_timeout_ns: int = 0
    max_waiting: int = 10_000
    bearing_unit_tol: float = 1e-3
    expected_bearing_frame: str = ""
    history: int = 100_000
    max_speed_mps: float = 100.0
    max_accel_mps2: float = 100.0
    max_twist_gap_ns: int = 1_000_000_000
    max_stamp_lead_ns: int = 300 * 1_000_000_000

    def __post_init__(self) -> None:
        check_config(self, ("max_speed_mps", "max_accel_mps2", "max_twist_gap_ns", "max_stamp_lead_ns"))
        for name in ("p1_initial_m", "p2_initial_m"):
            p = np.asarray(getattr(self, name), dtype=float)
            if p.shape != (3,) or not np.all(np.isfinite(p)):
                raise AssemblerError(f"{name} must be 3 finite numbers, got {getattr(self, name)!r}")
        if not self.match_timeout_ns >= 0:
            raise AssemblerError(f"match_timeout_ns must be >= 0 (0 = off), got {self.match_timeout_ns!r}")
        if not (np.isfinite(self.bearing_unit_tol) and 0 < self.bearing_unit_tol < 1):
            raise AssemblerError(f"bearing_unit_tol must be in (0, 1), got {self.bearing_unit_tol!r}")
        if self.history < 2:
            raise AssemblerError(f"history must be >= 2, got {self.history!r}")
        if int(self.window_phase) != self.window_phase or not 0 <= self.window_phase < self.stride:
            raise AssemblerError(f"window_phase must be an integer in [0, stride {self.stride}), "
                                 f"got {self.window_phase!r}")

    @property
    def stride(self) -> int:
        """The effective stride (``window_size`` when ``window_stride`` is 0)."""
        return int(self.window_stride) or int(self.window_size)

@dataclass(frozen=True)
class Rejection:
    """One rejected input: which stream, why, its stamp and a human-readable detail."""

    stream: str
    reason: str
    stamp_ns: int
    detail: str

@dataclass(frozen=True)
class StampedWindow(Window):
    """A :class:`~relloc_ros.core.types.Window` that also keeps the exact integer stamps (ns)."""

    stamps_ns: np.ndarray | None = None

    @property
    def last_stamp_ns(self) -> int:
        """Stamp of the window's last sample (ns): the stamp of the published pose."""
        return int(self.stamps_ns[-1])

@dataclass
class _Track:
    """Dead-reckoned twist stream: stamps, positions at the stamps, velocities, segment ids."""

    p0_m: np.ndarray
    stamps: list[int] = field(default_factory=list)
    p_m: list[np.ndarray] = field(default_factory=list)
    v_mps: list[np.ndarray] = field(default_factory=list)
    seg: list[int] = field(default_factory=list)
    segments: int = 0  # segments started after the first (track breaks)

    def append(self, stamp_ns: int, v_mps: np.ndarray, max_gap_ns: int) -> bool:
        """Append a twist; returns True when it starts a new segment (gap beyond ``max_gap_ns``)."""
        broke = False
        if self.stamps:
            dt_ns = stamp_ns - self.stamps[-1]
            if dt_ns > max_gap_ns:
                p, broke = self.p_m[-1].copy(), True
                self.segments += 1
            else:
                p = self.p_m[-1] + self.v_mps[-1] * (dt_ns / NS_PER_S)
        else:
            p = self.p0_m.copy()
        self.stamps.append(stamp_ns)
        self.p_m.append(p)
        self.v_mps.append(v_mps)
        self.seg.append(self.segments)
        return broke

    def position_m(self, i: int, stamp_ns: int) -> np.ndarray:
        return self.p_m[i] + self.v_mps[i] * ((stamp_ns - self.stamps[i]) / NS_PER_S)

    def discard_from(self, stamp_ns: int) -> int:
        """Drop the entries at or after ``stamp_ns`` (a clock reset); returns how many."""
        k = bisect.bisect_left(self.stamps, stamp_ns)
        n = len(self.stamps) - k
        del self.stamps[k:], self.p_m[k:], self.v_mps[k:], self.seg[k:]
        return n

    def prune(self, before_ns: int | None, keep: int) -> None:
        """Drop entries older than ``before_ns`` (the newest always stays) and beyond the cap ``keep``."""
        n = len(self.stamps)
        if n <= keep and (before_ns is None or n == 0 or self.stamps[0] >= before_ns):
            return  # nothing to drop (after every message of every pair: the common case)
        k = n - keep
        if before_ns is not None:
            k = max(k, min(bisect.bisect_left(self.stamps, before_ns), n - 1))
        if k > 0:
            del self.stamps[:k], self.p_m[:k], self.v_mps[:k], self.seg[:k]

@dataclass
class _Sample:
    stamp_ns: int
    p1_m: np.ndarray
    p2_m: np.ndarray
    d_m: float
    u: np.ndarray | None
    seg: tuple[int, int, int] = (0, 0, 0)  # (UAV 1 segment, UAV 2 segment, range clock epoch)

def _nearest(stamps: list[int], stamp_ns: int, tol_ns: int) -> int | None:
    """Index of the stamp nearest ``stamp_ns`` within ``tol_ns``, or None."""
    i = bisect.bisect_left(stamps, stamp_ns)
    best = None
    for j in (i - 1, i):
        if 0 <= j < len(stamps) and abs(stamps[j] - stamp_ns) <= tol_ns:
            if best is None or abs(stamps[j] - stamp_ns) < abs(stamps[best] - stamp_ns):
                best = j
    return best

def _median(values: list[int]) -> float:
    """``float(np.median(values))`` of a few stamps without numpy's per-call cost (the same float64 mean of
    the middle two for an even count)."""
    s = sorted(values)
    m = len(s) // 2
    return float(s[m]) if len(s) % 2 else 0.5 * (float(s[m - 1]) + float(s[m]))


def _vec3(x: Sequence[float] | np.ndarray) -> np.ndarray | None:
    """``x`` as a float (3,) array, or None when it is not 3 finite numbers."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == (3,):  # a converted message: no copy
        return x if math.isfinite(x[0]) and math.isfinite(x[1]) and math.isfinite(x[2]) else None
    try:
        a = np.asarray(x, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    if a.shape != (3,) or not np.isfinite(a).all():
        return None
    return a


def _norm3(a: np.ndarray) -> float:
    """``float(np.linalg.norm(a))`` of a float (3,) array (the same ``sqrt(a . a)``) without its per-call cost."""
    return math.sqrt(float(a @ a))


class RejectionCounter:
    """Counted, reported rejections of bad input (shared by the sample and the odometry assemblers).

    Attributes:
        rejections: count per reason.
        on_reject: called with every :class:`Rejection` (e.g. to log it), or None.
    """

    def __init__(self, on_reject: Callable[[Rejection], None] | None = None) -> None:
        self.on_reject = on_reject
        self.rejections: dict[str, int] = {}

    @property
    def rejected_total(self) -> int:
        """All rejections so far."""
        return sum(self.rejections.values())

    def _reject(self, stream: str, reason: str, stamp_ns: int, detail: str) -> str:
        self.rejections[reason] = self.rejections.get(reason, 0) + 1
        if self.on_reject is not None:
            self.on_reject(Rejection(stream, reason, stamp_ns, detail))
        return reason


def check_range(d_m: float, min_range_m: float, max_range_m: float) -> tuple[float | None, str, str]:
    """``(d, "", "")`` for a valid range (m), else ``(None, reason, detail)``: ``nonfinite``, ``range_nonpositive``
    or ``range_outside_limits`` (limits apply only when ``max_range_m > min_range_m >= 0``, both finite)."""
    try:
        d = float(d_m)
    except (TypeError, ValueError):
        d = float("nan")
    if not np.isfinite(d):
        return None, "nonfinite", f"range {d_m!r} is not finite"
    if d <= 0:
        return None, "range_nonpositive", f"range {d:.6g} m <= 0"
    lo, hi = float(min_range_m), float(max_range_m)
    if np.isfinite(lo) and np.isfinite(hi) and hi > lo >= 0 and not lo <= d <= hi:
        return None, "range_outside_limits", f"range {d:.6g} m outside [{lo:.6g}, {hi:.6g}] m"
    return d, "", ""


def check_bearing(u: Sequence[float] | np.ndarray, unit_tol: float) -> tuple[np.ndarray | None, str, str]:
    """``(unit vector, "", "")`` for a valid bearing (renormalised), else ``(None, reason, detail)``:
    ``nonfinite`` (not 3 finite numbers) or ``bearing_not_unit`` (| |u| - 1 | > ``unit_tol``)."""
    a = _vec3(u)
    if a is None:
        return None, "nonfinite", f"bearing {u!r} is not 3 finite numbers"
    norm = _norm3(a)
    if abs(norm - 1.0) > unit_tol:
        return None, "bearing_not_unit", f"bearing norm {norm:.6g}, tolerance {unit_tol:.3g}"
    return a / norm, "", ""


def first_of_one_segment(samples: deque, n: int, seg: Callable[[Any], Any]) -> list | None:
    """The first ``n`` of ``samples`` when they share one segment (``seg(sample)``); samples before a change of
    segment within them are dropped from ``samples`` (a window never spans a break). None when too few."""
    while len(samples) >= n:
        s = list(itertools.islice(samples, n))
        s0 = seg(s[0])
        for j in range(1, n):
            if seg(s[j]) != s0:
                break
        else:
            return s
        for _ in range(j):
            samples.popleft()
    return None


class StampedStreams(RejectionCounter):
    """Counted rejections and the per-stream stamp rules shared by the sample and the odometry assemblers.

    The rules (docs/robustness.md): ``stamp_invalid`` (<= 0); ``stamp_far_future`` (more than ``max_lead_ns``
    ahead of the median of the other streams' last stamps, unless the stream's next stamp confirms it);
    ``duplicate_stamp``; ``out_of_order_stamp``; a clock reset: a stamp more than ``max_gap_ns`` behind its
    stream's last one that agrees (within it) with another stream's last stamp, whose stream's newer entries
    are discarded (``stamp_jump_back``; ranges start a new clock epoch). Also the segment bookkeeping: a
    sample of another segment than the previous one is a track break (``track_breaks``).

    Subclasses keep their bearings in ``_bearing_stamps`` / ``_bearings``, their waiting ranges in
    ``_pending`` and implement :meth:`_discard_track` for their motion streams.
    """

    def __init__(self, streams: Sequence[str], max_gap_ns: int, max_lead_ns: int,
                 on_reject: Callable[[Rejection], None] | None = None) -> None:
        super().__init__(on_reject)
        self._max_gap_ns, self._max_lead_ns = int(max_gap_ns), int(max_lead_ns)
        self._last_stamp: dict[str, int | None] = dict.fromkeys(streams, None)
        self._future_candidate: dict[str, int] = {}
        self._bearing_stamps: list[int] = []
        self._bearings: list[np.ndarray] = []
        self._pending: deque[tuple[int, float]] = deque()
        self._epoch = 0  # range clock resets
        self._skip = 0
        self._last_seg: tuple | None = None
        self.track_breaks = 0

    def add_range(self, stamp_ns: int, d_m: float, min_range_m: float = 0.0, max_range_m: float = 0.0) -> str | None:
        """Add a range (m) measured at ``stamp_ns``; returns the rejection reason or None (see :func:`check_range`)."""
        stamp_ns = int(stamp_ns)
        d, reason, detail = check_range(d_m, min_range_m, max_range_m)
        if d is None:
            return self._reject("range", reason, stamp_ns, detail)
        bad = self._check_order("range", stamp_ns)
        if bad:
            return bad
        self._pending.append((stamp_ns, d))
        self._resolve()
        return None

    def _add_unit_bearing(self, stamp_ns: int, u: np.ndarray) -> str | None:
        """Keep a checked unit bearing once its stamp passes; returns the rejection reason or None."""
        bad = self._check_order("bearing", stamp_ns)
        if bad:
            return bad
        self._bearing_stamps.append(stamp_ns)
        self._bearings.append(u)
        self._resolve()
        return None

    def _resolve(self, final: bool = False) -> None:
        """Decide the waiting ranges that can be decided."""
        raise NotImplementedError

    def _check_order(self, stream: str, stamp_ns: int) -> str | None:
        """Stamp checks of one message; commits the stamp when it passes."""
        bad = self._check_stamp(stream, stamp_ns)
        if bad is None:
            self._commit_stamp(stream, stamp_ns)
        return bad

    def _check_stamp(self, stream: str, stamp_ns: int) -> str | None:
        """``stamp_invalid``, ``stamp_far_future``, ``duplicate_stamp``, ``out_of_order_stamp`` or None (no commit)."""
        if stamp_ns <= 0:
            return self._reject(stream, "stamp_invalid", stamp_ns, f"{stream} stamp {stamp_ns} ns is not positive")
        others = [v for k, v in self._last_stamp.items() if k != stream and v is not None]
        lead = stamp_ns - _median(others) if others else 0  # a glitched stream cannot set the clock
        if lead > self._max_lead_ns:
            cand = self._future_candidate.get(stream)
            self._future_candidate[stream] = stamp_ns
            if cand is None or not 0 < stamp_ns - cand <= self._max_gap_ns:
                return self._reject(stream, "stamp_far_future", stamp_ns,
                                    f"{stream} stamp {lead / NS_PER_S:.6g} s ahead of the other streams")
        else:
            self._future_candidate.pop(stream, None)
        last = self._last_stamp[stream]
        if last is not None and stamp_ns == last:
            return self._reject(stream, "duplicate_stamp", stamp_ns, f"{stream} stamp {stamp_ns} ns repeated")
        if last is not None and stamp_ns < last and not self._is_reset(stamp_ns, last, others):
            return self._reject(
                stream, "out_of_order_stamp", stamp_ns, f"{stream} stamp {stamp_ns} ns before previous {last} ns"
            )
        return None

    def _is_reset(self, stamp_ns: int, last_ns: int, others: list[int]) -> bool:
        """A stamp behind its stream's last one is a clock reset of that stream when it jumped back more than
        the gap tolerance and agrees (within it) with the last stamp of another stream, or no other stream has
        one: the stream's last stamp was the glitch. A looped bag (every stream behind) is not."""
        gap = self._max_gap_ns
        return last_ns - stamp_ns > gap and (not others or any(abs(stamp_ns - o) <= gap for o in others))

    def _commit_stamp(self, stream: str, stamp_ns: int) -> None:
        """Record the stream's new stamp; a stamp far behind the last one is a clock reset of that stream."""
        last = self._last_stamp[stream]
        self._last_stamp[stream] = stamp_ns
        if last is None or stamp_ns > last:
            return
        if stream == "bearing":
            k = bisect.bisect_left(self._bearing_stamps, stamp_ns)
            n = len(self._bearing_stamps) - k
            del self._bearing_stamps[k:], self._bearings[k:]
        elif stream == "range":
            n = sum(1 for x, _ in self._pending if x >= stamp_ns)
            self._pending = deque(x for x in self._pending if x[0] < stamp_ns)
            self._epoch += 1
        else:
            n = self._discard_track(stream, stamp_ns)
        self._reject(stream, "stamp_jump_back", stamp_ns,
                     f"{stream} stamp jumped back {(last - stamp_ns) / NS_PER_S:.6g} s: clock reset, "
                     f"{n} newer entries discarded")

    def _discard_track(self, stream: str, stamp_ns: int) -> int:
        """Drop the motion stream's entries at or after ``stamp_ns`` (a clock reset); returns how many."""
        raise NotImplementedError

    def _enter_segment(self, seg: tuple) -> bool:
        """Note an accepted sample's segment; a change is a track break (counted, the stride restarts).
        Returns True when the sample is to be skipped by the stride."""
        if self._last_seg is not None and seg != self._last_seg:
            self.track_breaks += 1
            self._skip = 0
        self._last_seg = seg
        if self._skip > 0:
            self._skip -= 1
            return True
        return False


class SampleAssembler(StampedStreams):
    """Match, check, dead-reckon and window the four input streams (see the module docstring).

    Attributes:
        config: the :class:`AssemblerConfig`.
        rejections: count of rejected inputs by reason (only reasons that occurred).
        accepted: number of accepted samples so far.
        received: number of add_* calls per stream.
        reasons: every rejection reason it can count (:data:`REASONS`).
    """

    reasons = REASONS

    def __init__(self, config: AssemblerConfig | None = None, on_reject: Callable[[Rejection], None] | None = None):
        self.config = config or AssemblerConfig()
        super().__init__(STREAMS, self.config.max_twist_gap_ns, self.config.max_stamp_lead_ns, on_reject)
        self.accepted = 0
        self.received: dict[str, int] = dict.fromkeys(STREAMS, 0)
        self._tw1 = _Track(np.asarray(self.config.p1_initial_m, float))
        self._tw2 = _Track(np.asarray(self.config.p2_initial_m, float))
        self._samples: deque[_Sample] = deque()
        self._skip = int(self.config.window_phase)  # the phase: the first window starts this many samples in

    # ------------------------------------------------------------------ inputs
    def add_range(
        self, stamp_ns: int, d_m: float, min_range_m: float = 0.0, max_range_m: float = 0.0
    ) -> str | None:
        """Add a range (m) measured at ``stamp_ns``; returns the rejection reason or None.

        ``min_range_m`` / ``max_range_m`` are the message's limits (ignored unless
        ``max_range_m > min_range_m >= 0``, both finite).
        """
        self.received["range"] += 1
        return super().add_range(stamp_ns, d_m, min_range_m, max_range_m)

    def add_bearing(self, stamp_ns: int, u: Sequence[float] | np.ndarray, frame_id: str | None = None) -> str | None:
        """Add a bearing (unit vector UAV 1 -> UAV 2 in UAV 2's axes); returns the rejection reason or None."""
        self.received["bearing"] += 1
        stamp_ns = int(stamp_ns)
        a, reason, detail = check_bearing(u, self.config.bearing_unit_tol)
        if a is None:
            return self._reject("bearing", reason, stamp_ns, detail)
        want = self.config.expected_bearing_frame
        if want and frame_id is not None and frame_id != want:
            return self._reject("bearing", "bearing_wrong_frame", stamp_ns, f"frame_id {frame_id!r}, expected {want!r}")
        return self._add_unit_bearing(stamp_ns, a)

    def add_twist1(self, stamp_ns: int, v_mps: Sequence[float] | np.ndarray) -> str | None:
        """Add UAV 1's velocity (global frame, m/s); returns the rejection reason or None."""
        return self._add_twist("twist1", self._tw1, stamp_ns, v_mps)

    def add_twist2(self, stamp_ns: int, v_mps: Sequence[float] | np.ndarray) -> str | None:
        """Add UAV 2's velocity (its local frame, m/s); returns the rejection reason or None."""
        return self._add_twist("twist2", self._tw2, stamp_ns, v_mps)

    # ----------------------------------------------------------------- outputs
    def pop_window(self) -> StampedWindow | None:
        """The next complete window, or None; advances by the stride."""
        n = self.config.window_size
        s = first_of_one_segment(self._samples, n, lambda x: x.seg)
        if s is None:
            return None
        stamps_ns = np.array([x.stamp_ns for x in s], dtype=np.int64)
        u = np.array([x.u for x in s]) if self.config.need_bearing else None
        w = StampedWindow(
            p1_m=np.array([x.p1_m for x in s]),
            p2_m=np.array([x.p2_m for x in s]),
            d_m=np.array([x.d_m for x in s]),
            u=u,
            stamps_s=stamps_ns.astype(float) / NS_PER_S,
            stamps_ns=stamps_ns,
        )
        drop = min(self.config.stride, len(self._samples))
        for _ in range(drop):
            self._samples.popleft()
        self._skip = self.config.stride - drop
        return w

    def flush(self) -> None:
        """Decide every waiting range now (end of a recording): match what is there, reject the rest."""
        self._resolve(final=True)

    @property
    def pending(self) -> int:
        """Ranges still waiting for their twists / bearing."""
        return len(self._pending)

    @property
    def buffered(self) -> int:
        """Accepted samples not yet handed out in a window."""
        return len(self._samples)

    # ---------------------------------------------------------------- internal
    def _discard_track(self, stream: str, stamp_ns: int) -> int:
        return (self._tw1 if stream == "twist1" else self._tw2).discard_from(stamp_ns)

    def _add_twist(self, stream: str, track: _Track, stamp_ns: int, v_mps: Sequence[float] | np.ndarray) -> str | None:
        self.received[stream] += 1
        stamp_ns = int(stamp_ns)
        cfg = self.config
        v = _vec3(v_mps)
        if v is None:
            return self._reject(stream, "nonfinite", stamp_ns, f"{stream} velocity {v_mps!r} is not 3 finite numbers")
        speed = _norm3(v)
        if speed > cfg.max_speed_mps:
            return self._reject(stream, "twist_implausible_speed", stamp_ns,
                                f"{stream} speed {speed:.6g} m/s above {cfg.max_speed_mps:.6g} m/s")
        bad = self._check_stamp(stream, stamp_ns)
        if bad:
            return bad
        if track.stamps and 0 < stamp_ns - track.stamps[-1] <= cfg.max_twist_gap_ns:
            dt_s = (stamp_ns - track.stamps[-1]) / NS_PER_S
            accel = _norm3(v - track.v_mps[-1]) / dt_s
            if accel > cfg.max_accel_mps2:
                return self._reject(stream, "twist_implausible_accel", stamp_ns,
                                    f"{stream} velocity change {accel:.6g} m/s^2 above {cfg.max_accel_mps2:.6g}")
        self._commit_stamp(stream, stamp_ns)
        track.append(stamp_ns, v, cfg.max_twist_gap_ns)
        self._resolve()
        return None

    def _decide(self, stamps: list[int], stamp_ns: int, final: bool, timed_out: bool) -> tuple[str, int | None]:
        """('match', i), ('wait', None) or ('miss', None) for one stream.

        Streams are in stamp order, so once a stamp >= ``stamp_ns`` has arrived the nearest one is known.
        """
        if (stamps and stamps[-1] >= stamp_ns) or final or timed_out:
            i = _nearest(stamps, stamp_ns, self.config.sync_tolerance_ns)
            return ("miss", None) if i is None else ("match", i)
        return "wait", None

    def _resolve(self, final: bool = False) -> None:
        newest = self._last_stamp["range"]
        while self._pending:
            stamp_ns, d = self._pending[0]
            timeout = self.config.match_timeout_ns
            timed_out = len(self._pending) > self.config.max_waiting or (
                timeout > 0 and newest is not None and newest - stamp_ns > timeout
            )
            k1, i1 = self._decide(self._tw1.stamps, stamp_ns, final, timed_out)
            k2, i2 = self._decide(self._tw2.stamps, stamp_ns, final, timed_out)
            kb, ib = "match", None
            if self.config.need_bearing:
                kb, ib = self._decide(self._bearing_stamps, stamp_ns, final, timed_out)
            if "miss" in (k1, k2):
                self._pending.popleft()
                which = " and ".join(n for n, k in (("UAV 1", k1), ("UAV 2", k2)) if k == "miss")
                self._reject("range", "range_without_twist", stamp_ns, f"range at {stamp_ns} ns has no {which} twist")
                continue
            if kb == "miss":
                self._pending.popleft()
                self._reject("range", "missing_bearing", stamp_ns, f"range at {stamp_ns} ns has no bearing")
                continue
            if "wait" in (k1, k2, kb):
                break
            self._pending.popleft()
            u = self._bearings[ib] if ib is not None else None
            p1, p2 = self._tw1.position_m(i1, stamp_ns), self._tw2.position_m(i2, stamp_ns)
            self._accept(_Sample(stamp_ns, p1, p2, d, u, (self._tw1.seg[i1], self._tw2.seg[i2], self._epoch)))
        self._prune()

    def _accept(self, s: _Sample) -> None:
        self.accepted += 1
        if not self._enter_segment(s.seg):
            self._samples.append(s)

    def _prune(self) -> None:
        """Drop entries no range still to come can match (by stamp), then apply the memory cap."""
        keep = self.config.history
        ref = self._pending[0][0] if self._pending else self._last_stamp["range"]
        before = None if ref is None else ref - self.config.sync_tolerance_ns
        self._tw1.prune(before, keep)
        self._tw2.prune(before, keep)
        k = len(self._bearing_stamps) - keep
        if before is not None:
            k = max(k, bisect.bisect_left(self._bearing_stamps, before))
        if k > 0:
            del self._bearing_stamps[:k], self._bearings[:k]

def config_from_params(params: Mapping[str, Any], need_bearing: bool) -> AssemblerConfig:
    """The assembler configuration from the estimator node's parameter names (seconds, metres).

    Shared by the estimator node and the offline bag evaluation so they cannot drift.
    """
    return AssemblerConfig(
        window_size=int(params["window_size"]),
        window_stride=int(params["window_stride"]),
        need_bearing=need_bearing,
        p1_initial_m=tuple(float(x) for x in params["p1_initial_m"]),
        p2_initial_m=tuple(float(x) for x in params["p2_initial_m"]),
        sync_tolerance_ns=int(round(float(params["sync_tolerance_s"]) * NS_PER_S)),
        match_timeout_ns=int(round(float(params["match_timeout_s"]) * NS_PER_S)),
        max_waiting=int(params["max_waiting_ranges"]),
        bearing_unit_tol=float(params["bearing_unit_tolerance"]),
        expected_bearing_frame=str(params["bearing_frame"]),
        **_hygiene_from_params(params),
    )

#: Stream-hygiene parameters of the estimator node (name, AssemblerConfig field, scale to the field's unit).
HYGIENE_PARAMS = (
    ("max_speed_mps", "max_speed_mps", 1.0),
    ("max_accel_mps2", "max_accel_mps2", 1.0),
    ("max_twist_gap_s", "max_twist_gap_ns", NS_PER_S),
    ("max_stamp_lead_s", "max_stamp_lead_ns", NS_PER_S),
)

def _hygiene_from_params(params: Mapping[str, Any]) -> dict[str, Any]:
    """The hygiene fields present in ``params`` (absent ones keep the AssemblerConfig defaults)."""
    out: dict[str, Any] = {}
    for name, fld, scale in HYGIENE_PARAMS:
        if name in params:
            x = float(params[name]) * scale
            out[fld] = int(round(x)) if fld.endswith("_ns") else x
    return out
