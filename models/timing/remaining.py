"""Remaining time of a trip under way: from where the car is to every possible destination, the duration
distribution of the rest of the route, adjusted by the trip's pace so far (seed 3.4's shared pace r,
updated by Bayes from the observed part), mixed over the destination posterior.

A remaining route's duration is log-normal: log T ~ N(log M − s²/2 + m_r, s² + v_r), with M, s² = log(1 + W)
from its parts (``models.timing.durations``) and (m_r, v_r) the posterior of log r — its prior N(−τ²/2, τ²)
(mean pace 1), its evidence the observed time of the part driven against that part's M and W.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr

from models.timing.durations import Pace, prior_pace


def pace_posterior(tau2: float, observed_s: float, expected_s: float, within: float) -> Pace:
    """The log pace after seeing ``observed_s`` on a part expected to take ``expected_s`` with relative
    variance ``within`` (W of that part). Normal prior N(−τ²/2, τ²), normal evidence
    log(observed / expected) ~ N(log r − s²/2, s²) with s² = log(1 + W)."""
    if tau2 <= 0.0:
        return Pace(0.0, 0.0)
    if not (observed_s > 0.0 and expected_s > 0.0):
        return prior_pace(tau2)
    s2 = max(np.log1p(within), 1e-6)
    evidence = np.log(observed_s / expected_s) + s2 / 2.0
    precision = 1.0 / tau2 + 1.0 / s2
    mean = ((-tau2 / 2.0) / tau2 + evidence / s2) / precision
    return Pace(float(mean), float(1.0 / precision))


def mixture_quantiles(
    weights: NDArray, mu: NDArray, sigma: NDArray, quantiles: tuple[float, ...], *, grid: int = 256
) -> NDArray[np.float64]:
    """Quantiles of a mixture of log-normals (weights (g,) summing to 1), by its CDF on a log grid."""
    weights = weights / weights.sum()
    sig = np.maximum(sigma, 1e-6)
    low = float(np.min(mu - 4.0 * sig))
    high = float(np.max(mu + 4.0 * sig))
    x = np.linspace(low, high, grid)
    cdf = (weights[None, :] * ndtr((x[:, None] - mu[None, :]) / sig[None, :])).sum(axis=1)
    return np.exp(np.interp(np.asarray(quantiles), cdf, x))
