"""The window's own frames: both tracks centred and turned to axes fixed by the tracks' shapes.

:func:`relloc_ros.estimation.pipeline.solve_window` solves every window in these frames and maps the answer back,
so its result does not depend on where either odometry origin sits or how its axes are turned (moved by
1e6 m or rotated: the same status, and the same pose expressed in the moved frames to ~1e-15 relative;
docs/robustness.md).

Frame ``k`` (k = 1: UAV 1's global frame, k = 2: UAV 2's local frame) has its origin at the centroid
``m_k`` of the window's track ``p_k`` and axes ``A_k`` (rows): ``x_k = A_k (p_k - m_k)``. The axes come
from the track alone (so they turn with the frame): ``e1`` along the chord from the first to the last
position, ``e2`` towards the position farthest from that line, ``e3 = e1 x e2``. A (nearly) straight track
has no second direction; its ``e2`` is then the coordinate axis most orthogonal to ``e1`` (rotation
invariance is lost only there, and such a window is unobservable anyway).

With ``p1 = R p2 + t`` the canonical pose is ``R_c = A1 R A2^T``, ``t_c = A1 (R m2 + t - m1)``, bearings
(UAV 2's axes) ``u_c = A2 u``; back: ``R = A1^T R_c A2``, ``t = A1^T t_c + m1 - R m2``. The left
perturbation maps as ``dtheta = A1^T dtheta_c``, ``dt = A1^T dt_c + [R m2]x A1^T dtheta_c``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relloc_ros import kernels
from relloc_ros.core.so3 import exp_left_batch, hat
from relloc_ros.core.types import Pose, Window, rigidly_moved
from relloc_ros.kernels.canonical import STRAIGHT_REL, bend_second_order, exact_map, track_axes

__all__ = ["Frames", "GH_RULE", "frames_of", "to_canonical", "pose_back", "ros_cov_back", "ros_cov_back_exact",
           "rotation_lever_m", "left_cov_back", "left_fisher_back", "lever_bend_second_order"]



@dataclass(frozen=True)
class Frames:
    """Centroids (m) and axes (rows) of both canonical frames."""

    m1_m: np.ndarray
    A1: np.ndarray
    m2_m: np.ndarray
    A2: np.ndarray


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` of two 3-vectors (``np.cross`` costs ~30x more for one pair)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _axes(x: np.ndarray) -> np.ndarray:
    """Rows e1, e2, e3 of the canonical axes of the centred track ``x`` (N, 3)."""
    chord = x[-1] - x[0]
    radius = np.sqrt((x * x).sum(axis=1))
    extent = float(radius.max()) if x.size else 0.0
    n = float(np.sqrt(chord @ chord))
    if extent == 0.0 or n <= STRAIGHT_REL * extent:
        # no chord (a closed or stationary track): the farthest position from the centroid
        far = x[int(np.argmax(radius))] if extent > 0 else np.array([1.0, 0.0, 0.0])
        chord, n = far, float(np.sqrt(far @ far))
    e1 = chord / n
    off = x - (x @ e1)[:, None] * e1
    dist = np.sqrt((off * off).sum(axis=1))
    k = int(np.argmax(dist))
    if dist[k] > STRAIGHT_REL * max(extent, 1.0):
        e2 = off[k] / dist[k]
    else:
        axis = np.eye(3)[int(np.argmin(np.abs(e1)))]
        e2 = axis - (axis @ e1) * e1
        e2 /= np.sqrt(e2 @ e2)
    return np.stack([e1, e2, _cross3(e1, e2)])


def frames_of(w: Window) -> Frames:
    """The canonical frames of a (validated) window (the axes through the compiled twin
    :func:`relloc_ros.kernels.canonical.track_axes` when the kernels are on)."""
    p1, p2 = np.asarray(w.p1_m, float), np.asarray(w.p2_m, float)
    m1, m2 = p1.sum(axis=0) / p1.shape[0], p2.sum(axis=0) / p2.shape[0]
    axes = track_axes if kernels.use_compiled() else _axes
    return Frames(m1, axes(np.ascontiguousarray(p1 - m1)), m2, axes(np.ascontiguousarray(p2 - m2)))


def to_canonical(w: Window, f: Frames) -> Window:
    """The window in the canonical frames (same type, stamps kept)."""
    u = None if w.u is None else np.asarray(w.u, float) @ f.A2.T
    return rigidly_moved(w, p1_m=(np.asarray(w.p1_m, float) - f.m1_m) @ f.A1.T,
                         p2_m=(np.asarray(w.p2_m, float) - f.m2_m) @ f.A2.T, u=u)


def pose_back(p: Pose, f: Frames) -> Pose:
    """A canonical pose in the window's original frames."""
    R = f.A1.T @ p.R @ f.A2
    return Pose(R, f.A1.T @ p.t_m + f.m1_m - R @ f.m2_m)


