"""Learning reward weights θ from observed trips: maximum likelihood in the MaxEnt path model.

For trips ζ_i from o_i to g_i the log-likelihood is Σ_i [θ·f̃_i + δ̃_i − log Z(o_i→g_i)] (δ̃: the
per-segment residuals the path collects when the graph carries them, ``models.maxent.residuals``), concave in θ,
with gradient f̃ − E[f] (seed Eq. 14: observed minus expected feature counts). ``MaxEntIRL`` maximises it
under a Gaussian prior (L2 toward ``prior``, in units of trips: strength λ counts as λ trips' worth of
evidence), optional L1 and an optional all-prices constraint, inside the convergence margin (certified
ρ(A) ≤ ``models.maxent.margin.MARGIN``, with a log barrier), by proximal Newton steps with the empirical Fisher
information (or L-BFGS for small samples). ``fit_hierarchical`` learns a population θ, group θs
shrunk toward it and user θs shrunk toward their group, with the shrinkage strengths chosen by held-out
likelihood.
"""

from __future__ import annotations

import hashlib
import math
import os
import threading
from collections.abc import Callable, Hashable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from models import kernels
from models.errors import DivergentRewardError, ProcabError
from models.maxent.graph import TurnGraph
from models.maxent.margin import (
    MARGIN,
    SAFETY,
    Barrier,
    PerronStarts,
    certify_shift,
    margin_barrier,
    spectral_radius_bound,
    within,
)
from models.maxent.optimize import MinimizeResult, minimize_lbfgs
from models.maxent.partition import HUGE, TINY, PartitionSolver

#: Shrinkage strengths (in trips) a member's θ may be drawn toward its parent's with: from a few trips' worth to
#: so many that the member's row is its parent's, so that where members do not differ the choice says so
MEMBER_STRENGTHS = (4.0, 16.0, 64.0, 256.0, 1024.0, 4096.0)
#: Members (drivers, groups) whose held-out trips choose each level's strength
STRENGTH_SAMPLE = 120

#: Trips per batch of triangular solves (wide enough to amortise, narrow enough to stay in cache).
BATCH = 32
_POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="procab-fit")


def _fresh_pool() -> None:
    """A forked child inherits the pool object but not its threads: give it a new one."""
    global _POOL
    _POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="procab-fit")


os.register_at_fork(after_in_child=_fresh_pool)


class NotFittedError(ProcabError):
    """The estimator has not been fitted."""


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
                *sparse,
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
    value, residuals = _likelihood_terms(graph, theta, trips)
    if residuals is None:
        return value, np.zeros(graph.n_features)
    return value, trips.weights @ residuals / trips.weights.sum()


