"""Dense interior-point SDP (:class:`relloc_ros.solvers.ipm.DenseSdp`) vs the cached Clarabel problem.

For each structure (17 x 17 TOA, 10 x 10 TOA-AOA rotation SDP, tight constraints) and each
tolerance, the same cost matrices go to both solvers:

- tol 1e-4: the first pass of the estimators (``W = I``);
- tol 1e-9: the final pass (weights from the first pass's Clarabel estimate, as ``sdr`` does).

Clarabel runs as the package calls it in the polished pipeline (``precise=False``); DenseSdp
with its defaults for TOA and ``start=1.0, step_fraction=0.98`` for TOA-AOA, once with its
iterations in the compiled kernel (``relloc_ros.kernels.ipm``, the default with numba) and once in
the numpy loop (``compiled=False``, the path without numba). Times are wall
times of the ``solve`` call; each solver makes ``--repeat`` passes over all windows, the best
pass per window is kept (other load on the machine out), then median / p95 over the windows;
the first pass alone is printed too. Differences ("normalised"): relative cost
``|c_ipm - c_cl| / |c_cl|``, the same over ``max|D|`` (the scale the tolerances refer to), and
``max |X_ipm - X_cl| / max |X_cl|``. At 1e-9 both are also compared with a tight Clarabel
reference (tol 1e-12, refinement on) to show which answer is closer.

    PYTHONPATH=. python -m benchmarks.bench_ipm [--windows 100] [--repeat 3]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.types import Window
from relloc_ros.estimation import lifting
from relloc_ros.sim.scenario import make_scenario, simulate
from relloc_ros.solvers.ipm import DenseSdp
from relloc_ros.solvers.sdp import SdpSolution, SdpStructure

TOLS = (1e-4, 1e-9)


@dataclass(frozen=True)
class Problem:
    """A structure under test: the Clarabel one, the dense one (compiled and numpy loops), per window two costs."""

    name: str
    clarabel: SdpStructure
    dense: DenseSdp
    dense_numpy: DenseSdp
    costs: Callable[[Window, NoiseModel], tuple[np.ndarray, np.ndarray]]


def toa_costs(w: Window, noise: NoiseModel) -> tuple[np.ndarray, np.ndarray]:
    """First-pass (``W = I``) and final-pass (reweighted) costs of SDR-TOA."""
    sc = lifting.scale_window(w)
    A, b = lifting.toa_rows(sc.p1, sc.p2, sc.d)
    D1 = lifting.cost_matrix_rows(A, b, np.ones(w.n))
    R, t, _ = lifting.extract_solution(lifting.toa_structure("tight", "clarabel").solve(D1, tol=TOLS[0], precise=False))
    weights = lifting.toa_weights(sc.p1, sc.p2, R, t, noise, sc.length_m)
    return D1, lifting.cost_matrix_rows(A, b, weights)


def aoa_costs(w: Window, noise: NoiseModel) -> tuple[np.ndarray, np.ndarray]:
    """First-pass (``W_n = I``) and final-pass (reweighted) reduced 10 x 10 costs of SDR-TOA-AOA."""
    sc = lifting.scale_window(w)
    u = np.asarray(w.u, float)
    A, b = lifting.aoa_rows(sc.p1, sc.p2, sc.d, u)
    D1, G = lifting.eliminate_translation(lifting.cost_matrix_blocks(A, b, np.broadcast_to(np.eye(3), (w.n, 3, 3))))
    R, _, _ = lifting.extract_solution(lifting.aoa_structure("tight", "clarabel").solve(D1, tol=TOLS[0], precise=False))
    t = G @ np.append(R.flatten(order="F"), 1.0)
    W = lifting.aoa_weights(sc.p1, sc.p2, u, R, t, noise, sc.length_m)
    return D1, lifting.eliminate_translation(lifting.cost_matrix_blocks(A, b, W))[0]


def passes(solve: Callable[[np.ndarray], SdpSolution], Ds: list[np.ndarray], repeat: int):
    """Solutions and wall times ``(repeat, windows)`` of ``repeat`` passes of one solver over all windows."""
    times = np.empty((repeat, len(Ds)))
    for k in range(repeat):
        sols = []
        for j, D in enumerate(Ds):
            t0 = time.perf_counter()
            sols.append(solve(D))
            times[k, j] = time.perf_counter() - t0
    return sols, times


def _spread(x: np.ndarray) -> str:
    """``median (min-max)`` of integer-valued counts."""
    return f"{np.median(x):.0f} ({x.min():.0f}-{x.max():.0f})"


def _times(name: str, t: np.ndarray) -> str:
    ms = 1e3
    best = t.min(axis=0)
    return (f"  {name:10s} median {np.median(best) * ms:6.3f} ms  p95 {np.percentile(best, 95) * ms:6.3f} ms"
            f"   (single pass: median {np.median(t[0]) * ms:6.3f} ms  p95 {np.percentile(t[0], 95) * ms:6.3f} ms)")


def report(problem: Problem, tol: float, Ds: list[np.ndarray], repeat: int) -> None:
    """Time both solvers on the cost matrices and print the block of one structure and tolerance."""
    cl, t_cl = passes(lambda D: problem.clarabel.solve(D, tol=tol, precise=False), Ds, repeat)
    ip, t_ip = passes(lambda D: problem.dense.solve(D, tol=tol), Ds, repeat)
    npy, t_np = passes(lambda D: problem.dense_numpy.solve(D, tol=tol), Ds, repeat)
    scale = np.array([np.max(np.abs(D)) for D in Ds])
    c_cl, c_ip = np.array([s.cost for s in cl]), np.array([s.cost for s in ip])
    dX = np.array([np.max(np.abs(a.X - c.X)) / np.max(np.abs(c.X)) for a, c in zip(ip, cl, strict=True)])
    it_cl, it_ip = np.array([s.iterations for s in cl]), np.array([s.iterations for s in ip])
    ratio = t_cl.min(axis=0) / t_ip.min(axis=0)
    print(f"{problem.name}  tol {tol:g}  ({len(Ds)} windows, m = {problem.dense.m_eq}, rank {problem.dense.rank})")
    print(f"  time/solve, best of {repeat} passes per window:")
    print(_times("Clarabel", t_cl))
    print(_times("DenseSdp", t_ip) + ("" if problem.dense.compiled else "  [numba unavailable: numpy loop]"))
    print(_times("numpy loop", t_np))
    print(f"  ratio numpy loop/compiled kernel: of the medians"
          f" {np.median(t_np.min(axis=0)) / np.median(t_ip.min(axis=0)):.2f}x; max |dX| between them"
          f" {max(np.max(np.abs(a.X - b.X)) for a, b in zip(ip, npy, strict=True)):.2e}")
    print(f"  ratio Clarabel/DenseSdp: of the medians {np.median(t_cl.min(axis=0)) / np.median(t_ip.min(axis=0)):.2f}x,"
          f" per window median {np.median(ratio):.2f}x (min {ratio.min():.2f}x)")
    print(f"  iterations  Clarabel {_spread(it_cl)}   DenseSdp {_spread(it_ip)}"
          f"   DenseSdp not 'Solved': {sum(s.status != 'Solved' for s in ip)}")
    rel = np.abs(c_ip - c_cl) / np.abs(c_cl)
    print(f"  difference  rel cost max {rel.max():.2e} (median {np.median(rel):.2e}),"
          f" |cost diff|/max|D| max {(np.abs(c_ip - c_cl) / scale).max():.2e}, max|dX|/max|X_cl| max {dX.max():.2e}")
    if tol == TOLS[-1]:
        ref = np.array([problem.clarabel.solve(D, tol=1e-12, precise=True).cost for D in Ds])
        e_cl, e_ip = np.abs(c_cl - ref) / np.abs(ref), np.abs(c_ip - ref) / np.abs(ref)
        print(f"  rel cost error vs Clarabel tol 1e-12: Clarabel max {e_cl.max():.2e} (median {np.median(e_cl):.2e}),"
              f" DenseSdp max {e_ip.max():.2e} (median {np.median(e_ip):.2e})")
    print()


def run(problem: Problem, windows: list[Window], noise: NoiseModel, repeat: int) -> None:
    """Both tolerances on the windows' cost matrices."""
    costs = [problem.costs(w, noise) for w in windows]
    for k, tol in enumerate(TOLS):
        Ds = [c[k] for c in costs]
        problem.clarabel.solve(Ds[0], tol=tol, precise=False)  # build the cached solver
        problem.dense.solve(Ds[0], tol=tol)
        problem.dense_numpy.solve(Ds[0], tol=tol)
        report(problem, tol, Ds, repeat)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    scenario = make_scenario("s3", n_samples=25)
    noise = NoiseModel.from_db(-20.0, eta=0.3)
    rng = np.random.default_rng(args.seed)
    windows = [simulate(scenario, noise, rng) for _ in range(args.windows)]
    toa_cons = (lifting.rotation_constraints(16, "tight") + lifting.toa_lifting_constraints("tight")
                + [({(16, 16): 1.0}, 1.0)])
    aoa_cons = lifting.rotation_constraints(9, "tight") + [({(9, 9): 1.0}, 1.0)]
    print(f"s3, N = 25, -20 dB, eta 0.3, seed {args.seed}\n")
    for problem in (
        Problem("TOA 17x17", lifting.toa_structure("tight", "clarabel"), DenseSdp(17, toa_cons),
                DenseSdp(17, toa_cons, compiled=False), toa_costs),
        Problem("TOA-AOA 10x10", lifting.aoa_structure("tight", "clarabel"),
                DenseSdp(10, aoa_cons, start=1.0, step_fraction=0.98),
                DenseSdp(10, aoa_cons, start=1.0, step_fraction=0.98, compiled=False), aoa_costs),
    ):
        run(problem, windows, noise, args.repeat)


if __name__ == "__main__":
    main()
