"""Observability, ambiguity, candidate poses and the certificate of global optimality.

* Observability: the Fisher information at the estimate, with translation
  scaled by the window's length scale ``L`` (so rotation in rad and
  translation in units of ``L`` weigh alike): ``unobservable`` when its
  numerical rank is below 6 or its condition number exceeds :data:`COND_LIMIT`.
* Ambiguity: several local minima of the exact likelihood, or a long valley (poses far
  outside the best minimum's covariance ellipsoid that fit almost as well; see
  :func:`search_candidates`). Candidate starts
  are the SDR / CWLS answer, the best points of a rotation grid (the
  translation solved linearly for each rotation), and the mirror images of
  the best pose in the planes fitted to the tracks (the s4 TOA mirror). Each
  start is refined (:func:`relloc_ros.solvers.lm.refine`); when the second-best
  distinct minimum is within :data:`AMBIGUITY_NATS` of the best NLL (a
  likelihood ratio below ``exp(AMBIGUITY_NATS)``) the window is ``ambiguous``. A range-only window
  about to be published is searched again from UAV 2's side (:func:`with_swapped_side`).
* Certificate: for a quadratic program ``min y^T D y`` s.t. ``y^T C_k y = c_k``
  (the lifted CWLS problems), a feasible ``y`` is globally optimal when
  multipliers ``lambda`` exist with ``S = D - sum lambda_k C_k >= 0`` and
  ``S y = 0`` (Lagrangian duality, zero gap). ``lambda`` is taken from the
  first-order conditions by least squares; the certificate holds when the
  smallest eigenvalue of ``S`` is above ``-CERT_TOL * |D|``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from relloc_ros import kernels
from relloc_ros.core.likelihood import Likelihood
from relloc_ros.core.so3 import so3_log
from relloc_ros.core.types import Pose, Window
from relloc_ros.estimation.lifting import length_scale_m, rotation_constraints, toa_lifting_constraints
from relloc_ros.kernels.certificate import certificate_spectrum
from relloc_ros.kernels.grid import diverse_picks, grid_range_cost
from relloc_ros.solvers.lm import Refined, refine_batch

__all__ = [
    "COND_LIMIT",
    "AMBIGUITY_NATS",
    "Certificate",
    "Observability",
    "observability",
    "length_scale_m",
    "dual_certificate",
    "certify",
    "stack_constraints",
    "rotation_constraint_matrices",
    "toa_lifting_constraint_matrices",
    "fit_plane",
    "mirror_poses",
    "grid_starts_toa",
    "Candidates",
    "search_candidates",
    "with_swapped_side",
    "swapped_likelihood",
    "points_across",
]

#: Condition number of the length-scaled Fisher information above which the pose is unobservable.
COND_LIMIT = 1e8
#: Two local minima within this NLL difference (nats) make the window ambiguous (likelihood ratio ~ 400).
AMBIGUITY_NATS = 6.0
#: LM iterations per start in the candidate search. The best NLL and the minima need fewer (8-15 gave the
#: statuses of a 400-iteration search on 108 windows), but the valley evidence (search_candidates) needs the
#: far starts to have descended into the 6-nat region: at 10, s2 TOA-only `ok` windows had mean NEES 75
#: (confident and wrong), at 25 they have 8 (60 runs). The batch runs every start to this limit.
SEARCH_ITER = 25
#: Minima whose NLLs differ by less than this (nats) are ties (the exact mirror of planar tracks).
TIE_NATS = 1e-4
#: Unconverged starts within AMBIGUITY_NATS of the best get up to this many more iterations.
EXTRA_ITER = 100
#: Relative tolerance on the smallest eigenvalue of the certificate matrix.
CERT_TOL = 1e-7
#: Largest relative residual ``|S y| / (|D|_F |y|)`` of the first-order conditions a certificate accepts.
CERT_RES_TOL = 1e-6
#: Linearised steps along the multiplier null space before a certificate gives up.
CERT_ITER = 12


# ------------------------------------------------------------ observability
@dataclass(frozen=True)
class Observability:
    """Rank and condition of the length-scaled Fisher information."""

    rank: int
    cond: float
    length_m: float

    @property
    def observable(self) -> bool:
        """Full rank and condition below :data:`COND_LIMIT`."""
        return self.rank == 6 and self.cond < COND_LIMIT


def observability(fisher_left: np.ndarray, length_m: float) -> Observability:
    """Rank / condition of ``T F T`` with ``T = diag(1, 1, 1, L, L, L)``."""
    s = np.array([1.0, 1.0, 1.0, length_m, length_m, length_m])
    ev = np.linalg.eigvalsh(fisher_left * (s[:, None] * s[None, :]))
    if not np.all(np.isfinite(ev)) or ev[-1] <= 0:
        return Observability(0, float("inf"), length_m)
    rank = int(np.sum(ev > 1e-12 * ev[-1]))
    cond = float(ev[-1] / ev[0]) if ev[0] > 0 else float("inf")
    return Observability(rank, cond, length_m)


# --------------------------------------------------------------- certificate
@dataclass(frozen=True)
class Certificate:
    """Tightness / optimality facts attached to an estimate.

    Attributes:
        kind: ``"dual"`` (Lagrangian certificate at the CWLS minimiser), ``"eig_ratio"`` (from an SDP) or ``"none"``.
        certified: the CWLS answer is proven globally optimal (dual) or the SDP returned rank one.
        min_eig_rel: smallest eigenvalue of the certificate matrix / its norm (``nan`` if not computed).
        eig_ratio: second / first eigenvalue of the SDP matrix (``nan`` if no SDP ran).
        residual_rel: relative residual of the first-order conditions ``|S y| / (|D|_F |y|)``.
    """

    kind: str
    certified: bool
    min_eig_rel: float = float("nan")
    eig_ratio: float = float("nan")
    residual_rel: float = float("nan")


def _monomial_matrix(n: int, terms: dict[tuple[int, int], float]) -> np.ndarray:
    C = np.zeros((n, n))
    for (i, j), v in terms.items():
        if i == j:
            C[i, i] += v
        else:
            C[i, j] += 0.5 * v
            C[j, i] += 0.5 * v
    return C


def rotation_constraint_matrices(n: int, one: int) -> tuple[list[np.ndarray], list[float]]:
    """The tight rotation constraints of :mod:`relloc_ros.estimation.sdr`: symmetric ``n x n`` matrices, right sides."""
    cons = rotation_constraints(one, "tight")
    return [_monomial_matrix(n, terms) for terms, _ in cons], [float(rhs) for _, rhs in cons]


def toa_lifting_constraint_matrices() -> tuple[list[np.ndarray], list[float]]:
    """``s = R^T t``, ``t = R s``, ``tau = |t|^2 = |s|^2`` for ``y = [vec R, t, s, tau, 1]`` (17), from sdr."""
    cons = toa_lifting_constraints("tight")
    return [_monomial_matrix(17, terms) for terms, _ in cons], [float(rhs) for _, rhs in cons]


def stack_constraints(mats: list[np.ndarray]) -> np.ndarray:
    """The constraint matrices stacked (m + 1, n, n), with the homogenising ``y_last^2 = 1`` appended."""
    n = mats[0].shape[0]
    E = np.zeros((n, n))
    E[-1, -1] = 1.0
    return np.stack([*mats, E])


def dual_certificate(D: np.ndarray, y: np.ndarray, mats: list[np.ndarray], max_iter: int = CERT_ITER) -> Certificate:
    """Lagrangian certificate that the feasible ``y`` minimises ``y^T D y`` under the constraints ``mats``.

    The homogenising constraint ``y_last^2 = 1`` is added here; see :func:`certify`.
    """
    return certify(D, y, stack_constraints(mats), max_iter)


def certify(D: np.ndarray, y: np.ndarray, Cs: np.ndarray, max_iter: int = CERT_ITER) -> Certificate:
    """:func:`dual_certificate` on prestacked constraints ``Cs`` (:func:`stack_constraints`; hot path).

    Multipliers solve ``sum lambda_k C_k y = D y`` (least squares); with redundant
    constraints they form an affine family ``lambda0 + N z``. When ``S(lambda0)`` is
    already positive semidefinite on the complement of ``y`` the answer is certified;
    otherwise ``z`` is moved (a few linearised steps on the negative eigenvalues of
    ``S`` restricted to the complement of ``y``); any PSD member certifies global optimality.
    With numba: the compiled twin :func:`relloc_ros.kernels.certificate.certificate_spectrum`.
    """
    if kernels.use_compiled():
        min_rel, res = certificate_spectrum(np.ascontiguousarray(D, dtype=float), np.ascontiguousarray(y, dtype=float),
                                            np.ascontiguousarray(Cs, dtype=float), CERT_TOL, max_iter)
    else:
        min_rel, res = _certificate_spectrum(D, y, Cs, max_iter)
    return Certificate("dual", bool(min_rel > -CERT_TOL and res < CERT_RES_TOL), float(min_rel), float("nan"),
                       float(res))


def _certificate_spectrum(D: np.ndarray, y: np.ndarray, Cs: np.ndarray, max_iter: int) -> tuple[float, float]:
    """:func:`certify`'s ``(min_eig_rel, residual_rel)`` in numpy."""
    scale = float(np.max(np.abs(D))) or 1.0
    Dn = D / scale
    A = Cs @ y  # (m, n): row k is C_k y
    target = Dn @ y
    # one SVD of A^T gives the least-squares multipliers and the null space of lambda -> A^T lambda
    u, sv, vt = np.linalg.svd(A.T)
    rank = int(np.sum(sv > 1e-10 * sv[0]))
    lam = vt[:rank].T @ ((u[:, :rank].T @ target) / sv[:rank])
    S = Dn - np.tensordot(lam, Cs, axes=1)
    res = float(np.linalg.norm(S @ y) / (np.linalg.norm(Dn) * np.linalg.norm(y)))  # Frobenius: no SVD
    ev = np.linalg.eigvalsh(S)
    # with S y = 0, the spectrum on the complement of y is the spectrum of S without its eigenvalue nearest 0
    ev = np.delete(ev, int(np.argmin(np.abs(ev))))
    norm = float(max(np.max(np.abs(ev)), 1e-300))
    if ev[0] <= -CERT_TOL * norm and rank < Cs.shape[0]:
        ev = _push_psd(S, y, Cs, vt[rank:].T, norm, max_iter)
    return float(ev[0] / norm), res


