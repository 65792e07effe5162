"""What serving keeps between requests: trip ends and destination priors that follow the stored trips, the
weights rows within their memory cap, and the cache they live in."""

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import delete, insert, select

from app.api import create_app
from app.db import queries
from app.db.engine import transaction
from app.db.tables import Network, Trip
from app.services.predictor import Predictor
from tests.app.api.test_api import od


def test_trip_ends_are_cached_per_user_and_refreshed_by_a_new_trip(world):
    from app.db import queries
    from app.db.engine import transaction
    from app.db.tables import Network
    from app.services.predictor import Predictor

    predictor = Predictor(world.data_dir)
    other = str(world.drivers[1].user)
    with world.factory() as session:
        mine = predictor.destinations.trip_ends(session, world.network_id, world.user)
        theirs = predictor.destinations.trip_ends(session, world.network_id, other)
        everyone = predictor.destinations.trip_ends(session, world.network_id, None)
        assert predictor.destinations.trip_ends(session, world.network_id, "nobody").size == 0
        # An unknown user has no trips, and still gets a prior (everyone's ends).
        assert predictor.destinations.trip_ends(session, world.network_id, "nobody").shape == (0, 2)
    assert mine.size and theirs.size and everyone.size >= mine.size + theirs.size
    assert not np.array_equal(mine, theirs)
    path = world.fresh_trips[0].tolist()
    with transaction(world.factory) as session:
        network = session.get(Network, world.network_id)
        queries.add_trips(
            session, network=network, trips=[queries.NewTrip(world.user, "ends-test", "simulated", [], path, 1.0, 0)]
        )
    with world.factory() as session:
        refreshed = predictor.destinations.trip_ends(session, world.network_id, world.user)
        assert np.array_equal(predictor.destinations.trip_ends(session, world.network_id, other), theirs)
    # Rows are (first, last) segments of each trip.
    assert refreshed.shape == (mine.shape[0] + 1, 2)
    assert sorted(map(tuple, refreshed.tolist())) == sorted([*map(tuple, mine.tolist()), (path[0], path[-1])])
    # A piece of a trip (seen between entering and leaving the map) teaches routes, but its ends are no
    # origin and destination: the priors never see them.
    piece = world.fresh_trips[1].tolist()
    with transaction(world.factory) as session:
        network = session.get(Network, world.network_id)
        queries.add_trips(
            session,
            network=network,
            trips=[queries.NewTrip(world.user, "piece-test", "cabspotting", [], piece, 1.0, 0, kind="piece")],
        )
    with world.factory() as session:
        assert np.array_equal(predictor.destinations.trip_ends(session, world.network_id, world.user), refreshed)
        assert len(queries.training_trips(session, network_id=world.network_id, users=[world.user])) == len(mine) + 2
    # One entry per user (and everyone's): a newer trip replaces the older ends instead of piling up beside them.
    assert len(predictor.destinations._ends) == 3


def test_the_destination_prior_weighs_own_ends_as_training_chose(world):
    """Serving reads how much a driver's own past ends count from the active population row (training chose it
    on held-out ends); at ∞ a driver's prior is everyone's, as a driver without trips gets."""
    import math

    from app.db import queries
    from app.db.tables import Network
    from app.services.predictor import Predictor
    from models.maxent.destinations import PriorChoice

    predictor = Predictor(world.data_dir)
    with world.factory() as session:
        network = session.get(Network, world.network_id)
        resolved = predictor.registry.resolve(session, network, world.user)
        stored = queries.destination_prior_choice(session, network_id=world.network_id)
        assert resolved.prior_choice == stored
        served = resolved.network
        origin = int(world.fresh_trips[0][0])
        everyone = predictor.destinations.prior(
            session, served, "nobody", origin, choice=PriorChoice(user_trust_trips=math.inf)
        )
        alone = predictor.destinations.prior(
            session, served, world.user, origin, choice=PriorChoice(user_trust_trips=math.inf)
        )
        own = predictor.destinations.prior(
            session, served, world.user, origin, choice=PriorChoice(user_trust_trips=1.0)
        )
    np.testing.assert_allclose(alone, everyone)
    assert not np.allclose(own, everyone)  # the driver's own ends, weighed in


