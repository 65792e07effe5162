"""Per-segment reward residuals learned with θ: what the features do not say about a street.

Google's RHIP (Barnes et al., ICLR 2024) gains most of its route match over an ETA baseline from one learned
parameter per road segment on top of the features. Here every turn into segment t gets δ_t on top of θ·f:

    r_{s→t} = θ·f_{s→t} + δ_t,   δ ~ N(0, I / strength)  (strength in trips, like the L2 prior on θ),

and δ is learned from the population's trips (groups and users share it; their θ is fitted on top). For fixed
θ the penalised log-likelihood is concave in δ with gradient (observed − expected entries of each segment)
− strength·δ (seed Eq. 14 with one indicator feature per segment); the expected entries are the path density
Z(o→t) Z(t→g) / Z(o→g) (Eq. 13) summed over trips. ``fit_segment_rewards`` takes diagonal Newton steps —
curvature ≈ expected entries + strength, an upper bound on the diagonal of the Fisher information, so steps
are conservative — with a backtracking line search that, like the θ fit, rejects any δ outside the
convergence margin and adds its barrier (``models.maxent.margin.segment_margin_barrier``). ``fit_with_residuals``
alternates θ and δ (both concave subproblems of one concave problem).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from models.errors import DivergentRewardError
from models.maxent.graph import TurnGraph
from models.maxent.learning import MaxEntIRL, TripData, TripPairs, pair_solves
from models.maxent.margin import SAFETY, PerronStarts, certify_shift, segment_margin_barrier
from models.maxent.partition import HUGE, TINY, PartitionSolver

#: Prior precision of every residual, in trips (chosen on held-out Porto route match; docs/benchmarks.md).
RESIDUAL_STRENGTH = 2.0


def entry_statistics(
    graph: TurnGraph, solver: PartitionSolver, trips: TripData
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(n,) log Z(o_i→g_i) and (m,) Σ_i w_i E_i[entries of each segment] (the weighted path densities minus
    the origins' initial presence), once per distinct (origin, goal) pair with the pair's summed weight
    (``TripPairs``, ``pair_solves``); pairs out of the range of doubles in log space."""
    m = graph.network.n_segments
    pairs = TripPairs.of(trips, m)
    pair_weights = pairs.weights(trips)
    log_z = np.empty(pairs.n_pairs)
    expected = np.zeros(m)
    for batch in pairs.batches:
        origins, goals, weights = pairs.origins[batch], pairs.goals[batch], pair_weights[batch]
        forward, backward = pair_solves(solver, origins, goals)
        z = forward[goals, np.arange(goals.shape[0])]
        fine = (z >= TINY) & (forward.max(axis=0) <= HUGE) & (backward.max(axis=0) <= HUGE)
        rows = np.arange(batch.start, batch.stop)
        if fine.any():
            expected += (forward[:, fine] * backward[:, fine]) @ (weights[fine] / z[fine])
            log_z[rows[fine]] = np.log(z[fine])
        for c in np.nonzero(~fine)[0]:
            log_from, log_to = solver.log_z_from(int(origins[c])), solver.log_z_to(int(goals[c]))
            log_z[rows[c]] = log_from[goals[c]]
            expected += weights[c] * np.exp(log_from + log_to - log_from[goals[c]])
    np.subtract.at(expected, trips.origins, trips.weights)
    return log_z[pairs.pair_of], expected


def _objective(
    graph: TurnGraph,
    theta: NDArray[np.float64],
    delta: NDArray[np.float64],
    trips: TripData,
    observed: NDArray[np.float64],
    l2: float,
    starts: PerronStarts,
    prior: NDArray[np.float64] | None = None,
) -> tuple[float, NDArray[np.float64], NDArray[np.float64]] | None:
    """Penalised mean log-likelihood in δ (θ fixed), its gradient (m,) and the diagonal curvature (m,), the
    Gaussian prior centred on ``prior`` (m,) (default 0); None outside the convergence margin."""
    rewards = graph.features.values @ theta + delta[graph.network.turn_targets]
    barrier = segment_margin_barrier(graph.ordering, graph.network, rewards, starts=starts)
    if barrier is None:
        return None
    try:
        solver = PartitionSolver(graph.ordering, rewards)
    except DivergentRewardError:
        return None
    log_z, expected = entry_statistics(graph, solver, trips)
    total = float(trips.weights.sum())
    collected = trips.feature_counts @ theta + trips.entries @ delta
    off = delta if prior is None else delta - prior
    value = float(trips.weights @ (collected - log_z)) / total - 0.5 * l2 * float(off @ off) + barrier[0]
    gradient = (observed - expected) / total - l2 * off + barrier[1]
    curvature = expected / total + l2
    return value, gradient, curvature


