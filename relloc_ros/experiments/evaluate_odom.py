"""Offline evaluation of the 4-DoF estimator and the fused track on a bag with odometry, ranges and mocap truth.

``python -m relloc_ros.experiments.evaluate_odom BAG --odom1 /tb2/odom --odom2 /tb3/odom --range /uwb/range
--truth1 /vicon/tb2 --truth2 /vicon/tb3 [--plot out.png] [--csv out.csv]`` reads the bag (rosbags,
typestore ROS2_JAZZY), feeds both odometries and the ranges in stamp order to
:class:`relloc_ros.io.odometry.OdomAssembler`, solves every window with
:func:`relloc_ros.estimation.dof4.solve_window_4dof`, fuses the confident ones with
:class:`relloc_ros.estimation.track.FusedTrack` (as the estimator node does with ``motion_source:=odom dof:=4``),
and compares both with the truth.

Truth from two mocap tracks (geometry_msgs/PoseStamped of each body in one world frame ``W``): the odometry
frame of UAV X in ``W`` is ``W_T_odomX(t) = W_T_X(t) inv(odomX_T_X(t))``, and the pose to estimate is
``odom1_T_odom2(t) = inv(W_T_odom1(t)) W_T_odom2(t)``. It drifts as the odometries drift, so a window is
compared with the truth at its middle sample. Errors: yaw (deg), horizontal translation (m), NEES over
(x, y, z, yaw). The PNG shows estimate and truth over time (yaw, x, y) with the windows' 2-sigma bars.
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import matrix_from_quat, yaw_of
from relloc_ros.estimation.dof4 import Dof4Config, Solution4
from relloc_ros.estimation.odom_calib import OdomCalibConfig, OdomCalibration, solve_window_calibrated
from relloc_ros.estimation.track import FusedTrack, TrackConfig
from relloc_ros.io.odometry import OdomAssembler, OdomAssemblerConfig, OdomErrorModel, OdomWindow

__all__ = ["OdomRun", "read_odom_bag", "truth_at", "windows_of", "evaluate_run", "EvalRow", "main"]


@dataclass
class OdomRun:
    """A recording as arrays: per topic role a list of ``(stamp_ns, ...)`` tuples."""

    odom1: list = field(default_factory=list)
    odom2: list = field(default_factory=list)
    ranges: list = field(default_factory=list)
    truth1: list = field(default_factory=list)
    truth2: list = field(default_factory=list)


def read_odom_bag(path: Path, odom1: str, odom2: str, range_topic: str, truth1: str | None,
                  truth2: str | None) -> OdomRun:
    """Read the five topics (nav_msgs/Odometry, sensor_msgs/Range, geometry_msgs/PoseStamped) of a bag.

    Raises:
        ValueError: a topic is missing.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    roles = {odom1: "odom1", odom2: "odom2", range_topic: "ranges"}
    if truth1 and truth2:
        roles.update({truth1: "truth1", truth2: "truth2"})
    run = OdomRun()
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        have = {c.topic for c in r.connections}
        missing = [t for t in roles if t not in have]
        if missing:
            raise ValueError(f"bag {path} has no topic {missing}; it has {sorted(have)}")
        conns = [c for c in r.connections if c.topic in roles]
        for c, _, raw in r.messages(connections=conns):
            m = r.deserialize(raw, c.msgtype)
            s = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
            role = roles[c.topic]
            if role == "ranges":
                run.ranges.append((s, float(m.range), float(m.min_range), float(m.max_range)))
                continue
            pose = m.pose.pose if role.startswith("odom") else m.pose
            p, q = pose.position, pose.orientation
            cov = np.asarray(m.pose.covariance, float) if role.startswith("odom") else None
            getattr(run, role).append((s, np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]), cov))
    return run