def test_the_weights_cache_stays_within_its_memory_cap_and_rebuilds_what_it_dropped(world):
    """A cap of about two rows: routes for many users keep at most that much solver state (reported at
    /metrics), the least recently used rows go first, and a dropped row's next answer is the same."""
    _, origin, destination = od(world)
    users = [str(d.user) for d in world.drivers[:6]]

    def route(client, user):
        response = client.get(
            "/v1/routes",
            params={"origin": origin, "destination": destination, "user_id": user},
            headers=world.headers(),
        )
        assert response.status_code == 200, response.text
        return response.json()

    with TestClient(create_app(world.settings())) as probe:  # how big one row is here
        probe.app.state.procab.warmup.join(120)  # its row is put when warmed: no put after the routes below
        route(probe, users[0])
        cached = (
            probe.app.state.procab.predictor.registry._weights
        )  # the population's row (warmed at start) and the user's
        row_bytes = max(cached._sizes.values())
    assert row_bytes > 0
    cap_mb = 2.5 * row_bytes / 2**20
    with TestClient(create_app(world.settings(weights_cache_mb=cap_mb))) as client:
        predictor = client.app.state.procab.predictor
        client.app.state.procab.warmup.join(120)
        first = route(client, users[0])
        for user in users[1:]:
            route(client, user)
            assert predictor.registry._weights.nbytes <= cap_mb * 2**20
        assert len(predictor.registry._weights) == 2  # the two most recent rows
        metrics = client.get("/metrics", headers=world.headers()).text
        reported = [line for line in metrics.splitlines() if line.startswith('procab_cache_bytes{cache="weights"}')]
        assert reported and float(reported[0].split()[-1]) == predictor.registry._weights.nbytes
        again = route(client, users[0])  # dropped long ago: rebuilt, same answer
        assert again["routes"][0]["segments"] == first["routes"][0]["segments"]
        assert again["routes"][0]["probability"] == pytest.approx(first["routes"][0]["probability"], rel=1e-12)


