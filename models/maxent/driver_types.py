"""Latent driver types: a mixture of reward weights learned by Expectation-Maximisation (seed 3.5, 4.5).

Drivers belong to one of K types, each with its own θ_k; a driver's trips share the driver's type, so the
likelihood of driver u's trips is Σ_k π_k Π_{i∈u} P(ζ_i | o_i, g_i, θ_k) (seed Eq. 6 per trip). EM:

- E-step: every type's factorisation gives each trip's log-likelihood under θ_k
  (``driver_log_likelihoods``: one factorisation and two sparse solves per trip per type); a driver's
  posterior over types is r_uk ∝ π_k exp(Σ_{i∈u} log P(ζ_i | θ_k)) (``type_posterior``).
- M-step: each θ_k is a MaxEnt fit to every trip weighted by its driver's r_uk (``MaxEntIRL`` with sample
  weights, warm-started) under a weak Gaussian prior; π_k = mean_u r_uk.

The penalised log-likelihood never decreases (up to the fits' tolerance). EM finds a local optimum, so it
starts from clusters of the drivers' own one-step estimates (k-means++ on Newton steps from the population,
``initial_responsibilities``) and keeps the best of several restarts; a type left with less than one
driver's worth of mass is dropped. ``choose_types`` picks K by BIC.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.cluster.vq import kmeans2
from scipy.special import logsumexp

from models.maxent.graph import TurnGraph
from models.maxent.hierarchy import newton_from_prior, pooled_fisher
from models.maxent.learning import MaxEntIRL, TripData, trip_log_likelihoods

#: trips whose driver holds less than this posterior mass on a type do not enter its M-step fit
MIN_WEIGHT = 1e-4
#: strength (in trips) of each type's Gaussian prior N(0, I/l2): on 3 planted types × 30 drivers × 30 trips
#: the worst type's cosine to the planted θ was 0.90 with it against 0.78 with a prior of 1 trip toward the
#: pooled θ (``python -m benchmarks.types``)
PRIOR_STRENGTH = 5.0


@dataclass(frozen=True)
class TypeMixture:
    """A fitted mixture of driver types.

    ``theta`` (K, d) each type's weights; ``log_weights`` (K,) log π_k; ``responsibilities`` (u, K) every
    driver's posterior over types; ``log_likelihood`` the training mixture log-likelihood per trip;
    ``bic`` = −2 Σ log-likelihood + (K·d + K − 1) log n; ``n_iter`` EM iterations of the kept restart;
    ``dropped`` types removed for lack of mass."""

    theta: NDArray[np.float64]
    log_weights: NDArray[np.float64]
    responsibilities: NDArray[np.float64]
    log_likelihood: float
    bic: float
    n_iter: int
    converged: bool
    dropped: int

    @property
    def n_types(self) -> int:
        return int(self.theta.shape[0])

    @property
    def labels(self) -> NDArray[np.int64]:
        """(u,) every driver's most probable type."""
        return np.argmax(self.responsibilities, axis=1).astype(np.int64)


def driver_log_likelihoods(
    graph: TurnGraph, theta: NDArray[np.float64], trips: TripData, drivers: NDArray[np.int64], n_drivers: int
) -> NDArray[np.float64]:
    """(u, K): Σ_{i∈u} log P(ζ_i | o_i, g_i, θ_k) for every driver u and type k. ``drivers`` (n,) gives each
    trip's driver in 0..u−1; ``theta`` is (K, d)."""
    out = np.zeros((n_drivers, theta.shape[0]))
    for k in range(theta.shape[0]):
        np.add.at(out[:, k], drivers, trip_log_likelihoods(graph, theta[k], trips))
    return out


