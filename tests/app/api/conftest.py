"""A served world for the API tests: a small synthetic city, simulated drivers, trained weights, keys."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.api import create_app
from app.auth import new_key
from app.db.engine import make_engine, session_factory, transaction
from app.db.migrate import upgrade
from app.jobs.executors import LocalExecutor
from app.jobs.training import TrainingParameters
from app.jobs.worker import train_now
from app.settings import get_settings
from models.evaluation.drivers import path_polyline, simulate_trips
from models.maxent.graph import TurnGraph
from tests.app.seed import seed_drivers
from tests.conftest import empty_database

FAST = TrainingParameters(strengths=(4.0, 32.0), max_iter=40)


@dataclass
class World:
    url: str
    data_dir: Path
    factory: object
    network: object
    graph: TurnGraph
    network_id: int
    drivers: list
    admin_key: str
    client_key: str  # bound to `user`
    open_key: str  # a client key bound to no user
    user: str
    fresh_trips: list = field(default_factory=list)  # simulated, not stored: for live tests

    def settings(self, **overrides):
        # Tests send far more than a client would: no rate limit unless a test sets one.
        unlimited = {"rate_limit_per_s": 1e9, "rate_limit_burst": 1e9}
        return get_settings(
            **{"data_dir": self.data_dir, "database_url": self.url, "embedded_worker": False, **unlimited, **overrides}
        )

    def headers(self, key=None):
        return {"Authorization": f"Bearer {key or self.admin_key}"}

    def timed_points(self, segments, start=1.8e9, spacing_s=5.0):
        line = path_polyline(self.network, np.asarray(segments))
        return [[float(x), float(y), start + spacing_s * i] for i, (x, y) in enumerate(line)]

    def start_trip(self, client, key=None) -> str:
        """A new live trip of ``user``: its id."""
        return client.post("/v1/trips", json={"user_id": self.user}, headers=self.headers(key)).json()["trip_id"]

    def post_each_point(self, client, trip_id, points, key=None, k=3):
        """Each (lon, lat, t) point in a request of its own, as a phone sends them: yields each response."""
        for seq, (lon, lat, t) in enumerate(points):
            yield client.post(
                f"/v1/trips/{trip_id}/points",
                json={"points": [{"seq": seq, "lon": lon, "lat": lat, "t": t}], "k": k},
                headers=self.headers(key),
            )


def build_world(url: str, data_dir: Path) -> World:
    upgrade(url)
    factory = session_factory(make_engine(url))
    rng = np.random.default_rng(21)
    network, graph, _, drivers, network_id = seed_drivers(
        factory, data_dir, rng, segments=2000, trips_per_user=12, min_distance_m=1200.0
    )
    train_now(factory, data_dir=data_dir, network_id=network_id, parameters=FAST, executor=LocalExecutor(1))
    user = str(drivers[0].user)
    with transaction(factory) as session:
        admin_key, _ = new_key(session, role="admin")
        client_key, _ = new_key(session, role="client", user=user)
        open_key, _ = new_key(session, role="client")
    fresh = simulate_trips(graph, [drivers[0]], 3, rng, min_distance_m=1500.0)
    return World(
        url, data_dir, factory, network, graph, network_id, drivers, admin_key, client_key, open_key, user,
        [t.segments for t in fresh],
    )  # fmt: skip


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def world(request, tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("world")
    with empty_database(request.param, data_dir) as url:
        yield build_world(url, data_dir)


@pytest.fixture(scope="module")
def client(world):
    with TestClient(create_app(world.settings())) as test_client:
        test_client.app.state.procab.warmup.join(120)  # its own puts into the caches happen before any test's
        yield test_client
