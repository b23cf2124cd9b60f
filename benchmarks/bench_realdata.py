"""The 4-DoF estimator and the fused track on the shared real run (two ground robots, UWB, odometry, Vicon).

``python benchmarks/bench_realdata.py [--bag DIR] [--window-s 20] [--stride-s 10]`` reads
``../shared/realdata/upf_rpe_exp1`` (rosbags, typestore ROS2_JAZZY), feeds ``/tb2/odom`` (UAV 1),
``/tb3/odom`` (UAV 2) and ``/uwb/range`` to :class:`relloc_ros.odometry.OdomAssembler`, solves every window
with :func:`relloc_ros.dof4.solve_window_4dof` and fuses the published ones with
:class:`relloc_ros.track.FusedTrack`. Truth (README of the run): ``W_T_odomX = W_T_X inv(odomX_T_X)``,
``odom2_T_odom3 = inv(W_T_odom2) W_T_odom3``, taken at each window's middle sample (it drifts). Prints the
per-window table, the summary against the targets, the 6-DoF pipeline's status on the same windows, and
the 4-DoF solve time at N = 25 against the 6-DoF TOA pipeline on the same windows (baseline in the same run).
Nothing of the run is written anywhere.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from relloc_ros import pipeline
from relloc_ros.dof4 import Dof4Config, Solution4, solve_window_4dof
from relloc_ros.geometry import matrix_from_quat
from relloc_ros.noise import NoiseModel
from relloc_ros.odometry import OdomAssembler, OdomAssemblerConfig, OdomErrorModel, yaw_of
from relloc_ros.track import FusedTrack, TrackConfig

BAG = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "upf_rpe_exp1"
if not BAG.exists():
    BAG = Path("/work/shared/realdata/upf_rpe_exp1")


def _T(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def read_run(bag: Path) -> dict:
    """Every message of the run as arrays: odometry, ranges, Vicon (stamps in ns)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    out: dict = {k: [] for k in ("odom1", "odom2", "range", "vicon1", "vicon2")}
    names = {"/tb2/odom": "odom1", "/tb3/odom": "odom2", "/uwb/range": "range",
             "/vicon/tb2": "vicon1", "/vicon/tb3": "vicon2"}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        conns = [c for c in r.connections if c.topic in names]
        for c, _, raw in r.messages(connections=conns):
            m = r.deserialize(raw, c.msgtype)
            s = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
            key = names[c.topic]
            if key == "range":
                out[key].append((s, m.range, m.min_range, m.max_range))
            else:
                pose = m.pose.pose if key.startswith("odom") else m.pose
                p, q = pose.position, pose.orientation
                cov = np.asarray(m.pose.covariance) if key.startswith("odom") else None
                out[key].append((s, np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]), cov))
    return out


def truth_at(run: dict, stamp_ns: int) -> tuple[float, np.ndarray]:
    """Yaw (rad) and translation (m) of odom2_T_odom3 at the Vicon / odometry sample nearest ``stamp_ns``."""
    Ts = {}
    for k in ("1", "2"):
        od, vi = run["odom" + k], run["vicon" + k]
        st = np.array([x[0] for x in od])
        i = int(np.argmin(np.abs(st - stamp_ns)))
        sv = np.array([x[0] for x in vi])
        j = int(np.argmin(np.abs(sv - stamp_ns)))
        W_X = _T(vi[j][1], matrix_from_quat(vi[j][2]))
        o_X = _T(od[i][1], matrix_from_quat(od[i][2]))
        Ts[k] = W_X @ np.linalg.inv(o_X)
    T = np.linalg.inv(Ts["1"]) @ Ts["2"]
    return float(yaw_of(T[:3, :3])), T[:3, 3].copy()