def _likelihood_terms(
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


class MaxEntIRL:
    """Maximum-entropy inverse optimal control on a turn graph (scikit-learn style).

    Hyperparameters:
      ``l2``: strength of the Gaussian prior N(prior, I/l2), in trips (0 disables it);
      ``prior``: (d,) its mean (default 0) — the group's θ when fitting a user, and so on;
      ``l1``: L1 penalty on θ per trip (toward 0, for sparse weights);
      ``prices``: constrain every weight to be a price, θ ≤ 0 (every feature is ≥ 0);
      ``max_iter``, ``tol``: iteration budget and tolerance on the (per-trip) gradient;
      ``warm_start``: start from the previous ``theta_``;
      ``method``: ``"fisher"`` (Newton steps with the empirical Fisher information: few iterations when
      trips far outnumber features), ``"lbfgs"`` (better with few trips, where the prior dominates), or
      ``"auto"`` (Fisher from 4 trips per feature up, and whenever L1 is on).
    Learned: ``theta_``, ``n_iter_``, ``converged_``, ``log_likelihood_`` (training mean), ``feature_names_``.
    """

    theta_: NDArray[np.float64]
    n_iter_: int
    converged_: bool
    log_likelihood_: float
    feature_names_: tuple[str, ...]

    def __init__(
        self,
        *,
        l2: float = 1.0,
        prior: NDArray[np.float64] | None = None,
        l1: float = 0.0,
        prices: bool = False,
        max_iter: int = 200,
        tol: float = 1e-4,
        warm_start: bool = False,
        method: str = "auto",
    ) -> None:
        self.l2 = l2
        self.prior = prior
        self.l1 = l1
        self.prices = prices
        self.max_iter = max_iter
        self.tol = tol
        self.warm_start = warm_start
        self.method = method

    def fit(
        self,
        graph: TurnGraph,
        paths: Sequence[NDArray[np.integer]] | TripData,
        sample_weight: NDArray[np.float64] | None = None,
        *,
        progress: Callable[[int, float], None] | None = None,
    ) -> MaxEntIRL:
        """Fit θ to trips (segment paths, or prepared ``TripData``). ``progress(iteration, log_likelihood)``
        is called after each iteration with the penalised mean log-likelihood."""
        if self.l2 < 0 or self.l1 < 0:
            raise ValueError("l2 and l1 must be non-negative")
        trips = paths if isinstance(paths, TripData) else trip_data(graph, paths, sample_weight)
        d = graph.n_features
        prior = np.zeros(d) if self.prior is None else np.asarray(self.prior, dtype=np.float64)
        if prior.shape != (d,):
            raise ValueError(f"prior must have shape ({d},)")
        n = float(trips.weights.sum())
        if n <= 0:
            raise ValueError("the trips carry no weight")

        # With ``prices`` every weight is a price (θ ≤ 0 on features ≥ 0); either way the margin barrier keeps
        # every iterate inside the convergent family.
        upper = np.zeros(d) if self.prices else np.full(d, np.inf)
        start = self.theta_ if self.warm_start and hasattr(self, "theta_") else prior
        start = margin_start(graph, np.minimum(start, upper))
        method = self.method
        if method == "auto":  # the empirical Fisher needs many more trips than features to be a good Hessian
            method = "fisher" if trips.n_trips >= 4 * d or self.l1 > 0 else "lbfgs"
        if method == "fisher":
            result = _fisher_scoring(
                graph, trips, start, prior, self.l2 / n, self.l1 / n, upper, self.max_iter, self.tol, progress
            )
        elif method == "lbfgs":
            if self.l1 > 0:
                raise ValueError("L1 needs method='fisher' (proximal Newton)")
            l2 = self.l2 / n
            starts: PerronStarts = {}

            def loss(theta: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
                found = _penalised(graph, theta, trips, prior, l2, starts)
                if found is None:
                    return math.inf, np.zeros(d)
                _adopt(starts, found)
                return -found.value, -found.gradient

            result = minimize_lbfgs(
                loss,
                start,
                upper=upper,
                max_iter=self.max_iter,
                gtol=self.tol,
                callback=None if progress is None else (lambda i, theta, f: progress(i, -f)),
            )
        else:
            raise ValueError(f"method must be 'auto', 'fisher' or 'lbfgs', not {self.method!r}")
        # Every iterate was inside the margin (exactly, by factorisation); certify the result all the same, and
        # should it ever be outside, one shift of the per-decision constant (ρ scales by e^shift) fixes it.
        theta_out = np.array(result.x, dtype=np.float64)
        shift = certify_shift(graph.network, graph.rewards(theta_out), ordering=graph.ordering)
        if shift < 0.0:
            theta_out[graph.feature_names.index("constant")] += shift
        self.theta_ = theta_out
        self.n_iter_ = result.n_iter
        self.converged_ = result.converged
        self.log_likelihood_ = mean_log_likelihood(graph, self.theta_, trips)[0]
        self.feature_names_ = graph.feature_names
        return self

    def _check_fitted(self) -> NDArray[np.float64]:
        if not hasattr(self, "theta_"):
            raise NotFittedError("this MaxEntIRL is not fitted yet: call fit() first")
        return self.theta_

    def score(self, graph: TurnGraph, paths: Sequence[NDArray[np.integer]] | TripData) -> float:
        """Mean log-likelihood of trips under the fitted weights."""
        theta = self._check_fitted()
        trips = paths if isinstance(paths, TripData) else trip_data(graph, paths)
        return mean_log_likelihood(graph, theta, trips)[0]


#: A fit has converged when a full Newton step is predicted to gain less than this times its gradient
#: tolerance (in mean log-likelihood per trip; 1e-5 at the default tolerance): the barrier's Perron vectors are
#: iterated, so its value is not exact to much better.
NEWTON_GAIN = 0.1
#: Fraction to the boundary: a step keeps at least this share of the slack left before the margin (as
#: interior point methods do), so iterates approach the margin geometrically and never stick to it.
KEEP_ROOM = 0.1
#: A line search halves the step at most this many times; within this slack of the margin a failed one means
#: the optimum lies on the margin.
HALVINGS = 8
ON_MARGIN = 1e-3


class _Penalised(NamedTuple):
    """J(θ) at one θ with what a Newton step needs: the gradient (d,), per-trip scores (n, d), and the margin
    barrier (``models.maxent.margin.Barrier``: its curvature, ∇ log ρ, slack and Perron vectors)."""

    value: float
    gradient: NDArray[np.float64]
    residuals: NDArray[np.float64]
    barrier: Barrier


def _penalised(
    graph: TurnGraph,
    theta: NDArray[np.float64],
    trips: TripData,
    prior: NDArray[np.float64],
    l2: float,
    starts: PerronStarts | None = None,
) -> _Penalised | None:
    """Smooth part of the objective, J(θ) = mean log-likelihood − ½ l2 ‖θ − prior‖² + the margin barrier
    (``models.maxent.margin.margin_barrier``, its power iterations begun from ``starts``), and what a Newton step
    needs; None outside the margin (ρ(A) not below ``MARGIN``, exactly), so no such θ is ever accepted."""
    rewards = graph.rewards(theta)
    barrier = margin_barrier(graph.ordering, graph.network, graph.features.values, rewards, starts=starts)
    if barrier is None:
        return None
    value, residuals = _likelihood_terms(graph, theta, trips)
    if residuals is None or not math.isfinite(value):
        return None
    value += barrier.value - 0.5 * l2 * float(np.sum((theta - prior) ** 2))
    gradient = trips.weights @ residuals / trips.weights.sum() + barrier.gradient - l2 * (theta - prior)
    return _Penalised(value, gradient, residuals, barrier)


def _adopt(starts: PerronStarts, found: _Penalised) -> None:
    """Begin later evaluations' Perron iterations from an accepted θ's vectors (θ moves little per step)."""
    starts["right"], starts["left"] = found.barrier.found.right, found.barrier.found.left


def _score_covariance(scores: NDArray[np.float64], weights: NDArray[np.float64]) -> NDArray[np.float64]:
    """(d, d) the weighted covariance of per-trip scores (n, d), weights (n,) summing to 1: the empirical
    Fisher information, centred (at a fitted θ the mean score is ~0; far from it the raw second moment is
    dominated by the mean and shrinks every step)."""
    mean = weights @ scores
    return np.asarray((scores * weights[:, None]).T @ scores - np.outer(mean, mean), dtype=np.float64)


def _newton_step(
    gradient: NDArray[np.float64],
    curvature: NDArray[np.float64],
    theta: NDArray[np.float64],
    l1: float,
    upper: NDArray[np.float64],
    sweeps: int = 200,
) -> NDArray[np.float64]:
    """Δ minimising −gᵀΔ + ½ ΔᵀHΔ + l1 ‖θ + Δ‖₁ subject to θ + Δ ≤ upper, by coordinate descent with
    soft-thresholding (the proximal Newton subproblem; d is small, so this costs nothing)."""
    bounded = np.isfinite(upper).any()
    if l1 == 0.0 and not bounded:
        return np.asarray(np.linalg.solve(curvature, gradient), dtype=np.float64)
    d = theta.shape[0]
    step = np.zeros(d)
    diagonal = np.diag(curvature)
    for _ in range(sweeps):
        largest = 0.0
        for k in range(d):
            c = -gradient[k] + curvature[k] @ step - diagonal[k] * step[k]
            x = theta[k] - c / diagonal[k]
            x = np.sign(x) * max(abs(x) - l1 / diagonal[k], 0.0)
            x = min(x, upper[k])
            change = x - theta[k] - step[k]
            step[k] = x - theta[k]
            largest = max(largest, abs(change))
        if largest <= 1e-12 * (1.0 + float(np.max(np.abs(theta)))):
            break
    return step


def _projected_gradient(
    gradient: NDArray[np.float64], theta: NDArray[np.float64], upper: NDArray[np.float64]
) -> NDArray:
    """The gradient with the components that push a weight held at its upper bound set to 0."""
    return np.where((theta >= upper) & (gradient > 0.0), 0.0, gradient)


def _fisher_scoring(
    graph: TurnGraph,
    trips: TripData,
    theta: NDArray[np.float64],
    prior: NDArray[np.float64],
    l2: float,
    l1: float,
    upper: NDArray[np.float64],
    max_iter: int,
    tol: float,
    progress: Callable[[int, float], None] | None,
) -> MinimizeResult:
    """Maximise J(θ) − l1 ‖θ‖₁ by damped (proximal) Newton steps with the empirical Fisher information plus
    the margin barrier's curvature: H = Cov_i(s_i) − ∇²B + l2 I + λ I, s_i = f̃_i − E_i[f] (the scores'
    covariance, not their raw second moment, which far from the optimum is dominated by the mean score and
    shrinks every step). With d ≈ 30 features the d×d subproblem is free.

    Two safeguards make it converge in tens of iterations from a poor start: Levenberg damping λ (divided by 3
    after a full step, doubled after a shortened one), which keeps rarely seen features from swinging from
    one extreme to the other; and the margin as a linearised constraint — a step may use at most half the
    slack left before the margin (∇ log ρ · Δ ≤ slack / 2 to first order: an SQP correction along H⁻¹∇ log ρ),
    and a step that keeps less than ``KEEP_ROOM`` of the slack is "too far", so iterates slide along the
    margin instead of sticking to it. A backtracking line search treats a θ outside the margin
    as "too far" too; ``upper`` bounds are kept exactly, L1 zeros are exact.

    Converged when the projected gradient's max-norm (per trip) is at most ``tol`` (without L1), or when
    the model's predicted gain for the (margin-constrained) step is below ``NEWTON_GAIN`` × ``tol`` (round-off with L1),
    or an iteration gains less than that (or 1e-9 of the objective), or no step keeps inside a margin that is within
    ``ON_MARGIN`` (the constrained optimum)."""
    d = theta.shape[0]
    weights = trips.weights / trips.weights.sum()
    starts: PerronStarts = {}  # the current iterate's Perron vectors: every trial's iterations begin there
    current = _penalised(graph, theta, trips, prior, l2, starts)
    evaluations = 1
    if current is None:
        raise DivergentRewardError("the starting weights are outside the convergence margin")
    _adopt(starts, current)
    value = current.value - l1 * float(np.sum(np.abs(theta)))
    damping: float | None = None
    for iteration in range(1, max_iter + 1):
        gradient = current.gradient
        if l1 == 0.0 and float(np.max(np.abs(_projected_gradient(gradient, theta, upper)))) <= tol:
            return MinimizeResult(theta, -value, iteration - 1, evaluations, True, "projected gradient below tol")
        curvature = _score_covariance(current.residuals, weights) + current.barrier.curvature + (l2 + 1e-10) * np.eye(d)
        if damping is None:
            damping = 0.1 * float(np.trace(curvature)) / d
        damped = curvature + damping * np.eye(d)
        step = _newton_step(gradient, damped, theta, l1, upper)
        # The margin, linearised: log ρ(θ + Δ) ≈ log ρ(θ) + ∇ log ρ · Δ may use at most half the slack left.
        a = current.barrier.log_rho_gradient
        excess = float(a @ step) - 0.5 * current.barrier.slack
        if excess > 0.0:
            toward = np.linalg.solve(damped, a)
            step = np.minimum(theta + step - toward * excess / float(a @ toward), upper) - theta
        # Model decrease of the full objective: the line search asks for a share of it.
        decrease = float(gradient @ step) - l1 * (float(np.sum(np.abs(theta + step))) - float(np.sum(np.abs(theta))))
        if decrease <= (NEWTON_GAIN * tol if l1 == 0.0 else 1e-12 * max(abs(value), 1.0)):
            return MinimizeResult(theta, -value, iteration - 1, evaluations, True, "predicted gain below tolerance")
        accepted: tuple[NDArray[np.float64], float, _Penalised] | None = None
        length = 1.0
        for _ in range(HALVINGS):
            candidate = np.minimum(theta + length * step, upper)
            trial = _penalised(graph, candidate, trips, prior, l2, starts)
            evaluations += 1
            if trial is not None and trial.barrier.slack >= KEEP_ROOM * current.barrier.slack:
                trial_value = trial.value - l1 * float(np.sum(np.abs(candidate)))
                if math.isfinite(trial_value) and trial_value >= value + 1e-4 * length * decrease:
                    accepted = (candidate, trial_value, trial)
                    break
            length *= 0.5
        if accepted is None:
            # Against the margin, ρ is the largest of several nearly uncoupled cycles' roots, a kink the
            # Newton model does not see: no step along it stays inside. That is the constrained optimum.
            if current.barrier.slack <= ON_MARGIN:
                return MinimizeResult(theta, -value, iteration - 1, evaluations, True, "optimum on the margin")
            converged = decrease <= 1e-9 * max(abs(value), 1.0)
            return MinimizeResult(theta, -value, iteration - 1, evaluations, converged, "line search found no ascent")
        # While the model predicted the gain well, try twice the step (a cautious model far from the optimum).
        if length == 1.0 and accepted[1] - value >= 0.45 * decrease:
            for factor in (2.0, 4.0, 8.0, 16.0):
                candidate = np.minimum(theta + factor * step, upper)
                trial = _penalised(graph, candidate, trips, prior, l2, starts)
                evaluations += 1
                if trial is None or trial.barrier.slack < KEEP_ROOM * current.barrier.slack:
                    break
                trial_value = trial.value - l1 * float(np.sum(np.abs(candidate)))
                if not (math.isfinite(trial_value) and trial_value > accepted[1]):
                    break
                accepted = (candidate, trial_value, trial)
        improvement = accepted[1] - value
        damping = damping / 3.0 if length == 1.0 else damping * 2.0
        theta, value, current = accepted
        _adopt(starts, current)
        if progress is not None:
            progress(iteration, value)
        if improvement <= max(1e-9 * max(abs(value), 1.0), NEWTON_GAIN * tol if l1 == 0.0 else 0.0):
            return MinimizeResult(theta, -value, iteration, evaluations, True, "objective stopped improving")
    return MinimizeResult(theta, -value, max_iter, evaluations, False, "iteration budget spent")


# ---- hierarchical fit ---------------------------------------------------------------------------------


@dataclass
class HierarchicalWeights:
    """Population, group and user weights with the shrinkage strengths chosen for them."""

    population: NDArray[np.float64]
    groups: dict[Hashable, NDArray[np.float64]] = field(default_factory=dict)
    users: dict[Hashable, NDArray[np.float64]] = field(default_factory=dict)
    group_strength: float = 0.0
    user_strength: float = 0.0
    held_out: dict[str, dict[float, float]] = field(default_factory=dict)  # level -> strength -> mean loglik

    def theta_for(self, user: Hashable | None = None, group: Hashable | None = None) -> NDArray[np.float64]:
        """A user's weights; a user without trips gets the group's, an unknown group the population's."""
        if user is not None and user in self.users:
            return self.users[user]
        if group is not None and group in self.groups:
            return self.groups[group]
        return self.population

    def scope_of(self, user: Hashable | None = None, group: Hashable | None = None) -> str:
        """Which level ``theta_for`` answers from: 'user', 'group' or 'population'."""
        if user is not None and user in self.users:
            return "user"
        if group is not None and group in self.groups:
            return "group"
        return "population"


@dataclass(frozen=True)
class Parents:
    """Whom a level's members shrink toward instead of their group: ``of`` member → parent key, ``theta``
    parent key → (d,) θ (a driver's latent type, ``models.maxent.driver_types``)."""

    of: Mapping[Any, Hashable]
    theta: Mapping[Any, NDArray[np.float64]]


@dataclass(frozen=True, eq=False)
class FitTask:
    """One penalised fit: trips, the prior mean (d,) and its strength in trips. ``newton_steps``: instead of
    fitting to convergence, take that many Newton steps from the prior mean (``newton_from_prior``; a member
    of a group or a driver, whose prior is their parent's fitted θ)."""

    trips: TripData
    prior: NDArray[np.float64]
    l2: float
    max_iter: int = 100
    newton_steps: int | None = None
    #: (d, d) the parent's per-trip Fisher information at its θ (``pooled_fisher``): the curvature of the first
    #: Newton step, far better conditioned than a few trips' own scores
    fisher: NDArray[np.float64] | None = None

    def run(self, graph: TurnGraph) -> NDArray[np.float64]:
        """(d,) θ of this fit on ``graph`` (what an executor calls)."""
        return run_fit_task(graph, self)


#: Runs fit tasks, anywhere (this process, a process pool, a Dask cluster), returning θs in task order.
FitMany = Callable[[Sequence[FitTask]], list[NDArray[np.float64]]]


def run_fit_task(graph: TurnGraph, task: FitTask) -> NDArray[np.float64]:
    """(d,) θ of one fit task."""
    if task.newton_steps is not None:
        return newton_from_prior(graph, task.trips, task.prior, task.l2, steps=task.newton_steps, fisher=task.fisher)
    model = MaxEntIRL(l2=task.l2, prior=task.prior, max_iter=task.max_iter)
    return model.fit(graph, task.trips).theta_


@dataclass(frozen=True, eq=False)
class _Parent:
    """What every member of one parent shares: the factorisation at the parent's θ and its margin barrier."""

    rewards: NDArray[np.float64]
    solver: PartitionSolver
    barrier: Barrier


#: Parents seen by this process (a worker fits many members of a few parents), newest last.
_PARENTS: dict[tuple[int, bytes], _Parent] = {}
_PARENTS_KEPT = 8
_PARENTS_LOCK = threading.Lock()


def _parent(graph: TurnGraph, theta: NDArray[np.float64]) -> _Parent:
    """The cached parent state for θ on this graph, keyed by the turn rewards themselves (θ·f plus any
    per-segment residuals: two graphs may share an ordering and θ but not their residuals)."""
    rewards = graph.rewards(theta)
    key = (id(graph.ordering), hashlib.blake2b(rewards.tobytes(), digest_size=16).digest())
    with _PARENTS_LOCK:
        found = _PARENTS.get(key)
    if found is not None:
        return found
    barrier = margin_barrier(graph.ordering, graph.network, graph.features.values, rewards)
    if barrier is None:
        raise DivergentRewardError("the parent's weights are outside the convergence margin")
    found = _Parent(rewards, PartitionSolver(graph.ordering, rewards), barrier)
    with _PARENTS_LOCK:
        _PARENTS[key] = found
        while len(_PARENTS) > _PARENTS_KEPT:
            _PARENTS.pop(next(iter(_PARENTS)))
    return found


def newton_from_prior(
    graph: TurnGraph,
    trips: TripData,
    prior: NDArray[np.float64],
    l2: float,
    *,
    steps: int = 1,
    tol: float = 1e-4,
    fisher: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """(d,) θ of a member (a group, a driver) whose prior N(prior, I/l2) is centred on its parent's fitted θ:
    ``steps`` Newton steps on J(θ) = mean log-likelihood − ½ (l2/n) ‖θ − prior‖² + margin barrier, starting at
    the prior. The first step needs no factorisation of its own: at θ = prior the scores of the member's
    trips come from the parent's factorisation, which this process caches (``_parent``) for all its members,
    so a driver costs two sparse solves per trip plus one factorisation that certifies the margin (a step
    outside it is halved until it is inside, never accepted outside). Later steps are damped Newton
    iterations of ``MaxEntIRL``'s solver. The first step's curvature is ``fisher`` (d, d), the parent's
    per-trip Fisher information (``pooled_fisher``); a driver's own few scores are no estimate of it (a step
    with them overshoots), so without ``fisher`` every step is a damped, line-searched iteration.

    On planted drivers (6 trips, strength 16) one step gains ~80 % of what the converged fit gains over the
    prior, three steps ~98 % (``tests/models/test_learning.py``)."""
    if steps < 1:
        raise ValueError("take at least one Newton step")
    d = graph.n_features
    prior = np.asarray(prior, dtype=np.float64)
    n = float(trips.weights.sum())
    if n <= 0:
        raise ValueError("the trips carry no weight")
    if fisher is None:  # no curvature worth a step without a line search: damped Newton iterations instead
        result = _fisher_scoring(graph, trips, prior, prior, l2 / n, 0.0, np.full(d, np.inf), steps, tol, None)
        return np.array(result.x, dtype=np.float64)
    parent = _parent(graph, prior)
    _, expected = trip_statistics(graph, parent.solver, parent.rewards, trips)
    gradient = (trips.weights / n) @ (trips.feature_counts - expected) + parent.barrier.gradient
    curvature = np.array(fisher, dtype=np.float64) + parent.barrier.curvature + (l2 / n + 1e-10) * np.eye(d)
    step = np.linalg.solve(curvature, gradient)
    # The margin, linearised (as in the fit): use at most half the slack, then certify exactly.
    a = parent.barrier.log_rho_gradient
    excess = float(a @ step) - 0.5 * parent.barrier.slack
    if excess > 0.0:
        toward = np.linalg.solve(curvature, a)
        step = step - toward * excess / float(a @ toward)
    theta = prior
    for _ in range(HALVINGS + 12):
        candidate = prior + step
        if within(graph.ordering, graph.rewards(candidate), MARGIN * (1.0 - SAFETY)):
            theta = candidate
            break
        step = 0.5 * step
    if steps > 1:
        result = _fisher_scoring(graph, trips, theta, prior, l2 / n, 0.0, np.full(d, np.inf), steps - 1, tol, None)
        theta = np.array(result.x, dtype=np.float64)
    return np.asarray(theta, dtype=np.float64)


def pooled_fisher(graph: TurnGraph, trips: TripData, theta: NDArray[np.float64]) -> NDArray[np.float64]:
    """(d, d) the per-trip Fisher information of the MaxEnt model at θ, estimated from trips: the weighted
    covariance of their scores f̃_i − E_i[f] (``_score_covariance``, as the fit's curvature)."""
    rewards = graph.rewards(theta)
    _, expected = trip_statistics(graph, PartitionSolver(graph.ordering, rewards), rewards, trips)
    return _score_covariance(trips.feature_counts - expected, trips.weights / trips.weights.sum())


def serial_fits(graph: TurnGraph) -> FitMany:
    """Fit tasks one after another in this process."""
    return lambda tasks: [run_fit_task(graph, task) for task in tasks]


def _split(index: NDArray[np.int64], holdout: float, rng: np.random.Generator) -> tuple[NDArray, NDArray]:
    """Train/held-out split of one member's trips; members with one trip keep it for training."""
    if index.shape[0] < 2:
        return index, index[:0]
    shuffled = rng.permutation(index)
    n_out = max(1, round(holdout * index.shape[0]))
    return shuffled[n_out:], shuffled[:n_out]


def fit_members(
    fit_many: FitMany,
    trips: TripData,
    members: Mapping[Hashable, NDArray[np.int64]],
    priors: Mapping[Hashable, NDArray[np.float64]],
    strength: float,
    max_iter: int,
    steps: int | None,
    fishers: Mapping[Hashable, NDArray[np.float64] | None],
) -> dict[Hashable, NDArray[np.float64]]:
    """(d,) θ of every member with trips (``members``: member → trip indices), each shrunk toward its
    ``priors`` entry with ``strength``, as ``FitTask``s through ``fit_many``."""
    keys = [key for key, index in members.items() if index.shape[0]]
    tasks = [
        FitTask(trips.subset(members[key]), priors[key], strength, max_iter, steps, fishers.get(key)) for key in keys
    ]
    return dict(zip(keys, fit_many(tasks), strict=True))


def choose_strength(
    graph: TurnGraph,
    fit_many: FitMany,
    trips: TripData,
    members: Mapping[Hashable, NDArray[np.int64]],
    priors: Mapping[Hashable, NDArray[np.float64]],
    strengths: Sequence[float],
    holdout: float,
    rng: np.random.Generator,
    max_iter: int,
    sample: int | None,
    steps: int | None,
    fishers: Mapping[Hashable, NDArray[np.float64] | None],
) -> tuple[float, dict[float, float]]:
    """The strength with the best held-out mean log-likelihood over members with ≥ 2 trips (at most
    ``sample`` of them, drawn at random: the choice is one number, and every candidate costs a fit per
    member)."""
    splits = {key: _split(index, holdout, rng) for key, index in members.items()}
    splits = {key: split for key, split in splits.items() if split[1].shape[0]}
    if sample is not None and len(splits) > sample:
        keys = list(splits)
        chosen = rng.choice(len(keys), size=sample, replace=False)
        splits = {keys[i]: splits[keys[i]] for i in sorted(chosen)}
    scores: dict[float, float] = {}
    if not splits:
        return float(strengths[len(strengths) // 2]), scores
    keys = list(splits)
    tasks = [
        FitTask(trips.subset(splits[key][0]), priors[key], float(strength), max_iter, steps, fishers.get(key))
        for strength in strengths
        for key in keys
    ]
    thetas = fit_many(tasks)
    count = sum(splits[key][1].shape[0] for key in keys)
    for k, strength in enumerate(strengths):
        total = 0.0
        for j, key in enumerate(keys):
            theta = thetas[k * len(keys) + j]
            total += float(trip_log_likelihoods(graph, theta, trips.subset(splits[key][1])).sum())
        scores[float(strength)] = total / count
    best = max(scores, key=lambda s: scores[s])
    return best, scores


def fit_hierarchical(
    graph: TurnGraph,
    trips: TripData,
    users: Sequence[Hashable],
    groups: Sequence[Hashable],
    *,
    strengths: Sequence[float] = MEMBER_STRENGTHS,
    holdout: float = 0.25,
    population_l2: float = 1.0,
    max_iter: int = 100,
    strength_sample: int | None = None,
    rng: np.random.Generator,
    fit_many: FitMany | None = None,
    progress: Callable[[str, float], None] | None = None,
    population: NDArray[np.float64] | None = None,
    group_steps: int | None = 2,
    user_steps: int | None = 1,
    user_parents: Parents | None = None,
) -> HierarchicalWeights:
    """Population θ ← all trips; group θ ← its trips, shrunk toward the population; user θ ← its trips,
    shrunk toward its group. Each level's strength (prior precision, in trips) is the one in ``strengths``
    with the best held-out likelihood on a ``holdout`` share of each member's trips (over at most
    ``strength_sample`` members); the final weights are then refitted on all trips. ``users[i]`` and
    ``groups[i]`` label trip i. Member fits go through ``fit_many`` (default: in this process);
    ``progress(stage, fraction done)`` is told as each level starts. ``population`` skips the population
    fit with θ already fitted on these trips. ``group_steps``/``user_steps``: member fits as that many Newton
    steps from the parent's θ (``newton_from_prior``; None: fitted to convergence). ``user_parents``: users it
    names shrink toward their parent's θ (their latent type's) instead of their group's, with the Fisher
    information of the parent's own members' trips."""
    say = progress or (lambda message, fraction: None)
    fits = fit_many or serial_fits(graph)
    users_arr = np.asarray(users, dtype=object)
    groups_arr = np.asarray(groups, dtype=object)
    if users_arr.shape != (trips.n_trips,) or groups_arr.shape != (trips.n_trips,):
        raise ValueError("users and groups need one label per trip")
    say(f"population: {trips.n_trips} trips", 0.0)
    if population is not None:
        population = np.asarray(population, dtype=np.float64)
        if population.shape != (graph.n_features,):
            raise ValueError(f"population must have shape ({graph.n_features},)")
    else:
        population = (
            MaxEntIRL(l2=population_l2, max_iter=max_iter)
            .fit(
                graph,
                trips,
                progress=lambda i, loglik: say(
                    f"population: {trips.n_trips} trips, iteration {i}, mean log-likelihood {loglik:.2f}",
                    0.2 * min(i / max_iter, 1.0),
                ),
            )
            .theta_
        )

    group_members = {g: np.nonzero(groups_arr == g)[0] for g in dict.fromkeys(groups_arr.tolist())}
    group_priors = {g: population for g in group_members}
    group_scores: dict[float, float] = {}
    if len(group_members) == 1:  # a lone group holds every trip: its weights are the population's
        (lone,) = group_members
        groups_theta, group_strength = {lone: population}, float(max(strengths))
    else:
        population_fisher = pooled_fisher(graph, trips, population) if group_steps is not None else None
        group_fishers = {g: population_fisher for g in group_members}
        say(f"groups: choosing shrinkage over {len(group_members)} groups", 0.2)
        group_strength, group_scores = choose_strength(
            graph, fits, trips, group_members, group_priors, strengths, holdout, rng, max_iter,
            strength_sample, group_steps, group_fishers,
        )  # fmt: skip
        say(f"groups: fitting {len(group_members)} groups", 0.3)
        groups_theta = fit_members(
            fits, trips, group_members, group_priors, group_strength, max_iter, group_steps, group_fishers
        )

    user_members = {u: np.nonzero(users_arr == u)[0] for u in dict.fromkeys(users_arr.tolist())}
    user_group = {u: groups_arr[index[0]] for u, index in user_members.items()}
    # Each user's parent: their group, or the parent ``user_parents`` names (keys kept apart from groups').
    parent_of: dict[Hashable, tuple[str, Hashable]] = {u: ("group", user_group[u]) for u in user_members}
    parent_theta: dict[tuple[str, Hashable], NDArray[np.float64]] = {("group", g): t for g, t in groups_theta.items()}
    if user_parents is not None:
        for u in user_members:
            if u in user_parents.of:
                parent_of[u] = ("parent", user_parents.of[u])
                parent_theta[parent_of[u]] = np.asarray(user_parents.theta[user_parents.of[u]], dtype=np.float64)
    user_priors = {u: parent_theta[parent_of[u]] for u in user_members}
    by_parent: dict[tuple[str, Hashable], NDArray[np.float64] | None] = {}
    if user_steps is not None:
        parents = sorted(set(parent_of.values()), key=str)
        say(f"users: the Fisher information of {len(parents)} parents", 0.4)
        for parent in parents:
            index = np.concatenate([user_members[u] for u in user_members if parent_of[u] == parent])
            by_parent[parent] = pooled_fisher(graph, trips.subset(index), parent_theta[parent])
    user_fishers = {u: by_parent.get(parent_of[u]) for u in user_members}
    say(f"users: choosing shrinkage over {len(user_members)} users", 0.4)
    user_strength, user_scores = choose_strength(
        graph, fits, trips, user_members, user_priors, strengths, holdout, rng, max_iter,
        strength_sample, user_steps, user_fishers,
    )  # fmt: skip
    say(f"users: fitting {len(user_members)} users", 0.6)
    users_theta = fit_members(fits, trips, user_members, user_priors, user_strength, max_iter, user_steps, user_fishers)
    say("fitted", 1.0)
    return HierarchicalWeights(
        population=population,
        groups=groups_theta,
        users=users_theta,
        group_strength=group_strength,
        user_strength=user_strength,
        held_out={"group": group_scores, "user": user_scores},
    )
