"""Routes and path densities under a resolved request's weights (MAP routes, alternatives, their model
probabilities P(route | origin, goal), and the expected visits of seed Eq. 13)."""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray

from app.services.cache import Observers
from app.services.registry import Registry, Resolved
from models.matching.endpoints import Endpoint, EndpointRoute, best_route
from models.maxent.inference import segment_visits
from models.network.planning import NoRouteError, Route, RoutePlanner


class Routing:
    """Route requests: the endpoints' choice, the routes and their probabilities, path densities."""

    def __init__(self, registry: Registry, observers: Observers | None = None) -> None:
        self.registry = registry
        self._on_solve = (observers or Observers()).solve

    def routes(
        self,
        resolved: Resolved,
        chosen: EndpointRoute,
        profile: str,
        alternatives: int,
        fastest: tuple[RoutePlanner, NDArray[np.float64]] | None = None,
    ) -> list[tuple[Route, float | None]]:
        """The chosen route and up to ``alternatives − 1`` others between its segments, the profile's best
        first (for personalized: the most probable), each with its model probability P(route | origin, goal)
        (None when the network has no trained weights). ``fastest``: the fastest profile's planner and segment
        times (default: posted speeds)."""
        served, weights = resolved.network, resolved.weights_or_none
        fastest_planner = served.fastest if fastest is None else fastest[0]
        planners = {"fastest": fastest_planner, "shortest": served.shortest}
        origin, goal = chosen.origin.segment, chosen.destination.segment
        found = [chosen.route]
        if alternatives > 1 and origin != goal:
            planner = self.registry.search_planner(resolved.weights) if profile == "personalized" else planners[profile]
            started = time.perf_counter()
            found = planner.alternatives(origin, goal, alternatives)
            self._on_solve("route", time.perf_counter() - started)
        if chosen.route.segments.shape[0] == 1:  # ahead on one segment: no turn, so no other way
            return [(chosen.route, 1.0)]
        if weights is None:
            return [(route, None) for route in found]
        started = time.perf_counter()
        log_z = weights.solver.log_z_between(origin, goal)
        self._on_solve("partition", time.perf_counter() - started)
        cost = weights.planner.turn_cost  # −rewards
        # In the planner's order: cheapest under the profile first (under the weights that is the most probable).
        return [(route, float(np.exp(-cost[route.turns].sum() - log_z))) for route in found]

    def choose_endpoints(
        self,
        resolved: Resolved,
        origins: list[Endpoint],
        destinations: list[Endpoint],
        profile: str,
        fastest: tuple[RoutePlanner, NDArray[np.float64]] | None = None,
    ) -> EndpointRoute:
        """The route's first and last points among the candidates (``models.matching.endpoints.best_route``), chosen
        under the profile's costs: the served weights price each candidate's snap distance too (their costs
        are negative log-probabilities); fastest and shortest take the cheapest route from the candidates."""
        served = resolved.network
        fastest_planner, fastest_s = (served.fastest, served.travel_time_s) if fastest is None else fastest
        if profile == "personalized":
            planner, along = self.registry.search_planner(resolved.weights), resolved.weights.along_cost
        else:
            planner, along = {
                "fastest": (fastest_planner, fastest_s),
                "shortest": (served.shortest, served.network.length_m),
            }[profile]
        started = time.perf_counter()
        chosen = best_route(
            planner, origins, destinations, along, snap_weight=1.0 if profile == "personalized" else 0.0
        )
        self._on_solve("route", time.perf_counter() - started)
        return chosen

    def path_density(self, resolved: Resolved, origin: int, goal: int) -> NDArray[np.float64]:
        """(m,) expected visits of each segment on a trip origin → goal (seed Eq. 13)."""
        solver = resolved.weights.solver
        started = time.perf_counter()
        log_from, log_to = solver.log_z_from(origin), solver.log_z_to(goal)
        self._on_solve("partition", time.perf_counter() - started)
        if not np.isfinite(log_to[origin]):
            raise NoRouteError(f"no route from segment {origin} to segment {goal}")
        return segment_visits(log_from, log_to, origin)
