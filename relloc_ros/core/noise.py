"""The distance-dependent noise model of the paper, as decided in docs/design.md.

Range noise: ``var(dd_n) = kappa * (d_n / d_ref)^mu`` (m^2).
Bearing noise: ``u_n = exp([dq_n]x) u_n^o`` with ``dq_n ~ N(0, sigma_q^2 I3)`` and
``sigma_q = eta * sigma_d`` (eta in rad per m: the ratio of standard deviations).
A noise level ``L`` dB means ``kappa = 10^(L/10)`` m^2, so -20 dB is 0.1 m std at d_ref.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["NoiseModel", "kappa_from_db"]


def kappa_from_db(level_db: float) -> float:
    """Range variance at ``d_ref`` (m^2) of a noise level in dB: ``10^(L/10)``."""
    if not np.isfinite(level_db):
        raise ValueError(f"noise level must be finite, got {level_db}")
    return float(10.0 ** (level_db / 10.0))


@dataclass(frozen=True)
class NoiseModel:
    """Range and bearing noise as functions of the true distance.

    Attributes:
        kappa_m2: range variance at ``d_ref_m`` (m^2), > 0.
        mu: power-law exponent of the variance in distance (0 = constant).
        d_ref_m: reference distance (m), > 0.
        eta: bearing std / range std (rad per m), >= 0.
    """

    kappa_m2: float = 0.01
    mu: float = 0.0
    d_ref_m: float = 1.0
    eta: float = 0.3

    def __post_init__(self) -> None:
        for name in ("kappa_m2", "mu", "d_ref_m", "eta"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"NoiseModel.{name} must be finite, got {getattr(self, name)}")
        if self.kappa_m2 <= 0:
            raise ValueError(f"NoiseModel.kappa_m2 must be > 0, got {self.kappa_m2}")
        if self.d_ref_m <= 0:
            raise ValueError(f"NoiseModel.d_ref_m must be > 0, got {self.d_ref_m}")
        if self.eta < 0:
            raise ValueError(f"NoiseModel.eta must be >= 0, got {self.eta}")
        if self.mu < 0:
            raise ValueError(f"NoiseModel.mu must be >= 0, got {self.mu}")

    @classmethod
    def from_db(cls, level_db: float, mu: float = 0.0, d_ref_m: float = 1.0, eta: float = 0.3) -> NoiseModel:
        """Model with ``kappa = 10^(level_db/10)`` m^2."""
        return cls(kappa_from_db(level_db), mu, d_ref_m, eta)

    @property
    def level_db(self) -> float:
        """The noise level in dB, ``10 log10(kappa)``."""
        return float(10.0 * np.log10(self.kappa_m2))

    def range_var_m2(self, d_m: np.ndarray) -> np.ndarray:
        """Range variance (m^2) at true distances ``d_m``."""
        d = np.asarray(d_m, dtype=float)
        return self.kappa_m2 * (d / self.d_ref_m) ** self.mu

    def range_var_deriv(self, d_m: np.ndarray) -> np.ndarray:
        """d var / d d (m): ``kappa mu d^(mu-1) / d_ref^mu``."""
        d = np.asarray(d_m, dtype=float)
        if self.mu == 0:
            return np.zeros_like(d)
        return self.kappa_m2 * self.mu * d ** (self.mu - 1.0) / self.d_ref_m**self.mu

    def range_std_m(self, d_m: np.ndarray) -> np.ndarray:
        """Range standard deviation (m) at true distances ``d_m``."""
        return np.sqrt(self.range_var_m2(d_m))

    def bearing_var_rad2(self, d_m: np.ndarray) -> np.ndarray:
        """Variance (rad^2) of each component of the bearing rotation ``dq``."""
        return self.eta**2 * self.range_var_m2(d_m)

    def bearing_std_rad(self, d_m: np.ndarray) -> np.ndarray:
        """Standard deviation (rad) of each component of ``dq``."""
        return np.sqrt(self.bearing_var_rad2(d_m))
