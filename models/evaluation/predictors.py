"""The predict interface that procab's MaxEnt model and every baseline (``models.evaluation.baselines``) share, and the
MaxEnt predictors themselves (population weights, per-user shrinkage weights, fixed "oracle" weights).

A **route predictor** is fitted on labelled trips and then asked, per trip with a known origin and goal, for
a ``TripRoutes``: the predicted route, the log-probability of any path (NaN for models that are not
probabilistic), and scores of the turns out of a segment given the path so far (the highest is the predicted
turn). A **destination predictor** gives, per trip with a known origin, a ``TripDestinations`` that turns the
path so far into (m,) destination probabilities over segments. Fitting sees training trips only; the
evaluation (``models.evaluation.scores``) asks for test trips.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from models.maxent.attributes import fit_attributes
from models.maxent.destinations import (
    DestinationTracker,
    FittedDestinationPrior,
    PriorChoice,
    SegmentIndex,
    point_estimate,
)
from models.maxent.driver_types import TypeMixture, fit_driver_types
from models.maxent.graph import TurnGraph
from models.maxent.hierarchy import (
    MEMBER_STRENGTHS,
    STRENGTH_SAMPLE,
    FitMany,
    HierarchicalWeights,
    Parents,
    fit_hierarchical,
)
from models.maxent.inference import path_log_probability, turn_log_probabilities
from models.maxent.learning import MaxEntIRL, TripData, trip_data
from models.maxent.partition import PartitionSolver
from models.maxent.progress import EndingSoon, held_out_ending, pulled_guess
from models.maxent.residuals import fit_with_residuals
from models.network.planning import RoutePlanner


@dataclass(frozen=True, eq=False)
class LabelledTrips:
    """Trips to learn from: (n_i,) segment paths with each trip's user and group, and (n,) start times
    (epoch seconds, NaN unknown) where the data has them."""

    paths: Sequence[NDArray[np.int64]]
    users: Sequence[Hashable]
    groups: Sequence[Hashable]
    starts: Sequence[float] | None = None

    def __post_init__(self) -> None:
        if not len(self.paths) == len(self.users) == len(self.groups):
            raise ValueError("one user and one group per trip")
        if self.starts is not None and len(self.starts) != len(self.paths):
            raise ValueError("one start time per trip")

    def __len__(self) -> int:
        return len(self.paths)


class TripRoutes(Protocol):
    """One trip's route predictions (origin and goal fixed)."""

    def route(self) -> NDArray[np.int64]:
        """(n,) the predicted path, origin first and goal last."""
        ...

    def log_probability(self, path: NDArray[np.int64]) -> float:
        """log P(path | origin, goal); NaN when the model is not probabilistic."""
        ...

    def turn_scores(self, path: NDArray[np.int64], step: int) -> NDArray[np.float64]:
        """(j,) scores of the j turns out of ``path[step]`` (in the network's turn order) given
        ``path[: step + 1]``: higher is more likely."""
        ...


class RoutePredictor(Protocol):
    name: str
    #: whether ``log_probability`` means anything
    probabilistic: bool

    def fit(self, graph: TurnGraph, trips: LabelledTrips) -> None: ...

    def for_trip(self, origin: int, goal: int, user: Hashable, group: Hashable) -> TripRoutes: ...


class TripDestinations(Protocol):
    def posterior(self, path: NDArray[np.int64]) -> NDArray[np.float64]:
        """(m,) P(destination segment | the trip so far ``path``, which starts at the trip's origin)."""
        ...


class DestinationPredictor(Protocol):
    name: str

    def fit(self, graph: TurnGraph, trips: LabelledTrips) -> None: ...

    def for_trip(self, origin: int, user: Hashable, group: Hashable) -> TripDestinations: ...


# ---- MaxEnt ---------------------------------------------------------------------------------------------


