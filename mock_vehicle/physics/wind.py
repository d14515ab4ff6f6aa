"""Wind: a mean vector per episode plus Ornstein–Uhlenbeck gusts per horizontal axis.

Each axis of the gust g(t) follows dg = −g/θ dt + σ·sqrt(2/θ) dW, which is
stationary with standard deviation σ and correlation time θ. The fixed-tick
integrators (the mock vehicle, the reference simulator) step it exactly with
`ou_step`; the event-driven simulator needs only the gust averaged over a
whole leg, whose law is Gaussian with the variance `ou_mean_variance`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class WindParams:
    """Mean wind (ENU, m/s: the air moves *toward* +east for a positive east
    component) and the gust process."""

    mean_east_m_s: float = 0.0
    mean_north_m_s: float = 0.0
    gust_std_m_s: float = 0.0
    gust_time_constant_s: float = 20.0

    @property
    def mean_m_s(self) -> FloatArray:
        return np.array([self.mean_east_m_s, self.mean_north_m_s], dtype=np.float64)


def ou_step(gust_m_s: FloatArray, dt_s: float, wind: WindParams, rng: np.random.Generator) -> FloatArray:
    """Advance gust state(s) of shape (..., 2) by dt with the exact OU transition."""
    if wind.gust_std_m_s <= 0.0:
        return np.zeros_like(gust_m_s)
    decay = np.exp(-dt_s / wind.gust_time_constant_s)
    noise_std = wind.gust_std_m_s * np.sqrt(1.0 - decay**2)
    return np.asarray(
        gust_m_s * decay + rng.normal(0.0, noise_std, size=np.shape(gust_m_s)), dtype=np.float64
    )


def ou_stationary_sample(wind: WindParams, rng: np.random.Generator, size: int | None = None) -> FloatArray:
    """A gust state drawn from the stationary law, shape (2,) or (size, 2)."""
    shape = (2,) if size is None else (size, 2)
    if wind.gust_std_m_s <= 0.0:
        return np.zeros(shape)
    return rng.normal(0.0, wind.gust_std_m_s, size=shape)


def ou_mean_variance(duration_s: float, wind: WindParams) -> float:
    """Variance of the time average of a stationary OU process over a window T.

    Var[(1/T)∫₀ᵀ g dt] = 2σ²θ/T · (1 − θ/T · (1 − e^{−T/θ})).
    """
    sigma2 = wind.gust_std_m_s**2
    if sigma2 == 0.0:
        return 0.0
    if duration_s <= 0.0:
        return sigma2
    u = duration_s / wind.gust_time_constant_s
    if u < 1e-4:  # the closed form cancels catastrophically here; its series is exact to ~u³
        return float(sigma2 * (1.0 - u / 3.0 + u * u / 12.0))
    return float(2.0 * sigma2 / u * (1.0 + np.expm1(-u) / u))


def sample_mean_gust(duration_s: float, wind: WindParams, rng: np.random.Generator) -> FloatArray:
    """The gust vector averaged over a leg of the given duration, drawn from its law."""
    std = np.sqrt(ou_mean_variance(duration_s, wind))
    if std == 0.0:
        return np.zeros(2)
    return rng.normal(0.0, std, size=2)