def windows(run: dict, n: int, stride: int) -> tuple:
    """The run's windows from the odometry assembler (messages in stamp order, odometry first)."""
    asm = OdomAssembler(OdomAssemblerConfig(window_size=n, window_stride=stride))
    events = [(s, 0, 1, p, q, c) for s, p, q, c in run["odom1"]]
    events += [(s, 0, 2, p, q, c) for s, p, q, c in run["odom2"]]
    events += [(s, 1, 0, d, lo, hi) for s, d, lo, hi in run["range"]]
    events.sort(key=lambda e: (e[0], e[1]))
    out = []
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


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bag", type=Path, default=BAG)
    ap.add_argument("--window-s", type=float, default=20.0)
    ap.add_argument("--stride-s", type=float, default=10.0)
    ap.add_argument("--range-std-m", type=float, default=0.15)
    ap.add_argument("--scale-error", type=float, default=0.1, help="odometry scale error std")
    ap.add_argument("--heading-drift", type=float, default=0.007, help="odometry heading drift std (rad/s)")
    ap.add_argument("--floor-m", type=float, default=0.02, help="odometry per-sample std (m)")
    ap.add_argument("--scale-mean", type=float, default=0.0, help="odometry scale error prior mean")
    ap.add_argument("--no-bias", action="store_true")
    ap.add_argument("--bias-prior-m", type=float, default=0.2)
    ap.add_argument("--yaw-rate", type=float, default=0.015, help="fused track: heading drift rad/sqrt(s)")
    ap.add_argument("--t-rate", type=float, default=0.02, help="fused track: position drift m/sqrt(s)")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--fast", action="store_true", help="skip the 6-DoF comparison and the timing")
    a = ap.parse_args(argv)
    if not a.bag.exists():
        print(f"bench_realdata: the run {a.bag} is not here; nothing to do")
        return 0
    run = read_run(a.bag)
    rate = 10.0
    n, stride = int(round(a.window_s * rate)), int(round(a.stride_s * rate))
    model = OdomErrorModel(a.scale_error, a.heading_drift, a.floor_m, a.scale_mean)
    ws, asm = windows(run, n, stride)
    noise = NoiseModel(a.range_std_m**2)
    cfg = Dof4Config(bias=not a.no_bias, bias_prior_std_m=a.bias_prior_m, tz_prior_m=0.0, tz_prior_std_m=0.05,
                     odom_model=model)
    track = FusedTrack(TrackConfig(a.yaw_rate, a.t_rate, information_scale=min(1.0, stride / n)))
    t_first = ws[0].stamps_ns[0]
    rows, fused = [], []
    for k, w in enumerate(ws):
        res = solve_window_4dof(w, noise, cfg)
        sol = Solution4.of(res)
        mid = int(w.stamps_ns[w.n // 2])
        ty, tt = truth_at(run, mid)
        e = np.r_[_wrap(sol.yaw_rad - ty), sol.t_m - tt]
        nees = float(e @ np.linalg.solve(sol.cov, e))
        rows.append((k, (mid - t_first) / 1e9, res.status, abs(e[0]), float(np.hypot(e[1], e[2])), nees,
                     float(np.sqrt(sol.cov[0, 0])), float(np.sqrt(sol.cov[1, 1] + sol.cov[2, 2])), res.message))
        track.set_positions(w.p1_m[w.n // 2], w.p2_m[w.n // 2])
        if res.status == "ok":
            track.update(mid, sol.yaw_rad, sol.t_m, sol.cov)
        if track.x is not None:
            x, P = track.predicted(mid)
            ef = np.r_[_wrap(x[0] - ty), x[1:] - tt]
            fused.append(((mid - t_first) / 1e9, abs(ef[0]), float(np.hypot(ef[1], ef[2])),
                          float(ef @ np.linalg.solve(P, ef))))
    if not a.quiet:
        print(f"{'win':>3} {'t_s':>6} {'status':>12} {'yaw_err_deg':>11} {'h_err_m':>8} {'nees4':>7} "
              f"{'sd_yaw_deg':>10} {'sd_h_m':>7}  message")
        for r in rows:
            print(f"{r[0]:3d} {r[1]:6.1f} {r[2]:>12} {np.degrees(r[3]):11.2f} {r[4]:8.3f} {r[5]:7.2f} "
                  f"{np.degrees(r[6]):10.2f} {r[7]:7.3f}  {r[8]}")
    pub = [r for r in rows if r[2] == "ok"]
    print(f"\nrun {a.bag.name}: {len(ws)} windows of {a.window_s:g} s (stride {a.stride_s:g} s), "
          f"rejections {asm.rejections or 'none'}; range std {a.range_std_m} m, odometry scale "
          f"{a.scale_error}, heading drift {a.heading_drift} rad/s, floor {a.floor_m} m, bias "
          f"{'prior std ' + str(a.bias_prior_m) + ' m' if cfg.bias else 'off'}")
    allw = np.array([[r[3], r[4]] for r in rows])
    print(f"all windows (published or not): yaw median {np.degrees(np.median(allw[:, 0])):.2f} deg, "
          f"horizontal median {np.median(allw[:, 1]):.3f} m")
    if pub:
        pa = np.array([[r[3], r[4], r[5]] for r in pub])
        print(f"4-DoF windows: published {len(pub)}/{len(rows)} = {100 * len(pub) / len(rows):.0f} % (target >= 70), "
              f"yaw median {np.degrees(np.median(pa[:, 0])):.2f} deg (<= 6), horizontal median "
              f"{np.median(pa[:, 1]):.3f} m (<= 0.6), mean NEES(4) {np.mean(pa[:, 2]):.2f} ([2, 8]), "
              f"median NEES {np.median(pa[:, 2]):.2f}")
    late = np.array([f[1:] for f in fused if f[0] >= 30.0])
    if late.size:
        print(f"fused track after 30 s ({late.shape[0]} points): yaw median {np.degrees(np.median(late[:, 0])):.2f}"
              f" deg (<= 3), horizontal median {np.median(late[:, 1]):.3f} m (<= 0.3), mean NEES(4)"
              f" {np.mean(late[:, 2]):.2f}; updates {track.updates}, gated {track.gated}, resets {track.resets}")
    if a.fast:
        return 0
    # 6-DoF on the same windows: what it says
    statuses: dict[str, int] = {}
    msg6 = ""
    for w in ws[: min(6, len(ws))]:
        r6 = pipeline.solve_window("sdr_toa", w, noise)
        statuses[r6.status] = statuses.get(r6.status, 0) + 1
        msg6 = msg6 or (r6.message if r6.status != "ok" else "")
    print(f"6-DoF sdr_toa on the first {sum(statuses.values())} windows: {statuses}; e.g. {msg6}")
    # latency at N = 25 (first 25 samples of each window), baseline the 6-DoF TOA pipeline on the same data
    short = [w.head(25) for w in ws]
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