class _SolverCache:
    """Partition solvers and MAP planners per weight vector (bounded: each holds a factorisation)."""

    def __init__(self, graph: TurnGraph, size: int = 8) -> None:
        self.graph = graph
        self.size = size
        self._entries: OrderedDict[bytes, tuple[NDArray[np.float64], PartitionSolver, RoutePlanner]] = OrderedDict()

    def get(self, theta: NDArray[np.float64]) -> tuple[NDArray[np.float64], PartitionSolver, RoutePlanner]:
        key = np.asarray(theta, dtype=np.float64).tobytes()
        if key in self._entries:
            self._entries.move_to_end(key)
            return self._entries[key]
        rewards = self.graph.rewards(theta)
        # No landmarks: one search per trip does not repay 2 × 12 one-to-all searches per weight vector.
        entry = (
            rewards,
            PartitionSolver(self.graph.ordering, rewards),
            RoutePlanner(self.graph.network, -rewards, landmarks=0),
        )
        self._entries[key] = entry
        if len(self._entries) > self.size:
            self._entries.popitem(last=False)
        return entry


class MaxEntTripRoutes:
    """MAP route (cheapest under −θ·f), path probability (seed Eq. 6) and turn probabilities (Eq. 8)."""

    def __init__(
        self, graph: TurnGraph, rewards: NDArray, solver: PartitionSolver, planner: RoutePlanner, origin: int, goal: int
    ) -> None:
        self.graph, self.rewards, self.planner = graph, rewards, planner
        self.origin, self.goal = origin, goal
        self.log_z_to = solver.log_z_to(goal)

    def route(self) -> NDArray[np.int64]:
        return self.planner.route(self.origin, self.goal).segments

    def log_probability(self, path: NDArray[np.int64]) -> float:
        turns = self.graph.network.path_turns(path)
        return path_log_probability(self.rewards, turns, float(self.log_z_to[path[0]]))

    def turn_scores(self, path: NDArray[np.int64], step: int) -> NDArray[np.float64]:
        network = self.graph.network
        span = slice(network.turn_offsets[path[step]], network.turn_offsets[path[step] + 1])
        return turn_log_probabilities(
            self.rewards[span], network.turn_sources[span], network.turn_targets[span], self.log_z_to
        )


