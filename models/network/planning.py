"""Route planning on the turn graph: the MAP route (most probable path = cheapest under cost −θ·f), fastest
and shortest routes through the same search, and alternatives that differ meaningfully.

A route from segment o to segment g pays the cost of every turn it makes, i.e. of every segment it enters;
the origin segment is common to all routes from o and costs nothing. Costs must be non-negative for A*;
a cost vector with negative entries is reweighted once by a potential (Johnson), which keeps every
shortest path and makes all costs non-negative — if a negative cycle exists, the MaxEnt model diverges too.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import dijkstra

from models import kernels
from models.errors import DivergentRewardError, ProcabError
from models.network.roads import RoadNetwork


class NoRouteError(ProcabError):
    """No path joins the two segments."""


@dataclass(frozen=True)
class Route:
    """A path of segments from an origin to a goal, with the turns it makes and its total cost."""

    segments: NDArray[np.int64]  # (n,) segment ids, origin first, goal last
    turns: NDArray[np.int64]  # (n - 1,) turn ids
    cost: float


class RoutePlanner:
    """Cheapest routes for one cost vector (k,) on one network: A* with landmark (ALT) and great-circle bounds.

    Build one per cost vector (e.g. per weights row) and reuse it: the landmark distances (2 × ``landmarks``
    one-to-all searches) and any reweighting are computed once. A planner built without landmarks can borrow
    another's (``borrow_landmarks``), scaled down to stay a lower bound on its own costs.
    """

    def __init__(self, network: RoadNetwork, turn_cost: NDArray[np.float64], *, landmarks: int = 12) -> None:
        turn_cost = np.ascontiguousarray(turn_cost, dtype=np.float64)
        if turn_cost.shape != (network.n_turns,):
            raise ValueError(f"turn_cost must have shape ({network.n_turns},), got {turn_cost.shape}")
        if not np.all(np.isfinite(turn_cost)):
            raise ValueError("turn costs must be finite")
        self.network = network
        self.turn_cost = turn_cost
        if turn_cost.size and turn_cost.min() < 0.0:
            # Johnson's reweighting c + π_s − π_t ≥ 0 (clipped at 0 against rounding); no per-metre A* bound.
            self._potential = _johnson_potential(network, turn_cost)
            self._search_cost = np.empty_like(turn_cost)
            kernels.reweighted_costs(_turn_graph(network, turn_cost), self._potential, self._search_cost)
            self.cost_per_metre = 0.0
        else:
            self._potential = np.zeros(network.n_segments)
            self._search_cost = np.ascontiguousarray(turn_cost)
            # A* bound: no turn costs less per metre of the segment it enters.
            per_metre = turn_cost / np.maximum(network.length_m[network.turn_targets], 1e-3)
            self.cost_per_metre = float(max(per_metre.min(), 0.0)) if turn_cost.size else 0.0
        self._circle = kernels.GreatCircle(*network.segment_end_radians, self.cost_per_metre)
        self._searched = _turn_graph(network, self._search_cost)  # the graph every search of its own costs takes
        from_landmark, to_landmark = _landmark_distances(network, self._search_cost, landmarks)
        #: the landmark distances its searches are bounded by, with the scale and shift that make them a bound
        #: on its own costs (``borrow_landmarks``; its own: 1 and 0). One tuple, so that borrowing swaps it whole.
        shift = np.zeros(network.n_segments if landmarks > 0 else 0)
        self._landmarks = kernels.Landmarks(from_landmark, to_landmark, 1.0, shift)
        self._owns_landmarks = landmarks > 0
        self._lender: RoutePlanner | None = None
        self._swap = threading.Lock()  # borrowing and building landmarks may run on different threads

    @property
    def nbytes(self) -> int:
        """Bytes of this planner's own arrays (costs, reweighting, its own landmark distances; borrowed ones
        are the lender's)."""
        arrays = [self.turn_cost, self._potential]
        if self._owns_landmarks:
            arrays += [self._landmarks.from_landmark, self._landmarks.to_landmark]
        arrays.append(self._landmarks.shift)  # the shift is its own either way
        shared = self._search_cost is self.turn_cost  # non-negative costs are searched as they are
        return int(sum(a.nbytes for a in arrays) + (0 if shared else self._search_cost.nbytes))

    @property
    def n_landmarks(self) -> int:
        """How many landmarks bound its searches (own or borrowed; 0: plain Dijkstra)."""
        return int(self._landmarks.from_landmark.shape[1])

    def borrow_landmarks(self, lender: RoutePlanner) -> float:
        """Bound this planner's searches by ``lender``'s landmark distances (a planner with landmarks of its own,
        on the same network). With α > 0 such that every turn costs here at least α times what it costs there
        (c ≥ α·c', turn by turn: α at most c/c' where c' > 0, at least c/c' where c' < 0), every path does too,
        so α·(the lender's ALT bound, on its reweighted costs) + φ(s) − φ(g), with φ = π − α·π' from the two
        reweighting potentials, is an admissible and consistent bound on this planner's reweighted costs: the
        same routes, found with less search the closer the two costs are (a user's weights beside the
        population's). α is the largest such value; no-op (returns 0) when there is none (a turn that earns
        here and costs there), when the lender has no landmarks, or when this planner has its own (returns 1).
        Tried once per lender (a pass over every turn)."""
        with self._swap:
            return self._borrow(lender)

    def _borrow(self, lender: RoutePlanner) -> float:
        if self._owns_landmarks:
            return 1.0
        if lender is self._lender:
            return self._landmarks.scale if self.n_landmarks else 0.0
        if lender.network is not self.network:
            raise ValueError("the lender plans on another network")
        self._lender = lender
        lent_from, lent_to, lent_scale, lent_shift = lender._landmarks
        if lent_from.shape[1] == 0:
            return 0.0
        mine, theirs = self.turn_cost, lender.turn_cost
        positive, negative = theirs > 0.0, theirs < 0.0
        if (mine[~positive & ~negative] < 0.0).any():
            return 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            upper = float((mine[positive] / theirs[positive]).min()) if positive.any() else np.inf
            lower = float((mine[negative] / theirs[negative]).max()) if negative.any() else 0.0
        if not (0.0 < upper < np.inf and lower <= upper):
            return 0.0
        # The lender's own bound may be scaled and shifted too (it borrowed): compose the two.
        alpha = upper * lent_scale
        shift = self._potential - upper * (lender._potential - lent_shift)
        self._landmarks = kernels.Landmarks(lent_from, lent_to, alpha, np.ascontiguousarray(shift))
        return alpha

    def build_landmarks(self, count: int) -> None:
        """Landmarks of its own from now on (2 × ``count`` one-to-all searches on its costs, 2·m·count floats),
        in place of borrowed ones: the exact ALT bound for its costs, not the lender's scaled down. Kept only
        when some, and as many as it borrowed, reach every segment both ways. Searches running meanwhile keep the
        bound they started with; every bound gives the same routes."""
        if self._owns_landmarks or count <= 0:
            return
        from_landmark, to_landmark = _landmark_distances(self.network, self._search_cost, count)
        with self._swap:
            if from_landmark.shape[1] == 0 or from_landmark.shape[1] < self.n_landmarks:
                return  # none reach everything both ways, or fewer than it borrowed: it keeps what it has
            self._landmarks = kernels.Landmarks(from_landmark, to_landmark, 1.0, np.zeros(self.network.n_segments))
            self._owns_landmarks = True

    def cheapest_between(
        self,
        sources: NDArray[np.int64],
        start_costs: NDArray[np.float64],
        targets: NDArray[np.int64],
        end_costs: NDArray[np.float64],
    ) -> tuple[int, int, Route] | None:
        """The cheapest pair over many starts and many ends, each priced ``start_costs[i]`` + route cost +
        ``end_costs[j]`` (prices of any sign): (i, j, the route from ``sources[i]`` to ``targets[j]``), or None
        when no target is reachable. One compiled A* from every start at once, guided by the landmarks towards
        the whole set of ends, that stops as soon as the best pair is certain (``kernels.cheapest_to_any``), on
        the reweighted costs."""
        m = self.network.n_segments
        sources = np.ascontiguousarray(sources, dtype=np.int64)
        targets = np.ascontiguousarray(targets, dtype=np.int64)
        start_costs = np.asarray(start_costs, dtype=np.float64)
        end_costs = np.asarray(end_costs, dtype=np.float64)
        for name, segments in (("sources", sources), ("targets", targets)):
            if segments.size and not (0 <= segments.min() and segments.max() < m):
                raise ValueError(f"{name} must be segments in 0..{m - 1}")
        distance = np.full(m, np.inf)
        predecessor = np.full(m, -1, dtype=np.int64)
        j = kernels.cheapest_to_any(
            self._searched,
            sources,
            np.ascontiguousarray(start_costs - self._potential[sources]),
            targets,
            np.ascontiguousarray(end_costs + self._potential[targets]),
            self._landmarks,
            distance,
            predecessor,
        )
        if j < 0:
            return None
        turns = []
        at = int(targets[j])
        while predecessor[at] >= 0:
            turn = int(predecessor[at])
            turns.append(turn)
            at = int(self.network.turn_sources[turn])
        here = np.nonzero(sources == at)[0]
        i = int(here[np.argmin(start_costs[here])])
        turn_ids = np.array(turns[::-1], dtype=np.int64)
        segments = np.concatenate([[at], self.network.turn_targets[turn_ids]]).astype(np.int64)
        return i, int(j), Route(segments=segments, turns=turn_ids, cost=float(self.turn_cost[turn_ids].sum()))

    def tree_sums(self, origin: int, values: NDArray[np.float64]) -> NDArray[np.float64]:
        """(m, c): for every segment, the sum of ``values`` (m, c) over the segments after ``origin`` on the
        cheapest route to it, the segment itself included (0 at the origin, NaN out of reach). One
        one-to-all Dijkstra on the (reweighted, non-negative) costs: the cheapest routes are the same."""
        m = self.network.n_segments
        if not 0 <= origin < m:
            raise ValueError(f"origin segment {origin} is not in 0..{m - 1}")
        values = np.ascontiguousarray(values, dtype=np.float64).reshape(m, -1)
        distance, predecessor = dijkstra(self._search_graph, directed=True, indices=origin, return_predecessors=True)
        reached = np.flatnonzero(np.isfinite(distance))
        order = reached[np.argsort(distance[reached], kind="stable")].astype(np.int64)
        out = np.full(values.shape, np.nan)
        out[reached] = 0.0
        kernels.tree_path_sums(order, np.where(predecessor < 0, -1, predecessor).astype(np.int64), values, out)
        return out

    def sums_to(self, origin: int, targets: NDArray[np.int64], values: NDArray[np.float64]) -> NDArray[np.float64]:
        """(q, c): for each of ``targets`` (q,), the sum of ``values`` (m, c) over the segments after ``origin``
        on the cheapest route to it (as ``tree_sums``, NaN out of reach), by one search that stops once every
        target is reached, guided towards those not yet reached by the planner's landmarks (its own or
        borrowed; ``kernels.sums_to_targets``) — for a few targets, far less work than the whole tree (a
        Dijkstra out to the farthest; ``benchmarks.core`` compares them)."""
        return self.sums_and_route(origin, targets, values, None)[0]

    def sums_and_route(
        self, origin: int, targets: NDArray[np.int64], values: NDArray[np.float64], goal: int | None
    ) -> tuple[NDArray[np.float64], Route | None]:
        """``sums_to`` and, from the same search, the cheapest route to ``goal`` (one of ``targets``; None when
        it is out of reach or not asked): a live update's ETAs and its remaining route in one search."""
        m = self.network.n_segments
        if not 0 <= origin < m:
            raise ValueError(f"origin segment {origin} is not in 0..{m - 1}")
        values = np.ascontiguousarray(values, dtype=np.float64).reshape(m, -1)
        targets = np.ascontiguousarray(targets, dtype=np.int64)
        if goal is not None and goal not in targets:
            raise ValueError(f"goal {goal} is not among the targets")
        out = np.full((targets.shape[0], values.shape[1]), np.nan)
        back = np.full(m, -1, dtype=np.int64)
        network = self.network
        kernels.sums_to_targets(
            self._searched, network.turn_sources, origin, targets, values, out, back, self._landmarks
        )
        if goal is None or (goal != origin and back[goal] < 0):
            return out, None
        return out, self._walk_back(origin, goal, back)

    @cached_property
    def _search_graph(self) -> sp.csr_matrix:
        """(m, m) the searched costs as a sparse graph (a zero cost stored as a tiny one: scipy drops zeros)."""
        m = self.network.n_segments
        return sp.csr_matrix(
            (np.maximum(self._search_cost, 1e-300), self.network.turn_targets, self.network.turn_offsets), shape=(m, m)
        )

    def route(self, origin: int, goal: int, *, turn_cost: NDArray[np.float64] | None = None) -> Route:
        """The cheapest route from ``origin`` to ``goal`` (``turn_cost`` overrides the costs for one search,
        e.g. with penalties; it must be ≥ the planner's costs for the bound to stay admissible)."""
        m = self.network.n_segments
        for name, segment in (("origin", origin), ("goal", goal)):
            if not 0 <= segment < m:
                raise ValueError(f"{name} segment {segment} is not in 0..{m - 1}")
        cost = self._search_cost if turn_cost is None else np.ascontiguousarray(turn_cost, dtype=np.float64)
        distance = np.full(m, np.inf)
        predecessor = np.full(m, -1, dtype=np.int64)
        graph = self._searched if turn_cost is None else _turn_graph(self.network, cost)
        settled = kernels.astar(graph, self._circle, self._landmarks, origin, goal, distance, predecessor)
        if settled < 0:
            raise NoRouteError(f"no route from segment {origin} to segment {goal}")
        return self._walk_back(origin, goal, predecessor)

    def _walk_back(self, origin: int, goal: int, back: NDArray[np.int64]) -> Route:
        """The route to ``goal`` from the turn into each segment on its way from ``origin`` (``back``)."""
        turns = []
        at = goal
        while at != origin:
            j = int(back[at])
            turns.append(j)
            at = int(self.network.turn_sources[j])
        turn_ids = np.array(turns[::-1], dtype=np.int64)
        segments = np.concatenate([[origin], self.network.turn_targets[turn_ids]]).astype(np.int64)
        return Route(segments=segments, turns=turn_ids, cost=float(self.turn_cost[turn_ids].sum()))

    def alternatives(
        self, origin: int, goal: int, k: int, *, max_overlap: float = 0.7, penalty: float = 0.6
    ) -> list[Route]:
        """Up to ``k`` routes, the cheapest first, each sharing at most ``max_overlap`` of its length with
        every route before it. Found by penalising the segments of accepted routes (×(1 + penalty)) and
        searching again, as routing engines do; costs reported are the true, unpenalised ones."""
        if k < 1:
            raise ValueError("k must be at least 1")
        best = self.route(origin, goal)
        routes = [best]
        length = self.network.length_m
        penalised = self._search_cost.copy()
        for _ in range(3 * k):
            if len(routes) >= k:
                break
            on_route = np.zeros(self.network.n_segments, dtype=bool)
            on_route[routes[-1].segments] = True
            penalised = np.where(on_route[self.network.turn_targets], penalised * (1.0 + penalty), penalised)
            candidate = self.route(origin, goal, turn_cost=penalised)
            candidate = Route(candidate.segments, candidate.turns, float(self.turn_cost[candidate.turns].sum()))
            own = length[candidate.segments].sum()
            if own <= 0.0:
                continue
            overlaps = [length[np.intersect1d(candidate.segments, other.segments)].sum() / own for other in routes]
            if max(overlaps) <= max_overlap:
                routes.append(candidate)
        return sorted(routes, key=lambda r: r.cost)


