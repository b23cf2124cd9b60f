"""Covariance of a 4-DoF window estimate under odometry errors that are correlated along the window.

The scale / heading-drift model of :class:`relloc_ros.io.odometry.OdomErrorModel` removes the odometry's
systematic error to first order; what remains (a heading that wanders rather than drifts at a constant
rate, wheel slip, short glitches) is correlated from sample to sample. Independent per-sample noise cannot
describe it: averaged over N samples it shrinks as 1/N, and the CRLB of a 20 s window then claims a few
degrees where the estimate is 20 deg off. Each UAV's residual position error is modelled here as a
horizontal random walk pinned at the window's anchor (the middle sample):
``Cov(delta_n, delta_m) = walk^2 k(tau_n, tau_m) I_2`` with ``k = min(|tau_n|, |tau_m|)`` on the same side of
the anchor, 0 across it. Its effect on the range residuals is ``Sigma_nm = (k_1 + k_2)(n, m) (h_n . h_m)``
(``h`` the horizontal part of the unit range direction; the yaw rotation keeps horizontal dot products).
Odometry glitches (runs of steps faster than the platform can move, ``max_speed_mps``) add the square
of their summed excess distance to that UAV's walk: every sample beyond the glitch, seen from the anchor, is
displaced by about that much. The estimator keeps its weights (the estimate is unchanged) and its
covariance is the sandwich ``F^-1 + F^-1 J^T W Sigma W J F^-1`` over all parameters, then the pose block.
"""

from __future__ import annotations

import numpy as np

__all__ = ["walk_kernel", "walk_covariance", "excess_steps_m", "glitch_step_var"]


def walk_kernel(tau_s: np.ndarray, step_var: np.ndarray | None = None) -> np.ndarray:
    """``k(n, m)`` (N, N) of a random walk pinned at ``tau = 0`` (s): the variance accumulated from the anchor to
    the nearer of the two samples when both are on the same side, 0 across it.

    ``step_var`` (N - 1,) is the variance of each step between consecutive samples (default: its duration,
    a unit-rate walk).
    """
    t = np.asarray(tau_s, float)
    sv = np.abs(np.diff(t)) if step_var is None else np.asarray(step_var, float)
    a = int(np.argmin(np.abs(t)))
    acc = np.zeros(t.shape[0])  # variance from the anchor to each sample
    acc[a + 1:] = np.cumsum(sv[a:])
    acc[:a] = np.cumsum(sv[:a][::-1])[::-1]
    side = np.sign(np.arange(t.shape[0]) - a)
    same = np.outer(side, side) > 0
    return np.where(same, np.minimum(acc[:, None], acc[None, :]), 0.0)


def excess_steps_m(p_m: np.ndarray, stamps_s: np.ndarray, max_speed_mps: float) -> np.ndarray:
    """(N - 1,) horizontal distance each odometry step travels beyond ``max_speed_mps`` (a glitch: the platform
    cannot move that fast); 0 everywhere when ``max_speed_mps`` is 0."""
    step = np.linalg.norm(np.diff(np.asarray(p_m, float)[:, :2], axis=0), axis=1)
    if max_speed_mps <= 0:
        return np.zeros_like(step)
    return np.maximum(step - max_speed_mps * np.diff(np.asarray(stamps_s, float)), 0.0)


def glitch_step_var(excess_m: np.ndarray, anchor: int) -> np.ndarray:
    """Step variances (N - 1,) of the glitches in ``excess_m`` (:func:`excess_steps_m`), seen from sample
    ``anchor``: a run of consecutive fast steps is one coherent displacement, so the square of its summed
    excess goes on its step nearest the anchor (a run across the anchor counts as its two halves)."""
    ex = np.asarray(excess_m, float)
    out = np.zeros_like(ex)
    k = 0
    while k < ex.size:
        if ex[k] <= 0:
            k += 1
            continue
        j = k
        while j + 1 < ex.size and ex[j + 1] > 0:
            j += 1
        left, right = ex[k:min(j + 1, anchor)], ex[max(k, anchor):j + 1]  # step i joins samples i and i + 1
        if left.size:
            out[min(j, anchor - 1)] += float(left.sum()) ** 2
        if right.size:
            out[max(k, anchor)] += float(right.sum()) ** 2
        k = j + 1
    return out


def walk_covariance(F: np.ndarray, J: np.ndarray, w: np.ndarray, h_dir: np.ndarray, tau_s: np.ndarray,
                    walk_std_m_per_sqrt_s: float, excess_m: tuple[np.ndarray, np.ndarray] | None = None
                    ) -> np.ndarray:
    """Sandwich covariance over all parameters (p, p).

    Args:
        F: (p, p) Fisher information of the estimator (priors included).
        J: (N, p) Jacobian of the modelled ranges.
        w: (N,) the estimator's range weights ``1 / v``.
        h_dir: (N, 3) unit range directions in UAV 1's odometry frame.
        tau_s: (N,) sample times relative to the anchor (s).
        walk_std_m_per_sqrt_s: the random walk's rate per UAV and horizontal axis (m / sqrt(s)).
        excess_m: per UAV (N - 1,) the distance of each step beyond the platform's top speed
            (:func:`excess_steps_m`); each glitch adds the square of its summed excess to the walk's step
            variance (:func:`glitch_step_var`): it displaces every sample beyond it by about its own size.
    """
    Finv = np.linalg.inv(F)
    dt = np.abs(np.diff(np.asarray(tau_s, float)))
    ex = excess_m if excess_m is not None else (np.zeros_like(dt), np.zeros_like(dt))
    if walk_std_m_per_sqrt_s <= 0 and not (np.any(ex[0]) or np.any(ex[1])):
        return Finv
    h = np.asarray(h_dir, float)[:, :2]
    a = int(np.argmin(np.abs(np.asarray(tau_s, float))))
    K = sum(walk_kernel(tau_s, walk_std_m_per_sqrt_s**2 * dt + glitch_step_var(e, a)) for e in ex)
    S = K * (h @ h.T)
    A = J * np.asarray(w, float)[:, None]  # W J
    B = A.T @ S @ A
    C = Finv + Finv @ B @ Finv
    return 0.5 * (C + C.T)