class MaxEntTripDestinations:
    """P(g | o→…→x) ∝ P(g) Z(x→g) / Z(o→g) (seed Eq. 15), with Z(o→·) once per trip; the next turn marginal
    over it (``DestinationTracker.next_turns``) with the (k,) turn ``rewards`` and the network's turns."""

    def __init__(
        self,
        solver: PartitionSolver,
        prior: NDArray[np.float64],
        origin: int,
        rewards: NDArray[np.float64],
        turn_offsets: NDArray[np.int64],
        turn_targets: NDArray[np.int32],
    ) -> None:
        self.tracker = DestinationTracker(solver, prior, origin)
        self.rewards, self.turn_offsets, self.turn_targets = rewards, turn_offsets, turn_targets

    def posterior(self, path: NDArray[np.int64]) -> NDArray[np.float64]:
        return self.tracker.probability(int(path[-1]))

    def next_turns(self, path: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """The segments the turns out of ``path[-1]`` lead to (network order) and P(each is next | path)."""
        current = int(path[-1])
        start, end = int(self.turn_offsets[current]), int(self.turn_offsets[current + 1])
        targets = self.turn_targets[start:end].astype(np.int64)
        return targets, self.tracker.next_turns(current, targets, self.rewards[start:end])[0]


class WeightsPredictor:
    """Routes and destinations from MaxEnt weights chosen per trip by ``theta_for(user, group)``; the
    destination prior mixes the user's training trip ends with everyone's (``destination_prior``, kernel
    bandwidth chosen on held-out ends) times how far training trips went from their origin
    (``TripLengthPrior``).

    Subclasses decide where the weights come from (``fit``). Used as it is, with fixed weights, it is the
    oracle: the true weights of simulated drivers.
    """

    probabilistic = True

    def __init__(self, name: str, theta_for: Callable[[Hashable, Hashable], NDArray[np.float64]] | None = None) -> None:
        self.name = name
        self._theta_for = theta_for
        self._graph: TurnGraph | None = None
        self._cache: _SolverCache | None = None
        self._trips: LabelledTrips | None = None
        self._prior: FittedDestinationPrior | None = None

    def theta_for(self, user: Hashable, group: Hashable) -> NDArray[np.float64]:
        if self._theta_for is None:
            raise RuntimeError(f"{self.name} is not fitted")
        return self._theta_for(user, group)

    def fit(self, graph: TurnGraph, trips: LabelledTrips) -> None:
        self._attach(graph, trips)

    def _attach(self, graph: TurnGraph, trips: LabelledTrips) -> None:
        self._graph = graph
        self._cache = _SolverCache(graph)
        self._trips = trips
        self._prior = FittedDestinationPrior(graph.network, SegmentIndex(graph.network), trips.paths, trips.users)

    @property
    def prior_choice(self) -> PriorChoice | None:
        """The destination prior's bandwidth and weight of a driver's own ends, once fitted."""
        return None if self._prior is None else self._prior.choice

    def destination_prior(self, origin: int, user: Hashable) -> NDArray[np.float64]:
        """(m,) P(g | origin, user) before the trip is seen."""
        assert self._prior is not None
        return self._prior.for_trip(origin, user)

    def _entry(self, user: Hashable, group: Hashable) -> tuple[NDArray, PartitionSolver, RoutePlanner]:
        if self._cache is None:
            raise RuntimeError(f"{self.name} is not fitted")
        return self._cache.get(self.theta_for(user, group))

    def planner_for(self, user: Hashable, group: Hashable) -> RoutePlanner:
        """The MAP route planner (costs −θ·f) that serves this user."""
        return self._entry(user, group)[2]

    def for_trip(self, origin: int, goal: int, user: Hashable, group: Hashable) -> MaxEntTripRoutes:
        assert self._graph is not None
        rewards, solver, planner = self._entry(user, group)
        return MaxEntTripRoutes(self._graph, rewards, solver, planner, origin, goal)

    def destinations_for_trip(self, origin: int, user: Hashable, group: Hashable) -> MaxEntTripDestinations:
        assert self._graph is not None
        rewards, solver, _ = self._entry(user, group)
        network = self._graph.network
        prior = self.destination_prior(origin, user)
        return MaxEntTripDestinations(solver, prior, origin, rewards, network.turn_offsets, network.turn_targets)


class MaxEntPopulation(WeightsPredictor):
    """One θ for everyone: penalised maximum likelihood on all training trips; with ``residuals``, also one
    learned reward per segment (``models.maxent.residuals``), and ``graph_`` is the graph that carries them."""

    def __init__(
        self,
        name: str = "MaxEnt (population)",
        *,
        l2: float = 1.0,
        max_iter: int = 100,
        residuals: bool = True,
        progress: Callable[[str], None] | None = None,
    ) -> None:
        super().__init__(name)
        self.l2, self.max_iter, self.residuals, self._progress = l2, max_iter, residuals, progress
        self.theta_: NDArray[np.float64] | None = None
        self.graph_: TurnGraph | None = None

    def fit(self, graph: TurnGraph, trips: LabelledTrips) -> None:
        data = trip_data(graph, trips.paths)
        if self.residuals:
            theta, delta = fit_with_residuals(graph, data, l2=self.l2, max_iter=self.max_iter, progress=self._progress)
            graph = graph.with_segment_rewards(delta)
        else:
            theta = MaxEntIRL(l2=self.l2, max_iter=self.max_iter).fit(graph, data).theta_
        self.theta_, self.graph_ = theta, graph
        self._theta_for = lambda user, group: theta
        self._attach(graph, trips)


class MaxEntPerUser(WeightsPredictor):
    """θ per user shrunk toward the group's, the group's toward the population's (``fit_hierarchical``);
    a user unseen in training gets the group's weights. ``population``: a fitted ``MaxEntPopulation`` on
    the same trips whose θ is reused instead of fitting it again."""

    def __init__(
        self,
        name: str = "MaxEnt (per user)",
        *,
        strengths: Sequence[float] = MEMBER_STRENGTHS,
        strength_sample: int | None = STRENGTH_SAMPLE,
        max_iter: int = 100,
        seed: int = 0,
        fit_many: Callable[[TurnGraph], FitMany] | None = None,
        progress: Callable[[str, float], None] | None = None,
        population: MaxEntPopulation | None = None,
    ) -> None:
        super().__init__(name)
        self._population = population
        self.strengths, self.strength_sample, self.max_iter, self.seed = strengths, strength_sample, max_iter, seed
        self._fit_many, self._progress = fit_many, progress
        self.weights_: HierarchicalWeights | None = None

    def fit(self, graph: TurnGraph, trips: LabelledTrips) -> None:
        if self._population is not None and self._population.graph_ is not None:
            graph = self._population.graph_  # users and groups fit on top of the population's residuals
        data = trip_data(graph, trips.paths)
        population = None if self._population is None else self._population.theta_
        parents = None
        if self.needs_population:
            if population is None:
                population = MaxEntIRL(l2=1.0, max_iter=self.max_iter).fit(graph, data).theta_
            parents = self._user_parents(graph, data, trips, population)
        weights = fit_hierarchical(
            graph,
            data,
            list(trips.users),
            list(trips.groups),
            strengths=self.strengths,
            strength_sample=self.strength_sample,
            max_iter=self.max_iter,
            rng=np.random.default_rng(self.seed),
            fit_many=None if self._fit_many is None else self._fit_many(graph),
            progress=self._progress,
            population=population,
            user_parents=parents,
        )
        self.weights_ = weights
        self._theta_for = lambda user, group: (
            weights.users[user] if user in weights.users else self._unseen(user, group, weights)
        )
        self._attach(graph, trips)

    #: whether ``_user_parents`` is used (it needs the population's θ first)
    needs_population = False

    def _user_parents(
        self, graph: TurnGraph, data: TripData, trips: LabelledTrips, population: NDArray[np.float64]
    ) -> Parents | None:
        """Whom each user shrinks toward instead of their group (None: their groups)."""
        return None

    def _unseen(self, user: Hashable, group: Hashable, weights: HierarchicalWeights) -> NDArray[np.float64]:
        """θ of a user without training trips: their group's, else the population's."""
        return weights.theta_for(None, group)


class MaxEntTypes(MaxEntPerUser):
    """Latent driver types by EM over the training drivers (``models.maxent.driver_types``; K by BIC among 1 …
    ``max_types``), every driver's θ shrunk toward their most probable type instead of their group — what a
    training with ``types`` serves. A user unseen in training gets their group's θ."""

    needs_population = True

    def __init__(self, name: str = "MaxEnt (types)", *, max_types: int = 5, **options: Any) -> None:
        super().__init__(name, **options)
        self.max_types = max_types
        self.types_: TypeMixture | None = None

    def _user_parents(
        self, graph: TurnGraph, data: TripData, trips: LabelledTrips, population: NDArray[np.float64]
    ) -> Parents | None:
        say = self._progress
        mixture, _, names = fit_driver_types(
            graph, data, list(trips.users), "auto", np.random.default_rng(self.seed), population=population,
            max_types=self.max_types, progress=None if say is None else (lambda stage: say(f"types: {stage}", 0.1)),
        )  # fmt: skip
        self.types_ = mixture
        return Parents({user: int(mixture.labels[u]) for u, user in enumerate(names)}, dict(enumerate(mixture.theta)))


class MaxEntAttributes(MaxEntPerUser):
    """θ from drivers' attributes (``models.maxent.attributes``: θ_0 plus each level's effect on the crossed road
    features, the effects' strength chosen by held-out drivers), every driver's own θ shrunk toward their
    combination's — what a training with ``attributes`` serves. ``attributes``: every known driver's
    attributes (test drivers included: a driver without training trips is served their combination's θ)."""

    needs_population = True

    def __init__(
        self,
        attributes: Mapping[Hashable, Mapping[str, Any]],
        columns: Sequence[str],
        name: str = "MaxEnt (attributes)",
        **options: Any,
    ) -> None:
        super().__init__(name, **options)
        self.attributes, self.columns = attributes, list(columns)
        self.strength_: float | None = None
        self._combination: dict[Hashable, NDArray[np.float64]] = {}

    def _user_parents(
        self, graph: TurnGraph, data: TripData, trips: LabelledTrips, population: NDArray[np.float64]
    ) -> Parents | None:
        fitted = fit_attributes(
            graph, data, list(trips.users), self.attributes, self.columns, start=population,
            rng=np.random.default_rng(self.seed),
        )  # fmt: skip
        self.strength_ = fitted.strength
        self._combination = {u: fitted.theta[key] for u, key in fitted.key_of.items()}
        drivers = set(trips.users)
        return Parents({u: key for u, key in fitted.key_of.items() if u in drivers}, fitted.theta)

    def _unseen(self, user: Hashable, group: Hashable, weights: HierarchicalWeights) -> NDArray[np.float64]:
        """θ of a user without training trips: their combination's, else their group's."""
        if user in self._combination:
            return self._combination[user]
        return weights.theta_for(None, group)


class MaxEntDestinations:
    """The destination side of a ``WeightsPredictor`` (same weights, same fit), as a destination predictor."""

    def __init__(self, routes: WeightsPredictor) -> None:
        self.routes = routes
        self.name = routes.name

    def fit(self, graph: TurnGraph, trips: LabelledTrips) -> None:
        """Nothing to do: the route predictor it wraps is fitted (once) for both."""

    def for_trip(self, origin: int, user: Hashable, group: Hashable) -> MaxEntTripDestinations:
        return self.routes.destinations_for_trip(origin, user, group)


class ProgressAwareDestinations:
    """The population's destination posterior (seed Eq. 15, unchanged) whose best guess is pulled toward the
    car by the chance the trip ends within the next stretch (``models.maxent.progress``), the stretch chosen on
    held-out training trips (``held_out_ending``) as a training run chooses it for serving."""

    def __init__(self, routes: MaxEntPopulation) -> None:
        self.routes = routes
        self.name = f"{routes.name} + trip progress"
        self.ending_: EndingSoon | None = None
        self._index: SegmentIndex | None = None
        self._length: NDArray[np.float64] | None = None

    def fit(self, graph: TurnGraph, trips: LabelledTrips) -> None:
        """Chooses the stretch (the wrapped population model is fitted once for both; its θ starts the
        held-out fit)."""
        network = graph.network
        self._index, self._length = SegmentIndex(network), network.length_m
        choice, theta = self.routes.prior_choice, self.routes.theta_
        assert choice is not None and theta is not None, "the population model is fitted first"
        self.ending_ = held_out_ending(graph, trips.paths, trips.users, choice, theta_start=theta, l2=self.routes.l2)

    def for_trip(self, origin: int, user: Hashable, group: Hashable) -> _ProgressAwareTrip:
        if self.ending_ is None or self._index is None or self._length is None:
            raise RuntimeError(f"{self.name} is not fitted")
        base = self.routes.destinations_for_trip(origin, user, group)
        return _ProgressAwareTrip(base, self.ending_, self._index, self._length)


class _ProgressAwareTrip:
    def __init__(
        self, base: MaxEntTripDestinations, ending: EndingSoon, index: SegmentIndex, length_m: NDArray[np.float64]
    ) -> None:
        self.base, self.ending, self.index, self.length_m = base, ending, index, length_m

    def posterior(self, path: NDArray[np.int64]) -> NDArray[np.float64]:
        return self.base.posterior(path)

    def next_turns(self, path: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """The same posterior's next turn (the pull moves the best point only)."""
        return self.base.next_turns(path)

    def best_point(self, path: NDArray[np.int64], posterior: NDArray[np.float64]) -> NDArray[np.float64]:
        """(2,) the posterior's geometric median pulled toward the car by q(driven length)."""
        median = point_estimate(self.index.xy, posterior, cells=self.index.cells)
        q = self.ending.probability(float(self.length_m[path].sum()))
        return pulled_guess(self.index.xy[int(path[-1])], median, q)