def _T(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def _nearest(track: list, stamp_ns: int) -> tuple:
    st = np.fromiter((x[0] for x in track), dtype=np.int64, count=len(track))
    return track[int(np.argmin(np.abs(st - stamp_ns)))]


def truth_at(run: OdomRun, stamp_ns: int) -> tuple[float, np.ndarray]:
    """Yaw (rad) and translation (m) of ``odom1_T_odom2`` at the samples nearest ``stamp_ns``."""
    T = []
    for od, tr in ((run.odom1, run.truth1), (run.odom2, run.truth2)):
        o, v = _nearest(od, stamp_ns), _nearest(tr, stamp_ns)
        T.append(_T(v[1], matrix_from_quat(v[2])) @ np.linalg.inv(_T(o[1], matrix_from_quat(o[2]))))
    rel = np.linalg.inv(T[0]) @ T[1]
    return float(yaw_of(rel[:3, :3])), rel[:3, 3].copy()


def windows_of(run: OdomRun, n: int, stride: int, tol_ns: int = 60_000_000) -> tuple[list[OdomWindow], OdomAssembler]:
    """The run's windows (messages in stamp order, odometry before a range of the same stamp)."""
    asm = OdomAssembler(OdomAssemblerConfig(window_size=n, window_stride=stride, sync_tolerance_ns=tol_ns))
    events = [(s, 0, 1, p, q, c) for s, p, q, c in run.odom1] + [(s, 0, 2, p, q, c) for s, p, q, c in run.odom2]
    events += [(s, 1, 0, d, lo, hi) for s, d, lo, hi in run.ranges]
    events.sort(key=lambda e: (e[0], e[1]))
    out: list[OdomWindow] = []
    for s, kind, uav, a, b, c in events:
        if kind == 0:
            asm.add_odom(uav, s, a, b, c)
        else:
            asm.add_range(s, a, b, c)
        while (w := asm.pop_window()) is not None:
            out.append(w)
    asm.flush()
    while (w := asm.pop_window()) is not None:
        out.append(w)
    return out, asm


@dataclass(frozen=True)
class EvalRow:
    """One window (or one fused-track point): time (s from the first window), status, errors, NEES, stds."""

    t_s: float
    status: str
    yaw_rad: float
    t_m: np.ndarray
    truth_yaw_rad: float
    truth_t_m: np.ndarray
    err_yaw_rad: float
    err_h_m: float
    nees4: float
    std_yaw_rad: float
    std_h_m: float
    message: str = ""


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def _row(t_s: float, status: str, yaw: float, t: np.ndarray, cov: np.ndarray, ty: float, tt: np.ndarray,
         message: str = "") -> EvalRow:
    e = np.r_[_wrap(yaw - ty), t - tt]
    return EvalRow(t_s, status, yaw, t.copy(), ty, tt, abs(e[0]), float(np.hypot(e[1], e[2])),
                   float(e @ np.linalg.solve(cov, e)), float(np.sqrt(cov[0, 0])),
                   float(np.sqrt(cov[1, 1] + cov[2, 2])), message)


def evaluate_run(run: OdomRun, windows: Sequence[OdomWindow], noise: NoiseModel, cfg: Dof4Config,
                 track_cfg: TrackConfig, calibration: OdomCalibration | None = None
                 ) -> tuple[list[EvalRow], list[EvalRow], FusedTrack]:
    """Solve and fuse every window (with the odometry calibration learnt across windows when given); rows per
    window and per fused-track point (after each window)."""
    track = FusedTrack(track_cfg)
    t0 = windows[0].stamps_ns[0] if windows else 0
    rows, fused = [], []
    for w in windows:
        res = solve_window_calibrated(w, noise, cfg, calibration)
        sol = Solution4.of(res)
        mid = int(w.stamps_ns[w.n // 2])
        ty, tt = truth_at(run, mid)
        ts = (mid - t0) / 1e9
        rows.append(_row(ts, res.status, sol.yaw_rad, sol.t_m, sol.cov, ty, tt, res.message))
        track.set_positions(w.p1_m[w.n // 2], w.p2_m[w.n // 2])
        track.observe_odometry(w.stamps_ns, w.p1_m, w.p2_m)
        if res.status == "ok":
            track.update(mid, sol.yaw_rad, sol.t_m, sol.cov)
        if track.x is not None:
            x, P = track.predicted(mid)
            fused.append(_row(ts, "fused", float(x[0]), x[1:], P, ty, tt))
    return rows, fused, track


def plot(rows: list[EvalRow], fused: list[EvalRow], path: Path) -> None:
    """PNG: yaw, x and y of the windows (2-sigma bars, published filled), the fused track and the truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    t = np.array([r.t_s for r in rows])
    ok = np.array([r.status == "ok" for r in rows])
    series = [("yaw (deg)", lambda r: np.degrees(r.yaw_rad), lambda r: np.degrees(r.truth_yaw_rad),
               lambda r: 2 * np.degrees(r.std_yaw_rad)),
              ("x (m)", lambda r: r.t_m[0], lambda r: r.truth_t_m[0], lambda r: 2 * r.std_h_m / np.sqrt(2)),
              ("y (m)", lambda r: r.t_m[1], lambda r: r.truth_t_m[1], lambda r: 2 * r.std_h_m / np.sqrt(2))]
    for ax, (name, est, tru, err) in zip(axes, series, strict=True):
        ref = np.array([tru(r) for r in rows])
        val = np.array([est(r) for r in rows])
        if name.startswith("yaw"):
            val = ref + np.degrees([_wrap(np.radians(v - g)) for v, g in zip(val, ref, strict=True)])
        bars = np.array([err(r) for r in rows])
        ax.plot(t, ref, "k-", label="truth (mocap)")
        ax.errorbar(t[ok], val[ok], yerr=bars[ok], fmt="o", color="C0", label="window, published (2 sigma)")
        ax.plot(t[~ok], val[~ok], "x", color="C3", label="window, withheld")
        if fused:
            tf = np.array([r.t_s for r in fused])
            vf = np.array([est(r) for r in fused])
            rf = np.array([tru(r) for r in fused])
            if name.startswith("yaw"):
                vf = rf + np.degrees([_wrap(np.radians(v - g)) for v, g in zip(vf, rf, strict=True)])
            ax.plot(tf, vf, "-", color="C2", label="fused track")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="best")
    axes[-1].set_xlabel("time of the window's middle sample (s)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def summary(rows: list[EvalRow], fused: list[EvalRow], skip_s: float = 30.0) -> dict[str, float]:
    """Medians and mean NEES of the published windows and of the fused track after ``skip_s``."""
    pub = [r for r in rows if r.status == "ok"]
    late = [r for r in fused if r.t_s >= skip_s]
    med = lambda xs: float(np.median(xs)) if xs else float("nan")  # noqa: E731
    return {
        "windows": len(rows), "published": len(pub),
        "yaw_med_deg": np.degrees(med([r.err_yaw_rad for r in pub])), "h_med_m": med([r.err_h_m for r in pub]),
        "nees_mean": float(np.mean([r.nees4 for r in pub])) if pub else float("nan"),
        "nees_med": med([r.nees4 for r in pub]),
        "all_yaw_med_deg": np.degrees(med([r.err_yaw_rad for r in rows])),
        "all_h_med_m": med([r.err_h_m for r in rows]),
        "fused_points": len(late), "fused_yaw_med_deg": np.degrees(med([r.err_yaw_rad for r in late])),
        "fused_h_med_m": med([r.err_h_m for r in late]),
        "fused_nees_mean": float(np.mean([r.nees4 for r in late])) if late else float("nan"),
    }


def parser(default_bag: Path | None = None) -> argparse.ArgumentParser:
    """Command-line options (also used by ``benchmarks/bench_realdata.py``, with a default bag: ``--bag``)."""
    ap = argparse.ArgumentParser(prog="evaluate_odom", description=__doc__.splitlines()[0])
    if default_bag is None:
        ap.add_argument("bag", type=Path)
    else:
        ap.add_argument("--bag", type=Path, default=default_bag)
    ap.add_argument("--odom1", default="/tb2/odom")
    ap.add_argument("--odom2", default="/tb3/odom")
    ap.add_argument("--range", dest="range_topic", default="/uwb/range")
    ap.add_argument("--truth1", default="/vicon/tb2")
    ap.add_argument("--truth2", default="/vicon/tb3")
    ap.add_argument("--rate-hz", type=float, default=10.0, help="range rate (windows are counted in samples)")
    ap.add_argument("--window-s", type=float, default=20.0)
    ap.add_argument("--stride-s", type=float, default=10.0)
    ap.add_argument("--range-std-m", type=float, default=0.15)
    ap.add_argument("--scale-error", type=float, default=0.1, help="odometry scale error std")
    ap.add_argument("--heading-drift", type=float, default=0.007, help="odometry heading drift std (rad/s)")
    ap.add_argument("--floor-m", type=float, default=0.02, help="odometry per-sample std (m)")
    ap.add_argument("--walk", type=float, default=0.02, help="odometry residual random walk (m/sqrt(s))")
    ap.add_argument("--max-speed", type=float, default=0.0, help="odometry: platform top speed (m/s), 0 = none")
    ap.add_argument("--scale-mean", type=float, default=0.0, help="odometry scale error prior mean")
    ap.add_argument("--no-bias", action="store_true", help="do not estimate a range bias")
    ap.add_argument("--bias-prior-m", type=float, default=0.2)
    ap.add_argument("--tz-prior-m", type=float, default=0.0, help="nan = tz free")
    ap.add_argument("--yaw-rate", type=float, default=0.015, help="fused track: heading drift rad/sqrt(s)")
    ap.add_argument("--t-rate", type=float, default=0.02, help="fused track: position drift m/sqrt(s)")
    ap.add_argument("--reset-after", type=int, default=3, help="fused track: consecutive gated windows to restart")
    ap.add_argument("--calibrate", action="store_true",
                    help="learn each UAV's odometry scale across windows (drift rates too with --drift-window)")
    ap.add_argument("--scale-window", type=float, default=0.05,
                    help="calibration: std of a window's scale error about the persistent one")
    ap.add_argument("--drift-window", type=float, default=None,
                    help="calibration: std of a window's heading-drift rate about the persistent one (rad/s)")
    ap.add_argument("--plot", type=Path, help="write a PNG of estimate vs truth")
    ap.add_argument("--csv", type=Path, help="write one row per window")
    ap.add_argument("-q", "--quiet", action="store_true", help="only the summary")
    return ap


def settings(a: argparse.Namespace) -> tuple[int, int, NoiseModel, Dof4Config, OdomErrorModel]:
    """Window sizes, noise, 4-DoF config and odometry model from parsed options."""
    n, stride = int(round(a.window_s * a.rate_hz)), int(round(a.stride_s * a.rate_hz))
    model = OdomErrorModel(a.scale_error, a.heading_drift, a.floor_m, a.scale_mean, a.walk, a.max_speed)
    cfg = Dof4Config(bias=not a.no_bias, bias_prior_std_m=a.bias_prior_m,
                     tz_prior_m=None if np.isnan(a.tz_prior_m) else a.tz_prior_m, odom_model=model)
    return n, stride, NoiseModel(a.range_std_m**2), cfg, model


def calibration_of(a: argparse.Namespace, model: OdomErrorModel, n: int, stride: int) -> OdomCalibration | None:
    """The odometry calibration the options ask for (``--calibrate``), or None."""
    if not a.calibrate:
        return None
    return OdomCalibration(model, OdomCalibConfig(a.scale_window, a.drift_window, min(1.0, stride / n)))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; exit 1 with ``evaluate_odom: error: ...`` on a bad bag or option."""
    a = parser().parse_args(argv)
    try:
        run = read_odom_bag(a.bag, a.odom1, a.odom2, a.range_topic, a.truth1, a.truth2)
        n, stride, noise, cfg, model = settings(a)
        ws, asm = windows_of(run, n, stride)
        if not ws:
            raise ValueError(f"no complete window of {n} samples in the bag")
        tcfg = TrackConfig(a.yaw_rate, a.t_rate, information_scale=min(1.0, stride / n), reset_after=a.reset_after,
                           max_speed_mps=a.max_speed, odom_walk_std_m_per_sqrt_s=a.walk)
        cal = calibration_of(a, model, n, stride)
        rows, fused, track = evaluate_run(run, ws, noise, cfg, tcfg, cal)
    except (OSError, ValueError) as err:
        print(f"evaluate_odom: error: {err}", file=sys.stderr)
        return 1
    if not a.quiet:
        print(f"{'t_s':>6} {'status':>12} {'yaw_err_deg':>11} {'h_err_m':>8} {'nees4':>8} {'sd_yaw_deg':>10}"
              f" {'sd_h_m':>7}  message")
        for r in rows:
            print(f"{r.t_s:6.1f} {r.status:>12} {np.degrees(r.err_yaw_rad):11.2f} {r.err_h_m:8.3f} {r.nees4:8.2f}"
                  f" {np.degrees(r.std_yaw_rad):10.2f} {r.std_h_m:7.3f}  {r.message}")
    s = summary(rows, fused)
    print(f"{s['windows']} windows, {s['published']} published; rejections {asm.rejections or 'none'}; published: "
          f"yaw median {s['yaw_med_deg']:.2f} deg, horizontal median {s['h_med_m']:.3f} m, NEES(4) mean "
          f"{s['nees_mean']:.2f} median {s['nees_med']:.2f}; fused after 30 s ({s['fused_points']} points): yaw "
          f"{s['fused_yaw_med_deg']:.2f} deg, horizontal {s['fused_h_med_m']:.3f} m, NEES(4) mean "
          f"{s['fused_nees_mean']:.2f}; track updates {track.updates}, gated {track.gated}, resets {track.resets}")
    if a.csv is not None:
        a.csv.parent.mkdir(parents=True, exist_ok=True)
        with open(a.csv, "w", newline="") as f:
            wr = csv.writer(f)
            wr.writerow(["t_s", "status", "yaw_rad", "tx_m", "ty_m", "tz_m", "truth_yaw_rad", "truth_tx_m",
                         "truth_ty_m", "truth_tz_m", "err_yaw_rad", "err_h_m", "nees4", "message"])
            for r in rows:
                wr.writerow([f"{r.t_s:.3f}", r.status, f"{r.yaw_rad:.6f}", *(f"{v:.4f}" for v in r.t_m),
                             f"{r.truth_yaw_rad:.6f}", *(f"{v:.4f}" for v in r.truth_t_m), f"{r.err_yaw_rad:.6f}",
                             f"{r.err_h_m:.4f}", f"{r.nees4:.3f}", r.message])
    if a.plot is not None:
        plot(rows, fused, a.plot)
        print(f"plot: {a.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
