"""Command-line demo without ROS: every estimator on a default scenario, against the truth and the CRLB."""

from __future__ import annotations

import argparse

import numpy as np

from relloc_ros.core.crlb import crlb
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import rotation_angle_rad
from relloc_ros.estimation.sdr import METHODS, estimate
from relloc_ros.sim.scenario import TRAJECTORIES, make_scenario, simulate


def _fmt(v: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:8.4f}" for x in v) + "]"


def run(trajectory: str, level_db: float, eta: float, n: int, seed: int) -> None:
    """Print truth, estimate, error and sqrt(CRLB) for each method."""
    sc = make_scenario(trajectory)
    noise = NoiseModel.from_db(level_db, eta=eta)
    w = simulate(sc, noise, np.random.default_rng(seed)).head(n)
    print(f"scenario {trajectory}: {sc.description}")
    print(f"noise {level_db:+.0f} dB (range std {np.sqrt(noise.kappa_m2):.3f} m), eta {eta}, N = {n}, seed {seed}")
    print(f"truth      phi_rad {_fmt(sc.pose.phi_rad)}  t_m {_fmt(sc.pose.t_m)}")
    bounds = {
        False: crlb(sc.pose, sc.p1_m[:n], sc.p2_m[:n], noise, False),
        True: crlb(sc.pose, sc.p1_m[:n], sc.p2_m[:n], noise, True),
    }
    for method in METHODS:
        e = estimate(method, w, noise)
        b = bounds[method == "sdr_toa_aoa"]
        err_rad, err_m = rotation_angle_rad(e.R, sc.pose.R), float(np.linalg.norm(e.t_m - sc.pose.t_m))
        print(
            f"{method:11s} phi_rad {_fmt(e.phi_rad)}  t_m {_fmt(e.t_m)}\n"
            f"{'':11s} error rot {err_rad:.4f} rad, t {err_m:.4f} m;"
            f" sqrt(CRLB) rot {b.rmse_phi_rad:.4f} rad, t {b.rmse_t_m:.4f} m;"
            f" eig ratio {e.eig_ratio:.1e}, {e.solve_time_s * 1e3:.1f} ms"
        )


def main(argv: list[str] | None = None) -> None:
    """Entry point: ``python -m relloc_ros.experiments.demo_cli [--trajectory s2] ...``."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--trajectory", default="s2", choices=sorted(TRAJECTORIES))
    ap.add_argument("--noise-db", type=float, default=-20.0)
    ap.add_argument("--eta", type=float, default=0.3)
    ap.add_argument("--samples", type=int, default=25)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    run(a.trajectory, a.noise_db, a.eta, a.samples, a.seed)


if __name__ == "__main__":
    main()
