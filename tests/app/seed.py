"""Simulated drivers stored in a database, as the training and API tests need them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from app.catalog import register_current_network
from app.db import queries
from app.db.engine import transaction
from app.io.artifacts import save_network
from models.evaluation.drivers import planted_drivers, simulate_trips
from models.maxent.graph import TurnGraph
from models.network.features import turn_features
from models.network.synthetic import synthetic_city


def seed_drivers(
    factory: Any,
    data_dir: Path,
    rng: np.random.Generator,
    *,
    segments: int,
    users_per_group: int = 2,
    trips_per_user: int = 10,
    min_distance_m: float = 800.0,
) -> tuple[Any, TurnGraph, np.ndarray, list, int]:
    """A synthetic city saved as network "town", 2 groups of planted drivers and their trips stored (one
    a minute, so the latest are held out): (network, graph, population θ, drivers, network row id)."""
    network, _ = synthetic_city(segments, rng)
    save_network(data_dir, "town", network)
    graph = TurnGraph(network, turn_features(network))
    population, _, drivers = planted_drivers(graph, 2, users_per_group, rng)
    trips = simulate_trips(graph, drivers, trips_per_user, rng, min_distance_m=min_distance_m)
    stored = [
        queries.NewTrip(str(t.user), f"t{i}", "simulated", [[0.0, 0.0, 1.7e9 + 60 * i]], t.segments.tolist(), 1, 0)
        for i, t in enumerate(trips)
    ]
    with transaction(factory) as session:
        row = register_current_network(session, data_dir, "town")
        queries.upsert_users(session, rows=[(str(d.user), str(d.group), {}) for d in drivers])
        queries.add_trips(session, network=row, trips=stored)
        network_id = row.id
    return network, graph, population, drivers, network_id
