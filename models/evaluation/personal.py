"""Is there a per-driver signal? Held-out likelihood of each driver's later trips under the population's model
and under models of the driver's own, compared driver by driver.

A per-driver model can only pay where drivers differ in a way their own trips reveal. Before any lever is
built on it, this asks the data: for every driver with enough trips, fit on the driver's earlier trips

- their own θ shrunk toward the population's at several strengths (N(θ_pop, I/s), s in trips; s = 0 is no
  shrinkage at all, the margin barrier keeping it finite), fitted to convergence on top of the population's
  per-segment residuals;
- their own per-segment residuals ("favourite streets"; RHIP's per-edge parameters, per driver), δ_u ~
  N(δ_pop, I/s) with the population's θ (``models.maxent.residuals.fit_segment_rewards`` with a prior);
- and, beside them, candidates fitted on everyone's trips that the same pairing scores on the same trips (a θ
  per departure time band, ``models.maxent.context``): the levers' table;

and score log P(ζ | o, g) (seed Eq. 5–6) of the driver's later trips under each. The paired difference to the
population, summed over a driver's held-out trips and divided by all held-out trips, is the gain per trip; its
95 % interval comes from resampling whole drivers (a cluster bootstrap: a driver's trips are not independent).
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from models.evaluation.scores import planned_route_matches
from models.maxent.graph import TurnGraph
from models.maxent.learning import MaxEntIRL, TripData, trip_log_likelihoods
from models.maxent.residuals import fit_segment_rewards
from models.network.planning import RoutePlanner

#: shrinkage strengths of a driver's own θ, in trips (0: none); wide enough that the best is interior or an end
THETA_STRENGTHS = (0.0, 1.0, 4.0, 16.0, 64.0, 256.0)
#: prior strengths of a driver's own per-segment residuals around the population's, in trips
RESIDUAL_STRENGTHS = (0.5, 2.0, 8.0, 32.0)
#: iterations of a driver's residual fit (diagonal Newton steps)
RESIDUAL_ITER = 10
POPULATION = "population"


def model_names(
    theta_strengths: Sequence[float], residual_strengths: Sequence[float], context: Sequence[str] = ()
) -> list[str]:
    """The rows of a ``DriverSignalTask``'s result, in order: the population first, ``context`` last."""
    names = [POPULATION]
    names += ["own θ, no shrinkage" if s == 0 else f"own θ, strength {s:g}" for s in theta_strengths]
    names += [f"own residuals, strength {s:g}" for s in residual_strengths]
    return names + list(context)


