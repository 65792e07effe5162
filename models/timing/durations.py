"""Semi-Markov durations (seed section 3.4): each decision carries a duration, and the model matches its
first and second moments feature by feature, so a route's duration is a distribution, not a mean.

The duration of a traversal, relative to the profile's expectation μ (``u = Δt / μ``), has the maximum-
entropy density under the constraints E[u·g] = Ẽ[u·g] and E[u²·g] = Ẽ[u²·g] for duration features g
(``DURATION_FEATURES``): p(u | g) ∝ exp(a·g u − b·g u²), a pseudo-Gaussian with mean a·g / (2 b·g) and
variance 1 / (2 b·g) — "a different penalty learned for each feature, each action's duration a weighted
combination of these penalties". Fitting (a, b) is convex (an exponential family; ``fit_duration_moments``).

Traversals of one trip share the driver's and the day's pace r (a random effect, log-normal with mean 1 and
log-variance ``tau2``), so a route of independent-looking parts is not falsely certain: with
M = Σ μ_j E[u_j] and W = Σ μ_j² Var[u_j] / M², T = r Σ μ_j u_j has mean M and
Var T = M² (e^τ² (1 + W) − 1); its quantiles come from the log-normal with those two moments.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtri

from models.network.roads import CONTROL_GIVE_WAY, CONTROL_SIGNALS, CONTROL_STOP

DURATION_FEATURES: tuple[str, ...] = ("constant", "signals", "stop_or_give_way", "short_lt_50m", "long_gt_300m")
#: relative durations beyond this are clipped before the moments are taken (a stop for something else)
MAX_RELATIVE = 10.0


def duration_features(length_m: NDArray[np.float64], end_control: NDArray[np.integer]) -> NDArray[np.float64]:
    """(m, len(DURATION_FEATURES)) 0/1 duration features of each segment."""
    control = np.asarray(end_control)
    return np.column_stack(
        [
            np.ones(length_m.shape[0]),
            (control & CONTROL_SIGNALS) != 0,
            (control & (CONTROL_STOP | CONTROL_GIVE_WAY)) != 0,
            length_m < 50.0,
            length_m > 300.0,
        ]
    ).astype(np.float64)


@dataclass(frozen=True)
class DurationMoments:
    """The fitted natural parameters: ``a``, ``b`` (q,), one pair per duration feature; ``tau2``: the
    log-variance of a trip's shared pace."""

    a: NDArray[np.float64]
    b: NDArray[np.float64]
    tau2: float

    def relative(self, features: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(mean, variance) (n,) of u for feature rows (n, q)."""
        precision = 2.0 * (features @ self.b)
        return (features @ self.a) / precision, 1.0 / precision


def _cell_stats(features: NDArray[np.float64], u: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """Distinct feature rows (c, q) and their (count, Σu, Σu²) (c, 3)."""
    rows, inverse = np.unique(features, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    stats = np.column_stack(
        [np.bincount(inverse, weights=w, minlength=rows.shape[0]) for w in (np.ones_like(u), u, u * u)]
    )
    return rows, stats


def fit_duration_moments(
    features: NDArray[np.float64], u: NDArray[np.float64], *, max_iter: int = 100, tol: float = 1e-10
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(a, b) maximising the likelihood of p(u | g) ∝ exp(a·g u − b·g u²) — equivalently matching
    Σ g u and Σ g u² (seed 3.4) — by damped Newton steps that keep every row's precision positive.

    ``features`` (n, q) rows g of the observations, ``u`` (n,) their relative durations.
    """
    rows, stats = _cell_stats(features, np.minimum(u, MAX_RELATIVE))
    n, s1, s2 = stats.T
    q = rows.shape[1]
    mean0, var0 = s1.sum() / n.sum(), max(s2.sum() / n.sum() - (s1.sum() / n.sum()) ** 2, 1e-6)
    theta = np.zeros(2 * q)
    theta[0], theta[q] = mean0 / var0, 0.5 / var0  # the constant feature first: the pooled Gaussian

    def objective(theta: NDArray) -> tuple[float, NDArray, NDArray] | None:
        eta1, beta = rows @ theta[:q], rows @ theta[q:]
        if np.any(beta <= 0):
            return None
        mean, var = eta1 / (2 * beta), 1 / (2 * beta)
        log_partition = eta1**2 / (4 * beta) - 0.5 * np.log(2 * beta)
        value = float(np.sum(-eta1 * s1 + beta * s2 + n * log_partition))
        second = mean**2 + var
        grad = np.concatenate([rows.T @ (n * mean - s1), rows.T @ (s2 - n * second)])
        # Covariance of the sufficient statistics (u, −u²) under each row's Gaussian.
        c11 = var
        c12 = -2 * mean * var
        c22 = 4 * mean**2 * var + 2 * var**2
        hess = np.block(
            [
                [rows.T @ (rows * (n * c11)[:, None]), rows.T @ (rows * (n * c12)[:, None])],
                [rows.T @ (rows * (n * c12)[:, None]), rows.T @ (rows * (n * c22)[:, None])],
            ]
        )
        return value, grad, hess

    current = objective(theta)
    assert current is not None
    for _ in range(max_iter):
        value, grad, hess = current
        step = np.linalg.lstsq(hess + 1e-9 * np.eye(2 * q), grad, rcond=None)[0]
        scale = 1.0
        while scale > 1e-8:
            trial = objective(theta - scale * step)
            if trial is not None and trial[0] <= value:
                break
            scale /= 2
        else:
            break
        theta = theta - scale * step
        current = trial
        if abs(value - trial[0]) <= tol * max(1.0, abs(value)):
            break
    return theta[:q], theta[q:]


def trip_pace_variance(
    observed_s: NDArray[np.float64], expected_s: NDArray[np.float64], within: NDArray[np.float64]
) -> float:
    """τ² by moments from trips: ``observed_s`` (t,) each trip's time, ``expected_s`` (t,) its M, ``within``
    (t,) its W. E[(T/M)²] = e^τ² (1 + W), so τ² = log(mean (T/M)² / mean (1 + W)), at least 0."""
    ratio = observed_s / expected_s
    return float(max(np.log(np.mean(ratio**2) / np.mean(1.0 + within)), 0.0))


@dataclass(frozen=True)
class Pace:
    """A trip's log pace log r ~ N(mean, var): the prior N(−τ²/2, τ²) (mean pace 1), or its posterior."""

    mean: float
    var: float


def prior_pace(tau2: float) -> Pace:
    return Pace(-tau2 / 2.0, tau2)


def log_normal_parameters(expected_s: NDArray, spread_s2: NDArray, pace: Pace) -> tuple[NDArray, NDArray]:
    """(μ, σ) (g,) of log T for routes whose parts' means and variances sum to M and V (g,), at ``pace``:
    log T ~ N(log M − s²/2 + pace.mean, s² + pace.var) with s² = log(1 + V / M²) (module docstring)."""
    within = spread_s2 / np.maximum(expected_s, 1e-9) ** 2
    s2 = np.log1p(within)
    return np.log(np.maximum(expected_s, 1e-9)) - s2 / 2.0 + pace.mean, np.sqrt(s2 + pace.var)


def log_normal_quantiles(mu: NDArray, sigma: NDArray, quantiles: tuple[float, ...]) -> NDArray[np.float64]:
    """(g, len(quantiles)) quantiles of the log-normals with these (μ, σ) (g,)."""
    z = ndtri(np.asarray(quantiles, dtype=np.float64))
    return np.exp(np.asarray(mu)[:, None] + np.asarray(sigma)[:, None] * z[None, :])


def route_duration(
    expected_s: NDArray[np.float64],
    variance_s2: NDArray[np.float64],
    tau2: float,
    quantiles: tuple[float, ...] = (0.1, 0.5, 0.9),
) -> tuple[float, NDArray[np.float64]]:
    """Mean and ``quantiles`` (seconds) of a route's duration from its parts' means and variances (k,)
    (module docstring: the trip's shared pace makes T = r Σ parts)."""
    total = float(np.sum(expected_s))
    if total <= 0:
        return 0.0, np.zeros(len(quantiles))
    mu, sigma = log_normal_parameters(np.array([total]), np.array([np.sum(variance_s2)]), prior_pace(tau2))
    return total, log_normal_quantiles(mu, sigma, quantiles)[0]
