"""Invariance bench: moving UAV 2's odometry origin changes neither the status nor the pose; is the published
covariance honest there?

Seeded; ``--runs`` windows (default 200) of s3 TOA-only and s2 TOA-AOA, N = 25, -20 dB, eta 0.3. Each window is
solved as simulated (offset 0) and with UAV 2's frame turned by a fixed rotation and its origin moved by
``L`` m (``--offsets``, default 0 100 1e4 1e6; moved along a fixed direction). Per cell: ``ok`` %, windows
whose status differs from offset 0, the largest pose difference from offset 0 (rotation rad; translation
relative to ``L``), and the NEES of the ``ok`` windows against the truth (mean, share > 25; a 6-dof
chi-square has 0.034 % above 25) under

* ``published``: ``cov_ros`` as published (the exact map of the canonical covariance when the lever arm bends
  it, :func:`relloc_ros.estimation.canonical.ros_cov_back_exact`; else the linear map);
* ``linear``: the offset-0 covariance carried by the first-order map of the origin move
  (``dt' = dt + [R' o]x dtheta``, rotation block unchanged).

    python benchmarks/bench_invariance.py [--runs 200] [--seed 11] [--offsets 0 100 1e4 1e6]
"""

from __future__ import annotations

import argparse

import numpy as np

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import hat, so3_exp, so3_log
from relloc_ros.core.types import Pose, Window
from relloc_ros.estimation.pipeline import solve_window
from relloc_ros.sim.scenario import make_scenario, simulate

N = 25
NOISE = NoiseModel.from_db(-20.0, eta=0.3)
CELLS = (("s3", "sdr_toa"), ("s2", "sdr_toa_aoa"))
DIRECTION = np.array([0.6, -0.48, 0.64])  # unit
TURN = so3_exp(np.array([0.3, -1.1, 0.7]))  # UAV 2's axes turned by this


def moved(w: Window, truth: Pose, offset_m: float) -> tuple[Window, Pose, np.ndarray]:
    """The window with UAV 2's frame turned by ``TURN`` and its origin moved by ``offset_m`` (p2' = Q p2 + o),
    the truth in the moved frames, and ``o``."""
    if offset_m == 0.0:
        return w, truth, np.zeros(3)
    o = offset_m * DIRECTION
    p2 = w.p2_m @ TURN.T + o
    u = None if w.u is None else w.u @ TURN.T
    R = truth.R @ TURN.T
    return Window(w.p1_m, p2, w.d_m, u, w.stamps_s), Pose(R, truth.t_m - R @ o), o


def nees(res, truth: Pose, cov: np.ndarray) -> float:
    e = np.concatenate([res.pose.t_m - truth.t_m, so3_log(res.pose.R @ truth.R.T)])
    return float(e @ np.linalg.solve(cov, e))


def run(runs: int, seed: int, offsets: list[float]) -> None:
    print(f"\n## Invariance and honesty: UAV 2's origin moved by L (and its axes turned), N = {N}, -20 dB, "
          f"{runs} windows\n")
    print("| scen | method | L (m) | ok % | status differs | max rot diff (rad) | max t diff / L | "
          "NEES published: mean / > 25 % | NEES linear: mean / > 25 % |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, method in CELLS:
        sc = make_scenario(name)
        base = []
        for r in range(runs):
            w = simulate(sc, NOISE, np.random.default_rng([seed, r])).head(N)
            if method == "sdr_toa":
                w = Window(w.p1_m, w.p2_m, w.d_m, None, w.stamps_s)
            base.append((w, solve_window(method, w, NOISE)))
        for L in offsets:
            ok = differ = 0
            rot_diff, t_diff = 0.0, 0.0
            pub, lin = [], []
            for w, r0 in base:
                wm, truth, o = moved(w, sc.pose, L)
                res = solve_window(method, wm, NOISE) if L else r0
                differ += res.status != r0.status
                R_exp = r0.pose.R @ TURN.T if L else r0.pose.R
                t_exp = r0.pose.t_m - R_exp @ o
                rot_diff = max(rot_diff, float(np.linalg.norm(so3_log(res.pose.R @ R_exp.T))))
                t_diff = max(t_diff, float(np.linalg.norm(res.pose.t_m - t_exp)) / max(L, 1.0))
                if res.status != "ok":
                    continue
                ok += 1
                J = np.eye(6)
                J[:3, 3:] = hat(res.pose.R @ o)
                pub.append(nees(res, truth, res.cov_ros))
                lin.append(nees(res, truth, J @ r0.cov_ros @ J.T) if r0.status == "ok" else np.nan)
            pub_a, lin_a = np.array(pub), np.array(lin)

            def fmt(a: np.ndarray) -> str:
                a = a[np.isfinite(a)]
                return f"{np.mean(a):.2f} / {100 * np.mean(a > 25):.1f}" if a.size else "-"

            print(f"| {name} | {method} | {L:g} | {100 * ok / runs:.1f} | {differ} | {rot_diff:.1e} | {t_diff:.1e} | "
                  f"{fmt(pub_a)} | {fmt(lin_a)} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--offsets", type=float, nargs="+", default=[0.0, 100.0, 1e4, 1e6])
    a = ap.parse_args()
    run(a.runs, a.seed, a.offsets)


if __name__ == "__main__":
    main()