@dataclass(frozen=True)
class DriverScores:
    """One driver's held-out trips under every candidate, rows as ``model_names``: (k, n_test) log P(ζ | o, g)
    and (k, n_test) the route match of the candidate's MAP route (seed Table 2)."""

    log_likelihood: NDArray[np.float64]
    route_match: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class DriverSignalTask:
    """One driver: fit every candidate on ``train``, score ``test`` (a ``GraphTask`` for any executor).

    ``graph`` (given to ``run``) carries the population's per-segment residuals δ_pop; ``population`` is its θ
    (d,); ``test_paths`` are the held-out trips' segment paths (``test`` is their ``TripData``). ``context``:
    candidates fitted elsewhere, each a name and the θ (d,) it gives each test trip (time of day: the θ of the
    trip's departure band), scored last."""

    train: TripData
    test: TripData
    test_paths: tuple[NDArray[np.int64], ...]
    population: NDArray[np.float64]
    theta_strengths: tuple[float, ...] = THETA_STRENGTHS
    residual_strengths: tuple[float, ...] = RESIDUAL_STRENGTHS
    max_iter: int = 100
    context: tuple[tuple[str, tuple[NDArray[np.float64], ...]], ...] = ()

    def run(self, graph: TurnGraph) -> DriverScores:
        population = np.asarray(self.population, dtype=np.float64)
        candidates: list[tuple[TurnGraph, NDArray[np.float64]]] = [(graph, population)]
        for strength in self.theta_strengths:
            model = MaxEntIRL(l2=strength, prior=population, max_iter=self.max_iter).fit(graph, self.train)
            candidates.append((graph, model.theta_))
        base = graph.segment_rewards if graph.segment_rewards is not None else np.zeros(graph.network.n_segments)
        for strength in self.residual_strengths:
            own = fit_segment_rewards(
                graph, self.train, population, strength=strength, prior=base, max_iter=RESIDUAL_ITER
            )
            candidates.append((graph.with_segment_rewards(own), population))
        rows = [self._score(g, theta, np.arange(self.test.n_trips)) for g, theta in candidates]
        for _, thetas in self.context:
            log_likelihood, match = np.empty(self.test.n_trips), np.empty(self.test.n_trips)
            keys = [np.asarray(theta, dtype=np.float64).tobytes() for theta in thetas]
            for key in dict.fromkeys(keys):  # the trips of one θ (one band) at once
                index = np.array([i for i, k in enumerate(keys) if k == key], dtype=np.int64)
                log_likelihood[index], match[index] = self._score(graph, np.frombuffer(key), index)
            rows.append((log_likelihood, match))
        return DriverScores(np.vstack([r[0] for r in rows]), np.vstack([r[1] for r in rows]))

    def _score(
        self, graph: TurnGraph, theta: NDArray[np.float64], index: NDArray[np.int64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(len(index),) log-likelihoods and route matches of the test trips ``index`` under θ on ``graph``."""
        log_likelihood = trip_log_likelihoods(graph, theta, self.test.subset(index))
        planner = RoutePlanner(graph.network, -graph.rewards(theta), landmarks=0)
        return log_likelihood, planned_route_matches(planner, [self.test_paths[i] for i in index])


@dataclass(frozen=True)
class PairedGain:
    """A candidate against the population over drivers: the mean gain in held-out log-likelihood per trip
    (nats; > 0: the candidate explains the later trips better), its 95 % cluster-bootstrap interval, and how
    many drivers it wins or loses (per-trip mean better or worse by more than 1e-6 nats)."""

    model: str
    drivers: int
    trips: int
    per_trip: float
    low: float
    high: float
    wins: int
    losses: int

    @property
    def significant(self) -> bool:
        """The interval excludes 0."""
        return self.low > 0.0 or self.high < 0.0


def paired_gain(
    model: str,
    gains: NDArray[np.float64],
    counts: NDArray[np.int64],
    rng: np.random.Generator,
    *,
    resamples: int = 4000,
) -> PairedGain:
    """``gains`` (J,): each driver's summed held-out log-likelihood difference (candidate − population) over
    their ``counts`` (J,) held-out trips. Gain per trip Σ gains / Σ counts, interval from ``resamples`` draws
    of J drivers with replacement (percentiles 2.5 and 97.5)."""
    gains = np.asarray(gains, dtype=np.float64)
    counts = np.asarray(counts, dtype=np.float64)
    if gains.shape != counts.shape or gains.ndim != 1 or gains.shape[0] == 0:
        raise ValueError("gains and counts need one entry per driver, and at least one driver")
    if np.any(counts <= 0):
        raise ValueError("every driver needs at least one held-out trip")
    draws = rng.integers(0, gains.shape[0], size=(resamples, gains.shape[0]))
    boot = gains[draws].sum(axis=1) / counts[draws].sum(axis=1)
    low, high = np.percentile(boot, [2.5, 97.5])
    per_driver = gains / counts
    return PairedGain(
        model,
        int(gains.shape[0]),
        int(counts.sum()),
        float(gains.sum() / counts.sum()),
        float(low),
        float(high),
        int((per_driver > 1e-6).sum()),
        int((per_driver < -1e-6).sum()),
    )


@dataclass(frozen=True)
class CandidateSummary:
    """One candidate over every driver: its paired gains against the population in held-out log-likelihood
    (nats per trip) and route match (share of the driven path, per trip), and its own route match and share
    of trips matched ≥ 90 % (the population's row has zero gains)."""

    model: str
    log_likelihood: PairedGain
    route_match: PairedGain
    mean_log_likelihood: float
    mean_route_match: float
    share_90: float


@dataclass(frozen=True)
class DriverSignal:
    """Every candidate's ``CandidateSummary`` (the population first) and, per band of training trips per
    driver, the gain in log-likelihood of the candidate best over all drivers."""

    candidates: list[CandidateSummary]
    by_trips: list[dict[str, object]]
    users: list[Hashable]

    @property
    def best(self) -> CandidateSummary:
        """The candidate (not the population) with the largest gain in log-likelihood."""
        return max(self.candidates[1:], key=lambda c: c.log_likelihood.per_trip)

    @property
    def found(self) -> bool:
        """Some candidate explains the drivers' later trips better than the population, its interval above 0."""
        return any(c.log_likelihood.low > 0.0 for c in self.candidates[1:])


def summarise_signal(
    users: Sequence[Hashable],
    train_counts: Sequence[int],
    scores: Sequence[DriverScores],
    names: Sequence[str],
    rng: np.random.Generator,
    *,
    bands: Sequence[tuple[int, int | None]] = ((5, 10), (10, 20), (20, 40), (40, None)),
) -> DriverSignal:
    """The paired comparison of ``DriverSignalTask`` results: driver j's ``scores`` (row 0 the population,
    rows named by ``names``), with their ``train_counts``; ``bands`` of training trips [lo, hi)."""
    if not scores:
        raise ValueError("no drivers to compare")
    ll = np.array([s.log_likelihood.sum(axis=1) for s in scores])  # (J, k)
    match = np.array([s.route_match.sum(axis=1) for s in scores])
    counts = np.array([s.log_likelihood.shape[1] for s in scores], dtype=np.int64)
    every_match = np.hstack([s.route_match for s in scores])  # (k, Σ n_j)
    total = counts.sum()
    candidates = [
        CandidateSummary(
            name,
            paired_gain(name, ll[:, k] - ll[:, 0], counts, rng),
            paired_gain(name, match[:, k] - match[:, 0], counts, rng),
            float(ll[:, k].sum() / total),
            float(every_match[k].mean()),
            float((every_match[k] >= 0.9).mean()),
        )
        for k, name in enumerate(names)
    ]
    best = 1 + int(np.argmax([c.log_likelihood.per_trip for c in candidates[1:]]))
    trained = np.asarray(train_counts)
    by_trips: list[dict[str, object]] = []
    for lo, hi in bands:
        inside = (trained >= lo) & (trained < (hi if hi is not None else np.iinfo(np.int64).max))
        if not inside.any():
            continue
        gain = paired_gain(names[best], ll[inside, best] - ll[inside, 0], counts[inside], rng)
        route = paired_gain(names[best], match[inside, best] - match[inside, 0], counts[inside], rng)
        by_trips.append(
            {
                "train_trips": f"{lo}–{hi - 1}" if hi is not None else f"{lo}+",
                "model": names[best],
                "drivers": gain.drivers,
                "trips": gain.trips,
                "log_likelihood": asdict(gain),
                "route_match": asdict(route),
            }
        )
    return DriverSignal(candidates, by_trips, list(users))