def type_posterior(
    log_likelihood: NDArray[np.float64], log_weights: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Every driver's posterior over types, r_uk ∝ π_k exp(L_uk) (u, K), and their log marginal likelihoods
    log Σ_k π_k exp(L_uk) (u,), from (u, K) log-likelihoods and (K,) log π."""
    joint = log_likelihood + log_weights[None, :]
    marginal = logsumexp(joint, axis=1)
    return np.exp(joint - marginal[:, None]), marginal


def initial_responsibilities(
    graph: TurnGraph,
    trips: TripData,
    drivers: NDArray[np.int64],
    n_drivers: int,
    k: int,
    population: NDArray[np.float64],
    rng: np.random.Generator,
    *,
    strength: float = 4.0,
) -> NDArray[np.float64]:
    """(u, K) hard assignments from k-means++ on every driver's own estimate: one Newton step from the
    population's θ (``newton_from_prior`` with the pooled Fisher information F, prior strength ``strength``
    trips), in F's metric — ‖F^½ (θ_u − θ_v)‖² is, per trip, twice the log-likelihood two drivers' weights
    are apart by, so directions the trips say little about do not drown the rest."""
    fisher = pooled_fisher(graph, trips, population)
    estimates = np.empty((n_drivers, graph.n_features))
    for u in range(n_drivers):
        own = trips.subset(np.nonzero(drivers == u)[0])
        estimates[u] = newton_from_prior(graph, own, population, strength, steps=1, fisher=fisher)
    values, vectors = np.linalg.eigh(0.5 * (fisher + fisher.T))
    root = vectors * np.sqrt(np.maximum(values, 0.0))  # F = root rootᵀ
    scaled = (estimates - estimates.mean(axis=0)) @ root
    seed = int(rng.integers(2**31 - 1))
    _, labels = kmeans2(scaled, k, minit="++", seed=seed)
    out = np.zeros((n_drivers, k))
    out[np.arange(n_drivers), labels] = 1.0
    return out


def _m_step(
    graph: TurnGraph,
    trips: TripData,
    drivers: NDArray[np.int64],
    responsibilities: NDArray[np.float64],
    fits: list[MaxEntIRL],
) -> NDArray[np.float64]:
    """(K, d) each type's weighted MaxEnt fit (warm-started from its previous θ)."""
    theta = np.empty((responsibilities.shape[1], graph.n_features))
    for k, model in enumerate(fits):
        weight = responsibilities[drivers, k] * trips.weights
        keep = np.nonzero(weight > MIN_WEIGHT)[0]
        own = dataclasses.replace(trips.subset(keep), weights=weight[keep])
        theta[k] = model.fit(graph, own).theta_
    return theta


def fit_types(
    graph: TurnGraph,
    trips: TripData,
    drivers: NDArray[np.int64],
    k: int,
    rng: np.random.Generator,
    *,
    population: NDArray[np.float64],
    prior: NDArray[np.float64] | None = None,
    l2: float = PRIOR_STRENGTH,
    restarts: int = 3,
    max_iter: int = 50,
    tol: float = 1e-4,
    fit_iter: int = 30,
    progress: Callable[[str], None] | None = None,
) -> TypeMixture:
    """K driver types by EM from ``restarts`` starts (k-means++ on the drivers' one-step estimates, each with
    its own seed); the start with the highest penalised log-likelihood is kept. ``drivers`` (n,) names each
    trip's driver 0..u−1; ``population`` (d,) the pooled fit, where the starts are estimated from;
    ``prior`` (d,) the mean of every type's Gaussian prior, of strength ``l2`` trips (default 0, as for the
    population's own fit: directions the trips cannot tell apart — on the synthetic city motorways are the
    roads faster than 80 km/h — stay near 0 instead of near the pooled θ's guess);
    stops when the log-likelihood per trip gains less than ``tol``. Types left with less than one driver's
    mass are dropped as they appear (``dropped``). ``progress`` is told each restart's iterations."""
    drivers = np.asarray(drivers, dtype=np.int64)
    n_drivers = int(drivers.max()) + 1
    if k < 1 or k > n_drivers:
        raise ValueError(f"k must be between 1 and the number of drivers ({n_drivers}), got {k}")
    n = float(trips.weights.sum())
    centre = np.zeros(graph.n_features) if prior is None else np.asarray(prior, dtype=np.float64)
    best: TypeMixture | None = None
    best_value = -math.inf
    say = progress or (lambda stage: None)
    for restart in range(max(restarts, 1)):
        say(f"{k} types, start {restart + 1}/{max(restarts, 1)}")
        responsibilities = (
            np.ones((n_drivers, 1))
            if k == 1
            else initial_responsibilities(graph, trips, drivers, n_drivers, k, population, rng)
        )
        responsibilities = responsibilities[:, responsibilities.sum(axis=0) >= 1.0 - 1e-9]
        dropped = k - responsibilities.shape[1]
        fits = [MaxEntIRL(l2=l2, prior=centre, max_iter=fit_iter, warm_start=True) for _ in range(k)]
        fits = fits[: responsibilities.shape[1]]
        previous, converged, iterations = -math.inf, False, 0
        theta = _m_step(graph, trips, drivers, responsibilities, fits)
        log_weights = np.log(responsibilities.mean(axis=0))
        value = -math.inf
        while iterations < max_iter:
            iterations += 1
            log_likelihood = driver_log_likelihoods(graph, theta, trips, drivers, n_drivers)
            responsibilities, marginal = type_posterior(log_likelihood, log_weights)
            penalty = 0.5 * l2 * float(((theta - centre) ** 2).sum())
            value = (float(marginal.sum()) - penalty) / n
            say(f"{k} types, start {restart + 1}: iteration {iterations}, log-likelihood per trip {value:.3f}")
            mass = responsibilities.sum(axis=0)
            alive = mass >= 1.0
            if not alive.all():  # a type no driver holds: drop it and carry on with the rest
                dropped += int((~alive).sum())
                theta, responsibilities = theta[alive], responsibilities[:, alive]
                responsibilities /= responsibilities.sum(axis=1, keepdims=True)
                fits = [fit for fit, keep in zip(fits, alive, strict=True) if keep]
                previous = -math.inf
            elif value - previous < tol:
                converged = True
                break
            else:
                previous = value
            log_weights = np.log(responsibilities.mean(axis=0))
            theta = _m_step(graph, trips, drivers, responsibilities, fits)
        types = theta.shape[0]
        total = float(marginal.sum())
        found = TypeMixture(
            theta=theta,
            log_weights=log_weights,
            responsibilities=responsibilities,
            log_likelihood=total / n,
            bic=-2.0 * total + (types * graph.n_features + types - 1) * math.log(n),
            n_iter=iterations,
            converged=converged,
            dropped=dropped,
        )
        if best is None or value > best_value:  # the penalised log-likelihood per trip
            best, best_value = found, value
        if k == 1:
            break
    assert best is not None
    return best


