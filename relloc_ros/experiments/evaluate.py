"""Offline evaluation: run the estimator core on a recorded bag, without DDS.

``python -m relloc_ros.experiments.evaluate bags/s2`` (or ``ros2 run relloc_ros evaluate``)
reads the bag, feeds its ``range``, ``bearing``, ``uav1/twist`` and
``uav2/twist`` messages in log-time order to the same
:class:`~relloc_ros.io.assembler.SampleAssembler` as the estimator node, solves each
window with :func:`relloc_ros.estimation.pipeline.solve_window` like the node does, and
prints one line per window; where the bag has ``ground_truth``, the rotation and
translation errors against the truth pose nearest in stamp to the window's last
sample. ``--csv FILE`` writes the same rows.

Settings (the estimator node's parameter names) come from, in order of
precedence: the command line, the bag's run configuration
(``custom_data['relloc.config']`` JSON or the ``relloc/config`` topic, written
by ``record --config`` and ``scripts/make_bags.py``), the node's defaults. The
initial positions ``p1_initial_m`` / ``p2_initial_m`` have no default: a bag
without them needs ``--p1-initial-m X Y Z --p2-initial-m X Y Z``.

Errors (unreadable, truncated or corrupt bag, missing topic, wrong type, bad
setting) print ``evaluate: error: ...`` and exit with status 1 before anything
is printed or written.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from relloc_ros.core.errors import RellocError
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import matrix_from_quat, project_to_so3, rotation_angle_rad
from relloc_ros.core.types import NS_PER_S, Pose
from relloc_ros.estimation import pipeline
from relloc_ros.io.assembler import AssemblerConfig, AssemblerError, SampleAssembler, StampedWindow, config_from_params
from relloc_ros.io.bag_errors import BagError
from relloc_ros.io.bag_reader import BagMessage, BagReader, read_config
from relloc_ros.io.topics import CONFIG_KEY, CONFIG_TOPIC, INPUT_TOPICS, REQUIRED_INPUTS, resolve_topic, stamp_ns_of

__all__ = ["EvalSettings", "WindowRow", "Evaluation", "EvaluateError", "evaluate_bag", "settings_from", "main"]

#: The estimator node's defaults (``relloc_ros.ros.params.ESTIMATOR_PARAMS``; a test keeps them equal).
DEFAULTS: dict[str, Any] = {
    "method": "sdr_toa",
    "window_size": 25,
    "window_stride": 0,
    "noise_db": -20.0,
    "kappa_m2": 0.0,
    "mu": 0.0,
    "d_ref_m": 1.0,
    "eta": 0.3,
    "sync_tolerance_s": 0.02,
    "match_timeout_s": 0.0,
    "max_waiting_ranges": 10_000,
    "bearing_unit_tolerance": 1e-3,
    "bearing_frame": "",
    "constraints": "tight",
    "refine": True,
}
CSV_FIELDS = (
    "window", "first_stamp_ns", "last_stamp_ns", "n", "status", "confident",
    "phi_x_rad", "phi_y_rad", "phi_z_rad", "t_x_m", "t_y_m", "t_z_m",
    "sigma_rot_rad", "sigma_t_m", "eig_ratio", "solve_time_s", "err_rot_rad", "err_t_m", "message",
)  # fmt: skip


class EvaluateError(RellocError, ValueError):
    """A setting that cannot be used (the message names it)."""


@dataclass(frozen=True)
class EvalSettings:
    """Everything the evaluation needs; names as the estimator node's parameters."""

    p1_initial_m: tuple[float, float, float]
    p2_initial_m: tuple[float, float, float]
    method: str = DEFAULTS["method"]
    window_size: int = DEFAULTS["window_size"]
    window_stride: int = DEFAULTS["window_stride"]
    noise_db: float = DEFAULTS["noise_db"]
    kappa_m2: float = DEFAULTS["kappa_m2"]
    mu: float = DEFAULTS["mu"]
    d_ref_m: float = DEFAULTS["d_ref_m"]
    eta: float = DEFAULTS["eta"]
    sync_tolerance_s: float = DEFAULTS["sync_tolerance_s"]
    match_timeout_s: float = DEFAULTS["match_timeout_s"]
    max_waiting_ranges: int = DEFAULTS["max_waiting_ranges"]
    bearing_unit_tolerance: float = DEFAULTS["bearing_unit_tolerance"]
    bearing_frame: str = DEFAULTS["bearing_frame"]
    constraints: str = DEFAULTS["constraints"]
    refine: bool = DEFAULTS["refine"]
    namespace: str = "/"

    @property
    def need_bearing(self) -> bool:
        """The method uses bearings."""
        return self.method in getattr(pipeline, "BEARING_METHODS", ("sdr_toa_aoa",))

    def noise(self) -> NoiseModel:
        """The noise model: ``kappa_m2`` when > 0, else ``10^(noise_db/10)`` (as the node)."""
        if self.kappa_m2 > 0:
            return NoiseModel(self.kappa_m2, self.mu, self.d_ref_m, self.eta)
        return NoiseModel.from_db(self.noise_db, self.mu, self.d_ref_m, self.eta)

    def assembler_config(self) -> AssemblerConfig:
        """The assembler configuration the node would build from these parameters."""
        return config_from_params(dataclasses.asdict(self), self.need_bearing)