def test_startup_warms_the_population_row_and_touches_what_the_cache_may_take_within_its_cap(world):
    """At start the served network's fallback row is built and memory for the network's active rows (each
    that row's size) is touched ahead, never past the cache's cap (whole chunks); off with pretouch=false."""
    from app.db.queries import count_active_weights
    from app.memory import CHUNK

    with world.factory() as db:
        rows = count_active_weights(db, network_id=world.network_id)
    assert rows > 2
    with TestClient(create_app(world.settings())) as client:
        client.app.state.procab.warmup.join(120)
        predictor = client.app.state.procab.predictor
        assert len(predictor.registry._weights) == 1  # the population's (or default group's) row, before any request
        row_bytes = predictor.registry._weights.nbytes
        assert predictor.registry.pretouched == -(-rows * row_bytes // CHUNK) * CHUNK
    cap_mb = 1.5 * row_bytes / 2**20
    with TestClient(create_app(world.settings(weights_cache_mb=cap_mb))) as client:
        client.app.state.procab.warmup.join(120)
        assert client.app.state.procab.predictor.registry.pretouched == -(-int(cap_mb * 2**20) // CHUNK) * CHUNK
    with TestClient(create_app(world.settings(pretouch=False))) as client:
        client.app.state.procab.warmup.join(120)
        assert client.app.state.procab.predictor.registry.pretouched == 0


def test_a_byte_capped_cache_drops_the_least_recently_used_and_keeps_the_newest():
    from app.services.predictor import LRU

    cache: LRU[str, bytes] = LRU(10, "test", weigh=len, max_bytes=10)
    cache.put("a", b"1234")
    cache.put("b", b"1234")
    assert cache.get_or_create("a", lambda: b"") == b"1234"  # a is now the most recent
    cache.put("c", b"1234")  # 12 bytes: b (least recent) goes
    assert cache.get("b") is None and cache.get("a") is not None and cache.nbytes == 8
    cache.put("big", b"x" * 50)  # alone over the cap: it stays, alone
    assert len(cache) == 1 and cache.get("big") is not None and cache.nbytes == 50
    cache.pop("big")
    assert cache.nbytes == 0 and len(cache) == 0


def test_the_prior_follows_new_trips_by_reading_only_them_and_equals_a_fresh_build(world, monkeypatch):
    """A newer stored trip is read alone and added to the held ends and everyone's prior (no reading of every
    trip again): the ends and the prior are those a server starting now builds. A trip given a lower id that
    commits after a higher one (concurrent writers on PostgreSQL) is found at the next trip: everything is read
    again then."""
    from models.maxent.destinations import PopulationPrior

    reads: list[int] = []
    read = queries.whole_trip_ends
    monkeypatch.setattr(queries, "whole_trip_ends", lambda *a, **k: (reads.append(k.get("after", 0)), read(*a, **k))[1])
    extended: list[int] = []
    extend = PopulationPrior.extended
    monkeypatch.setattr(
        PopulationPrior, "extended", lambda self, o, e: (extended.append(len(e)), extend(self, o, e))[1]
    )
    predictor = Predictor(world.data_dir)
    origin = int(world.fresh_trips[0][0])

    def prior(server: Predictor) -> np.ndarray:
        with world.factory() as session:
            resolved = server.registry.resolve(session, session.get(Network, world.network_id), world.user)
            return server.destinations.prior(
                session, resolved.network, world.user, origin, choice=resolved.prior_choice
            )

    def same_as_a_fresh_server() -> None:
        fresh = Predictor(world.data_dir)
        with world.factory() as session:
            for user in (None, world.user):
                np.testing.assert_array_equal(
                    predictor.destinations.trip_ends(session, world.network_id, user),
                    fresh.destinations.trip_ends(session, world.network_id, user),
                )
        np.testing.assert_allclose(prior(predictor), prior(fresh), rtol=1e-9)

    def store(*names: str) -> list[int]:
        paths = world.fresh_trips
        trips = [
            queries.NewTrip(world.user, name, "simulated", [], paths[k % len(paths)].tolist(), 1.0, 0)
            for k, name in enumerate(names)
        ]
        with transaction(world.factory) as session:
            queries.add_trips(session, network=session.get(Network, world.network_id), trips=trips)
            return list(session.scalars(select(Trip.id).where(Trip.external_id.in_(names)).order_by(Trip.id)))

    prior(predictor)
    reads.clear()
    store("grow-a", "grow-b")
    prior(predictor)
    assert len(reads) == 2 and min(reads) > 0  # everyone's and the user's: only the trips after those held
    assert extended == [2]  # everyone's prior grew by the two trips
    same_as_a_fresh_server()
    # A trip whose id was given first commits last: held back, then put in with its own (lower) id.
    late, early = store("late", "early")
    with transaction(world.factory) as session:
        row = dict(session.execute(select(Trip.__table__).where(Trip.id == late)).mappings().one())
        session.execute(delete(Trip).where(Trip.id == late))
    prior(predictor)  # sees "early" (the newest id) without "late"
    with transaction(world.factory) as session:
        session.execute(insert(Trip.__table__).values(**row))
    reads.clear()
    store("after-late")
    prior(predictor)
    # The trips after those held, then, the counts telling one is missing ("late"), all of them again.
    assert reads[1::2] == [0, 0] and min(reads[::2]) > 0
    same_as_a_fresh_server()
    assert early > late


def test_a_retrained_row_replaces_the_one_it_superseded_in_the_weights_cache(tmp_path):
    """Once a retraining's rows are served, the rows they replaced leave the process's weights cache (one version
    per scope and key), instead of ageing out of it one retraining after another."""
    from app.jobs.executors import LocalExecutor
    from app.jobs.worker import train_now
    from tests.app.api.conftest import FAST, build_world

    world = build_world(f"sqlite:///{tmp_path / 'procab.db'}", tmp_path)
    predictor = Predictor(world.data_dir)

    def served() -> tuple[int, int]:
        with world.factory() as session:
            network = session.get(Network, world.network_id)
            own = predictor.registry.resolve(session, network, world.user).weights
            everyone = predictor.registry.resolve(session, network, None).weights
            assert own.scope == "user" and everyone.scope != "user"
            return own.weights_id, everyone.weights_id

    before = served()
    train_now(world.factory, data_dir=world.data_dir, network_id=world.network_id, parameters=FAST,
              executor=LocalExecutor(1))  # fmt: skip
    after = served()
    assert set(before).isdisjoint(after)
    cached = set(predictor.registry._weights._items)
    assert set(after) <= cached and cached.isdisjoint(before)
