"""A seeded K-UAV swarm: curved paths in a shared volume, one local frame per UAV, pairwise measurements.

World frame: only the simulator knows it. UAV k's local (odometry) frame is ``F_k`` (world <- local k):
a random heading (yaw in [-pi, pi)) with a small tilt, origin at the UAV's start, so its local track
starts at its origin like an odometry frame. The truth of the directed pair (i, j) (UAV j's local frame
in UAV i's) is ``F_i^-1 F_j``.

Paths: a sinusoidal drift about a centre in the ``volume_m`` cube (5-9 m, 0.6-1.2 rad/s per axis,
helix-like as s3) plus a gentle weave (1.5-2.5 m, 1.6-2.6 rad/s, as the single-pair trajectories
carry: over a 5 s window a smooth path spans too few independent signals for the TOA relaxation),
speed <= 10 m/s. With bearings every pair's N = 25 window is observable and unambiguous; TOA-only
needs longer windows (N = 50: 33 of 40 directed pairs of two seeded 5-UAV swarms ``ok``; N = 25:
none, several likelihood minima).
Centres are drawn at least ``min_separation_m`` apart.

Measurements (:func:`simulate_swarm`): one range per unordered pair and sample, shared by both
directions (a two-way ranging exchange), with the paper's noise model; one bearing per directed pair
(i, j) (the paper's u: unit vector i -> j in j's axes, measured on j), independent per direction. A pair
farther apart than ``max_range_m`` at a sample has no measurement there. Every draw comes from one
``numpy.random.Generator``; per directed pair the draws are :func:`relloc_ros.sim.scenario.simulate`'s.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import so3_exp
from relloc_ros.core.types import Pose, Window
from relloc_ros.sim.scenario import Scenario, simulate, true_ranges

__all__ = ["SwarmScenario", "SwarmMeasurements", "make_swarm", "simulate_swarm", "all_pairs", "directed_edges"]

MAX_SPEED_MPS = 10.0
#: Ranges of the path parameters (uniform per UAV and axis).
DRIFT_AMP_M = (5.0, 9.0)
DRIFT_W_RADPS = (0.6, 1.2)
WEAVE_AMP_M = (1.5, 2.5)
WEAVE_W_RADPS = (1.6, 2.6)


def all_pairs(num_uavs: int) -> tuple[tuple[int, int], ...]:
    """Every directed pair (i, j), i != j, of ``num_uavs`` UAVs."""
    return tuple((i, j) for i in range(num_uavs) for j in range(num_uavs) if i != j)


def directed_edges(num_uavs: int, graph: Iterable[Sequence[int]] | None) -> tuple[tuple[int, int], ...]:
    """The directed pairs of a neighbour graph (undirected pairs, both directions); None = all pairs.

    Raises:
        ValueError: an id outside ``[0, num_uavs)``, a self-loop, or a pair that is not two ids.
    """
    if graph is None:
        return all_pairs(num_uavs)
    out = set()
    for e in graph:
        e = tuple(int(x) for x in e)
        if len(e) != 2 or e[0] == e[1] or not all(0 <= x < num_uavs for x in e):
            raise ValueError(f"neighbour graph edge {e!r} must be two distinct ids in [0, {num_uavs})")
        out.update({(e[0], e[1]), (e[1], e[0])})
    return tuple(sorted(out))


@dataclass(frozen=True)
class SwarmScenario:
    """K UAVs: path parameters, local frames, the directed pairs that measure, the max range.

    Attributes:
        frames: UAV k's local frame in the world, ``F_k`` (world <- local k).
        centre_m, drift_amp_m, drift_w_radps, drift_phase_rad, weave_amp_m, weave_w_radps, weave_phase_rad:
            (K, 3) path parameters.
        edges: directed pairs (i, j) that measure (ranges, bearings) and are estimated.
        max_range_m: no measurement beyond this distance.
        rate_hz: sample rate.
    """

    frames: tuple[Pose, ...]
    centre_m: np.ndarray
    drift_amp_m: np.ndarray
    drift_w_radps: np.ndarray
    drift_phase_rad: np.ndarray
    weave_amp_m: np.ndarray
    weave_w_radps: np.ndarray
    weave_phase_rad: np.ndarray
    edges: tuple[tuple[int, int], ...]
    max_range_m: float = float("inf")
    rate_hz: float = 5.0

    @property
    def num_uavs(self) -> int:
        """K."""
        return len(self.frames)

    def stamps_s(self, start: int, stop: int) -> np.ndarray:
        """Times (s) of samples ``[start, stop)``."""
        return np.arange(start, stop) / self.rate_hz

    def world_tracks_m(self, ts: np.ndarray) -> np.ndarray:
        """(K, n, 3) world positions at times ``ts`` (s)."""
        t = np.asarray(ts, float)[None, :, None]
        drift = self.drift_amp_m[:, None] * (np.sin(self.drift_w_radps[:, None] * t + self.drift_phase_rad[:, None])
                                             - np.sin(self.drift_phase_rad[:, None]))
        weave = self.weave_amp_m[:, None] * np.sin(self.weave_w_radps[:, None] * t + self.weave_phase_rad[:, None])
        return self.centre_m[:, None] + drift + weave

    def local_tracks_m(self, ts: np.ndarray) -> np.ndarray:
        """(K, n, 3) positions of each UAV in its own local frame."""
        w = self.world_tracks_m(ts)
        return np.stack([f.inverse_apply(w[k]) for k, f in enumerate(self.frames)])

    def local_velocities_mps(self, start: int, stop: int) -> np.ndarray:
        """(K, n, 3) velocities in each local frame with ``p_{n+1} = p_n + v_n dt`` (exact dead reckoning)."""
        p = self.local_tracks_m(self.stamps_s(start, stop + 1))
        return np.diff(p, axis=1) * self.rate_hz

    def relative_pose(self, i: int, j: int) -> Pose:
        """Truth of (i, j): UAV j's local frame in UAV i's, ``F_i^-1 F_j``."""
        fi, fj = self.frames[i], self.frames[j]
        return Pose(fi.R.T @ fj.R, fi.R.T @ (fj.t_m - fi.t_m))

    def pair_scenario(self, i: int, j: int, start: int, stop: int) -> Scenario:
        """Samples ``[start, stop)`` of pair (i, j) as a single-pair :class:`~relloc_ros.sim.scenario.Scenario`."""
        ts = self.stamps_s(start, stop)
        loc = self.local_tracks_m(ts)
        return Scenario(f"uav_{i}-uav_{j}", self.relative_pose(i, j), loc[i], loc[j], ts)


@dataclass(frozen=True)
class SwarmMeasurements:
    """Samples ``[start, stop)`` of every directed pair: ranges, bearings, which samples are in range.

    Attributes:
        start: first sample number; rate_hz: sample rate (sample n is at n / rate_hz s).
        local_m: (K, n, 3) local tracks; v_mps: (K, n, 3) local velocities.
        d_m: (i, j) -> (n,) ranges (the same array for (i, j) and (j, i)); NaN where out of range.
        u: (i, j) -> (n, 3) bearings (or None); NaN where out of range.
    """

    start: int
    rate_hz: float
    local_m: np.ndarray
    v_mps: np.ndarray
    d_m: dict[tuple[int, int], np.ndarray]
    u: dict[tuple[int, int], np.ndarray | None]

    @property
    def n(self) -> int:
        """Samples."""
        return int(self.local_m.shape[1])

    def window(self, i: int, j: int, first: int = 0, count: int | None = None) -> Window:
        """The in-range samples ``[first, first + count)`` (indices into this chunk) of (i, j) as a Window."""
        stop = self.n if count is None else first + int(count)
        sl = slice(first, stop)
        d = self.d_m[(i, j)][sl]
        keep = np.isfinite(d)
        u = self.u[(i, j)]
        ts = (self.start + np.arange(first, stop)) / self.rate_hz
        return Window(self.local_m[i, sl][keep], self.local_m[j, sl][keep], d[keep],
                      None if u is None else u[sl][keep], ts[keep])


def _random_frame(rng: np.random.Generator, origin_m: np.ndarray, tilt_rad: float) -> Pose:
    yaw = rng.uniform(-np.pi, np.pi)
    tilt = rng.uniform(-tilt_rad, tilt_rad, 2)
    return Pose(so3_exp(np.array([tilt[0], tilt[1], yaw])), origin_m)


def _centres(rng: np.random.Generator, k: int, volume_m: float, min_sep_m: float) -> np.ndarray:
    margin = 20.0
    for _ in range(1000):
        c = rng.uniform(margin, volume_m - margin, (k, 3))
        d = np.linalg.norm(c[:, None] - c[None], axis=-1) + np.eye(k) * 1e9
        if d.min() >= min_sep_m:
            return c
    raise ValueError(f"make_swarm: cannot place {k} UAVs {min_sep_m} m apart in a {volume_m} m cube")


def make_swarm(num_uavs: int = 6, seed: int = 0, graph: Iterable[Sequence[int]] | None = None,
               max_range_m: float = float("inf"), volume_m: float = 100.0, min_separation_m: float = 15.0,
               tilt_rad: float = 0.2, rate_hz: float = 5.0) -> SwarmScenario:
    """A seeded swarm of ``num_uavs`` UAVs (see the module docstring).

    Raises:
        ValueError: fewer than 2 UAVs, a bad graph, a non-positive max range or rate.
    """
    if int(num_uavs) != num_uavs or num_uavs < 2:
        raise ValueError(f"num_uavs must be an integer >= 2, got {num_uavs!r}")
    if not max_range_m > 0 or not rate_hz > 0:
        raise ValueError(f"max_range_m and rate_hz must be > 0, got {max_range_m!r}, {rate_hz!r}")
    k = int(num_uavs)
    edges = directed_edges(k, graph)
    rng = np.random.default_rng(seed)
    centre = _centres(rng, k, volume_m, min_separation_m)
    drift_amp = rng.uniform(*DRIFT_AMP_M, (k, 3))
    drift_w = rng.uniform(*DRIFT_W_RADPS, (k, 3))
    drift_ph = rng.uniform(0, 2 * np.pi, (k, 3))
    weave_amp = rng.uniform(*WEAVE_AMP_M, (k, 3))
    weave_w = rng.uniform(*WEAVE_W_RADPS, (k, 3))
    weave_ph = rng.uniform(0, 2 * np.pi, (k, 3))
    # speed bound per axis: |a w| + |b v| summed in quadrature over the axes
    peak = np.sqrt(np.sum((drift_amp * drift_w + weave_amp * weave_w) ** 2, axis=1))
    scale = np.minimum(1.0, MAX_SPEED_MPS / peak)[:, None]
    drift_amp, weave_amp = drift_amp * scale, weave_amp * scale
    sw = SwarmScenario((), centre, drift_amp, drift_w, drift_ph, weave_amp, weave_w, weave_ph, edges,
                       float(max_range_m), float(rate_hz))
    start = sw.world_tracks_m(np.zeros(1))[:, 0]
    frames = tuple(_random_frame(rng, start[q], tilt_rad) for q in range(k))
    return SwarmScenario(frames, centre, drift_amp, drift_w, drift_ph, weave_amp, weave_w, weave_ph, edges,
                         float(max_range_m), float(rate_hz))


def simulate_swarm(sw: SwarmScenario, noise: NoiseModel | None, rng: np.random.Generator | None,
                   start: int, stop: int, with_bearings: bool = True) -> SwarmMeasurements:
    """Measurements of samples ``[start, stop)`` (see the module docstring); ``noise=None``: exact."""
    ts = sw.stamps_s(start, stop)
    local = sw.local_tracks_m(ts)
    v = sw.local_velocities_mps(start, stop)
    d_all: dict[tuple[int, int], np.ndarray] = {}
    u_all: dict[tuple[int, int], np.ndarray | None] = {}
    for i, j in sw.edges:
        sc = Scenario(f"uav_{i}-uav_{j}", sw.relative_pose(i, j), local[i], local[j], ts)
        w = simulate(sc, noise, rng, with_bearings=with_bearings)
        out = true_ranges(sc.pose, local[i], local[j]) > sw.max_range_m
        if (j, i) in d_all:
            d = d_all[(j, i)]  # one two-way ranging exchange serves both directions
        else:
            d = np.where(out, np.nan, w.d_m)
        d_all[(i, j)] = d
        u_all[(i, j)] = None if w.u is None else np.where(out[:, None], np.nan, w.u)
    return SwarmMeasurements(int(start), sw.rate_hz, local, v, d_all, u_all)