def _push_psd(
    S: np.ndarray, y: np.ndarray, Cs: np.ndarray, N: np.ndarray, norm: float, max_iter: int
) -> np.ndarray:
    """Move along the multiplier null space ``N`` to lift the negative eigenvalues of ``S`` off ``y``.

    Every member of the family keeps ``S y = 0`` (``N`` spans the multipliers with
    ``sum z_k C_k y = 0``), so ``y`` stays an eigenvector with eigenvalue ~0 and the
    other eigenpairs are the spectrum on the complement of ``y``. ``norm`` is the
    scale of the spectrum. Returns that spectrum at the end.
    """
    G = np.tensordot(N.T, Cs, axes=1)  # (nz, n, n)
    yh = y / np.linalg.norm(y)
    goal = 1e-6 * norm
    ev, V = _off_y(S, yh)
    for _ in range(max_iter):
        if ev[0] > -CERT_TOL * norm:
            break
        low = ev < goal
        Vl = V[:, low]
        M = np.sum(Vl[None] * (G @ Vl[None]), axis=1).T  # d eig_k / d z_j = -v_k^T G_j v_k
        # minimum-norm dz with M dz = ev_low - 2 goal (a few rows: solve the small Gram system)
        gram = M @ M.T
        gram[np.diag_indices_from(gram)] += 1e-12 * (np.trace(gram) or 1.0)
        S = S - np.tensordot(M.T @ np.linalg.solve(gram, ev[low] - 2.0 * goal), G, axes=1)
        ev, V = _off_y(S, yh)
    return ev