def _vec3(name: str, v: Any) -> tuple[float, float, float]:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError) as err:
        raise EvaluateError(f"{name} must be 3 numbers, got {v!r}") from err
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise EvaluateError(f"{name} must be 3 finite numbers, got {v!r}")
    return (float(a[0]), float(a[1]), float(a[2]))


def settings_from(config: dict[str, Any], overrides: dict[str, Any], where: str = "the bag") -> EvalSettings:
    """Merge defaults < bag configuration < overrides (None values ignored) into :class:`EvalSettings`.

    Raises:
        EvaluateError: missing initial positions, unknown method or constraint set, bad value.
    """
    merged: dict[str, Any] = dict(DEFAULTS)
    merged.update({k: v for k, v in config.items() if k in DEFAULTS or k in ("p1_initial_m", "p2_initial_m")})
    merged.update({k: v for k, v in overrides.items() if v is not None})
    for name in ("p1_initial_m", "p2_initial_m"):
        if name not in merged:
            flag = "--" + name.replace("_", "-")
            raise EvaluateError(
                f"{where} carries no {name} (custom_data[{CONFIG_KEY!r}] or {CONFIG_TOPIC!r}); "
                f"pass {flag} X Y Z"
            )
        merged[name] = _vec3(name, merged[name])
    if merged["method"] not in pipeline.PIPELINE_METHODS:
        raise EvaluateError(f"unknown method {merged['method']!r}; choose one of {tuple(pipeline.PIPELINE_METHODS)}")
    if merged["constraints"] not in ("tight", "paper"):
        raise EvaluateError(f"constraints must be 'tight' or 'paper', got {merged['constraints']!r}")
    try:
        s = EvalSettings(**{k: merged[k] for k in EvalSettings.__dataclass_fields__ if k in merged})
        s.assembler_config()
        s.noise()
    except (AssemblerError, ValueError, TypeError) as err:
        raise EvaluateError(f"bad setting: {err}") from err
    return s


@dataclass(frozen=True)
class WindowRow:
    """The result of one window (one CSV row)."""

    window: int
    first_stamp_ns: int
    last_stamp_ns: int
    n: int
    status: str
    confident: bool
    pose: Pose
    sigma_rot_rad: float
    sigma_t_m: float
    eig_ratio: float
    solve_time_s: float
    err_rot_rad: float = math.nan
    err_t_m: float = math.nan
    message: str = ""

    def as_csv(self) -> dict[str, Any]:
        """The row as CSV fields."""
        phi, t = self.pose.phi_rad, self.pose.t_m
        vals = [self.window, self.first_stamp_ns, self.last_stamp_ns, self.n, self.status, int(self.confident),
                *(f"{x:.9g}" for x in (*phi, *t, self.sigma_rot_rad, self.sigma_t_m, self.eig_ratio,
                                        self.solve_time_s, self.err_rot_rad, self.err_t_m)),
                self.message]  # fmt: skip
        return dict(zip(CSV_FIELDS, vals, strict=True))


