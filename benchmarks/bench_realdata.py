"""The 4-DoF estimator and the fused track on the shared real run (two ground robots, UWB, odometry, Vicon).

``python benchmarks/bench_realdata.py [--bag DIR] [--window-s 20] [--stride-s 10] [--plot out.png]`` reads
``../shared/realdata/upf_rpe_exp1`` and evaluates it with :mod:`relloc_ros.experiments.evaluate_odom` (``/tb2/odom`` is
UAV 1, ``/tb3/odom`` UAV 2, ``/uwb/range``, Vicon truth ``/vicon/tb2``, ``/vicon/tb3``; truth as in the
run's README, at each window's middle sample). Prints the per-window table, the summary against the issue's
targets, the 6-DoF pipeline's status on the same windows, and the 4-DoF solve time at N = 25 against the
6-DoF TOA pipeline on the same data (baseline in the same run). Nothing of the run is written into the
repository (``--plot`` / ``--csv`` go where you say).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from relloc_ros.estimation import pipeline
from relloc_ros.estimation.dof4 import Dof4Config, solve_window_4dof
from relloc_ros.estimation.track import TrackConfig
from relloc_ros.experiments.evaluate_odom import (
    calibration_of,
    evaluate_run,
    parser,
    plot,
    read_odom_bag,
    settings,
    summary,
    windows_of,
)

BAG = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "upf_rpe_exp1"
if not BAG.exists():
    BAG = Path("/work/shared/realdata/upf_rpe_exp1")
#: The run's robots (Turtlebot 4) top out at 0.31 m/s; odometry steps beyond 0.35 m/s are glitches.
TB4_MAX_SPEED_MPS = 0.35


def heading_offsets_deg(track: list, min_speed_mps: float = 0.12, max_rate_rad_s: float = 0.2) -> float:
    """Median angle (deg) between a pose track's direction of travel and its yaw, over forward, straight motion.

    A differential-drive robot moves along its heading: a mocap body frame turned from the robot's axes shows up
    as a constant offset here (and goes straight into the computed truth's yaw).
    """
    from relloc_ros.core.so3 import matrix_from_quat, yaw_of

    s = np.array([x[0] for x in track]) / 1e9
    p = np.array([x[1][:2] for x in track])
    yaw = np.unwrap([yaw_of(matrix_from_quat(x[2])) for x in track])
    k = 5
    v = (p[2 * k:] - p[:-2 * k]) / (s[2 * k:] - s[:-2 * k])[:, None]
    rate = (yaw[2 * k:] - yaw[:-2 * k]) / (s[2 * k:] - s[:-2 * k])
    off = np.angle(np.exp(1j * (np.arctan2(v[:, 1], v[:, 0]) - yaw[k:-k])))
    m = (np.hypot(v[:, 0], v[:, 1]) > min_speed_mps) & (np.abs(rate) < max_rate_rad_s) & (np.abs(off) < np.pi / 2)
    return float(np.degrees(np.median(off[m])))


def mocap_aligned(run):
    """The run with each mocap body turned onto its odometry body: by the difference of their directions of travel
    (:func:`heading_offsets_deg`). The run's README takes the mocap body as the odometry body; this says how much
    of the error that assumption carries."""
    from dataclasses import replace as dc_replace

    from relloc_ros.core.so3 import matrix_from_quat, quat_from_matrix, rot_z

    out = {}
    for tr, od in (("truth1", "odom1"), ("truth2", "odom2")):
        c = np.radians(heading_offsets_deg(getattr(run, tr)) - heading_offsets_deg(getattr(run, od)))
        out[tr] = [(s, p, quat_from_matrix(matrix_from_quat(q) @ rot_z(c)), cov) for s, p, q, cov in getattr(run, tr)]
    return dc_replace(run, **out)


def _shifted(track: list, lag_s: float) -> list:
    """A stamped pose track read ``lag_s`` later: each stamp takes the pose interpolated at stamp + lag (positions
    linear, attitudes slerp; held at the ends)."""
    from relloc_ros.core.so3 import slerp_xyzw

    st = np.array([x[0] for x in track], float) / 1e9
    out = []
    for i, (s, _, _, c) in enumerate(track):
        t = min(max(st[i] + lag_s, st[0]), st[-1])
        j = int(min(max(np.searchsorted(st, t) - 1, 0), len(st) - 2))
        f = float((t - st[j]) / (st[j + 1] - st[j]))
        (_, pa, qa, _), (_, pb, qb, _) = track[j], track[j + 1]
        out.append((s, pa + f * (pb - pa), slerp_xyzw(qa, qb, f), c))
    return out


def mocap_lag_s(run, max_lag_s: float = 0.2, step_s: float = 0.01) -> float:
    """The delay of the mocap behind the odometry (s) that makes ``yaw(W_T_odomX)`` smoothest: a lag between the two
    turns the computed truth by (yaw rate x lag), which a 5 s moving average shows as jitter."""
    from relloc_ros.core.so3 import matrix_from_quat, yaw_of

    def yaws(track):
        return np.unwrap([yaw_of(matrix_from_quat(x[2])) for x in track])

    st = np.array([x[0] for x in run.odom1], float) / 1e9
    cost = []
    lags_s = np.arange(-max_lag_s, max_lag_s + step_s / 2, step_s)
    tracks = [((np.array([x[0] for x in od], float) / 1e9, yaws(od)), (np.array([x[0] for x in tr], float) / 1e9,
                                                                        yaws(tr)))
              for od, tr in ((run.odom1, run.truth1), (run.odom2, run.truth2))]
    for lag in lags_s:
        c = 0.0
        for (so, yo), (sv, yv) in tracks:
            off = np.interp(st + lag, sv, yv) - np.interp(st, so, yo)
            sm = np.convolve(off, np.ones(51) / 51, "same")
            c += float(np.var((off - sm)[60:-60]))
        cost.append(c)
    return float(lags_s[int(np.argmin(cost))])


def _evaluate(run, ws, a, calibrate: bool) -> dict[str, float]:
    n, stride, noise, cfg, model = settings(a)
    a2 = type(a)(**{**vars(a), "calibrate": calibrate})
    rows, fused, _ = evaluate_run(run, ws, noise, cfg, TrackConfig(a.yaw_rate, a.t_rate, reset_after=a.reset_after,
                                                                   information_scale=min(1.0, stride / n),
                                                                   max_speed_mps=a.max_speed,
                                                                   odom_walk_std_m_per_sqrt_s=a.walk),
                                  calibration_of(a2, model, n, stride))
    return summary(rows, fused)


def _line(s: dict[str, float]) -> str:
    return (f"published {s['published']}/{s['windows']}, yaw median {s['yaw_med_deg']:.2f} deg, horizontal median "
            f"{s['h_med_m']:.3f} m, mean NEES(4) {s['nees_mean']:.2f}; fused after 30 s: yaw "
            f"{s['fused_yaw_med_deg']:.2f} deg, horizontal {s['fused_h_med_m']:.3f} m, mean NEES(4) "
            f"{s['fused_nees_mean']:.2f}")


def variant(label: str, run, ws, a, calibrate: bool) -> None:
    """One summary line of the same windows under other options (truth, odometry calibration)."""
    print(f"{label}: {_line(_evaluate(run, ws, a, calibrate))}")


def phases(run, a, k: int) -> None:
    """The summary averaged over ``k`` window phases (the run's start trimmed by ``j stride / k``, j < k), with and
    without the odometry calibration: a single set of 21 windows moves its medians by a degree."""
    from dataclasses import replace as dc_replace

    n, stride, *_ = settings(a)
    keys = ("published", "windows", "yaw_med_deg", "h_med_m", "nees_mean", "fused_yaw_med_deg", "fused_h_med_m",
            "fused_nees_mean")
    for calibrate in (False, True):
        got = []
        for j in range(k):
            cut = j * stride // k
            r = dc_replace(run, **{f: getattr(run, f)[cut:] for f in ("odom1", "odom2", "ranges", "truth1", "truth2")})
            got.append(_evaluate(r, windows_of(r, n, stride)[0], a, calibrate))
        mean = {key: float(np.mean([g[key] for g in got])) for key in keys}
        print(f"mean over {k} window phases, {'with' if calibrate else 'without'} the odometry calibration: "
              f"{_line(mean)}")


def limits(run, rows: list) -> None:
    """What bounds the fused track: the truth's mocap heading calibration and the windows' shared bias."""
    off = {n: heading_offsets_deg(getattr(run, n)) for n in ("truth1", "truth2", "odom1", "odom2")}
    cal = -(off["truth2"] - off["odom2"]) + (off["truth1"] - off["odom1"])
    print(f"direction of travel - yaw (median, deg): mocap UAV 1 {off['truth1']:.2f}, UAV 2 {off['truth2']:.2f}; "
          f"odometry UAV 1 {off['odom1']:.2f}, UAV 2 {off['odom2']:.2f}: the truth's yaw carries about {cal:+.1f} deg "
          f"of mocap calibration")
    pub = [r for r in rows if r.status == "ok"]
    if not pub:
        return
    ey = np.degrees([np.angle(np.exp(1j * (r.yaw_rad - r.truth_yaw_rad))) for r in pub])
    ex = np.array([r.t_m[:2] - r.truth_t_m[:2] for r in pub])
    print(f"published windows' signed mean error: yaw {np.mean(ey):+.2f} deg, x {ex[:, 0].mean():+.3f} m, "
          f"y {ex[:, 1].mean():+.3f} m (a bias the fusion cannot average out)")
    ok = np.array([r.status == "ok" for r in rows])
    for k in (1, 2):
        ys, hs = [], []
        for i, r in enumerate(rows):
            sel = [rows[j] for j in range(max(0, i - k), min(len(rows), i + k + 1)) if ok[j]]
            if r.t_s < 30 or not sel:
                continue
            yw = np.angle(np.mean(np.exp(1j * np.array([q.yaw_rad for q in sel]))))
            ys.append(abs(np.degrees(np.angle(np.exp(1j * (yw - r.truth_yaw_rad))))))
            hs.append(float(np.hypot(*(np.mean([q.t_m[:2] for q in sel], 0) - r.truth_t_m[:2]))))
        print(f"after 30 s, the mean of the published windows within +-{k} windows (non-causal, a smoother's best "
              f"case): yaw median {np.median(ys):.2f} deg, horizontal median {np.median(hs):.3f} m")


def main(argv: list[str] | None = None) -> int:
    from dataclasses import replace as dc_replace

    ap = parser(default_bag=BAG)
    ap.set_defaults(max_speed=TB4_MAX_SPEED_MPS)
    ap.add_argument("--fast", action="store_true", help="skip the 6-DoF comparison and the timing")
    ap.add_argument("--phases", type=int, default=0, help="also average the summary over this many window phases")
    a = ap.parse_args(argv)
    if not a.bag.exists():
        print(f"bench_realdata: the run {a.bag} is not here; nothing to do")
        return 0
    run = read_odom_bag(a.bag, a.odom1, a.odom2, a.range_topic, a.truth1, a.truth2)
    n, stride, noise, cfg, model = settings(a)
    ws, asm = windows_of(run, n, stride)
    cal = calibration_of(a, model, n, stride)
    rows, fused, track = evaluate_run(run, ws, noise, cfg, TrackConfig(a.yaw_rate, a.t_rate, reset_after=a.reset_after,
                                                                       information_scale=min(1.0, stride / n),
                                                                       max_speed_mps=a.max_speed,
                                                                       odom_walk_std_m_per_sqrt_s=a.walk), cal)
    if not a.quiet:
        print(f"{'win':>3} {'t_s':>6} {'status':>12} {'yaw_err_deg':>11} {'h_err_m':>8} {'nees4':>7} "
              f"{'sd_yaw_deg':>10} {'sd_h_m':>7}  message")
        for k, r in enumerate(rows):
            print(f"{k:3d} {r.t_s:6.1f} {r.status:>12} {np.degrees(r.err_yaw_rad):11.2f} {r.err_h_m:8.3f} "
                  f"{r.nees4:7.2f} {np.degrees(r.std_yaw_rad):10.2f} {r.std_h_m:7.3f}  {r.message}")
    s = summary(rows, fused)
    print(f"\nrun {a.bag.name}: {len(ws)} windows of {a.window_s:g} s (stride {a.stride_s:g} s), rejections "
          f"{asm.rejections or 'none'}; range std {a.range_std_m} m, odometry scale {model.scale_error}, heading "
          f"drift {model.heading_drift_rad_per_s} rad/s, floor {model.floor_std_m} m, walk "
          f"{model.walk_std_m_per_sqrt_s} m/sqrt(s), top speed {model.max_speed_mps} m/s, bias "
          f"{'prior std ' + str(a.bias_prior_m) + ' m' if cfg.bias else 'off'}; track {a.yaw_rate} rad/sqrt(s), "
          f"{a.t_rate} m/sqrt(s)")
    print(f"all windows (published or not): yaw median {s['all_yaw_med_deg']:.2f} deg, horizontal median "
          f"{s['all_h_med_m']:.3f} m")
    print(f"4-DoF windows: published {s['published']}/{s['windows']} = {100 * s['published'] / s['windows']:.0f} % "
          f"(target >= 70), yaw median {s['yaw_med_deg']:.2f} deg (<= 6), horizontal median {s['h_med_m']:.3f} m "
          f"(<= 0.6), mean NEES(4) {s['nees_mean']:.2f} ([2, 8]), median NEES {s['nees_med']:.2f}")
    print(f"fused track after 30 s ({s['fused_points']} points): yaw median {s['fused_yaw_med_deg']:.2f} deg (<= 3), "
          f"horizontal median {s['fused_h_med_m']:.3f} m (<= 0.3), mean NEES(4) {s['fused_nees_mean']:.2f}; "
          f"updates {track.updates}, gated {track.gated}, resets {track.resets}")
    if cal is not None:
        sd = np.sqrt(np.diag(cal.P))
        print(f"odometry calibration ({cal.updates} updates, {cal.gated} gated): scale UAV 1 {cal.K[0]:+.3f} +- "
              f"{sd[0]:.3f}, UAV 2 {cal.K[2]:+.3f} +- {sd[2]:.3f}; drift UAV 1 {cal.K[1]:+.4f} +- {sd[1]:.4f}, UAV 2 "
              f"{cal.K[3]:+.4f} +- {sd[3]:.4f} rad/s")
    if a.plot is not None:
        plot(rows, fused, a.plot)
    limits(run, rows)
    other = "without" if a.calibrate else "with"
    variant(f"{other} the odometry calibration", run, ws, a, not a.calibrate)
    aligned = mocap_aligned(run)
    variant("mocap bodies turned onto the odometry bodies, no calibration", aligned, ws, a, False)
    variant("mocap bodies turned onto the odometry bodies, with the calibration", aligned, ws, a, True)
    lag = mocap_lag_s(run)
    late = dc_replace(run, truth1=_shifted(run.truth1, lag), truth2=_shifted(run.truth2, lag))
    variant(f"truth with the mocap read {lag:+.2f} s later (its lag behind the odometry), no calibration", late, ws, a,
            False)
    if a.phases > 0:
        phases(run, a, a.phases)
    if a.fast:
        return 0
    statuses: dict[str, int] = {}
    msg6 = ""
    for w in ws[: min(6, len(ws))]:
        r6 = pipeline.solve_window("sdr_toa", w, noise)
        statuses[r6.status] = statuses.get(r6.status, 0) + 1
        msg6 = msg6 or (r6.message if r6.status != "ok" else "")
    print(f"6-DoF sdr_toa on the first {sum(statuses.values())} windows: {statuses}; e.g. {msg6}")
    short = [w.head(25) for w in ws]
    solve_window_4dof(short[0], noise, Dof4Config(tz_prior_m=0.0))  # compile / load the kernel first
    t4, t6 = [], []
    for w in short:
        t0 = time.perf_counter()
        solve_window_4dof(w, noise, Dof4Config(tz_prior_m=0.0))
        t4.append(time.perf_counter() - t0)
    for w in short[:8]:
        t0 = time.perf_counter()
        pipeline.solve_window("sdr_toa", w, noise)
        t6.append(time.perf_counter() - t0)
    print(f"solve time N = 25: 4-DoF median {1e3 * np.median(t4):.2f} ms (target <= 1 ms), "
          f"6-DoF sdr_toa median {1e3 * np.median(t6):.2f} ms (ratio {np.median(t6) / np.median(t4):.1f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