def _landmark_distances(
    network: RoadNetwork, turn_cost: NDArray[np.float64], count: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(m, L) costs from and to L landmarks, chosen greedily far apart (each the segment farthest from those
    already chosen), for the ALT bound. Landmarks that do not reach every segment both ways are dropped.
    Compiled searches that let go of the interpreter lock (``kernels.one_to_all``): a row's landmarks are built
    beside the requests it serves."""
    m = network.n_segments
    count = min(count, m)
    if count == 0:
        empty = np.zeros((m, 0))
        return empty, empty
    turn_cost = np.ascontiguousarray(turn_cost, dtype=np.float64)
    # The reverse graph, for the costs to a landmark: turns grouped by the segment they enter.
    by_target = np.argsort(network.turn_targets, kind="stable")
    reverse = kernels.Sparse(
        np.concatenate([[0], np.cumsum(np.bincount(network.turn_targets, minlength=m))]).astype(np.int64),
        np.ascontiguousarray(network.turn_sources[by_target]),
        np.ascontiguousarray(turn_cost[by_target]),
    )
    forward = _turn_graph(network, turn_cost)
    chosen = [int(np.argmax(network.length_m))]
    from_landmark, to_landmark = np.empty((count, m)), np.empty((count, m))
    nearest = np.full(m, np.inf)
    for i in range(count):
        landmark = chosen[-1]
        kernels.one_to_all(forward, landmark, from_landmark[i])
        kernels.one_to_all(reverse, landmark, to_landmark[i])
        nearest = np.minimum(nearest, np.where(np.isfinite(from_landmark[i]), from_landmark[i], 0.0))
        if len(chosen) < count:
            chosen.append(int(np.argmax(nearest)))
    from_landmark, to_landmark = from_landmark.T, to_landmark.T
    # A landmark bound is only valid where the landmark reaches, and is reached from, everything.
    usable = np.isfinite(from_landmark).all(axis=0) & np.isfinite(to_landmark).all(axis=0)
    return np.ascontiguousarray(from_landmark[:, usable]), np.ascontiguousarray(to_landmark[:, usable])


def _turn_graph(network: RoadNetwork, turn_cost: NDArray[np.float64]) -> kernels.Sparse:
    """The turn graph by rows with ``turn_cost`` (k,) per turn, as the compiled searches take it."""
    return kernels.Sparse(network.turn_offsets, network.turn_targets, np.ascontiguousarray(turn_cost, dtype=np.float64))


def _johnson_potential(network: RoadNetwork, turn_cost: NDArray[np.float64]) -> NDArray[np.float64]:
    """π with c_{s→t} + π_s − π_t ≥ 0 for every turn (distances from a virtual source joined to all; compiled
    label correction: SciPy's Bellman–Ford relaxes every turn m times even without a negative cost)."""
    potential, feasible = kernels.feasible_potential(_turn_graph(network, turn_cost))
    if not feasible:
        raise DivergentRewardError("a cycle of turns has negative cost: the route and Z are unbounded")
    return np.asarray(potential, dtype=np.float64)


def profile_turn_costs(network: RoadNetwork, profile: str, travel_time_s: NDArray[np.float64]) -> NDArray:
    """(k,) turn costs for the fixed profiles: ``fastest`` (seconds) or ``shortest`` (metres) of the
    entered segment."""
    if profile == "fastest":
        return np.asarray(travel_time_s[network.turn_targets], dtype=np.float64)
    if profile == "shortest":
        return np.asarray(network.length_m[network.turn_targets], dtype=np.float64)
    raise ValueError(f"unknown profile {profile!r}: use 'fastest' or 'shortest'")