def _off_y(S: np.ndarray, yh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenpairs of ``S`` without the one along the unit vector ``yh`` (ascending)."""
    ev, V = np.linalg.eigh(S)
    keep = np.ones(ev.shape[0], dtype=bool)
    keep[int(np.argmax(np.abs(yh @ V)))] = False
    return ev[keep], V[:, keep]


# ---------------------------------------------------------------- mirrors
def fit_plane(points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares plane of points: unit normal, centroid (m) and RMS distance from the plane (m)."""
    c = points_m.mean(0)
    _, s, vt = np.linalg.svd(points_m - c, full_matrices=False)
    rms = float(s[-1] / np.sqrt(points_m.shape[0]))
    return vt[-1], c, rms


def mirror_poses(
    pose: Pose, p1_m: np.ndarray, p2_m: np.ndarray, length_m: float,
    planes: tuple[tuple[np.ndarray, np.ndarray, float], tuple[np.ndarray, np.ndarray, float]] | None = None,
) -> list[Pose]:
    """Mirror image of ``pose`` in the tracks' best-fit planes: equal ranges when both tracks are planar.

    Used as an extra start whatever the planarity (a near-planar pair, like s2, has
    a near-mirror minimum); ``length_m`` is kept for the signature's stability.

    Reflect the global picture in UAV 1's plane (``M = I - 2 n n^T`` through
    ``c1``) and UAV 2's local track in its own plane (``S`` through ``c2``):
    ``R' = M R S``, ``t' = M t + 2 (n.c1) n - 2 (m.c2) M R m``. Exact for planar tracks.
    ``planes``: the two :func:`fit_plane` results, when the caller has them already.
    """
    (n1, c1, _), (n2, c2, _) = planes or (fit_plane(p1_m), fit_plane(p2_m))
    M = np.eye(3) - 2.0 * np.outer(n1, n1)
    S = np.eye(3) - 2.0 * np.outer(n2, n2)
    R = M @ pose.R @ S
    t = M @ pose.t_m + 2.0 * (n1 @ c1) * n1 - 2.0 * (n2 @ c2) * (M @ pose.R @ n2)
    return [Pose(R, t)]


# ------------------------------------------------------------- grid starts
_GRID_CACHE: dict[int, np.ndarray] = {}


def _rotation_grid(k: int) -> np.ndarray:
    """``k`` fixed, roughly uniform rotations (seeded), (k, 3, 3)."""
    if k not in _GRID_CACHE:
        _GRID_CACHE[k] = Rotation.random(k, random_state=np.random.default_rng(20251212)).as_matrix()
    return _GRID_CACHE[k]


def grid_starts_toa(lik: Likelihood, k: int = 512, top: int = 4) -> list[Pose]:
    """Best ``top`` poses of a rotation grid, each with its translation solved linearly from the ranges.

    For fixed ``R``, ``d^2 - |R p2 - p1|^2 = 2 (R p2 - p1)^T t + tau`` is linear in ``(t, tau)``
    (``tau`` for ``|t|^2``, left free): weighted least squares per grid rotation, then the
    poses are ranked by the NLL (variances at the measured ranges; bearings included when the
    likelihood has them). Kept starts differ by more than 0.5 rad in rotation.
    """
    Rs = _rotation_grid(k)
    d = np.ascontiguousarray(lik.d)
    var = lik.noise.range_var_m2(d)
    c1, c2 = lik.p1.mean(0), lik.p2.mean(0)
    p1, p2 = lik.p1 - c1, lik.p2 - c2  # centred; T = t + R c2 - c1 is then the unknown
    T, ts = _grid_translations(Rs, p1, p2, d, 1.0 / (4.0 * d**2 * var), c1, c2)
    if not lik.with_bearings and kernels.use_compiled():
        cost = grid_range_cost(Rs, T, p1, p2, d, np.ascontiguousarray(var))
    else:
        cost = _grid_cost(lik, Rs, T, p1, p2, var)
    return [Pose(Rs[i], ts[i]) for i in _diverse(Rs, np.argsort(cost), top, 0.5)]


def _grid_translations(
    Rs: np.ndarray, p1: np.ndarray, p2: np.ndarray, d: np.ndarray, w: np.ndarray, c1: np.ndarray, c2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Linear translation of every grid rotation: ``T`` (k, 3) for the tracks centred on ``c1``, ``c2`` and ``t`` (m).

    Weighted (``w``, N) least squares of :func:`_grid_normal_equations` with a ridge of
    ``1e-9 trace(H)`` (degenerate tracks), one batched solve; ``t = T - R c2 + c1``.
    """
    H, rhs = _grid_normal_equations(Rs, p1, p2, d, w)
    H = H + 1e-9 * np.trace(H, axis1=1, axis2=2)[:, None, None] * np.eye(4)[None]  # ridge: degenerate tracks
    T = np.ascontiguousarray(np.linalg.solve(H, rhs[..., None])[..., 0][:, :3])
    return T, T - Rs @ c2 + c1


def _grid_cost(lik: Likelihood, Rs: np.ndarray, T: np.ndarray, p1: np.ndarray, p2: np.ndarray,
               var: np.ndarray) -> np.ndarray:
    """NLL of every grid pose (variances at the measured ranges; bearings when the likelihood has them)."""
    d = lik.d
    g = p2 @ np.transpose(Rs, (0, 2, 1)) - p1 + T[:, None, :]  # (k, n, 3): R p2_n + t - p1_n
    r = np.sqrt(np.sum(g * g, axis=2))
    cost = 0.5 * np.sum((d - r) ** 2 / var, axis=1)  # range part of the NLL (variance at d)
    if lik.with_bearings:
        gh = g / r[..., None]
        ug = lik.u @ np.transpose(Rs, (0, 2, 1))
        c = np.cross(gh, ug)
        cost += 0.5 * np.sum(lik.bw * np.sum(c * c, axis=2) / (lik.eta2 * var), axis=1)
    return cost


def _grid_moments(p1: np.ndarray, p2: np.ndarray, d: np.ndarray, w: np.ndarray) -> tuple:
    """Sample moments of the centred tracks (m) for :func:`_grid_normal_equations`, weights ``w`` (N).

    ``(S11, S21, S22, P12, T1, T2, w1s, w2s, w1c, w2c, wc, wsum)``: ``S11 = sum w p1 p1^T``,
    ``S21 = sum w p2 p1^T``, ``S22 = sum w p2 p2^T``, ``P12 = sum w p1 p2^T``,
    ``T1[a] = sum w p1_a p1 p2^T``, ``T2[a] = sum w p2_a p1 p2^T``, ``w1s = sum w p1``,
    ``w2s = sum w p2``, ``w1c = sum w c p1``, ``w2c = sum w c p2``, ``wc = sum w c``,
    ``wsum = sum w`` with ``c = d^2 - |p1|^2 - |p2|^2``.
    """
    c = d**2 - np.sum(p1 * p1, 1) - np.sum(p2 * p2, 1)  # b_n = c_n + 2 p1_n^T R p2_n
    w1, w2 = w[:, None] * p1, w[:, None] * p2
    S11, S21, P12 = p1.T @ w1, w2.T @ p1, w1.T @ p2
    T2 = np.einsum("na,ni,nj->aij", w2, p1, p2)
    T1 = np.einsum("na,ni,nj->aij", w1, p1, p2)
    return S11, S21, p2.T @ w2, P12, T1, T2, w1.sum(0), w2.sum(0), w1.T @ c, w2.T @ c, float(w @ c), float(w.sum())


def _grid_normal_equations(
    Rs: np.ndarray, p1: np.ndarray, p2: np.ndarray, d: np.ndarray, w: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted normal equations of ``d^2 - |q|^2 = 2 q^T T + tau``, ``q = R p2 - p1``, for every ``R`` (k, 4, 4 / 4).

    Summed once over the samples into moments of the (centred) tracks (:func:`_grid_moments`),
    then contracted with each rotation: O(k) work instead of O(k n). ``p1^T R p2 = <R, p1 p2^T>``.
    """
    S11, S21, S22, P12, T1, T2, w1s, w2s, w1c, w2c, wc, wsum = _grid_moments(p1, p2, d, w)
    RS21 = Rs @ S21
    Sqq = Rs @ S22 @ np.transpose(Rs, (0, 2, 1)) - RS21 - np.transpose(RS21, (0, 2, 1)) + S11
    Sq = Rs @ w2s - w1s
    Sb = wc + 2.0 * np.einsum("kij,ij->k", Rs, P12)
    Sqb = (Rs @ (w2c + 2.0 * np.einsum("aij,kij->ka", T2, Rs))[..., None])[..., 0] \
        - (w1c + 2.0 * np.einsum("aij,kij->ka", T1, Rs))
    H = np.empty((Rs.shape[0], 4, 4))
    H[:, :3, :3] = 4.0 * Sqq
    H[:, :3, 3] = H[:, 3, :3] = 2.0 * Sq
    H[:, 3, 3] = wsum
    return H, np.concatenate([2.0 * Sqb, Sb[:, None]], axis=1)


def _diverse(Rs: np.ndarray, order: np.ndarray, top: int, min_angle_rad: float) -> list[int]:
    """Greedy pick along ``order`` of up to ``top`` rotations pairwise more than ``min_angle_rad`` apart.

    Compiled (:func:`relloc_ros.kernels.grid.diverse_picks`, the same picks) when numba is installed.
    """
    cos_limit = 1.0 + 2.0 * np.cos(min_angle_rad)  # angle > limit  <=>  trace(Ra^T Rb) < 1 + 2 cos(limit)
    if kernels.use_compiled():
        picks = diverse_picks(np.ascontiguousarray(Rs, float), np.ascontiguousarray(order, np.int64), int(top),
                                     float(cos_limit))
        return [int(i) for i in picks]
    return _diverse_numpy(Rs, order, top, cos_limit)


def _diverse_numpy(Rs: np.ndarray, order: np.ndarray, top: int, cos_limit: float) -> list[int]:
    """:func:`_diverse` in numpy (the reference); ``cos_limit = 1 + 2 cos(min angle)`` in trace form."""
    Ro = Rs[order]
    free = np.ones(order.shape[0], dtype=bool)
    picked: list[int] = []
    while len(picked) < top and free.any():
        i = int(np.argmax(free))
        picked.append(int(order[i]))
        free &= np.einsum("kij,ij->k", Ro, Ro[i]) < cos_limit
    return picked


# -------------------------------------------------------------- candidates
@dataclass(frozen=True)
class Candidates:
    """Distinct local minima of the NLL, best first."""

    minima: tuple[Refined, ...]

    @property
    def best(self) -> Refined:
        """The minimum with the lowest NLL."""
        return self.minima[0]

    @property
    def gap_nats(self) -> float:
        """NLL of the second-best minimum minus the best (inf when only one)."""
        return float(self.minima[1].nll - self.minima[0].nll) if len(self.minima) > 1 else float("inf")

    @property
    def ambiguous(self) -> bool:
        """Two distinct minima within :data:`AMBIGUITY_NATS`."""
        return self.gap_nats < AMBIGUITY_NATS


#: Two poses are one minimum within this rotation (rad) and this fraction of the length scale in translation.
_NEAR = 0.05
#: cos(_NEAR) in trace form: two rotations are more than _NEAR rad apart when trace(Ra^T Rb) < this.
_TRACE_005 = 1.0 + 2.0 * float(np.cos(_NEAR))


def _distinct(a: Refined | Pose, b: Refined | Pose, length_m: float) -> bool:
    """More than 0.05 rad or 0.05 L apart (rotation compared by ``trace(Ra^T Rb)``: no validation, hot path)."""
    return float(np.vdot(a.R, b.R)) < _TRACE_005 or float(np.linalg.norm(a.t_m - b.t_m)) > _NEAR * length_m


def _merge_minima(results: list[Refined], length_m: float) -> list[Refined]:
    """The distinct finite results, in order of first appearance; of nearby ones (:func:`_distinct`) the lowest NLL."""
    keep = [r for r in results if np.isfinite(r.nll)]
    if len(keep) < 2:
        return keep
    Rs = np.stack([r.R for r in keep]).reshape(len(keep), 9)
    ts = np.stack([r.t_m for r in keep])
    gap = ts[:, None, :] - ts[None, :, :]
    # the rule of _distinct for every pair at once
    near = ((Rs @ Rs.T >= _TRACE_005) & (np.einsum("abi,abi->ab", gap, gap) <= (_NEAR * length_m) ** 2)).tolist()
    found: list[int] = []  # indices into keep, the lowest NLL of each group of nearby results
    for k, r in enumerate(keep):
        for i, f in enumerate(found):
            if near[k][f]:
                if r.nll < keep[f].nll:
                    found[i] = k
                break
        else:
            found.append(k)
    return [keep[i] for i in found]


def _refine_all(lik: Likelihood, starts: list[Pose], max_iter: int) -> tuple[list[Refined], list[Refined]]:
    """Refine every start (vectorised over the starts).

    A start still unconverged after ``max_iter`` whose NLL is within :data:`AMBIGUITY_NATS`
    of the best gets up to :data:`EXTRA_ITER` more iterations: an
    unconverged point on a slope is not a minimum, and counting it as one made
    false "ambiguous" verdicts (seen at eta = 3: a "second minimum" 3.2 nats up with
    Newton decrement 5.5 that descends to the best one).
    """
    out = refine_batch(lik, starts, max_iter)
    first = list(out)
    best = min((r.nll for r in out if np.isfinite(r.nll)), default=np.inf)
    again = [i for i, r in enumerate(out) if not r.converged and r.nll - best < AMBIGUITY_NATS]
    if again:
        more = refine_batch(lik, [out[i].pose for i in again], EXTRA_ITER)
        for i, r in zip(again, more, strict=True):
            out[i] = r
    return out, first


def gaussian_excess_nats(point: Refined, best: Refined) -> float:
    """How much less likely the Gaussian at ``best`` says ``point`` is than the likelihood does (nats).

    ``e^T F e / 2 - (NLL(point) - NLL(best))`` with ``e`` the left-perturbation offset
    ``(log(R_p R_b^T), t_p - t_b)`` and ``F`` the Fisher information at ``best``. Near 0 (or
    negative) inside the region where the likelihood is Gaussian; large when a pose many
    standard deviations away explains the data almost as well (a long curved valley).
    """
    e = np.concatenate([so3_log(point.R @ best.R.T), point.t_m - best.t_m])
    return float(0.5 * e @ best.fisher_left @ e - (point.nll - best.nll))


def search_candidates(
    lik: Likelihood, starts: list[Pose], length_m: float, mirrors: bool = True, max_iter: int = SEARCH_ITER
) -> Candidates:
    """Refine every start (and the mirror images of the first two); keep the distinct minima, best first.

    Mirror of the best minimum: when it is distinct from every minimum found, it is refined
    too (a second, one-start batch). The SDR answer of a planar pair often lies in the mirror
    plane itself (the relaxation averages the two images), so its own mirror is the same
    point and both descend to the same side; without this step 5-6 % of the N = 50 s4
    TOA-only windows of a long run were ``ok`` in the wrong image (NEES ~6e5,
    ``bench_beyond --only longrun``).

    Valley evidence: a start's point after the first ``max_iter`` iterations (converged or
    not) that lies within :data:`AMBIGUITY_NATS` of the best minimum, is distinct from it,
    and is more than :data:`AMBIGUITY_NATS` less likely under the best minimum's Gaussian
    than under the likelihood (:func:`gaussian_excess_nats`) is kept as a candidate too:
    the likelihood then has a long curved valley, poses many standard deviations away fit
    the data as well, and the CRLB at the best minimum would be a dishonest covariance.
    """
    if mirrors:
        # mirror images of the first two starts (the convex answer, the best grid start), refined in the same
        # batch: on 108 s2-s4 windows the same statuses and best NLL as mirroring the two best minima
        # afterwards, one batch instead of two (TOA-only 32 -> 25 ms median)
        planes = (fit_plane(lik.p1), fit_plane(lik.p2))
        starts = [*starts, *[m for p in starts[:2] for m in mirror_poses(p, lik.p1, lik.p2, length_m, planes)]]
    refined, first = _refine_all(lik, starts, max_iter)
    found = _merge_minima(refined, length_m)
    if found and mirrors:
        found = _with_best_mirror(lik, found, length_m, planes, max_iter)
    if found:
        valley = _valley_points(first, min(found, key=lambda f: f.nll), length_m)
        if valley:
            found = _merge_minima(found + valley, length_m)
    return Candidates(tuple(_ranked(found)))


def _valley_points(points: list[Refined], best: Refined, length_m: float) -> list[Refined]:
    """The points of ``points`` within :data:`AMBIGUITY_NATS` of ``best``, distinct from it and more than
    :data:`AMBIGUITY_NATS` less likely under its Gaussian than under the likelihood (:func:`gaussian_excess_nats`)."""
    return [p for p in points if np.isfinite(p.nll) and p.nll - best.nll < AMBIGUITY_NATS
            and _distinct(p, best, length_m) and gaussian_excess_nats(p, best) > AMBIGUITY_NATS]


def swapped_likelihood(lik: Likelihood) -> Likelihood:
    """The range likelihood of ``lik``'s window seen from UAV 2's side: the tracks swapped, no bearings.

    The range likelihood of ``(R, t)`` with the tracks ``(p1, p2)`` is the same function as that of
    ``(R^T, -R^T t)`` with ``(p2, p1)`` (:func:`points_across`), but the search's starts (a rotation grid,
    linear translations), its left-perturbation steps and the Laplace check's probes are not symmetric: each
    side sees points the other misses. Bearings (in UAV 2's axes) are left out.
    """
    return Likelihood(Window(lik.p2, lik.p1, lik.d), lik.noise, False)


def points_across(lik: Likelihood, points: tuple[Refined, ...] | list[Refined]) -> list[Refined]:
    """``points`` of the other side mapped to ``lik``'s: ``(R^T, -R^T t)``, NLL and Fisher information evaluated
    in ``lik`` (a minimum there is one here: the same function, another chart); iterations, convergence and
    decrement kept."""
    Rs = np.stack([p.R.T for p in points])
    ts = -np.einsum("kij,kj->ki", Rs, np.stack([p.t_m for p in points]))
    nll, _, fisher = lik.evaluate_batch(Rs, ts)
    return [Refined(R, t, float(f), p.iterations, p.converged, p.decrement, F)
            for R, t, f, F, p in zip(Rs, ts, nll, fisher, points, strict=True)]


def with_swapped_side(lik: Likelihood, cands: Candidates, length_m: float, top: int,
                      max_iter: int = SEARCH_ITER, convex: Pose | None = None) -> Candidates:
    """``cands`` with the minima and valley points a range-only search from UAV 2's side finds, mapped back.

    On the K = 10 TOA-only swarm (seed 7) 10 of the 16 unordered pairs' windows that one side alone would publish
    are ``ambiguous`` from the other, one of them with NEES 298 (:func:`swapped_likelihood`). The starts there: the
    convex answer ``convex`` seen from UAV 2 (when given), ``top`` grid starts and the mirrors, refined there
    (:func:`search_candidates`; without the convex answer and the mirrors a window whose best minimum is 1.6 nats
    below the one found here is published with NEES 458). Its converged minima join the minima here, its other
    points are tested here as valley evidence (:func:`_valley_points`) against the best minimum.
    """
    swapped = swapped_likelihood(lik)
    starts = grid_starts_toa(swapped, top=top)
    if convex is not None:
        starts = [convex.inverse(), *starts]
    found = search_candidates(swapped, starts, length_m, max_iter=max_iter)
    back = points_across(lik, found.minima)
    minima = _merge_minima([*cands.minima, *(b for b in back if b.converged)], length_m)
    valley = _valley_points([b for b in back if not b.converged], min(minima, key=lambda f: f.nll), length_m)
    return Candidates(tuple(_ranked(_merge_minima(minima + valley, length_m) if valley else minima)))


def _with_best_mirror(lik: Likelihood, found: list[Refined], length_m: float,
                      planes: tuple[tuple[np.ndarray, np.ndarray, float], tuple[np.ndarray, np.ndarray, float]],
                      max_iter: int) -> list[Refined]:
    """``found`` plus the refined mirror image of its best minimum, when that image is a new point."""
    best = min(found, key=lambda f: f.nll)
    new = [m for m in mirror_poses(best.pose, lik.p1, lik.p2, length_m, planes)
           if all(_distinct(m, f, length_m) for f in found)]
    if not new:
        return found
    more, _ = _refine_all(lik, new, max_iter)
    return _merge_minima(found + more, length_m)


def _ranked(found: list[Refined]) -> list[Refined]:
    """Minima by NLL; exact ties (within :data:`TIE_NATS`, e.g. the planar mirror) broken by ``t`` rounded to 1 mm.

    Every method then publishes the same one of two mirror-equal minima, whatever the
    convergence noise in their NLLs (rounding the NLL itself split such ties at random).
    """
    found = sorted(found, key=lambda f: f.nll)
    if len(found) < 2:
        return found
    tied = [f for f in found if f.nll - found[0].nll < TIE_NATS]
    first = min(tied, key=lambda f: tuple(np.round(f.t_m, 3)))
    return [first, *[f for f in found if f is not first]]