@dataclass
class Evaluation:
    """All windows of a bag, the assembler's rejection counts and the time spent solving."""

    settings: EvalSettings
    rows: list[WindowRow] = field(default_factory=list)
    rejections: dict[str, int] = field(default_factory=dict)
    samples_accepted: int = 0
    messages: int = 0
    has_truth: bool = False
    solve_wall_s: float = 0.0

    def rmse(self) -> tuple[float, float]:
        """RMS rotation (rad) and translation (m) error over the confident windows with truth."""
        rows = [r for r in self.rows if r.confident and np.isfinite(r.err_rot_rad)]
        if not rows:
            return math.nan, math.nan
        return (
            float(np.sqrt(np.mean([r.err_rot_rad**2 for r in rows]))),
            float(np.sqrt(np.mean([r.err_t_m**2 for r in rows]))),
        )


# ------------------------------------------------------------------ bag -> windows
def _truth_pose(msg: Any) -> Pose:
    p, q = msg.pose.position, msg.pose.orientation
    R = project_to_so3(matrix_from_quat(np.array([q.x, q.y, q.z, q.w], float)))
    return Pose(R, np.array([p.x, p.y, p.z], float))


def _nearest(stamps: np.ndarray, stamp_ns: int) -> int:
    i = int(np.searchsorted(stamps, stamp_ns))
    cands = [j for j in (i - 1, i) if 0 <= j < len(stamps)]
    return min(cands, key=lambda j: abs(int(stamps[j]) - stamp_ns))


def load_messages(path: str | Path, s: EvalSettings) -> tuple[list[BagMessage], dict[str, Any]]:
    """Read and decode every input and ground-truth message of the bag, and its run configuration.

    Raises:
        BagError: unreadable / corrupt bag, missing input topic, wrong type.
    """
    ns = s.namespace
    with BagReader(path) as r:
        required = list(REQUIRED_INPUTS) + (["bearing"] if s.need_bearing else [])
        r.check_topics(required, ns)
        wanted = [resolve_topic(t, ns) for t in (*INPUT_TOPICS, "ground_truth")]
        present = [t for t in wanted if t in r.topics]
        return list(r.messages(present)), read_config(r, ns)


def evaluate_messages(messages: Sequence[BagMessage], s: EvalSettings) -> Evaluation:
    """Feed the messages to the assembler and solve every window (the estimator node's path, without DDS)."""
    ns = s.namespace
    t_range, t_bear, t_tw1, t_tw2, t_gt = (
        resolve_topic(x, ns) for x in ("range", "bearing", "uav1/twist", "uav2/twist", "ground_truth")
    )
    asm = SampleAssembler(s.assembler_config())
    windows: list[StampedWindow] = []
    gt_stamps: list[int] = []
    gt_poses: list[Pose] = []
    for m in messages:
        msg = m.msg
        if m.topic == t_range:
            asm.add_range(stamp_ns_of(msg.header), msg.range, msg.min_range, msg.max_range)
        elif m.topic == t_tw1:
            v = msg.twist.linear
            asm.add_twist1(stamp_ns_of(msg.header), (v.x, v.y, v.z))
        elif m.topic == t_tw2:
            v = msg.twist.linear
            asm.add_twist2(stamp_ns_of(msg.header), (v.x, v.y, v.z))
        elif m.topic == t_bear:
            if s.need_bearing:
                v = msg.vector
                asm.add_bearing(stamp_ns_of(msg.header), (v.x, v.y, v.z), msg.header.frame_id)
        elif m.topic == t_gt:
            gt_stamps.append(stamp_ns_of(msg.header))
            gt_poses.append(_truth_pose(msg))
        while (w := asm.pop_window()) is not None:
            windows.append(w)
    asm.flush()
    while (w := asm.pop_window()) is not None:
        windows.append(w)
    ev = Evaluation(s, rejections=dict(asm.rejections), samples_accepted=asm.accepted, messages=len(messages))
    ev.has_truth = bool(gt_stamps)
    order = np.argsort(np.asarray(gt_stamps, dtype=np.int64), kind="stable")
    gt_sorted = np.asarray(gt_stamps, dtype=np.int64)[order]
    noise = s.noise()
    t0 = time.perf_counter()
    for k, w in enumerate(windows):
        ev.rows.append(_solve(k, w, s, noise, gt_sorted, [gt_poses[i] for i in order]))
    ev.solve_wall_s = time.perf_counter() - t0
    return ev


