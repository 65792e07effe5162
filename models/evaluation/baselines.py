"""The models procab's MaxEnt predictor is measured against (seed Tables 2–3 and Fig. 4), behind the same
interface (``models.evaluation.predictors``):

Route predictors
  - ``FixedCostRoutes``: the cheapest route under a fixed cost: free-flow travel time ("fastest") or length
    ("shortest"); turn prediction takes the first turn of the cheapest way on.
  - ``MarkovRoutes``: Markov-k next-segment models, k = 1 (P(next | segment)) or 2 (P(next | previous turn)),
    conditioned on the destination's cell of an N×N grid over the map (Simmons et al. 2006; N = 1 is
    unconditioned). Counts are smoothed by interpolated back-off, uniform → k=1 → k=1 in the cell → k=2 in
    the cell. The route is the most probable chain from origin to goal (Dijkstra on −log P).
  - ``BoltzmannActions``: P(a | s, g) ∝ exp(Q(s, a)) with Q(s, a) = θ·f_a − (cost of the best path on to g)
    under learned costs −θ·f (Neu & Szepesvári 2007; Ramachandran & Amir 2007, seed Eq. 4), fitted by
    maximum likelihood of the demonstrated actions (a non-convex problem: L-BFGS-B from a time-based start).
    Its route is the best path under the learned costs ("Action (costs)").
  - ``MaxMarginPlanning``: costs −θ·f learned by loss-augmented subgradient descent (Ratliff, Bagnell &
    Zinkevich 2006): each demonstration should be cheaper than any other path by its loss (the km it
    leaves the demonstration).

Destination predictors
  - ``MarkovDestinations``: the unconditioned Markov-k chain with a learned stop probability per state;
    P(end at g | trip so far) is the chain's absorption distribution from the current state (one sparse
    solve per query).
  - ``Predestination``: Krumm & Horvitz (2006): grid cells, a prior over cells, and a driving-efficiency
    likelihood: each newly entered cell brings the driver closer (in free-flow time) to the destination
    with probability p, learned from training trips.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray
from scipy.optimize import minimize
from scipy.sparse.csgraph import dijkstra

from models import kernels
from models.evaluation.metrics import route_match
from models.evaluation.predictors import LabelledTrips
from models.maxent.destinations import FittedDestinationPrior, SegmentIndex
from models.maxent.graph import TurnGraph
from models.network.features import travel_time_s
from models.network.planning import NoRouteError, RoutePlanner
from models.network.roads import RoadNetwork

#: smallest turn cost a shortest-path search sees (SciPy's csgraph drops explicit zeros)
COST_FLOOR = 1e-9


# ---- shortest paths to a goal ---------------------------------------------------------------------------


class ReverseSearch:
    """One-to-all cheapest costs *to* a goal on one network (Dijkstra on the reversed turn graph)."""

    def __init__(self, network: RoadNetwork) -> None:
        self.network = network
        m = network.n_segments
        self._order = np.argsort(network.turn_targets, kind="stable")  # reversed rows are turn targets
        self._indices = network.turn_sources[self._order].astype(np.int32)
        self._indptr = np.concatenate([[0], np.cumsum(np.bincount(network.turn_targets, minlength=m))])

    def to_goal(self, turn_cost: NDArray[np.float64], goal: int | NDArray[np.int64]) -> tuple[NDArray, NDArray]:
        """(m,) cost from every segment to ``goal`` (inf where out of reach) and (m,) each segment's turn on
        its cheapest way there (−1 at the goal and out of reach). Costs are floored at ``COST_FLOOR``.
        ``goal`` may be several segments (the cost to the nearest; no turns are returned then)."""
        m = self.network.n_segments
        weight = np.maximum(turn_cost[self._order], COST_FLOOR)
        reverse = sp.csr_matrix((weight, self._indices, self._indptr), shape=(m, m))
        if np.ndim(goal):
            distance = dijkstra(reverse, directed=True, indices=goal, min_only=True)
            return distance, np.full(m, -1, dtype=np.int64)
        distance, predecessor = dijkstra(reverse, directed=True, indices=int(goal), return_predecessors=True)
        next_turn = np.full(m, -1, dtype=np.int64)
        on_tree = np.nonzero(predecessor >= 0)[0]
        next_turn[on_tree] = self.network.turn_ids(on_tree, predecessor[on_tree])
        return distance, next_turn

    def follow(self, next_turn: NDArray[np.int64], origin: int, goal: int) -> NDArray[np.int64]:
        """(n,) the tree path from ``origin`` to ``goal``."""
        path = [origin]
        at = origin
        while at != goal:
            j = int(next_turn[at])
            if j < 0:
                raise NoRouteError(f"no route from segment {origin} to segment {goal}")
            at = int(self.network.turn_targets[j])
            path.append(at)
        return np.array(path, dtype=np.int64)


def _turn_span(network: RoadNetwork, segment: int) -> slice:
    return slice(int(network.turn_offsets[segment]), int(network.turn_offsets[segment + 1]))


def _log_softmax(scores: NDArray[np.float64]) -> NDArray[np.float64]:
    top = np.max(scores)
    if not np.isfinite(top):
        return np.full(scores.shape, -np.log(scores.shape[0]))
    return scores - (top + np.log(np.sum(np.exp(scores - top))))


class CostTripRoutes:
    """One trip under fixed turn costs: the cheapest route, turn scores −(cost of the turn + cheapest cost on
    to the goal), and, for a Boltzmann model, log P(path) = Σ log softmax of those scores (seed Eq. 4)."""

    def __init__(
        self, search: ReverseSearch, cost: NDArray[np.float64], origin: int, goal: int, *, probabilistic: bool
    ) -> None:
        self.search, self.cost, self.origin, self.goal = search, cost, origin, goal
        self.probabilistic = probabilistic
        self.to_goal, self.next_turn = search.to_goal(cost, goal)

    def route(self) -> NDArray[np.int64]:
        return self.search.follow(self.next_turn, self.origin, self.goal)

    def turn_scores(self, path: NDArray[np.int64], step: int) -> NDArray[np.float64]:
        network = self.search.network
        span = _turn_span(network, int(path[step]))
        scores = -(np.maximum(self.cost[span], COST_FLOOR) + self.to_goal[network.turn_targets[span]])
        return _log_softmax(scores) if self.probabilistic else scores

    def log_probability(self, path: NDArray[np.int64]) -> float:
        if not self.probabilistic:
            return float("nan")
        network = self.search.network
        total = 0.0
        for step in range(path.shape[0] - 1):
            span = _turn_span(network, int(path[step]))
            choice = np.nonzero(network.turn_targets[span] == path[step + 1])[0]
            if choice.shape[0] == 0:
                raise ValueError(f"the path jumps from segment {path[step]} to {path[step + 1]}")
            total += float(self.turn_scores(path, step)[choice[0]])
        return total


class FixedCostRoutes:
    """The cheapest route under a fixed per-turn cost (k,), e.g. free-flow travel time or length."""

    probabilistic = False

    def __init__(self, name: str, cost_of: Callable[[RoadNetwork], NDArray[np.float64]]) -> None:
        self.name = name
        self._cost_of = cost_of
        self._search: ReverseSearch | None = None
        self._cost: NDArray[np.float64] | None = None

    @classmethod
    def fastest(cls) -> FixedCostRoutes:
        """Free-flow travel time of the entered segment."""
        return cls("Fastest (free-flow time)", lambda network: travel_time_s(network)[network.turn_targets])

    @classmethod
    def shortest(cls) -> FixedCostRoutes:
        return cls("Shortest (distance)", lambda network: network.length_m[network.turn_targets].astype(np.float64))

    def fit(self, graph: TurnGraph, trips: LabelledTrips) -> None:
        self._search = ReverseSearch(graph.network)
        self._cost = np.asarray(self._cost_of(graph.network), dtype=np.float64)

    def for_trip(self, origin: int, goal: int, user: Hashable, group: Hashable) -> CostTripRoutes:
        if self._search is None or self._cost is None:
            raise RuntimeError(f"{self.name} is not fitted")
        return CostTripRoutes(self._search, self._cost, origin, goal, probabilistic=False)


# ---- learned costs: Boltzmann action model and maximum-margin planning ------------------------------------


def _time_start(graph: TurnGraph) -> NDArray[np.float64]:
    """θ of the travel-time cost (−1 per minute), or −1 per turn when the features have no time."""
    theta = np.zeros(graph.n_features)
    name = "time_min" if "time_min" in graph.feature_names else "constant"
    theta[graph.feature_names.index(name)] = -1.0
    return theta


#: learned turn costs −θ·f are floored here: a route search needs non-negative costs, and θ may reward
#: some features (drivers who like motorways), so a few turns would otherwise cost less than nothing
LEARNED_COST_FLOOR = 1e-3


def _sample(trips: LabelledTrips, limit: int | None, rng: np.random.Generator) -> list[NDArray[np.int64]]:
    paths = [np.asarray(p, dtype=np.int64) for p in trips.paths if len(p) >= 2]
    if limit is not None and len(paths) > limit:
        chosen = np.sort(rng.choice(len(paths), size=limit, replace=False))
        paths = [paths[i] for i in chosen]
    if not paths:
        raise ValueError("no training trip has a turn")
    return paths


class _LearnedCosts:
    """Shared by the two learned-cost baselines: θ, the turn costs max(−θ·f, floor), per-trip answers."""

    name: str
    probabilistic: bool
    theta_: NDArray[np.float64] | None = None

    def _set(self, graph: TurnGraph, theta: NDArray[np.float64]) -> None:
        self.theta_ = theta
        self._graph = graph
        self._search = ReverseSearch(graph.network)
        self._cost = np.maximum(-graph.rewards(theta), LEARNED_COST_FLOOR)

    def for_trip(self, origin: int, goal: int, user: Hashable, group: Hashable) -> CostTripRoutes:
        if self.theta_ is None:
            raise RuntimeError(f"{self.name} is not fitted")
        return CostTripRoutes(self._search, self._cost, origin, goal, probabilistic=self.probabilistic)


class BoltzmannActions(_LearnedCosts):
    """Boltzmann action model P(a | s, g) ∝ exp(Q(s, a)), Q = θ·f_a + V(next → g), V the best path's reward
    (seed Eq. 4), costs floored at ``LEARNED_COST_FLOOR``. Fitted by L-BFGS on the demonstrated actions'
    mean log-likelihood (with ``l2`` / n shrinkage toward the time-based start); ``max_trips`` bounds the
    sample per evaluation (one tree search per trip)."""

    probabilistic = True

    def __init__(
        self,
        name: str = "Boltzmann actions",
        *,
        l2: float = 1.0,
        max_trips: int | None = 300,
        max_iter: int = 60,
        seed: int = 0,
        progress: Callable[[str], None] | None = None,
    ) -> None:
        self.name, self.l2, self.max_trips, self.max_iter, self.seed = name, l2, max_trips, max_iter, seed
        self.progress = progress
        self._searches: dict[int, ReverseSearch] = {}

    def objective(
        self, graph: TurnGraph, paths: list[NDArray[np.int64]], theta: NDArray[np.float64], start: NDArray
    ) -> tuple[float, NDArray[np.float64]]:
        """Negative penalised mean log-likelihood of the demonstrated actions and its gradient."""
        network = graph.network
        search = self._searches.get(id(network))
        if search is None or search.network is not network:  # one reversed graph per network, not per call
            search = self._searches[id(network)] = ReverseSearch(network)
        values = graph.features.values
        features = graph.sparse_features
        cost = np.maximum(-graph.rewards(theta), LEARNED_COST_FLOOR)
        total, gradient, steps = 0.0, np.zeros(graph.n_features), 0
        best = np.zeros((network.n_segments, graph.n_features))
        for path in paths:
            goal = int(path[-1])
            to_goal, next_turn = search.to_goal(cost, goal)
            order = np.argsort(to_goal, kind="stable")
            order = order[np.isfinite(to_goal[order])]
            best[:] = 0.0
            kernels.tree_feature_sums(order, next_turn, network.turn_targets, features, best)
            turns = network.path_turns(path)
            for step, taken in enumerate(turns):
                span = _turn_span(network, int(path[step]))
                targets = network.turn_targets[span]
                q = -(cost[span] + to_goal[targets])
                reachable = np.isfinite(q)
                if not reachable.any():
                    continue
                log_p = np.full(q.shape, -np.inf)
                log_p[reachable] = _log_softmax(q[reachable])
                local = int(taken) - span.start
                total += log_p[local]
                grad_q = values[span] + best[targets]  # ∂Q/∂θ for every action
                p = np.exp(log_p)
                gradient += grad_q[local] - p @ np.where(reachable[:, None], grad_q, 0.0)
                steps += 1
        n = len(paths)
        shrink = self.l2 / n
        value = total / n - 0.5 * shrink * float(np.sum((theta - start) ** 2))
        grad = gradient / n - shrink * (theta - start)
        return -value, -grad

    def fit(self, graph: TurnGraph, trips: LabelledTrips) -> None:
        rng = np.random.default_rng(self.seed)
        paths = _sample(trips, self.max_trips, rng)
        start = _time_start(graph)
        iteration = [0]

        def report(theta: NDArray[np.float64]) -> None:
            iteration[0] += 1
            if self.progress is not None:
                self.progress(f"iteration {iteration[0]} of at most {self.max_iter} ({len(paths)} trips)")

        result = minimize(
            lambda theta: self.objective(graph, paths, theta, start),
            start,
            jac=True,
            method="L-BFGS-B",
            callback=report,
            options={"maxiter": self.max_iter},
        )
        self.n_iter_ = int(result.nit)
        self._set(graph, np.asarray(result.x, dtype=np.float64))


class MaxMarginPlanning(_LearnedCosts):
    """Maximum-margin planning: minimise λ/2 |θ − θ₀|² + mean_i [c(ζ_i) − min_ζ (c(ζ) − L_i(ζ))] with
    c = max(−θ·f, floor), L_i(ζ) = margin × km of ζ off demonstration i and θ₀ the time-based start, by
    subgradient steps (AdaGrad step sizes, mini-batches, the average of the second half's iterates).

    The margin sets how much cheaper than the demonstration the loss makes other roads, so it only means
    something against the cost scale; it is chosen from ``margins`` by route match on a held-out quarter of
    the training sample, then θ is refitted on all of it."""

    probabilistic = False

    def __init__(
        self,
        name: str = "Max-margin planning",
        *,
        l2: float = 0.01,
        margins: tuple[float, ...] = (0.03, 0.1, 0.3),
        epochs: int = 12,
        batch: int = 16,
        step: float = 0.1,
        max_trips: int | None = 300,
        seed: int = 0,
        progress: Callable[[str], None] | None = None,
    ) -> None:
        if not margins or min(margins) < 0:
            raise ValueError("margins must be non-negative numbers")
        self.name, self.l2, self.margins, self.epochs, self.batch = name, l2, margins, epochs, batch
        self.step, self.max_trips, self.seed, self.progress = step, max_trips, seed, progress
        self.margin_: float | None = None

    def fit(self, graph: TurnGraph, trips: LabelledTrips) -> None:
        rng = np.random.default_rng(self.seed)
        paths = _sample(trips, self.max_trips, rng)
        margin = self.margins[0]
        if len(self.margins) > 1 and len(paths) >= 8:
            order = rng.permutation(len(paths))
            held = [paths[i] for i in order[: len(paths) // 4]]
            kept = [paths[i] for i in order[len(paths) // 4 :]]
            search = ReverseSearch(graph.network)
            scores = []
            for candidate in self.margins:
                cost = np.maximum(-graph.rewards(self.solve(graph, kept, candidate, rng)), LEARNED_COST_FLOOR)
                routes = [CostTripRoutes(search, cost, int(p[0]), int(p[-1]), probabilistic=False) for p in held]
                length = graph.network.length_m
                scores.append(
                    float(np.mean([route_match(length, p, r.route()) for p, r in zip(held, routes, strict=True)]))
                )
            margin = self.margins[int(np.argmax(scores))]
        self.margin_ = margin
        self._set(graph, self.solve(graph, paths, margin, rng))

    def solve(
        self, graph: TurnGraph, paths: list[NDArray[np.int64]], margin: float, rng: np.random.Generator
    ) -> NDArray[np.float64]:
        """(d,) θ for one margin."""
        network = graph.network
        values = graph.features.values
        counts = np.stack([values[network.path_turns(p)].sum(axis=0) for p in paths])
        km = network.length_m[network.turn_targets] / 1000.0
        theta = start = _time_start(graph)
        squared = np.zeros_like(theta)
        iterates = []
        per_epoch = math.ceil(len(paths) / self.batch)
        n_steps = self.epochs * per_epoch
        for step in range(n_steps):
            if self.progress is not None and step % per_epoch == 0:
                self.progress(f"margin {margin}: epoch {step // per_epoch + 1} of {self.epochs} ({len(paths)} trips)")
            batch = rng.choice(len(paths), size=min(self.batch, len(paths)), replace=False)
            cost = np.maximum(-graph.rewards(theta), LEARNED_COST_FLOOR)
            subgradient = self.l2 * (theta - start)
            for i in batch:
                path = paths[i]
                off = np.ones(network.n_segments, dtype=bool)
                off[path] = False
                augmented = np.maximum(cost - margin * km * off[network.turn_targets], LEARNED_COST_FLOOR)
                found = RoutePlanner(network, augmented, landmarks=0).route(int(path[0]), int(path[-1]))
                subgradient += (values[found.turns].sum(axis=0) - counts[i]) / len(batch)
            squared += subgradient**2
            theta = theta - self.step * subgradient / (np.sqrt(squared) + 1e-8)
            if step >= n_steps // 2:
                iterates.append(theta)
        return np.asarray(np.mean(iterates, axis=0), dtype=np.float64)


# ---- Markov next-segment models ----------------------------------------------------------------------------


def grid_cells(xy: NDArray[np.float64], n: int) -> NDArray[np.int64]:
    """(m,) the cell of each point of (m, 2) ``xy`` in an n × n grid over their bounding box."""
    if n < 1:
        raise ValueError("the grid needs at least 1 cell a side")
    low, high = xy.min(axis=0), xy.max(axis=0)
    span = np.maximum(high - low, 1e-9)
    ij = np.minimum(((xy - low) / span * n).astype(np.int64), n - 1)
    return ij[:, 0] * n + ij[:, 1]


class _LineGraph:
    """Pairs of consecutive turns (j → j′, target(j) = source(j′)), in CSR by the first turn: the edges of
    turn j are ``indptr[j] … indptr[j + 1]``, in the order of the turns out of target(j)."""

    def __init__(self, network: RoadNetwork) -> None:
        self._offsets = network.turn_offsets.astype(np.int64)
        self._targets = network.turn_targets.astype(np.int64)
        per_turn = np.diff(self._offsets)[self._targets]
        self.indptr = np.concatenate([[0], np.cumsum(per_turn)]).astype(np.int64)
        self.first = np.repeat(np.arange(network.n_turns), per_turn)
        starts = self._offsets[self._targets]
        self.second = (np.repeat(starts - self.indptr[:-1], per_turn) + np.arange(self.indptr[-1])).astype(np.int64)

    @property
    def n_edges(self) -> int:
        return int(self.indptr[-1])

    def edges(self, first: NDArray[np.int64], second: NDArray[np.int64]) -> NDArray[np.int64]:
        """(n,) the edge ids of turn pairs (first[i] → second[i])."""
        return self.indptr[first] + (second - self._offsets[self._targets[first]])


def _backoff(counts: NDArray, context_of: NDArray, n_contexts: int, lower: NDArray, alpha: float) -> NDArray:
    """Interpolated back-off: (c(event) + α·P_lower(event)) / (c(context) + α), per event."""
    context_total = np.bincount(context_of, weights=counts, minlength=n_contexts)
    return (counts + alpha * lower) / (context_total[context_of] + alpha)


class _MarkovCounts:
    """Transition counts of training paths: per turn (k = 1) and per turn pair (k = 2), overall and per
    destination cell, and the trip ends per segment and per arriving turn."""

    def __init__(self, network: RoadNetwork, paths: list[NDArray[np.int64]], cells: NDArray[np.int64], n_cells: int):
        self.network = network
        self.line = _LineGraph(network)
        k, m = network.n_turns, network.n_segments
        first_turns, first_cells, pair_edges, pair_cells = [], [], [], []
        ends, end_turns = [], []
        for path in paths:
            turns = network.path_turns(path)
            cell = cells[path[-1]]
            ends.append(path[-1])
            if turns.shape[0]:
                end_turns.append(turns[-1])
            first_turns.append(turns)
            first_cells.append(np.full(turns.shape[0], cell))
            if turns.shape[0] >= 2:
                pair_edges.append(self.line.edges(turns[:-1], turns[1:]))
                pair_cells.append(np.full(turns.shape[0] - 1, cell))
        turns_all = np.concatenate(first_turns) if first_turns else np.zeros(0, dtype=np.int64)
        cells_all = np.concatenate(first_cells) if first_cells else np.zeros(0, dtype=np.int64)
        edges_all = np.concatenate(pair_edges) if pair_edges else np.zeros(0, dtype=np.int64)
        edge_cells = np.concatenate(pair_cells) if pair_cells else np.zeros(0, dtype=np.int64)
        self.turn = np.bincount(turns_all, minlength=k).astype(np.float64)
        self.pair = np.bincount(edges_all, minlength=self.line.n_edges).astype(np.float64)
        self.turn_by_cell = sp.csr_matrix((np.ones(turns_all.shape[0]), (cells_all, turns_all)), shape=(n_cells, k))
        self.pair_by_cell = sp.csr_matrix(
            (np.ones(edges_all.shape[0]), (edge_cells, edges_all)), shape=(n_cells, self.line.n_edges)
        )
        self.ends = np.bincount(np.asarray(ends, dtype=np.int64), minlength=m).astype(np.float64)
        self.end_turns = np.bincount(np.asarray(end_turns, dtype=np.int64), minlength=k).astype(np.float64)
        self.n_trips = len(paths)


class _MarkovTables:
    """The smoothed probabilities of ``_MarkovCounts``: P1(turn | segment) overall; per cell P1c and P2c."""

    def __init__(self, counts: _MarkovCounts, alpha: float) -> None:
        network = counts.network
        self.counts, self.alpha = counts, alpha
        out_degree = np.diff(network.turn_offsets).astype(np.float64)
        uniform = 1.0 / out_degree[network.turn_sources]
        self.p1 = _backoff(counts.turn, network.turn_sources, network.n_segments, uniform, alpha)
        self._by_cell: dict[int, tuple[NDArray, NDArray]] = {}

    def for_cell(self, cell: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(k,) P1c(turn | segment, cell) and (L,) P2c(second turn | first turn, cell)."""
        if cell in self._by_cell:
            return self._by_cell[cell]
        network, counts, line = self.counts.network, self.counts, self.counts.line
        row1 = counts.turn_by_cell.getrow(cell).toarray().ravel()
        p1c = _backoff(row1, network.turn_sources, network.n_segments, self.p1, self.alpha)
        row2 = counts.pair_by_cell.getrow(cell).toarray().ravel()
        p2c = _backoff(row2, line.first, network.n_turns, p1c[line.second], self.alpha)
        if len(self._by_cell) >= 64:
            self._by_cell.pop(next(iter(self._by_cell)))
        self._by_cell[cell] = (p1c, p2c)
        return p1c, p2c


class MarkovTripRoutes:
    """One trip under a destination-conditioned Markov-k model: turn log-probabilities, path probability and
    the most probable chain from origin to goal."""

    def __init__(self, model: MarkovRoutes, origin: int, goal: int) -> None:
        self.model, self.origin, self.goal = model, origin, goal
        assert model.tables is not None and model.cells is not None
        self.log_p1, self.log_p2 = (np.log(p) for p in model.tables.for_cell(int(model.cells[goal])))

    def turn_scores(self, path: NDArray[np.int64], step: int) -> NDArray[np.float64]:
        network = self.model.network
        span = _turn_span(network, int(path[step]))
        if self.model.order == 1 or step == 0:
            return self.log_p1[span]
        line = self.model.line
        previous = int(network.turn_ids(path[step - 1 : step], path[step : step + 1])[0])
        return self.log_p2[line.indptr[previous] : line.indptr[previous + 1]]

    def log_probability(self, path: NDArray[np.int64]) -> float:
        network = self.model.network
        turns = network.path_turns(path)
        if turns.shape[0] == 0:
            return 0.0
        if self.model.order == 1:
            return float(self.log_p1[turns].sum())
        edges = self.model.line.edges(turns[:-1], turns[1:])
        return float(self.log_p1[turns[0]] + self.log_p2[edges].sum())

    def route(self) -> NDArray[np.int64]:
        network = self.model.network
        if self.origin == self.goal:
            return np.array([self.origin], dtype=np.int64)
        if self.model.order == 1:
            search = self.model.search
            _, next_turn = search.to_goal(-self.log_p1, self.goal)
            return search.follow(next_turn, self.origin, self.goal)
        # Order 2: the states are turns; a virtual start node k leads into the origin's turns.
        line, k = self.model.line, network.n_turns
        span = _turn_span(network, self.origin)
        first = np.concatenate([line.first, np.full(span.stop - span.start, k)])
        second = np.concatenate([line.second, np.arange(span.start, span.stop)])
        weight = np.maximum(np.concatenate([-self.log_p2, -self.log_p1[span]]), COST_FLOOR)
        graph = sp.csr_matrix((weight, (first, second)), shape=(k + 1, k + 1))
        distance, predecessor = dijkstra(graph, directed=True, indices=k, return_predecessors=True)
        arriving = np.nonzero(network.turn_targets == self.goal)[0]
        best = arriving[np.argmin(distance[arriving])]
        if not np.isfinite(distance[best]):
            raise NoRouteError(f"no route from segment {self.origin} to segment {self.goal}")
        turns = []
        at = int(best)
        while at != k:
            turns.append(at)
            at = int(predecessor[at])
        return np.concatenate([[self.origin], network.turn_targets[np.array(turns[::-1])]]).astype(np.int64)


class MarkovRoutes:
    """Markov-k (k = 1, 2) next-segment model conditioned on the destination cell of a ``grid`` × ``grid``
    map grid (Simmons et al. 2006); add-``alpha`` interpolated back-off."""

    probabilistic = True

    def __init__(self, order: int, grid: int, *, alpha: float = 1.0, name: str | None = None) -> None:
        if order not in (1, 2):
            raise ValueError("order must be 1 or 2")
        self.order, self.grid, self.alpha = order, grid, alpha
        self.name = name or f"Markov-{order} ({grid}x{grid})"
        self.tables: _MarkovTables | None = None
        self.cells: NDArray[np.int64] | None = None

    def fit(self, graph: TurnGraph, trips: LabelledTrips) -> None:
        self.network = graph.network
        self.search = ReverseSearch(graph.network)
        self.cells = grid_cells(SegmentIndex(graph.network).xy, self.grid)
        paths = [np.asarray(p, dtype=np.int64) for p in trips.paths]
        counts = _MarkovCounts(graph.network, paths, self.cells, self.grid * self.grid)
        self.line = counts.line
        self.tables = _MarkovTables(counts, self.alpha)

    def for_trip(self, origin: int, goal: int, user: Hashable, group: Hashable) -> MarkovTripRoutes:
        if self.tables is None:
            raise RuntimeError(f"{self.name} is not fitted")
        return MarkovTripRoutes(self, origin, goal)


class MarkovTripDestinations:
    def __init__(self, model: MarkovDestinations, origin: int) -> None:
        self.model, self.origin = model, origin

    def posterior(self, path: NDArray[np.int64]) -> NDArray[np.float64]:
        return self.model.absorption(np.asarray(path, dtype=np.int64))


class MarkovDestinations:
    """The unconditioned Markov-k chain with a stop probability per state: P(stop | state) =
    (ends + α·P_lower(stop)) / (visits + α), lower = the overall stop rate for k = 1 and the segment's k = 1
    stop probability for k = 2. Destinations are the chain's absorption distribution from the current state:
    y = (I − T)⁻ᵀ e_state, P(end at g) = Σ_{states at g} y · P(stop)."""

    def __init__(self, order: int, *, alpha: float = 1.0, name: str | None = None) -> None:
        if order not in (1, 2):
            raise ValueError("order must be 1 or 2")
        self.order, self.alpha = order, alpha
        self.name = name or f"Markov-{order}"
        self._solve: Callable[[NDArray[np.float64]], NDArray[np.float64]] | None = None

    def fit(self, graph: TurnGraph, trips: LabelledTrips) -> None:
        network = self.network = graph.network
        paths = [np.asarray(p, dtype=np.int64) for p in trips.paths]
        counts = _MarkovCounts(network, paths, np.zeros(network.n_segments, dtype=np.int64), 1)
        tables = _MarkovTables(counts, self.alpha)
        m, k = network.n_segments, network.n_turns
        visits = np.bincount(network.turn_sources, weights=counts.turn, minlength=m) + counts.ends
        rate = counts.n_trips / max(float(visits.sum()), 1.0)
        self.stop1 = (counts.ends + self.alpha * rate) / (visits + self.alpha)
        self.p1 = tables.p1
        if self.order == 1:
            go = (1.0 - self.stop1)[network.turn_sources] * self.p1
            transitions = sp.csr_matrix((go, (network.turn_sources, network.turn_targets)), shape=(m, m))
        else:
            line = counts.line
            _, p2 = tables.for_cell(0)
            turn_visits = np.bincount(line.first, weights=counts.pair, minlength=k) + counts.end_turns
            self.stop2 = (counts.end_turns + self.alpha * self.stop1[network.turn_targets]) / (turn_visits + self.alpha)
            go = (1.0 - self.stop2)[line.first] * p2
            transitions = sp.csr_matrix((go, (line.first, line.second)), shape=(k, k))
        system = (sp.identity(transitions.shape[0], format="csc") - transitions).T.tocsc()
        self._solve = spla.splu(system).solve

    def absorption(self, path: NDArray[np.int64]) -> NDArray[np.float64]:
        """(m,) P(the trip ends at each segment | it is at the end of ``path``)."""
        if self._solve is None:
            raise RuntimeError(f"{self.name} is not fitted")
        network = self.network
        m, k = network.n_segments, network.n_turns
        if self.order == 1:
            start = np.zeros(m)
            start[path[-1]] = 1.0
            visits = self._solve(start)
            ends = visits * self.stop1
        else:
            start = np.zeros(k)
            here = int(path[-1])
            ends = np.zeros(m)
            if path.shape[0] >= 2:
                start[network.turn_ids(path[-2:-1], path[-1:])[0]] = 1.0
            else:  # at the origin with no previous turn: one first-order step (or stop at once)
                span = _turn_span(network, here)
                start[span] = (1.0 - self.stop1[here]) * self.p1[span]
                ends[here] = self.stop1[here]
            visits = self._solve(start)
            ends += np.bincount(network.turn_targets, weights=visits * self.stop2, minlength=m)
        ends = np.maximum(ends, 0.0)
        return ends / ends.sum()

    def for_trip(self, origin: int, user: Hashable, group: Hashable) -> MarkovTripDestinations:
        return MarkovTripDestinations(self, origin)


# ---- Predestination -----------------------------------------------------------------------------------


class Predestination:
    """Krumm & Horvitz (2006): square cells of ``cell_m``; prior P(cell) from the same destination prior the
    MaxEnt model uses (the user's and everyone's past trip ends, plus an open-world share, times the
    trip-length term); likelihood
    Π over newly entered cells of p if the free-flow time to the candidate cell fell, else 1 − p, with p the
    share of such steps that approached the true destination in training. Cell probabilities are spread
    over the cell's segments in proportion to the prior."""

    def __init__(self, name: str = "Predestination", *, cell_m: float = 1000.0) -> None:
        self.name, self.cell_m = name, cell_m
        self.efficiency_: float | None = None

    def fit(self, graph: TurnGraph, trips: LabelledTrips) -> None:
        network = self.network = graph.network
        self.index = SegmentIndex(network)
        xy = self.index.xy
        ij = np.floor((xy - xy.min(axis=0)) / self.cell_m).astype(np.int64)
        keys = ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1]
        _, self.cell = np.unique(keys, return_inverse=True)
        self.n_cells = int(self.cell.max()) + 1
        search = ReverseSearch(network)
        cost = travel_time_s(network)[network.turn_targets]
        members = [np.nonzero(self.cell == c)[0] for c in range(self.n_cells)]
        # (C, m) free-flow seconds from every segment to the nearest segment of each cell.
        self.time_to_cell = np.stack([search.to_goal(cost, inside)[0] for inside in members]).astype(np.float32)
        self.prior = FittedDestinationPrior(network, self.index, trips.paths, trips.users)
        approached = total = 0
        for path in trips.paths:
            steps = self._entries(np.asarray(path, dtype=np.int64))
            if steps.shape[0] < 2:
                continue
            times = self.time_to_cell[self.cell[path[-1]], steps]
            closer = (times[1:] < times[:-1]) | (times[1:] == 0)
            approached += int(closer.sum())
            total += closer.shape[0]
        self.efficiency_ = float(np.clip((approached + 1) / (total + 2), 0.5, 0.99))

    def _entries(self, path: NDArray[np.int64]) -> NDArray[np.int64]:
        """The segments at which the path enters a new cell (its first segment included)."""
        cells = self.cell[path]
        new = np.concatenate([[True], cells[1:] != cells[:-1]])
        return path[new]

    def for_trip(self, origin: int, user: Hashable, group: Hashable) -> PredestinationTrip:
        if self.efficiency_ is None:
            raise RuntimeError(f"{self.name} is not fitted")
        return PredestinationTrip(self, self.prior.for_trip(origin, user))


class PredestinationTrip:
    def __init__(self, model: Predestination, prior: NDArray[np.float64]) -> None:
        self.model = model
        self.prior = prior
        self.cell_prior = np.bincount(model.cell, weights=prior, minlength=model.n_cells)

    def posterior(self, path: NDArray[np.int64]) -> NDArray[np.float64]:
        model = self.model
        assert model.efficiency_ is not None
        steps = model._entries(np.asarray(path, dtype=np.int64))
        log_like = np.zeros(model.n_cells)
        if steps.shape[0] >= 2:
            times = model.time_to_cell[:, steps]
            closer = (times[:, 1:] < times[:, :-1]) | (times[:, 1:] == 0)
            n_closer = closer.sum(axis=1)
            log_like = n_closer * math.log(model.efficiency_) + (closer.shape[1] - n_closer) * math.log(
                1.0 - model.efficiency_
            )
        with np.errstate(divide="ignore"):
            score = np.log(self.cell_prior) + log_like
        cell_posterior = np.exp(score - score.max())
        cell_posterior /= cell_posterior.sum()
        share = np.divide(self.prior, self.cell_prior[model.cell], out=np.zeros_like(self.prior), where=self.prior > 0)
        return cell_posterior[model.cell] * share
