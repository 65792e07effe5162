"""Hierarchical fits (user → group → population): θ of each member drawn toward its parent's with a shrinkage
strength chosen by held-out likelihood, by Newton steps from the parent (``newton_from_prior``), fanned out by a
``FitMany`` (serial, a thread pool, worker processes)."""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.errors import DivergentRewardError
from models.maxent.graph import TurnGraph
from models.maxent.learning import HALVINGS, MaxEntIRL, fisher_scoring, score_covariance
from models.maxent.likelihood import TripData, trip_log_likelihoods, trip_statistics
from models.maxent.margin import (
    MARGIN,
    SAFETY,
    Barrier,
    margin_barrier,
    within,
)
from models.maxent.partition import PartitionSolver

#: Shrinkage strengths (in trips) a member's θ may be drawn toward its parent's with: from a few trips' worth to
#: so many that the member's row is its parent's, so that where members do not differ the choice says so
MEMBER_STRENGTHS = (4.0, 16.0, 64.0, 256.0, 1024.0, 4096.0)
#: Members (drivers, groups) whose held-out trips choose each level's strength
STRENGTH_SAMPLE = 120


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
        result = fisher_scoring(graph, trips, prior, prior, l2 / n, 0.0, np.full(d, np.inf), steps, tol, None)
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
        result = fisher_scoring(graph, trips, theta, prior, l2 / n, 0.0, np.full(d, np.inf), steps - 1, tol, None)
        theta = np.array(result.x, dtype=np.float64)
    return np.asarray(theta, dtype=np.float64)


def pooled_fisher(graph: TurnGraph, trips: TripData, theta: NDArray[np.float64]) -> NDArray[np.float64]:
    """(d, d) the per-trip Fisher information of the MaxEnt model at θ, estimated from trips: the weighted
    covariance of their scores f̃_i − E_i[f] (``score_covariance``, as the fit's curvature)."""
    rewards = graph.rewards(theta)
    _, expected = trip_statistics(graph, PartitionSolver(graph.ordering, rewards), rewards, trips)
    return score_covariance(trips.feature_counts - expected, trips.weights / trips.weights.sum())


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


def _user_parents(
    graph: TurnGraph,
    trips: TripData,
    user_members: dict[Hashable, NDArray[np.int64]],
    user_group: dict[Hashable, Hashable],
    groups_theta: dict[Hashable, NDArray[np.float64]],
    user_parents: Parents | None,
    user_steps: int | None,
    say: Callable[[str, float], None],
) -> tuple[
    dict[Hashable, NDArray[np.float64]],
    dict[tuple[str, Hashable], NDArray[np.float64] | None],
    dict[Hashable, tuple[str, Hashable]],
]:
    """Each user's prior θ — their group's, or the parent ``user_parents`` names (keys kept apart from groups')
    — the Fisher information of each parent's members' trips (when user fits are Newton steps), and each user's
    parent."""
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
    return user_priors, by_parent, parent_of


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

    def level(
        name: str,
        members: Mapping[Hashable, NDArray[np.int64]],
        priors: Mapping[Hashable, NDArray[np.float64]],
        steps: int | None,
        fishers: Mapping[Hashable, NDArray[np.float64] | None],
        at: tuple[float, float],
    ) -> tuple[dict[Hashable, NDArray[np.float64]], float, dict[float, float]]:
        """One level below the population: its shrinkage chosen on held-out trips, then its members fitted."""
        say(f"{name}: choosing shrinkage over {len(members)} {name}", at[0])
        strength, scores = choose_strength(
            graph, fits, trips, members, priors, strengths, holdout, rng, max_iter, strength_sample, steps, fishers
        )
        say(f"{name}: fitting {len(members)} {name}", at[1])
        return fit_members(fits, trips, members, priors, strength, max_iter, steps, fishers), strength, scores

    group_members = {g: np.nonzero(groups_arr == g)[0] for g in dict.fromkeys(groups_arr.tolist())}
    group_priors = {g: population for g in group_members}
    group_scores: dict[float, float] = {}
    if len(group_members) == 1:  # a lone group holds every trip: its weights are the population's
        (lone,) = group_members
        groups_theta, group_strength = {lone: population}, float(max(strengths))
    else:
        population_fisher = pooled_fisher(graph, trips, population) if group_steps is not None else None
        group_fishers = {g: population_fisher for g in group_members}
        fitted = level("groups", group_members, group_priors, group_steps, group_fishers, (0.2, 0.3))
        groups_theta, group_strength, group_scores = fitted

    user_members = {u: np.nonzero(users_arr == u)[0] for u in dict.fromkeys(users_arr.tolist())}
    user_group = {u: groups_arr[index[0]] for u, index in user_members.items()}
    user_priors, by_parent, parent_of = _user_parents(
        graph, trips, user_members, user_group, groups_theta, user_parents, user_steps, say
    )
    user_fishers = {u: by_parent.get(parent_of[u]) for u in user_members}
    users_theta, user_strength, user_scores = level(
        "users", user_members, user_priors, user_steps, user_fishers, (0.4, 0.6)
    )
    say("fitted", 1.0)
    return HierarchicalWeights(
        population=population,
        groups=groups_theta,
        users=users_theta,
        group_strength=group_strength,
        user_strength=user_strength,
        held_out={"group": group_scores, "user": user_scores},
    )
