"""The embedded demo behind ``make run``: simulated drivers on the synthetic city go into the database,
a training job learns their weights, and the active weights predict a new trip."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from app.catalog import register_current_network
from app.db import queries
from app.db.engine import transaction
from app.io.artifacts import load_network
from app.jobs.executors import Executor
from app.jobs.worker import train_now
from models.destinations import DestinationTracker, SegmentIndex, destination_prior, places
from models.drivers import path_polyline, planted_drivers, simulate_trips
from models.features import travel_time_s
from models.graph import TurnGraph
from models.metrics import route_match
from models.planning import RoutePlanner, profile_turn_costs

#: simulated trips start on 2026-07-01 (epoch seconds), one every ten minutes
DEMO_EPOCH = 1_782_864_000.0


@dataclass(frozen=True)
class DemoReport:
    trips_added: int
    users: int
    job_id: int
    training: dict[str, Any]
    population_cosine: float
    user_cosine_median: float
    map_route_match: float
    fastest_route_match: float
    destination_found: bool
    served_from: str
    example_user: str
    example_origin: tuple[float, float]
    example_destination: tuple[float, float]


def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


def run_demo(
    factory: sessionmaker[Session],
    data_dir: Path,
    network_name: str,
    seed: int,
    executor: Executor,
    say: Callable[[str], None],
    on_progress: Callable[[float, str], None] | None = None,
) -> DemoReport:
    """Simulate 2 groups × 3 drivers × 25 trips from planted weights, store them, train, and predict."""
    artifact = load_network(data_dir, network_name)
    network = artifact.network
    graph = TurnGraph(network, artifact.features)
    rng = np.random.default_rng(seed)
    say("simulating 2 groups × 3 drivers × 25 trips from planted weights")
    population, _, drivers = planted_drivers(graph, 2, 3, rng)
    trips = simulate_trips(graph, drivers, 25, rng)
    new_trips = []
    for i, trip in enumerate(trips):
        line = path_polyline(network, trip.segments)
        times = DEMO_EPOCH + 600.0 * i + 5.0 * np.arange(line.shape[0])
        new_trips.append(
            queries.NewTrip(
                user=f"driver-{trip.user}",
                external_id=f"sim-{seed}-{i}",
                source="simulated",
                points=[[float(x), float(y), float(t)] for (x, y), t in zip(line, times, strict=True)],
                segment_path=[int(s) for s in trip.segments],
                matched_share=1.0,
                breaks=0,
            )
        )
    with transaction(factory) as session:
        row = register_current_network(session, data_dir, network_name)
        network_id = row.id
        queries.upsert_users(session, rows=[(f"driver-{d.user}", str(d.group), {"planted": True}) for d in drivers])
        added, _ = queries.add_trips(session, network=row, trips=new_trips)
    say(f"stored {added} new trips; training population, group and per-driver weights")
    job_id, result = train_now(
        factory, data_dir=data_dir, network_id=network_id, executor=executor, on_progress=on_progress
    )

    say("predicting a new trip of the first driver from the active weights")
    driver = drivers[0]
    with factory() as session:
        weights, served_from = queries.weights_for_user(session, network_id=network_id, user=f"driver-{driver.user}")
        active = queries.active_weights(session, network_id=network_id)
        served = graph.with_segment_rewards(queries.segment_rewards_of(session, weights))  # θ with its residuals
    theta = np.asarray(weights.theta)
    user_cosines = [
        _cosine(np.asarray(active[("user", f"driver-{d.user}")].theta), d.theta)
        for d in drivers
        if ("user", f"driver-{d.user}") in active
    ]
    new_trip = simulate_trips(graph, [driver], 1, rng, min_distance_m=1500.0)[0].segments
    origin, goal = int(new_trip[0]), int(new_trip[-1])
    personal = RoutePlanner(network, -served.rewards(theta)).route(origin, goal)
    fastest = RoutePlanner(network, profile_turn_costs(network, "fastest", travel_time_s(network))).route(origin, goal)
    index = SegmentIndex(network)
    past_ends = np.array([t.segments[-1] for t in trips if t.user == driver.user], dtype=np.int64)
    all_ends = np.array([t.segments[-1] for t in trips], dtype=np.int64)
    tracker = DestinationTracker(served.solver(theta), destination_prior(network, index, past_ends, all_ends), origin)
    top = places(index, np.exp(tracker.update(int(new_trip[len(new_trip) // 2]))), 3)
    return DemoReport(
        trips_added=added,
        users=len(drivers),
        job_id=job_id,
        training=result,
        population_cosine=_cosine(np.asarray(active[("population", "")].theta), population),
        user_cosine_median=float(np.median(user_cosines)) if user_cosines else float("nan"),
        map_route_match=route_match(network.length_m, new_trip, personal.segments),
        fastest_route_match=route_match(network.length_m, new_trip, fastest.segments),
        destination_found=any(goal in place.segments for place in top),
        served_from=served_from,
        example_user=f"driver-{driver.user}",
        example_origin=tuple(float(v) for v in network.geometry(origin)[0]),  # type: ignore[arg-type]
        example_destination=tuple(float(v) for v in network.geometry(goal)[-1]),  # type: ignore[arg-type]
    )