def _solve(k: int, w: StampedWindow, s: EvalSettings, noise: NoiseModel, gt_stamps: np.ndarray, gts: list) -> WindowRow:
    try:
        res = pipeline.solve_window(s.method, w, noise, constraints=s.constraints, refine=s.refine)
    except Exception as err:  # the node catches, counts and survives a solver failure; so do we
        nan = Pose(np.full((3, 3), np.nan), np.full(3, np.nan))
        return WindowRow(k, int(w.stamps_ns[0]), w.last_stamp_ns, w.n, "error", False, nan, math.nan, math.nan,
                         math.nan, math.nan, message=f"{type(err).__name__}: {err}")  # fmt: skip
    cov = res.cov_ros
    confident = bool(res.confident and np.all(np.isfinite(cov)))
    err_rot = err_t = math.nan
    if len(gt_stamps):
        truth = gts[_nearest(gt_stamps, w.last_stamp_ns)]
        err_rot = rotation_angle_rad(res.pose.R, truth.R)
        err_t = float(np.linalg.norm(res.pose.t_m - truth.t_m))
    sig_t = float(np.sqrt(max(0.0, np.trace(cov[:3, :3])))) if np.all(np.isfinite(cov)) else math.nan
    sig_r = float(np.sqrt(max(0.0, np.trace(cov[3:, 3:])))) if np.all(np.isfinite(cov)) else math.nan
    return WindowRow(k, int(w.stamps_ns[0]), w.last_stamp_ns, w.n, res.status, confident, res.pose, sig_r, sig_t,
                     float(res.sdr.eig_ratio), float(res.solve_time_s), err_rot, err_t, res.message)  # fmt: skip


def evaluate_bag(path: str | Path, overrides: dict[str, Any] | None = None) -> Evaluation:
    """Evaluate a bag: settings from ``overrides`` > the bag's configuration > defaults.

    Raises:
        BagError: unreadable / corrupt bag, missing topic, wrong type.
        EvaluateError: a missing or bad setting.
    """
    overrides = dict(overrides or {})
    ns = overrides.get("namespace") or "/"
    with BagReader(path) as r:
        r.check_topics(REQUIRED_INPUTS, ns)
        config = read_config(r, ns)
    s = settings_from(config, overrides, where=f"bag {str(path)!r}")
    messages, _ = load_messages(path, s)
    return evaluate_messages(messages, s)


# ------------------------------------------------------------------ output
def _fmt_vec(v: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:9.4f}" for x in v) + "]"


def report(ev: Evaluation, out: Any = None, show_rows: bool = True) -> None:
    """Print the windows (unless not ``show_rows``) and a summary to ``out`` (default stdout)."""
    out = sys.stdout if out is None else out
    s = ev.settings
    noise = s.noise()
    print(
        f"method {s.method}, N = {s.window_size}, stride {s.assembler_config().stride}, "
        f"noise {noise.level_db:.1f} dB (range std {math.sqrt(noise.kappa_m2):.3g} m), eta {s.eta}",
        file=out,
    )
    for r in ev.rows if show_rows else []:
        line = (
            f"window {r.window:3d} last stamp {r.last_stamp_ns / NS_PER_S:.3f} s  n {r.n:3d}  {r.status:12s}"
            f" phi_rad {_fmt_vec(r.pose.phi_rad)}  t_m {_fmt_vec(r.pose.t_m)}"
        )
        if np.isfinite(r.err_rot_rad):
            line += f"  err rot {r.err_rot_rad:.4f} rad t {r.err_t_m:.4f} m"
        if r.message:
            line += f"  ({r.message})"
        print(line, file=out)
    rej = ", ".join(f"{k} {v}" for k, v in sorted(ev.rejections.items())) or "none"
    conf = sum(r.confident for r in ev.rows)
    print(
        f"{ev.messages} messages, {ev.samples_accepted} samples accepted, rejections: {rej}; "
        f"{len(ev.rows)} windows, {conf} confident",
        file=out,
    )
    if ev.has_truth:
        er, et = ev.rmse()
        if np.isfinite(er):
            print(f"RMS error over confident windows: rot {er:.4f} rad, t {et:.4f} m", file=out)
        else:
            print("no confident window: no RMS error", file=out)
    else:
        print("no ground_truth in the bag: no errors", file=out)


