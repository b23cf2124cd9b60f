"""The liftings of the relative-pose problem, their constraint sets and SDP structures, and the data rows.

TOA lifting (docs/design.md): ``x = [vec(R); t; s = R^T t; tau = |t|^2]`` (16), with
``X = [x; 1][x; 1]^T`` (17 x 17) and per sample the squared-range row
``-2 (p2 kron p1)^T vec(R) - 2 p1^T t + 2 p2^T s + tau = d^2 - |p1|^2 - |p2|^2``.

TOA-AOA lifting: ``x_H = [vec(R); t]`` (12), ``X_H`` 13 x 13, per sample the
three rows ``((d u - p2)^T kron I3) vec(R) - t = -p1``. ``t`` is unconstrained,
so it is eliminated exactly (Schur complement of the cost): the SDP solved is
10 x 10 over ``[vec(R); 1]`` and ``t`` follows from ``R`` in closed form.

``vec`` is column-major. Constraint sets: ``"tight"`` (default: ``R^T R = I``,
``R R^T = I``, the det = +1 cross products for columns and rows, and for TOA
``t = R s``, ``s = R^T t``, ``tau = t^T t = s^T s``) and ``"paper"`` (``R^T R = I``
and for TOA ``s = R^T t``, ``tau = t^T t``: the ten constraints as we read them).

Data are centred and scaled to O(1) (:func:`scale_window`) before solving.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cache

import numpy as np

from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.so3 import hat_batch, project_to_so3
from relloc_ros.core.types import Window
from relloc_ros.solvers.ipm import DenseSdp
from relloc_ros.solvers.sdp import Monomials, SdpError, SdpSolution, SdpStructure

__all__ = [
    "CONSTRAINT_SETS",
    "SOLVERS",
    "ScaledWindow",
    "aoa_rows",
    "aoa_structure",
    "aoa_weights",
    "check_constraint_set",
    "check_solver",
    "cost_matrix_blocks",
    "cost_matrix_rows",
    "eliminate_translation",
    "extract_solution",
    "length_scale_m",
    "lift_jacobian",
    "rotation_constraints",
    "scale_window",
    "solve_sdp",
    "toa_lifting_constraints",
    "toa_rows",
    "toa_structure",
    "toa_weights",
]

CONSTRAINT_SETS = ("tight", "paper")


_R = np.arange(9).reshape(3, 3, order="F")  # _R[i, j] = index of R_ij in vec(R)
_T = np.arange(9, 12)
_S = np.arange(12, 15)
_TAU = 15
def rotation_constraints(one: int, kind: str = "tight") -> list[Monomials]:
    """Rotation constraints on ``vec(R)`` (indices 0-8) with the homogenising index ``one``."""
    cons: list[Monomials] = []
    for a in range(3):
        for b in range(a, 3):
            cons.append(({(_R[i, a], _R[i, b]): 1.0 for i in range(3)}, float(a == b)))
    if kind == "paper":
        return cons
    for a in range(3):
        for b in range(a, 3):
            cons.append(({(_R[a, j], _R[b, j]): 1.0 for j in range(3)}, float(a == b)))
    for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        for k in range(3):
            i, j = (k + 1) % 3, (k + 2) % 3
            # columns: (c_a x c_b)_k = R_ia R_jb - R_ja R_ib = R_kc
            cons.append(({(_R[i, a], _R[j, b]): 1.0, (_R[j, a], _R[i, b]): -1.0, (_R[k, c], one): -1.0}, 0.0))
            # rows: (r_a x r_b)_k = R_ai R_bj - R_aj R_bi = R_ck
            cons.append(({(_R[a, i], _R[b, j]): 1.0, (_R[a, j], _R[b, i]): -1.0, (_R[c, k], one): -1.0}, 0.0))
    return cons


def toa_lifting_constraints(kind: str = "tight") -> list[Monomials]:
    """Ties of ``t`` (9-11), ``s = R^T t`` (12-14) and ``tau`` (15) in the 17-dim TOA lifting."""
    one = 16
    cons = [_product_tie(_R[:, j], _T, _S[j], one) for j in range(3)] + [_norm_tie(_T, one)]  # s = R^T t, tau = t^T t
    if kind == "paper":
        return cons
    return cons + [_product_tie(_R[i, :], _S, _T[i], one) for i in range(3)] + [_norm_tie(_S, one)]  # t = R s, s^T s


def _product_tie(left: np.ndarray, right: np.ndarray, target: int, one: int) -> Monomials:
    """``x_target = sum_i x_left_i x_right_i``."""
    terms = {(int(a), int(b)): -1.0 for a, b in zip(left, right, strict=True)}
    terms[(target, one)] = 1.0
    return terms, 0.0


def _norm_tie(v: np.ndarray, one: int) -> Monomials:
    """``tau = |x_v|^2``."""
    terms = {(int(i), int(i)): 1.0 for i in v}
    terms[(_TAU, one)] = -1.0
    return terms, 0.0


#: SDP back ends: the dense interior-point method (default) and Clarabel (the reference).
SOLVERS = ("dense", "clarabel")


def check_constraint_set(kind: str) -> None:
    """Raise ``ValueError`` unless ``kind`` is one of :data:`CONSTRAINT_SETS`."""
    _check_choice("constraints", kind, CONSTRAINT_SETS)


def check_solver(solver: str) -> None:
    """Raise ``ValueError`` unless ``solver`` is one of :data:`SOLVERS`."""
    _check_choice("solver", solver, SOLVERS)


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")


@cache
def toa_structure(kind: str = "tight", solver: str = "dense") -> DenseSdp | SdpStructure:
    """The cached 17 x 17 TOA SDP for a constraint set.

    ``solver="dense"``: :class:`relloc_ros.solvers.ipm.DenseSdp` (5-6x faster than Clarabel on this
    problem, ``benchmarks/bench_ipm.py``); ``"clarabel"``: :class:`relloc_ros.solvers.sdp.SdpStructure`.
    """
    check_constraint_set(kind)
    check_solver(solver)
    one = 16
    cons = rotation_constraints(one, kind) + toa_lifting_constraints(kind)
    cons.append(({(one, one): 1.0}, 1.0))
    return DenseSdp(17, cons) if solver == "dense" else SdpStructure(17, cons)


@cache
def aoa_structure(kind: str = "tight", solver: str = "dense") -> DenseSdp | SdpStructure:
    """The cached 10 x 10 rotation SDP of TOA-AOA (``t`` eliminated) for a constraint set; see :func:`toa_structure`."""
    check_constraint_set(kind)
    check_solver(solver)
    one = 9
    cons = rotation_constraints(one, kind)
    cons.append(({(one, one): 1.0}, 1.0))
    if solver == "dense":
        return DenseSdp(10, cons, start=1.0, step_fraction=0.98)
    return SdpStructure(10, cons)


def eliminate_translation(D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reduce the 13 x 13 cost over ``[r; t; 1]`` to 10 x 10 over ``[r; 1]``.

    Returns the reduced cost and ``G`` (3 x 10) with ``t*(r) = G @ [r; 1]``.
    """
    keep = np.r_[0:9, 12]
    Dtt = D[9:12, 9:12]
    Dtz = D[9:12][:, keep]
    G = -np.linalg.solve(Dtt, Dtz)
    Dzz = D[np.ix_(keep, keep)]
    return Dzz + Dtz.T @ G, G


