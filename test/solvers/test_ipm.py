"""The dense interior-point SDP solver (relloc_ros.solvers.ipm) against Clarabel on the real pose SDPs.

Accuracy notes (measured, s3 windows at -20 dB): at the package's tolerance 1e-9 the optimal
cost (~1e-5 of max|D| on TOA) is only known to ~1e-9 absolute, so Clarabel's own answers at 1e-9
differ from its 1e-12 answers by up to ~1e-3 relative; the relative-1e-6 agreement is therefore
checked at tight tolerances, and at 1e-9 in units of max|D|. Likewise the rank-one recovery of
noise-free windows to ratio < 1e-6 and 1e-5 rad needs ~1e-12 (at 1e-9 both solvers give eigenvalue
ratios ~1e-5 and rotation errors ~1e-4 rad; the package's Gauss-Newton polish removes that floor).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from relloc_ros import kernels
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import rotation_angle_rad
from relloc_ros.core.types import Window
from relloc_ros.estimation import lifting
from relloc_ros.sim.scenario import make_scenario, simulate
from relloc_ros.solvers.ipm import ALMOST_TOL, DenseSdp, constraint_matrices, reduce_constraints
from relloc_ros.solvers.sdp import SdpError

TOA_CONS = (lifting.rotation_constraints(16, "tight") + lifting.toa_lifting_constraints("tight")
            + [({(16, 16): 1.0}, 1.0)])
AOA_CONS = lifting.rotation_constraints(9, "tight") + [({(9, 9): 1.0}, 1.0)]


#: Both iteration loops: the numpy one (the reference, and the path without numba) and the compiled kernel.
LOOPS = [False, pytest.param(True, marks=pytest.mark.skipif(not kernels.NUMBA, reason="numba not installed"))]


@cache
def toa_dense(compiled: bool | None = None) -> DenseSdp:
    return DenseSdp(17, TOA_CONS, compiled=compiled)


@cache
def aoa_dense(compiled: bool | None = None) -> DenseSdp:
    return DenseSdp(10, AOA_CONS, start=1.0, step_fraction=0.98, compiled=compiled)


@cache
def noisy_window(seed: int) -> Window:
    return simulate(make_scenario("s3", n_samples=25), NoiseModel.from_db(-20.0, eta=0.3), np.random.default_rng(seed))


def toa_cost(w: Window) -> np.ndarray:
    """First-pass TOA cost as in ``sdr._solve_toa``."""
    sc = lifting.scale_window(w)
    A, b = lifting.toa_rows(sc.p1, sc.p2, sc.d)
    return lifting.cost_matrix_rows(A, b, np.ones(w.n))


def aoa_cost(w: Window) -> np.ndarray:
    """First-pass reduced 10 x 10 TOA-AOA cost as in ``sdr.sdr_toa_aoa``."""
    sc = lifting.scale_window(w)
    A, b = lifting.aoa_rows(sc.p1, sc.p2, sc.d, np.asarray(w.u))
    return lifting.eliminate_translation(lifting.cost_matrix_blocks(A, b, np.broadcast_to(np.eye(3), (w.n, 3, 3))))[0]


CASES = {
    "toa": (toa_dense, lambda kind: lifting.toa_structure(kind, "clarabel"), TOA_CONS, 17, toa_cost),
    "aoa": (aoa_dense, lambda kind: lifting.aoa_structure(kind, "clarabel"), AOA_CONS, 10, aoa_cost),
}


def check_solution(sol, D: np.ndarray, cons, n: int) -> None:
    """Feasible, PSD, and certified by its multipliers (``D - sum lambda C >= 0``, zero gap)."""
    C, c = constraint_matrices(n, cons)
    assert np.max(np.abs(np.einsum("kij,ij->k", C, sol.X) - c)) < 1e-7
    ev = np.linalg.eigvalsh(sol.X)
    assert ev[0] > -1e-8 * ev[-1]
    assert sol.cost == pytest.approx(float(np.vdot(D, sol.X)))
    scale = np.max(np.abs(D))
    S = D - np.einsum("k,kij->ij", sol.dual_eq, C)
    assert np.linalg.eigvalsh(S)[0] > -1e-8 * scale
    assert abs(sol.cost - sol.dual_eq @ c) < 1e-8 * scale


def test_constraint_rank() -> None:
    assert (toa_dense().m_eq, toa_dense().rank) == (lifting.toa_structure("tight").m_eq, 29) == (39, 29)
    assert (aoa_dense().m_eq, aoa_dense().rank) == (lifting.aoa_structure("tight").m_eq, 21) == (31, 21)


@pytest.mark.parametrize("compiled", LOOPS)
@pytest.mark.parametrize("kind", sorted(CASES))
@pytest.mark.parametrize("seed", [0, 1])
def test_matches_clarabel_at_package_tolerance(kind: str, seed: int, compiled: bool) -> None:
    dense, clarabel, cons, n, cost = CASES[kind]
    D = cost(noisy_window(seed))
    for tol in (1e-4, 1e-9):
        sol = dense(compiled).solve(D, tol=tol)
        ref = clarabel("tight").solve(D, tol=tol)
        assert sol.status == "Solved"
        # each answer is within ~tol of the optimum in units of max|D| (Clarabel measures it its own way)
        assert abs(sol.cost - ref.cost) < 20 * tol * np.max(np.abs(D))
        if tol == 1e-9:
            check_solution(sol, D, cons, n)


@pytest.mark.parametrize("kind", sorted(CASES))
def test_matches_clarabel_to_1e6_when_tight(kind: str) -> None:
    dense, clarabel, cons, n, cost = CASES[kind]
    for seed in (0, 1):
        D = cost(noisy_window(seed))
        sol = dense().solve(D, tol=1e-11)
        ref = clarabel("tight").solve(D, tol=1e-12, precise=True)
        assert sol.status in ("Solved", "AlmostSolved")
        assert sol.cost == pytest.approx(ref.cost, rel=1e-6)
        check_solution(sol, D, cons, n)


@pytest.mark.parametrize("compiled", LOOPS)
@pytest.mark.parametrize("name", ["s2", "s3"])
def test_noise_free_is_rank_one_and_recovers_rotation(name: str, compiled: bool) -> None:
    scenario = make_scenario(name, phi_rad=np.array([-0.5, 0.4, 1.0]), n_samples=25)
    w = simulate(scenario, None)
    D = toa_cost(w)
    sol = toa_dense(compiled).solve(D, tol=1e-12)  # below the accuracy floor: often "AlmostSolved" (last PD iterate)
    assert sol.status in ("Solved", "AlmostSolved")
    R, _, ratio = lifting.extract_solution(sol)
    assert ratio < 1e-6
    assert rotation_angle_rad(R, scenario.pose.R) < 1e-5
    # at the package tolerance the relaxation is rank one to ~1e-5 only (Clarabel likewise)
    R9, _, ratio9 = lifting.extract_solution(toa_dense(compiled).solve(D, tol=1e-9))
    assert ratio9 < 1e-4
    assert rotation_angle_rad(R9, scenario.pose.R) < 1e-3


@pytest.mark.parametrize("compiled", LOOPS)
@pytest.mark.parametrize("seed", range(3))
def test_trace_constraint_gives_smallest_eigenvalue(seed: int, compiled: bool) -> None:
    rng = np.random.default_rng(seed)
    n = 6
    B = rng.standard_normal((n, n))
    D = B + B.T
    sdp = DenseSdp(n, [({(i, i): 1.0 for i in range(n)}, 1.0)], compiled=compiled)
    sol = sdp.solve(D)
    lam, V = np.linalg.eigh(D)
    assert sol.status == "Solved"
    assert sol.cost == pytest.approx(lam[0], abs=1e-8)
    assert sol.dual_eq[0] == pytest.approx(lam[0], abs=1e-8)
    assert np.max(np.abs(sol.X - np.outer(V[:, 0], V[:, 0]))) < 1e-4


@pytest.mark.parametrize("compiled", LOOPS)
def test_redundant_constraints_are_dropped_consistently(compiled: bool) -> None:
    # tr X = 1 given three times (scaled): rank one, multipliers spread by minimum norm
    n = 4
    cons = [({(i, i): s for i in range(n)}, s) for s in (1.0, 2.0, -1.0)] + [({(0, 1): 1.0}, 0.0)]
    sdp = DenseSdp(n, cons, compiled=compiled)
    assert sdp.rank == 2
    D = np.diag([3.0, 1.0, 2.0, 5.0])
    sol = sdp.solve(D)
    assert sol.cost == pytest.approx(1.0, abs=1e-8)
    check_solution(sol, D, cons, n)


def test_inconsistent_constraints_raise() -> None:
    with pytest.raises(ValueError, match="inconsistent"):
        DenseSdp(3, [({(0, 0): 1.0}, 1.0), ({(0, 0): 2.0}, 1.0)])
    with pytest.raises(ValueError, match="outside"):
        DenseSdp(3, [({(0, 3): 1.0}, 1.0)])
    C, c = constraint_matrices(2, [({(0, 1): 2.0}, 1.0), ({(1, 0): -4.0}, -2.0)])
    assert np.allclose(C[0], [[0.0, 1.0], [1.0, 0.0]])
    Q, b, back = reduce_constraints(C, c)
    assert Q.shape == (1, 2, 2) and back.shape == (2, 1)
    assert np.vdot(Q[0], Q[0]) == pytest.approx(1.0)
    X = np.array([[1.0, 0.5], [0.5, 1.0]])  # satisfies both
    assert np.vdot(Q[0], X) == pytest.approx(b[0])
    # multipliers y of Q and back @ y of C give the same matrix
    assert np.allclose(np.einsum("k,kij->ij", back @ np.array([0.7]), C), 0.7 * Q[0])


def test_bad_input_raises() -> None:
    sdp = toa_dense()
    D = toa_cost(noisy_window(0))
    bad = D.copy()
    bad[3, 4] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        sdp.solve(bad)
    bad[3, 4] = np.inf
    with pytest.raises(ValueError, match="NaN"):
        sdp.solve(bad)
    with pytest.raises(ValueError, match="shape"):
        sdp.solve(D[:16, :16])
    with pytest.raises(ValueError, match="shape"):
        sdp.solve(D.ravel())
    with pytest.raises(ValueError, match="tol"):
        sdp.solve(D, tol=0.0)


@pytest.mark.parametrize(
    "cons",
    [
        [({(0, 0): 1.0}, -1.0)],  # X_00 = -1
        [({(0, 1): 1.0}, 3.0), ({(0, 0): 1.0}, 1.0), ({(1, 1): 1.0}, 1.0)],  # |X_01| > sqrt(X_00 X_11)
    ],
)
@pytest.mark.parametrize("compiled", LOOPS)
def test_infeasible_problem_raises_sdp_error(cons, compiled: bool) -> None:
    with np.errstate(all="raise"), pytest.raises(SdpError):
        DenseSdp(2, cons, compiled=compiled).solve(np.eye(2))


def test_scale_and_symmetric_part() -> None:
    sdp = toa_dense()
    D = toa_cost(noisy_window(1))
    base = sdp.solve(D, tol=1e-9)
    scaled = sdp.solve(1e4 * D, tol=1e-9)
    # the same problem up to rounding: the same answer within the tolerance (units of max|D|)
    assert scaled.cost == pytest.approx(1e4 * base.cost, abs=2e-9 * np.max(np.abs(1e4 * D)))
    assert np.max(np.abs(scaled.X - base.X)) < 1e-4
    # only the symmetric part counts (max|D| is on the diagonal of this PSD D: same scaling)
    skew = np.triu(np.ones_like(D), 1) * 1e-3
    asym = sdp.solve(D + skew - skew.T, tol=1e-9)
    assert np.allclose(asym.X, base.X)
    assert asym.cost == pytest.approx(base.cost, rel=1e-9)


@pytest.mark.skipif(not kernels.NUMBA, reason="numba not installed")
@pytest.mark.parametrize("kind", sorted(CASES))
def test_compiled_loop_matches_numpy_loop(kind: str) -> None:
    """Same algorithm: the same status, cost to the tolerance and (tight windows) the same X, on s1-s4.

    On the degenerate s1 / s4 windows the iterates may stall near 1e-9 in one loop and not the
    other (rounding): both must then be within the "AlmostSolved" tolerance.
    """
    dense, _, _, n, cost = CASES[kind]
    assert dense(True).compiled and not dense(False).compiled
    noise = NoiseModel.from_db(-20.0, eta=0.3)
    for name in ("s1", "s2", "s3", "s4"):
        rng = np.random.default_rng(7)
        for _ in range(3):
            D = cost(simulate(make_scenario(name, n_samples=25), noise, rng))
            for tol in (1e-4, 1e-9):
                a, b = dense(False).solve(D, tol=tol), dense(True).solve(D, tol=tol)
                stalled = "AlmostSolved" in (a.status, b.status)
                assert a.status == b.status or (stalled and name in ("s1", "s4"))
                assert stalled or abs(a.iterations - b.iterations) <= 2
                assert abs(a.cost - b.cost) < 20 * (ALMOST_TOL if stalled else tol) * np.max(np.abs(D))
                if tol == 1e-9 and name == "s3":  # a unique, rank-one optimum
                    assert np.max(np.abs(a.X - b.X)) < 1e-4


@pytest.mark.skipif(not kernels.NUMBA, reason="numba not installed")
def test_warm_up_compiles_the_kernel() -> None:
    from relloc_ros.kernels import ipm as ipm_kernel

    ipm_kernel.warm_up()  # what relloc_ros.kernels.warm_up calls
    compiled = list(ipm_kernel.ipm_loop.signatures)
    assert compiled  # compiled (or loaded from the cache)
    sol = DenseSdp(2, [({(0, 0): 1.0, (1, 1): 1.0}, 1.0)], compiled=True).solve(np.diag([1.0, 2.0]))
    assert sol.status == "Solved" and sol.cost == pytest.approx(1.0, abs=1e-8)
    toa_dense(compiled=True).solve(np.eye(17))
    assert list(ipm_kernel.ipm_loop.signatures) == compiled  # the warm-up built the solver's very signature