def write_csv(ev: Evaluation, path: Path) -> None:
    """Write the rows to ``path`` atomically (a temporary file renamed into place)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
            w.writeheader()
            for r in ev.rows:
                w.writerow(r.as_csv())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="evaluate", description="Run the estimator core on a bag, without DDS.")
    ap.add_argument("bag", type=Path, help="rosbag2 directory, .mcap or .db3")
    ap.add_argument("--csv", type=Path, help="write one row per window to this CSV file")
    ap.add_argument("--namespace", default="/", help="namespace of the contract topics in the bag")
    ap.add_argument("--method", help=f"one of {tuple(pipeline.PIPELINE_METHODS)}")
    ap.add_argument("--window-size", type=int)
    ap.add_argument("--window-stride", type=int, help="0 = window size (batches), 1 = sliding")
    ap.add_argument("--p1-initial-m", type=float, nargs=3, metavar=("X", "Y", "Z"), help="UAV 1 start (global, m)")
    ap.add_argument("--p2-initial-m", type=float, nargs=3, metavar=("X", "Y", "Z"), help="UAV 2 start (local, m)")
    ap.add_argument("--noise-db", type=float)
    ap.add_argument("--kappa-m2", type=float)
    ap.add_argument("--mu", type=float)
    ap.add_argument("--d-ref-m", type=float)
    ap.add_argument("--eta", type=float)
    ap.add_argument("--sync-tolerance-s", type=float)
    ap.add_argument("--match-timeout-s", type=float)
    ap.add_argument("--max-waiting-ranges", type=int)
    ap.add_argument("--constraints", choices=("tight", "paper"))
    ap.add_argument("--refine", action=argparse.BooleanOptionalAction, default=None)
    ap.add_argument("-q", "--quiet", action="store_true", help="only the summary")
    ap.add_argument(
        "--ros-params", action="store_true", help="print the estimator node's --ros-args for this bag and exit"
    )
    return ap


def ros_params(s: EvalSettings) -> str:
    """``--ros-args -p name:=value ...`` that make the estimator node match these settings."""

    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, tuple | list):
            return "[" + ",".join(repr(float(x)) for x in v) + "]"
        return repr(v) if isinstance(v, float) else str(v)

    items = {k: getattr(s, k) for k in ("p1_initial_m", "p2_initial_m", *DEFAULTS)}
    args = " ".join(f"-p {k}:={val(v)}" for k, v in items.items() if k in ("p1_initial_m", "p2_initial_m")
                    or v != DEFAULTS[k] or k == "method")  # fmt: skip
    return f"--ros-args {args}"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``evaluate``; returns the exit code (1 on any error, nothing written then)."""
    a = _parser().parse_args(argv)
    keys = ("namespace", "p1_initial_m", "p2_initial_m", *DEFAULTS)
    overrides = {k: getattr(a, k, None) for k in keys}
    try:
        if a.ros_params:
            with BagReader(a.bag) as r:
                config = read_config(r, a.namespace)
            print(ros_params(settings_from(config, overrides, where=f"bag {str(a.bag)!r}")))
            return 0
        ev = evaluate_bag(a.bag, overrides)
        if a.csv is not None:
            write_csv(ev, a.csv)
    except (BagError, EvaluateError, OSError) as err:
        print(f"evaluate: error: {err}", file=sys.stderr)
        return 1
    report(ev, show_rows=not a.quiet)
    return 0


if __name__ == "__main__":
    sys.exit(main())