def fit_segment_rewards(
    graph: TurnGraph,
    trips: TripData,
    theta: NDArray[np.float64],
    *,
    start: NDArray[np.float64] | None = None,
    strength: float = RESIDUAL_STRENGTH,
    prior: NDArray[np.float64] | None = None,
    max_iter: int = 20,
    tol: float = 1e-5,
    progress: Callable[[int, float], None] | None = None,
) -> NDArray[np.float64]:
    """(m,) residuals δ maximising the penalised likelihood of ``trips`` for fixed θ (d,) on ``graph`` (whose
    own residuals, if any, are ignored), δ ~ N(``prior``, I/strength) (prior default 0: a driver's residuals
    are shrunk toward the population's), from ``start`` (default: the prior). Stops when the largest gradient
    entry is below ``tol`` (per trip), when an iteration gains less than 1e-7 of the objective, or after
    ``max_iter`` iterations; ``progress(iteration, objective)`` after each."""
    if strength <= 0:
        raise ValueError("the residuals' strength must be positive (they need a prior)")
    m = graph.network.n_segments
    if prior is not None:
        prior = np.asarray(prior, dtype=np.float64)
        if prior.shape != (m,):
            raise ValueError(f"prior must have shape ({m},)")
    if start is None:
        start = prior
    delta = np.zeros(m) if start is None else np.array(start, dtype=np.float64)
    total = float(trips.weights.sum())
    observed = np.asarray(trips.weights @ trips.entries, dtype=np.float64).ravel()
    l2 = strength / total
    starts: PerronStarts = {}  # this fit's Perron vectors, carried from one evaluation to the next
    current = _objective(graph, theta, delta, trips, observed, l2, starts, prior)
    if current is None:  # on the boundary (θ was fitted up to it): step inside, lowering every δ a little
        delta = delta + math.log(1.0 - 3.0 * SAFETY)
        current = _objective(graph, theta, delta, trips, observed, l2, starts, prior)
    if current is None:
        raise DivergentRewardError("the starting residuals are outside the convergence margin")
    value, gradient, curvature = current
    for iteration in range(1, max_iter + 1):
        if float(np.max(np.abs(gradient))) <= tol:
            break
        step = gradient / curvature
        length, accepted = 1.0, None
        for _ in range(20):
            trial = _objective(graph, theta, delta + length * step, trips, observed, l2, starts, prior)
            if trial is not None and trial[0] > value:
                accepted = trial
                break
            length *= 0.5
        if accepted is None:
            break
        delta = delta + length * step
        gain = accepted[0] - value
        value, gradient, curvature = accepted
        if progress is not None:
            progress(iteration, value)
        if gain <= 1e-7 * max(abs(value), 1.0):
            break
    # Certify the result with the patient bound: a δ shifted by c on every segment shifts every turn's reward
    # by c, so ρ scales by e^c.
    rewards = graph.features.values @ theta + delta[graph.network.turn_targets]
    return delta + certify_shift(graph.network, rewards, ordering=graph.ordering)


def fit_with_residuals(
    graph: TurnGraph,
    trips: TripData,
    *,
    l2: float = 1.0,
    strength: float = RESIDUAL_STRENGTH,
    rounds: int = 2,
    max_iter: int = 100,
    residual_iter: int = 12,
    theta: NDArray[np.float64] | None = None,
    progress: Callable[[str], None] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(θ (d,), δ (m,)) maximising the likelihood with both, by alternating: θ on the graph with the current δ
    (``MaxEntIRL``, warm-started), then δ for that θ. ``theta``: a θ already fitted without residuals, to
    start from. ``graph`` must carry no residuals of its own."""
    if graph.segment_rewards is not None:
        raise ValueError("fit residuals on a graph without residuals")
    say = progress or (lambda message: None)
    model = MaxEntIRL(l2=l2, max_iter=max_iter, warm_start=True)
    if theta is None:
        say("θ without residuals")
        model.fit(
            graph, trips, progress=lambda i, value: say(f"θ without residuals: iteration {i}, objective {value:.3f}")
        )
    else:
        model.theta_ = np.asarray(theta, dtype=np.float64)
    delta = np.zeros(graph.network.n_segments)
    for round_ in range(1, rounds + 1):
        say(f"round {round_}/{rounds}: per-segment residuals")

        def tell(iteration: int, value: float, round_: int = round_) -> None:
            say(f"round {round_}/{rounds}: residuals iteration {iteration}, objective {value:.3f}")

        delta = fit_segment_rewards(
            graph,
            trips,
            model.theta_,
            start=delta,
            strength=strength,
            max_iter=residual_iter,
            progress=tell,
        )
        say(f"round {round_}/{rounds}: θ on top of the residuals")

        def tell_theta(iteration: int, value: float, round_: int = round_) -> None:
            say(f"round {round_}/{rounds}: θ iteration {iteration}, objective {value:.3f}")

        model.fit(graph.with_segment_rewards(delta), trips, progress=tell_theta)
    if not math.isfinite(model.log_likelihood_):
        raise DivergentRewardError("the joint fit left the convergence margin")
    return model.theta_, delta
