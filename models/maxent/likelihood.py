"""Trip data and the MaxEnt path likelihood (seed Eq. 14): per-trip observed feature counts, the partition
solves each distinct origin→goal pair needs, expected counts, and log P(ζ | o, g) = θ·f̃ + δ̃ − log Z(o→g)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from models import kernels
from models.errors import DivergentRewardError, ProcabError
from models.maxent.graph import TurnGraph
from models.maxent.margin import (
    MARGIN,
    SAFETY,
    spectral_radius_bound,
)
from models.maxent.partition import HUGE, TINY, PartitionSolver
from models.threads import ForkSafePool

#: Trips per batch of triangular solves (wide enough to amortise, narrow enough to stay in cache).
BATCH = 32
_POOL = ForkSafePool(2, "procab-fit")


@dataclass(frozen=True, eq=False)
class TripData:
    """Trips reduced to what the likelihood needs: (n,) origins and goals, (n, d) feature counts f̃,
    (n,) sample weights, and (n, m) ``entries``: how often each trip enters each segment (sparse; what
    per-segment residuals are counted on)."""

    origins: NDArray[np.int64]
    goals: NDArray[np.int64]
    feature_counts: NDArray[np.float64]
    weights: NDArray[np.float64]
    entries: sp.csr_matrix

    def residual_counts(self, graph: TurnGraph) -> NDArray[np.float64]:
        """(n,) the per-segment residual reward each trip collects on ``graph`` (0 without residuals)."""
        if graph.segment_rewards is None:
            return np.zeros(self.n_trips)
        return np.asarray(self.entries @ graph.segment_rewards, dtype=np.float64)

    @property
    def n_trips(self) -> int:
        return int(self.origins.shape[0])

    @staticmethod
    def concat(parts: Sequence[TripData]) -> TripData:
        """The trips of several ``TripData`` on one graph, in order."""
        return TripData(
            np.concatenate([p.origins for p in parts]),
            np.concatenate([p.goals for p in parts]),
            np.concatenate([p.feature_counts for p in parts]),
            np.concatenate([p.weights for p in parts]),
            sp.vstack([p.entries for p in parts]).tocsr(),
        )

    def subset(self, index: NDArray[np.integer]) -> TripData:
        return TripData(
            self.origins[index], self.goals[index], self.feature_counts[index], self.weights[index], self.entries[index]
        )


def trip_data(
    graph: TurnGraph, paths: Sequence[NDArray[np.integer]], sample_weight: NDArray[np.float64] | None = None
) -> TripData:
    """Reduce segment paths (each ≥ 1 segment, consecutive segments joined by turns) to ``TripData``."""
    if len(paths) == 0:
        raise ValueError("no trips to learn from")
    origins = np.empty(len(paths), dtype=np.int64)
    goals = np.empty(len(paths), dtype=np.int64)
    counts = np.zeros((len(paths), graph.n_features))
    values = graph.features.values
    for i, path in enumerate(paths):
        path = np.asarray(path, dtype=np.int64)
        try:
            turns = graph.network.path_turns(path)
        except ProcabError as exc:
            raise ValueError(f"trip {i}: {exc}") from None
        origins[i] = path[0]
        goals[i] = path[-1]
        counts[i] = values[turns].sum(axis=0)
    rows = np.repeat(np.arange(len(paths)), [max(len(p) - 1, 0) for p in paths])
    columns = np.concatenate([np.asarray(p[1:], dtype=np.int64) for p in paths])
    entries = sp.csr_matrix(
        (np.ones(rows.shape[0]), (rows, columns)), shape=(len(paths), graph.network.n_segments), dtype=np.float64
    )
    weights = np.ones(len(paths)) if sample_weight is None else np.asarray(sample_weight, dtype=np.float64)
    if weights.shape != (len(paths),) or np.any(weights < 0) or not np.isfinite(weights).all():
        raise ValueError("sample_weight must be one finite, non-negative number per trip")
    return TripData(origins, goals, counts, weights, entries)


@dataclass(frozen=True)
class TripPairs:
    """The distinct (origin, goal) pairs of some trips, in batches: what every per-trip statistic depends on.

    ``origins``/``goals`` (p,) the pairs, sorted origin-major (so that a batch's pairs share origins, and so
    their forward solves); ``pair_of`` (n,) each trip's pair; ``batches``: slices of at most ``BATCH`` pairs."""

    origins: NDArray[np.int64]
    goals: NDArray[np.int64]
    pair_of: NDArray[np.int64]

    @staticmethod
    def of(trips: TripData, n_segments: int) -> TripPairs:
        keys = trips.origins.astype(np.int64) * n_segments + trips.goals
        unique, pair_of = np.unique(keys, return_inverse=True)
        return TripPairs(unique // n_segments, unique % n_segments, pair_of.reshape(-1))

    @property
    def n_pairs(self) -> int:
        return int(self.origins.shape[0])

    @property
    def batches(self) -> list[slice]:
        return [slice(start, min(start + BATCH, self.n_pairs)) for start in range(0, self.n_pairs, BATCH)]

    def weights(self, trips: TripData) -> NDArray[np.float64]:
        """(p,) the summed sample weights of each pair's trips."""
        return np.bincount(self.pair_of, weights=trips.weights, minlength=self.n_pairs).astype(np.float64)


def pair_solves(
    solver: PartitionSolver, origins: NDArray[np.int64], goals: NDArray[np.int64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(m, p) Z(o_c→·) and (m, p) Z(·→g_c) for pairs c: one transposed solve per distinct origin and one plain
    solve per distinct goal (many right-hand sides at once), gathered per pair."""
    m = solver.n_segments
    firsts, first_of = np.unique(origins, return_inverse=True)
    lasts, last_of = np.unique(goals, return_inverse=True)
    unit = np.zeros((m, firsts.shape[0]))
    unit[firsts, np.arange(firsts.shape[0])] = 1.0
    forward = solver.solve(unit, transpose=True)[:, first_of.reshape(-1)]
    unit = np.zeros((m, lasts.shape[0]))
    unit[lasts, np.arange(lasts.shape[0])] = 1.0
    backward = solver.solve(unit)[:, last_of.reshape(-1)]
    return forward, backward


def trip_statistics(
    graph: TurnGraph, solver: PartitionSolver, rewards: NDArray[np.float64], trips: TripData
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(n,) log Z(o_i→g_i) and (n, d) expected feature counts E_i[f] of every trip (seed Eq. 13–14).

    Both depend on a trip's (origin, goal) only: they are computed once per distinct pair (``TripPairs``), per
    batch of pairs from one solve per distinct origin and one per distinct goal (``pair_solves``); the expected
    counts Σ_turns Z(o→s) e^r Z(t→g) f / Z(o→g) are summed in a compiled loop. Pairs whose vectors leave the
    range of doubles are redone in log space.
    """
    network = graph.network
    sources, targets = network.turn_sources, network.turn_targets
    turn_weight = np.exp(rewards)
    sparse = graph.sparse_features
    pairs = TripPairs.of(trips, network.n_segments)
    log_z = np.empty(pairs.n_pairs)
    expected = np.empty((pairs.n_pairs, graph.n_features))

    def process(batch: slice) -> None:  # fills its own rows of log_z and expected: batches run concurrently
        origins, goals = pairs.origins[batch], pairs.goals[batch]
        forward, backward = pair_solves(solver, origins, goals)
        z = forward[goals, np.arange(goals.shape[0])]
        fine = (z >= TINY) & (forward.max(axis=0) <= HUGE) & (backward.max(axis=0) <= HUGE)
        rows = np.arange(batch.start, batch.stop)
        if fine.any():
            counts = kernels.trip_expected_features(
                sources,
                targets,
                np.ascontiguousarray(forward[:, fine]),
                np.ascontiguousarray(backward[:, fine]),
                1.0 / z[fine],
                turn_weight,
                sparse,
                graph.n_features,
            )
            expected[rows[fine]] = counts.T
            log_z[rows[fine]] = np.log(z[fine])
        for c in np.nonzero(~fine)[0]:
            origin, goal = int(origins[c]), int(goals[c])
            log_from = solver.log_z_from(origin)
            log_to = solver.log_z_to(goal)
            log_z[rows[c]] = log_from[goal]
            flow = np.exp(log_from[sources] + rewards + log_to[targets] - log_from[goal])
            expected[rows[c]] = flow @ graph.features.values

    batches = pairs.batches
    if len(batches) > 1:
        list(_POOL.map(process, batches))  # numba kernels release the GIL: two cores work
    else:
        for batch in batches:
            process(batch)
    return log_z[pairs.pair_of], expected[pairs.pair_of]


def mean_log_likelihood(
    graph: TurnGraph, theta: NDArray[np.float64], trips: TripData
) -> tuple[float, NDArray[np.float64]]:
    """Weighted mean log-likelihood of the trips under θ and its gradient (d,) = mean (f̃ − E[f]).
    −∞ (with a zero gradient) when θ makes Z infinite."""
    value, residuals = likelihood_terms(graph, theta, trips)
    if residuals is None:
        return value, np.zeros(graph.n_features)
    return value, trips.weights @ residuals / trips.weights.sum()


def likelihood_terms(
    graph: TurnGraph, theta: NDArray[np.float64], trips: TripData
) -> tuple[float, NDArray[np.float64] | None]:
    """Mean log-likelihood and the (n, d) per-trip score vectors f̃_i − E_i[f] (None when Z diverges)."""
    rewards = graph.rewards(theta)
    try:
        solver = PartitionSolver(graph.ordering, rewards)
    except DivergentRewardError:
        return -math.inf, None
    log_z, expected = trip_statistics(graph, solver, rewards, trips)
    collected = trips.feature_counts @ theta + trips.residual_counts(graph)
    value = float((trips.weights * (collected - log_z)).sum() / trips.weights.sum())
    return value, trips.feature_counts - expected


def trip_log_likelihoods(
    graph: TurnGraph, theta: NDArray[np.float64], trips: TripData, *, solver: PartitionSolver | None = None
) -> NDArray[np.float64]:
    """(n,) log P(ζ_i | o_i, g_i, θ) of each trip. ``solver``: the factorisation at ``graph.rewards(θ)``, when
    the caller already holds one (a served weights row)."""
    rewards = graph.rewards(theta)
    solver = PartitionSolver(graph.ordering, rewards) if solver is None else solver
    log_z, _ = trip_statistics(graph, solver, rewards, trips)
    return trips.feature_counts @ theta + trips.residual_counts(graph) - log_z


#: How far inside the margin a starting point is put (in log row sum): room for the first Newton steps.
START_SLACK = 0.5


def margin_start(graph: TurnGraph, theta: NDArray[np.float64]) -> NDArray[np.float64]:
    """(d,) θ itself when its certified ρ(A) is below MARGIN, else θ with its per-decision ``constant``
    weight lowered until ρ(A) ≤ MARGIN·e^−START_SLACK: a starting point strictly inside the convergence margin
    (``models.maxent.margin``). Adding δ to the constant weight multiplies A, hence ρ(A), by e^δ: one shift does it."""
    theta = np.array(theta, dtype=np.float64)
    if "constant" not in graph.feature_names:
        raise ValueError("a margin start needs the 'constant' feature")
    bound = spectral_radius_bound(graph.network, graph.rewards(theta), ordering=graph.ordering)
    if bound >= MARGIN * (1.0 - 2.0 * SAFETY):  # at or outside the boundary: the barrier needs a strict inside
        theta[graph.feature_names.index("constant")] -= math.log(bound) - (math.log(MARGIN) - START_SLACK)
    return theta


def check_margin(graph: TurnGraph, theta: NDArray[np.float64]) -> None:
    """Raise ``DivergentRewardError`` unless θ has a certified ρ(exp(θ·f)) ≤ MARGIN, i.e. unless θ is in the
    family the fit produces: weights outside it are never served."""
    bound = spectral_radius_bound(graph.network, graph.rewards(theta), ordering=graph.ordering)
    if not bound <= MARGIN * (1.0 + 1e-9):
        raise DivergentRewardError(
            f"these weights have a spectral radius bound of {bound:.3g} > {MARGIN}: too close to divergence "
            "(weights are served only with the convergence margin; retrain them)"
        )
