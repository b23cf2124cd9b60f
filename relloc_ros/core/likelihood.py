"""The likelihood of a window (ranges and bearings): NLL, gradient and Fisher information on
SO(3) x R^3 with the rotation perturbation on the left, one pose or a batch."""

from __future__ import annotations

import numpy as np

from relloc_ros.core.errors import RellocError
from relloc_ros.core.measurement import bearing_jacobian, cross_rows, range_jacobian
from relloc_ros.core.noise import NoiseModel
from relloc_ros.core.types import Window

__all__ = [
    "RefineError",
    "Likelihood",
    "BEARING_STD_LIMIT_RAD",
]


#: Bearings whose std (rad, at the measured range) exceeds this are left out of the likelihood: the
#: tangent-plane Gaussian of ``u = exp([dq]x) u0`` no longer describes them (the noise wraps round the sphere).
BEARING_STD_LIMIT_RAD = 0.5

class RefineError(RellocError, ValueError):
    """Invalid input to the refinement (window without bearings, bad start pose...)."""

class Likelihood:
    """The exact NLL of a window, its gradient and Fisher information.

    Args:
        w: the measurement window (``u`` is used when ``with_bearings``).
        noise: the noise model.
        with_bearings: include the bearings (TOA-AOA); ``False`` is TOA only.

    Raises:
        RefineError: bearings requested but the window has none, or ``eta == 0`` with bearings.
    """

    def __init__(self, w: Window, noise: NoiseModel, with_bearings: bool) -> None:
        if with_bearings and w.u is None:
            raise RefineError("with_bearings=True but the window has no bearings (u is None)")
        if with_bearings and noise.eta <= 0:
            raise RefineError(f"bearing likelihood needs eta > 0, got eta = {noise.eta}")
        self.p1 = np.asarray(w.p1_m, float)
        self.p2 = np.asarray(w.p2_m, float)
        self.d = np.asarray(w.d_m, float)
        self.u = np.asarray(w.u, float) if with_bearings else None
        self.noise = noise
        self.with_bearings = with_bearings
        self.eta2 = noise.eta**2
        # bearings too noisy for the tangent-plane Gaussian are left out (weight 0)
        self.bw = (noise.bearing_std_rad(self.d) <= BEARING_STD_LIMIT_RAD).astype(float) if with_bearings else None
        self._tiles: dict[tuple[int, int], np.ndarray] = {}

    # ------------------------------------------------------------ pieces
    def _var(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nz = self.noise
        v = nz.kappa_m2 * (r / nz.d_ref_m) ** nz.mu if nz.mu else np.full_like(r, nz.kappa_m2)
        rel = nz.mu / r  # v' / v
        return v, rel

    def nll(self, R: np.ndarray, t: np.ndarray) -> float:
        """Negative log-likelihood at ``(R, t)`` (constants dropped)."""
        return float(self.nll_batch(R[None], t[None])[0])

    def _rows(self, Rs: np.ndarray, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``R p2_n`` and ``g_n = R p2_n + t - p1_n`` for K poses, stacked (K N, 3), and ``|g_n|`` (K N,)."""
        Rp2 = (self.p2 @ np.transpose(Rs, (0, 2, 1))).reshape(-1, 3)
        g = (Rp2.reshape(Rs.shape[0], -1, 3) + (ts[:, None, :] - self.p1)).reshape(-1, 3)
        return Rp2, g, np.sqrt(np.einsum("ni,ni->n", g, g))

    def _tile(self, a: np.ndarray, k: int) -> np.ndarray:
        """``a`` repeated for ``k`` stacked poses (cached per array and ``k``)."""
        if k == 1:
            return a
        key = (id(a), k)
        out = self._tiles.get(key)
        if out is None:
            out = self._tiles[key] = np.tile(a, k)
        return out

    def nll_batch(self, Rs: np.ndarray, ts: np.ndarray) -> np.ndarray:
        """NLL at ``K`` poses: ``Rs`` (K, 3, 3), ``ts`` (K, 3) in m -> (K,)."""
        k = Rs.shape[0]
        _, g, r = self._rows(Rs, ts)
        v, _ = self._var(r)
        e = self._tile(self.d, k) - r
        per = 0.5 * (e * e / v + np.log(v))
        if self.with_bearings:
            c = cross_rows(g / r[:, None], (self.u @ np.transpose(Rs, (0, 2, 1))).reshape(-1, 3))
            vq = self.eta2 * v
            per += self._tile(self.bw, k) * (0.5 * np.einsum("ni,ni->n", c, c) / vq + np.log(vq))
        return per.reshape(k, -1).sum(1)

    def residuals(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Squared normalised residuals at ``(R, t)``: ranges ``(d - r)^2 / v(r)`` (N,), chi-square 1 dof each,
        and bearings ``angle(u0, u)^2 / s_q^2`` (N,), chi-square 2 dof each (0 where ``bw`` is 0; None without
        bearings). The bearing residual is the angle, not its sine: a bearing pointing backwards is far off."""
        _, g, r = self._rows(R[None], t[None])
        v, _ = self._var(r)
        z2 = (self.d - r) ** 2 / v
        if not self.with_bearings:
            return z2, None
        ug = self.u @ R.T
        gh = g / r[:, None]
        ang = np.arctan2(np.linalg.norm(cross_rows(gh, ug), axis=1), np.einsum("ni,ni->n", gh, ug))
        return z2, np.where(self.bw > 0, ang * ang / (self.eta2 * v), 0.0)

    def range_leverages(self, R: np.ndarray, t: np.ndarray, fisher: np.ndarray | None = None) -> np.ndarray:
        """Leverage of each range at ``(R, t)`` (N,): ``h_n = w_n J_n F^-1 J_n^T``.

        With ``F`` this window's Fisher information (the default; bearings of weight ``bw`` included), ``h_n`` in
        [0, 1] is the fraction of a bias on range n that the ML fit absorbs: its normalised residual has variance
        ``1 - h_n`` (``sum h = 6`` for ranges alone). With ``fisher`` the information of a fit that left range n
        out, ``h_n`` is the variance the fit's error adds to range n's prediction (its predictive variance is
        ``1 + h_n``)."""
        _, g, r = self._rows(R[None], t[None])
        Rp2 = g - (t - self.p1)
        gh = g / r[:, None]
        v, rel = self._var(r)
        Jd = range_jacobian(Rp2, gh)
        wd = 1.0 / v + 0.5 * rel * rel
        if self.with_bearings:
            wd = wd + self.bw * rel * rel
        F = self.evaluate(R, t)[2] if fisher is None else fisher
        X = np.linalg.lstsq(F, Jd.T, rcond=None)[0]
        h = wd * np.einsum("ni,in->n", Jd, X)
        return np.clip(h, 0.0, 1.0) if fisher is None else np.maximum(h, 0.0)

    def evaluate(self, R: np.ndarray, t: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """NLL, its gradient (6,) and the Fisher information (6, 6) over ``(dtheta left, t)``."""
        f, g, F = self.evaluate_batch(R[None], t[None])
        return float(f[0]), g[0], F[0]

    def evaluate_batch(self, Rs: np.ndarray, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`evaluate` at ``K`` poses: NLL (K,), gradients (K, 6), Fisher informations (K, 6, 6).

        The K windows' samples are stacked (K N rows) and summed per pose.
        """
        k = Rs.shape[0]
        Rp2, g, r = self._rows(Rs, ts)
        gh = g / r[:, None]
        v, rel = self._var(r)
        Jd = range_jacobian(Rp2, gh)
        e = self._tile(self.d, k) - r
        per = 0.5 * (e * e / v + np.log(v))
        dnll_dr = -e / v - 0.5 * e * e / v * rel + 0.5 * rel
        wd = 1.0 / v + 0.5 * rel * rel
        if self.with_bearings:
            # bearing residual in global axes: c = gh x (R u) = R (u0 x u); |c| is the same
            ug = (self.u @ np.transpose(Rs, (0, 2, 1))).reshape(-1, 3)
            c = cross_rows(gh, ug)
            vq = self.eta2 * v
            cc = np.einsum("ni,ni->n", c, c)
            bw = self._tile(self.bw, k)
            per += bw * (0.5 * cc / vq + np.log(vq))
            dnll_dr = dnll_dr + bw * (1.0 - 0.5 * cc / vq) * rel
            wd = wd + bw * rel * rel
        grad = (Jd * dnll_dr[:, None]).reshape(k, -1, 6).sum(1)
        Jk = Jd.reshape(k, -1, 6)
        F = np.transpose((Jd * wd[:, None]).reshape(k, -1, 6), (0, 2, 1)) @ Jk
        if self.with_bearings:
            J = bearing_jacobian(Rp2, gh, r)  # R du0 = J dparam
            # d(|c|^2 / 2) = -(R (c_local x u))^T R du0 = -(c x ug)^T J
            grad -= np.einsum("ni,nik->nk", cross_rows(c, ug) * (bw / vq)[:, None], J).reshape(k, -1, 6).sum(1)
            Js = (J * np.sqrt(bw / vq)[:, None, None]).reshape(k, -1, 6)
            F += np.transpose(Js, (0, 2, 1)) @ Js  # J already lies in the tangent plane of gh: P J = J
        return per.reshape(k, -1).sum(1), grad, 0.5 * (F + np.transpose(F, (0, 2, 1)))
