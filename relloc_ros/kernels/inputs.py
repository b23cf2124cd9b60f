"""The kernels' structured inputs: one window's samples, the noise model's numbers, a stop rule.

Kernels take these small named tuples instead of long positional lists; numba compiles (and caches) them
as typed tuples. Build them with :func:`samples`, :func:`noise_params` and :func:`lm_stop`, which fix every
field's type (float64 arrays, C order; Python floats and ints), so one call site never triggers a second
compilation with other field types.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["LmStop", "NoiseParams", "RangeSamples", "lm_stop", "noise_params", "samples"]

_NO_U, _NO_BW = np.zeros((0, 3)), np.zeros(0)


class RangeSamples(NamedTuple):
    """A window's samples: positions ``p1``, ``p2`` (N, 3) m, ranges ``d`` (N,) m, bearings ``u`` (N, 3) unit
    vectors in UAV 2's axes and their weights ``bw`` (N,) (both (0, ...) for a TOA-only likelihood)."""

    p1: np.ndarray
    p2: np.ndarray
    d: np.ndarray
    u: np.ndarray
    bw: np.ndarray


class NoiseParams(NamedTuple):
    """The noise model ``v(r) = kappa (r / d_ref)^mu`` (m^2) and the bearing-to-range variance ratio ``eta2``."""

    kappa_m2: float
    mu: float
    d_ref_m: float
    eta2: float


class LmStop(NamedTuple):
    """A Levenberg-Marquardt stop rule: at most ``max_iter`` iterations, Newton decrement below ``tol`` (nats);
    a step is accepted when it raises the cost by at most ``slack`` (nats; 0: only steps that do not raise it)."""

    max_iter: int
    tol: float
    slack: float


def samples(p1_m: np.ndarray, p2_m: np.ndarray, d_m: np.ndarray, u: np.ndarray | None = None,
            bw: np.ndarray | None = None) -> RangeSamples:
    """:class:`RangeSamples` with C-ordered float64 arrays (no bearings: empty ``u`` and ``bw``)."""
    c = np.ascontiguousarray
    if u is None:
        return RangeSamples(c(p1_m, dtype=float), c(p2_m, dtype=float), c(d_m, dtype=float), _NO_U, _NO_BW)
    return RangeSamples(c(p1_m, dtype=float), c(p2_m, dtype=float), c(d_m, dtype=float), c(u, dtype=float),
                        c(bw, dtype=float))


def noise_params(kappa_m2: float, mu: float, d_ref_m: float, eta2: float = 1.0) -> NoiseParams:
    """:class:`NoiseParams` of Python floats."""
    return NoiseParams(float(kappa_m2), float(mu), float(d_ref_m), float(eta2))


def lm_stop(max_iter: int, tol: float, slack: float = 0.0) -> LmStop:
    """:class:`LmStop` of a Python int and floats."""
    return LmStop(int(max_iter), float(tol), float(slack))