def choose_types(
    graph: TurnGraph,
    trips: TripData,
    drivers: NDArray[np.int64],
    ks: tuple[int, ...],
    rng: np.random.Generator,
    *,
    population: NDArray[np.float64],
    progress: Callable[[str], None] | None = None,
    **options: float,
) -> tuple[TypeMixture, dict[int, float]]:
    """The mixture with the lowest BIC among ``ks`` type counts (on a tie, the fewest types: a count whose
    extra types were dropped for lack of mass is the smaller mixture again), and every count's BIC."""
    fitted = {
        k: fit_types(graph, trips, drivers, k, rng, population=population, progress=progress, **options)  # type: ignore[arg-type]
        for k in ks
    }
    scores = {k: mixture.bic for k, mixture in fitted.items()}
    best = min(fitted, key=lambda k: (round(fitted[k].bic, 6), fitted[k].n_types))
    return fitted[best], scores


def fit_driver_types(
    graph: TurnGraph,
    trips: TripData,
    trip_drivers: Sequence[Hashable],
    k: int | str,
    rng: np.random.Generator,
    *,
    population: NDArray[np.float64],
    max_types: int = 5,
    progress: Callable[[str], None] | None = None,
) -> tuple[TypeMixture, dict[int, float], list[Hashable]]:
    """Types of the drivers named per trip (``trip_drivers`` (n,), any labels): ``k`` types (at most one per
    driver), or ``"auto"`` for the lowest BIC among 1 … ``max_types``. Returns the mixture (its rows of
    ``responsibilities`` in the order of the returned drivers, first appearance first) and the BIC of each K
    fitted."""
    names = list(dict.fromkeys(trip_drivers))
    index = {name: u for u, name in enumerate(names)}
    owner = np.array([index[name] for name in trip_drivers], dtype=np.int64)
    if k == "auto":
        ks = tuple(range(1, min(max_types, len(names)) + 1))
        mixture, bic = choose_types(graph, trips, owner, ks, rng, population=population, progress=progress)
    else:
        count = min(int(k), len(names))
        mixture = fit_types(graph, trips, owner, count, rng, population=population, progress=progress)
        bic = {count: mixture.bic}
    return mixture, bic, names