def _jacobian_left(R: np.ndarray, f: Frames) -> np.ndarray:
    """d(dtheta, t) / d(dtheta_c, t_c) at the original-frame rotation ``R`` (the left-perturbation order of
    :mod:`relloc_ros.core.crlb`)."""
    J = np.zeros((6, 6))
    J[:3, :3] = f.A1.T
    J[3:, :3] = hat(R @ f.m2_m) @ f.A1.T
    J[3:, 3:] = f.A1.T
    return J


#: ``(dtheta, t)`` <-> ``(t, dtheta)`` (ROS order): the two blocks swapped.
_SWAP = np.block([[np.zeros((3, 3)), np.eye(3)], [np.eye(3), np.zeros((3, 3))]])


def _congruence(J: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """``J cov J^T`` symmetrised; all-infinite when ``cov`` is not finite."""
    if not np.all(np.isfinite(cov)):
        return np.full((6, 6), np.inf)
    c = J @ cov @ J.T
    return 0.5 * (c + c.T)


def ros_cov_back(cov_c: np.ndarray, R: np.ndarray, f: Frames) -> np.ndarray:
    """A ROS-order covariance ``(t, dtheta)`` from the canonical frames to the original ones (symmetrised)."""
    return _congruence(_SWAP @ _jacobian_left(R, f) @ _SWAP, cov_c)


def left_cov_back(cov_c: np.ndarray, R: np.ndarray, f: Frames) -> np.ndarray:
    """A left-perturbation covariance ``(dtheta, t)`` to the original frames."""
    return _congruence(_jacobian_left(R, f), cov_c)


def left_fisher_back(F_c: np.ndarray, R: np.ndarray, f: Frames) -> np.ndarray:
    """A left-perturbation Fisher information ``(dtheta, t)`` to the original frames: ``J^-T F_c J^-1``."""
    Ji = np.zeros((6, 6))  # the exact inverse of _jacobian_left
    Ji[:3, :3] = f.A1
    Ji[3:, :3] = -f.A1 @ hat(R @ f.m2_m)
    Ji[3:, 3:] = f.A1
    F = Ji.T @ F_c @ Ji
    return 0.5 * (F + F.T)


#: Gauss-Hermite nodes per rotation axis of :func:`ros_cov_back_exact` (5: exact for polynomials of degree 9).
GH_NODES = 5


def _gauss_hermite_3d(k: int = GH_NODES) -> tuple[np.ndarray, np.ndarray]:
    """Nodes (k^3, 3) and weights (k^3,) of the tensor Gauss-Hermite rule for a standard normal in 3-D."""
    x, wx = np.polynomial.hermite_e.hermegauss(k)
    wx = wx / wx.sum()
    g = np.stack(np.meshgrid(x, x, x, indexing="ij"), axis=-1).reshape(-1, 3)
    wg = np.einsum("i,j,k->ijk", wx, wx, wx).reshape(-1)
    return g, wg


#: The tensor Gauss-Hermite rule (nodes, weights) of :func:`ros_cov_back_exact`.
GH_RULE = _gauss_hermite_3d()


def _sqrt_psd(c: np.ndarray) -> np.ndarray:
    ev, V = np.linalg.eigh(0.5 * (c + c.T))
    return V * np.sqrt(np.clip(ev, 0.0, None))[None, :]


def rotation_lever_m(cov_c: np.ndarray) -> np.ndarray:
    """The lever arm ``v`` (canonical axes, m) of the rotation that a canonical ROS-order covariance correlates with.

    A rotation ``theta`` of UAV 2's track about a point ``p`` of UAV 1's canonical frame moves the canonical
    translation by ``(exp(theta) - I) v``, ``v = t_c - p`` (to first order ``theta x v = -[v]x theta``). The
    regression ``K = C_t,theta C_theta,theta^-1`` of the translation error on the rotation error has the skew part
    ``-[v]x``: ``v`` is read from it (zero when the errors are uncorrelated). A far pair whose weakest rotation turns
    UAV 2 about UAV 1's track has ``v`` ~ the 75 m between them, and its likelihood is a banana in ``(t, theta)``:
    the truth ``|v| theta^2 / 2`` along ``v`` from where the linear model puts it.
    """
    return _lever_of(_regression(0.5 * (cov_c + cov_c.T)))


def _lever_of(K: np.ndarray) -> np.ndarray:
    """``v`` with ``-[v]x`` the skew part of ``K``."""
    S = 0.5 * (K - K.T)
    return -np.array([S[2, 1], S[0, 2], S[1, 0]])


def _regression(c: np.ndarray) -> np.ndarray:
    """``K = C_t,theta C_theta,theta^-1`` of a symmetric ROS-order covariance (pseudo-inverse when singular)."""
    try:
        return np.linalg.solve(c[3:, 3:], c[3:, :3]).T  # C_theta,theta symmetric
    except np.linalg.LinAlgError:
        return c[:3, 3:] @ np.linalg.pinv(c[3:, 3:], rcond=1e-12, hermitian=True)


def ros_cov_back_exact(cov_c: np.ndarray, pose_c: Pose, f: Frames) -> np.ndarray:
    """A canonical ROS-order covariance mapped to the original frames through the exact (nonlinear) map.

    The second moment, about the mapped estimate, of the published error when the canonical error is Gaussian
    with covariance ``cov_c`` in coordinates that turn UAV 2's track about the point its rotation error is
    correlated with (:func:`rotation_lever_m`, lever ``v``). The rotation error maps exactly
    (``dtheta = A1^T dtheta_c``); the translation error is split into its regression on the rotation error and an
    independent rest, and the regression's rotation part is carried by the rotation itself: the published
    translation error is ``A1^T ((K + [v]x) dtheta_c + rest) + (exp(dtheta) - I) b`` with the lever arm
    ``b = A1^T v - R m2`` (``R m2``: UAV 2's origin seen from its track, which the published ``t`` locates). The
    rotation error is integrated with a tensor Gauss-Hermite rule (:data:`GH_NODES`^3 points; it carries every
    product of rotation components, e.g. the ``|b| theta_par theta_perp`` term across the lever arm that a
    sigma-point rule along the axes misses). Equal to :func:`ros_cov_back` for ``b = 0``; beyond it, a rotation
    error ``theta`` moves ``t`` by ``|b| theta^2 / 2`` along the lever arm (and by higher orders), where the linear
    map claims nothing.
    """
    if not np.all(np.isfinite(cov_c)):
        return np.full((6, 6), np.inf)
    if kernels.use_compiled():  # the compiled twin, kernels.canonical.exact_map
        cc = np.ascontiguousarray
        R = pose_back(pose_c, f).R
        return exact_map(cc(cov_c, dtype=float), cc(f.A1), cc(R), cc(f.m2_m), GH_RULE[0], GH_RULE[1])
    c = 0.5 * (cov_c + cov_c.T)
    C_tt, C_tr, C_rr = c[:3, :3], c[:3, 3:], c[3:, 3:]
    K = _regression(c)
    rest = C_tt - K @ C_tr.T  # translation covariance given the rotation (canonical axes)
    v = _lever_of(K)
    z, wts = GH_RULE
    th_c = z @ _sqrt_psd(C_rr).T  # (k^3, 3) canonical rotation errors
    th = th_c @ f.A1  # the same errors about the original axes (A1^T dtheta_c, as rows)
    b = _map_lever(v, pose_back(pose_c, f).R, f)
    Rs = exp_left_batch(th)
    h_t = (th_c @ (K + hat(v)).T) @ f.A1 + (Rs @ b - b)
    H = np.concatenate([h_t, th], axis=1)
    M = (H * wts[:, None]).T @ H
    M[:3, :3] += f.A1.T @ _psd_part(rest) @ f.A1
    return 0.5 * (M + M.T)


def _psd_part(c: np.ndarray) -> np.ndarray:
    S = _sqrt_psd(c)
    return S @ S.T


def _map_lever(v: np.ndarray, R: np.ndarray, f: Frames) -> np.ndarray:
    """The lever arm ``b = A1^T v - R m2`` (m, original axes) that bends :func:`ros_cov_back_exact`."""
    return f.A1.T @ v - R @ f.m2_m


def lever_bend_second_order(cov_c: np.ndarray, R: np.ndarray, f: Frames) -> np.ndarray:
    """The second-order part of :func:`ros_cov_back_exact`'s bend in closed form: (3, 3) m^2, original axes.

    The published translation error's second-order term ``q = [theta]x^2 b / 2`` (lever ``b`` as there)
    is ``q_i = theta^T M_i theta`` with ``M_i = (sym(e_i b^T) - b_i I) / 2``; for ``theta ~ N(0, P)`` it adds
    ``Cov(q) + E[q] E[q]^T`` (``E[q_i] = tr(M_i P)``, ``Cov(q_i, q_j) = 2 tr(M_i P M_j P)``) to the translation block
    of the linear map's second moment and is uncorrelated with the linear terms. A cheap gate: where it leaves the
    linear map within :data:`relloc_ros.estimation.pipeline.UT_GATE`, the Gauss-Hermite map is not computed.
    """
    if kernels.use_compiled():  # the compiled twin, kernels.canonical.bend_second_order
        cc = np.ascontiguousarray
        return bend_second_order(cc(cov_c, dtype=float), cc(f.A1), cc(R, dtype=float), cc(f.m2_m))
    c = 0.5 * (cov_c + cov_c.T)
    P = f.A1.T @ c[3:, 3:] @ f.A1
    b = _map_lever(rotation_lever_m(c), R, f)
    eye = np.eye(3)
    M = 0.5 * (0.5 * (eye[:, :, None] * b[None, None, :] + b[None, :, None] * eye[:, None, :]) - b[:, None, None] * eye)
    MP = M @ P  # (3, 3, 3): M_i P
    mean = np.trace(MP, axis1=1, axis2=2)
    cov = 2.0 * np.einsum("iab,jba->ij", MP, MP)
    return cov + np.outer(mean, mean)
