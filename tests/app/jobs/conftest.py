from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from app.catalog import register_current_network
from app.db import queries
from app.db.engine import transaction
from app.io.artifacts import save_network
from models.drivers import planted_drivers, simulate_trips
from models.features import turn_features
from models.graph import TurnGraph
from models.synthetic import synthetic_city


@dataclass
class TrainingSetup:
    url: str
    factory: object
    data_dir: Path
    network_id: int
    population: np.ndarray
    drivers: list


@pytest.fixture
def training_setup(database, tmp_path):
    """A migrated database holding a small synthetic city and 2 groups × 2 drivers × 10 simulated trips."""
    url, factory = database
    rng = np.random.default_rng(12)
    network, _ = synthetic_city(1500, rng)
    save_network(tmp_path, "town", network)
    graph = TurnGraph(network, turn_features(network))
    population, _, drivers = planted_drivers(graph, 2, 2, rng)
    trips = simulate_trips(graph, drivers, 10, rng)
    with transaction(factory) as session:
        row = register_current_network(session, tmp_path, "town")
        queries.upsert_users(session, rows=[(str(d.user), str(d.group), {}) for d in drivers])
        queries.add_trips(
            session,
            network=row,
            trips=[
                queries.NewTrip(
                    str(t.user), f"t{i}", "simulated", [[0.0, 0.0, 1.7e9 + 60 * i]], t.segments.tolist(), 1, 0
                )
                for i, t in enumerate(trips)
            ],
        )
        network_id = row.id
    return TrainingSetup(url, factory, tmp_path, network_id, population, drivers)