@dataclass(frozen=True)
class ScaledWindow:
    """A window centred (``c1``, ``c2``, m) and divided by its length scale ``length_m``: unitless tracks, ranges."""

    p1: np.ndarray
    p2: np.ndarray
    d: np.ndarray
    c1: np.ndarray
    c2: np.ndarray
    length_m: float

    def pose_m(self, R: np.ndarray, t_scaled: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Undo centring/scaling: ``t = L t' - R c2 + c1``."""
        return R, self.length_m * t_scaled - R @ self.c2 + self.c1


def _rms_radius(q: np.ndarray) -> float:
    """RMS distance of the rows of the centred ``q`` (N, 3) from the origin."""
    return float(np.sqrt((q * q).sum() / q.shape[0]))


def length_scale_m(p1_m: np.ndarray, p2_m: np.ndarray, d_m: np.ndarray) -> float:
    """The window's length scale: the largest RMS of the ranges and of the centred tracks (m)."""
    q1 = p1_m - p1_m.sum(0) / p1_m.shape[0]
    q2 = p2_m - p2_m.sum(0) / p2_m.shape[0]
    return _length_scale(q1, q2, d_m)


def _length_scale(q1: np.ndarray, q2: np.ndarray, d_m: np.ndarray) -> float:
    """:func:`length_scale_m` of tracks already centred."""
    return max(float(np.sqrt((d_m * d_m).sum() / d_m.shape[0])), _rms_radius(q1), _rms_radius(q2))


def scale_window(w: Window) -> ScaledWindow:
    """Centre both tracks and divide positions and ranges by :func:`length_scale_m`."""
    c1, c2 = w.p1_m.sum(0) / w.p1_m.shape[0], w.p2_m.sum(0) / w.p2_m.shape[0]
    q1, q2 = w.p1_m - c1, w.p2_m - c2
    length = _length_scale(q1, q2, w.d_m)
    return ScaledWindow(q1 / length, q2 / length, w.d_m / length, c1, c2, length)


def toa_rows(p1: np.ndarray, p2: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``A`` (N, 16) and ``b`` (N,) of the squared-range model ``A x = b``."""
    n = d.shape[0]
    A = np.zeros((n, 16))
    A[:, :9] = -2.0 * np.einsum("nj,ni->nji", p2, p1).reshape(n, 9)  # (p2 kron p1) in vec order
    A[:, 9:12] = -2.0 * p1
    A[:, 12:15] = 2.0 * p2
    A[:, 15] = 1.0
    b = d**2 - np.sum(p1**2, 1) - np.sum(p2**2, 1)
    return A, b


def aoa_rows(p1: np.ndarray, p2: np.ndarray, d: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Blocks ``A`` (N, 3, 12) and ``b`` (N, 3) of ``R (d u - p2) - t = -p1``."""
    n = d.shape[0]
    w = d[:, None] * u - p2
    A = np.zeros((n, 3, 12))
    for j in range(3):
        A[:, :, 3 * j : 3 * j + 3] = w[:, j, None, None] * np.eye(3)
    A[:, :, 9:12] = -np.eye(3)
    return A, -p1


def cost_matrix_rows(A: np.ndarray, b: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The cost ``sum w_n (a_n^T x - b_n)^2`` as a matrix over ``[x; 1]`` (rows ``A`` (N, m), ``b`` (N,))."""
    M = np.hstack([A, -b[:, None]])
    return (M * weights[:, None]).T @ M


def cost_matrix_blocks(A: np.ndarray, b: np.ndarray, W: np.ndarray) -> np.ndarray:
    """The cost ``sum (A_n x - b_n)^T W_n (A_n x - b_n)`` over ``[x; 1]`` (blocks ``A`` (N, 3, m), ``W`` (N, 3, 3))."""
    M = np.concatenate([A, -b[:, :, None]], axis=2)  # (N, 3, 13)
    WM = (W @ M).reshape(-1, M.shape[2])  # stacked W_n M_n
    return M.reshape(-1, M.shape[2]).T @ WM


def extract_solution(sol: SdpSolution) -> tuple[np.ndarray, np.ndarray, float]:
    """R (projected onto SO(3)), the entries 9:12 (scaled t for TOA) and the eigenvalue ratio of X."""
    evals, evecs = np.linalg.eigh(sol.X)
    v = evecs[:, -1]
    ratio = float(max(evals[-2], 0.0) / evals[-1]) if evals[-1] > 0 else 1.0
    if abs(v[-1]) > 1e-9:
        x = v / v[-1]
    else:  # degenerate: fall back to the last column
        x = sol.X[:, -1] / max(sol.X[-1, -1], 1e-12)
    R = project_to_so3(x[:9].reshape(3, 3, order="F"))
    return R, x[9:12].copy(), ratio


def lift_jacobian(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lifted ``y = [vec R, t, R^T t, |t|^2]`` and dy/d(dtheta, dt) (left perturbation)."""
    y = np.concatenate([R.flatten(order="F"), t, R.T @ t, [t @ t]])
    J = np.zeros((16, 6))
    J[:9, :3] = -hat_batch(R.T).reshape(9, 3)  # column j of R moves by -[R_j]x dtheta
    J[9:12, 3:] = np.eye(3)
    J[12:15, :3] = R.T @ hat_batch(t)
    J[12:15, 3:] = R.T
    J[15, 3:] = 2 * t
    return y, J


def toa_weights(
    p1: np.ndarray, p2: np.ndarray, R: np.ndarray, t: np.ndarray, noise: NoiseModel, length_m: float = 1.0
) -> np.ndarray:
    """``W = (B Sigma B)^-1``, ``B = 2 diag(d)``, at the distances of the estimate, scaled to max 1.

    Positions and ``t`` in units of ``length_m`` (1.0: metres).
    """
    dist = np.linalg.norm(p2 @ R.T + t - p1, axis=1)
    dist = np.maximum(dist, 1e-6)
    var = noise.range_var_m2(dist * length_m) / length_m**2
    w = 1.0 / (4.0 * dist**2 * var)
    return w / w.max()


def solve_sdp(
    structure_of, kind: str, solver: str, D: np.ndarray, cached: bool = True, tol: float | None = None,
    precise: bool = True,
) -> SdpSolution:
    """Solve one SDP of ``structure_of(kind, solver)``; if the dense solver fails, solve it with Clarabel.

    ``structure_of`` is :func:`toa_structure` or :func:`aoa_structure`. The dense solver raises
    :class:`relloc_ros.solvers.sdp.SdpError` when its iterates stall (degenerate windows); the answer then
    comes from Clarabel and its ``status`` says so (``"<status> (clarabel fallback)"``).
    """
    try:
        return structure_of(kind, solver).solve(D, cached=cached, tol=tol, precise=precise)
    except SdpError:
        if solver != "dense":
            raise
    sol = structure_of(kind, "clarabel").solve(D, cached=cached, tol=tol, precise=precise)
    return dataclasses.replace(sol, status=f"{sol.status} (clarabel fallback)")


def aoa_weights(sc_p1: np.ndarray, sc_p2: np.ndarray, u: np.ndarray, R: np.ndarray, t: np.ndarray,
                noise: NoiseModel, length_m: float) -> np.ndarray:
    """``W_n = (R Sigma_n R^T)^-1``, ``Sigma_n = s_d^2 u u^T + d^2 s_q^2 (I - u u^T)`` (scaled units)."""
    dist = np.maximum(np.linalg.norm(sc_p2 @ R.T + t - sc_p1, axis=1), 1e-6)
    var_d = noise.range_var_m2(dist * length_m) / length_m**2
    var_q = np.maximum(noise.bearing_var_rad2(dist * length_m), 1e-12)
    uu = np.einsum("ni,nj->nij", u, u)
    eye = np.eye(3)[None]
    # inverse of s_d^2 uu + d^2 s_q^2 (I - uu) is uu / s_d^2 + (I - uu) / (d^2 s_q^2)
    inv_local = uu / var_d[:, None, None] + (eye - uu) / (dist**2 * var_q)[:, None, None]
    W = R @ inv_local @ R.T
    return W / np.max(np.abs(W))
