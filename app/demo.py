"""The offline demo behind ``make run``: a synthetic city, simulated drivers, learning and predictions."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from models.destinations import DestinationTracker, SegmentIndex, destination_prior, places
from models.drivers import planted_drivers, simulate_trips
from models.features import travel_time_s, turn_features
from models.graph import TurnGraph
from models.inference import segment_visits
from models.learning import fit_hierarchical, trip_data
from models.metrics import route_match
from models.network import RoadNetwork
from models.planning import RoutePlanner, profile_turn_costs


@dataclass(frozen=True)
class DemoReport:
    trips: int
    users: int
    population_cosine: float
    user_cosine_median: float
    user_strength: float
    map_route_match: float
    fastest_route_match: float
    destination_found: bool
    densest_segments: list[int]


def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


def run_offline_demo(network: RoadNetwork, seed: int, say: Callable[[str], None]) -> DemoReport:
    """Simulate drivers with planted weights on ``network``, learn them back, and predict a new trip."""
    rng = np.random.default_rng(seed)
    graph = TurnGraph(network, turn_features(network))
    say("simulating 2 groups × 3 drivers × 25 trips from planted weights")
    population, _, drivers = planted_drivers(graph, 2, 3, rng)
    trips = simulate_trips(graph, drivers, 25, rng)
    data = trip_data(graph, [t.segments for t in trips])
    say("learning population, group and per-driver weights (shrinkage chosen on held-out trips)")
    weights = fit_hierarchical(
        graph, data, [t.user for t in trips], [t.group for t in trips], strengths=(4.0, 16.0, 64.0), rng=rng
    )
    user_cosines = [_cosine(weights.users[d.user], d.theta) for d in drivers]

    say("predicting a new trip of the first driver")
    driver = drivers[0]
    new_trip = simulate_trips(graph, [driver], 1, rng, min_distance_m=1500.0)[0].segments
    theta = weights.theta_for(driver.user, driver.group)
    origin, goal = int(new_trip[0]), int(new_trip[-1])
    personal = RoutePlanner(network, -graph.rewards(theta)).route(origin, goal)
    fastest = RoutePlanner(network, profile_turn_costs(network, "fastest", travel_time_s(network))).route(origin, goal)
    solver = graph.solver(theta)
    visits = segment_visits(solver.log_z_from(origin), solver.log_z_to(goal), origin)
    index = SegmentIndex(network)
    past_ends = np.array([t.segments[-1] for t in trips if t.user == driver.user], dtype=np.int64)
    all_ends = np.array([t.segments[-1] for t in trips], dtype=np.int64)
    tracker = DestinationTracker(solver, destination_prior(network, index, past_ends, all_ends), origin)
    halfway = int(new_trip[len(new_trip) // 2])
    top = places(index, np.exp(tracker.update(halfway)), 3)
    return DemoReport(
        trips=data.n_trips,
        users=len(drivers),
        population_cosine=_cosine(weights.population, population),
        user_cosine_median=float(np.median(user_cosines)),
        user_strength=weights.user_strength,
        map_route_match=route_match(network.length_m, new_trip, personal.segments),
        fastest_route_match=route_match(network.length_m, new_trip, fastest.segments),
        destination_found=any(goal in place.segments for place in top),
        densest_segments=[int(s) for s in np.argsort(-visits)[:5]],
    )
