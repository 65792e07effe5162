"""The serving generation: every write to what a request is resolved from raises one counter, in the
writer's transaction, whoever writes it; lookups kept per value are dropped when it moves."""

from __future__ import annotations

import importlib.util
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import event as sa_event
from sqlalchemy import inspect, text

from app.db import generation, queries
from app.db.base import utc_now
from app.db.engine import make_engine, transaction
from app.db.generation import GenerationCache


def _network(session):
    return queries.register_network(
        session, name="n", version="v1", artifact="a.npz", feature_names=["x"], feature_set_version=1,
        n_segments=3, n_turns=2,
    )  # fmt: skip


def _value(factory) -> int:
    with factory() as session:
        return generation.current(session)


def test_every_write_to_the_watched_tables_raises_the_generation_and_nothing_else_does(database):
    _, factory = database
    with transaction(factory) as session:
        network_id = _network(session).id
    writes = {
        "a user": lambda s: queries.ensure_user(s, external_id="u1"),
        "a user's group": lambda s: queries.upsert_users(s, rows=[("u1", "g1", {"age": 30})]),
        "a key": lambda s: queries.create_api_key(s, digest="d" * 64, prefix="p", role="client", user=None, name=""),
        "a revocation": lambda s: queries.revoke_api_key(s, key_id=1),
        "weights activated": lambda s: queries.store_and_activate(
            s,
            network=queries.get_network(s, name="n"),
            job_id=None,
            feature_names=["x"],
            feature_set_version=1,
            weights=[queries.NewWeights("population", "", [0.0], {})],
        ),
        "a travel-time model": lambda s: queries.store_travel_times(
            s, network_id=network_id, timezone="UTC", hour_edges=[0], model=b"", metrics={}
        ),
        "an incident": lambda s: queries.add_incident(
            s,
            network_id=network_id,
            kind="closure",
            factor=0.0,
            segments=[1],
            starts_at=utc_now(),
            ends_at=utc_now() + timedelta(hours=1),
        ),
        "an incident deleted": lambda s: s.execute(text("DELETE FROM incidents")),
        "a network": lambda s: _network(s).__setattr__("trips_removed", 1),
    }
    for what, write in writes.items():
        before = _value(factory)
        with transaction(factory) as session:
            write(session)
        assert _value(factory) > before, f"{what} did not raise the serving generation"
    before = _value(factory)
    with transaction(factory) as session:  # a live trip and its points are not part of what is resolved
        queries.create_live_trip(session, trip_id="t1", network_id=network_id, user="u1")
        queries.add_live_points(session, trip_id="t1", points=[(0, -8.6, 41.1, 0.0)])
    assert _value(factory) == before


def test_a_session_sees_its_own_writes_and_other_sessions_commits(database):
    _, factory = database
    with factory() as reader:
        seen = generation.current(reader)
        with transaction(factory) as writer:
            queries.ensure_user(writer, external_id="someone")
        reader.commit()  # a new transaction: the other session's commit is visible
        assert generation.current(reader) > seen
        seen = generation.current(reader)
        queries.ensure_user(reader, external_id="another")
        reader.flush()  # its own write, in the same transaction
        assert generation.current(reader) > seen
        reader.rollback()
        assert generation.current(reader) == seen


def test_the_cache_drops_everything_when_the_generation_moves_and_keeps_nothing_from_older_snapshots(database):
    _, factory = database
    cache = GenerationCache()
    loads = []

    def load(value):
        loads.append(value)
        return value

    with factory() as session:
        assert cache.get(session, "k", lambda: load(1)) == 1
        assert cache.get(session, "k", lambda: load(2)) == 1  # kept
        assert cache.get(session, "none", lambda: load(None), keep_none=False) is None
        assert cache.get(session, "none", lambda: load(None), keep_none=False) is None  # not kept: loaded again
        assert cache.get(session, "kept", lambda: load(None)) is None
        assert cache.get(session, "kept", lambda: load(0)) is None
    assert loads == [1, None, None, None]
    with factory() as old:
        generation.current(old)  # this transaction began before the write below
        with transaction(factory) as writer:
            queries.ensure_user(writer, external_id="x")
        with factory() as new:
            assert cache.get(new, "k", lambda: load(3)) == 3  # a newer generation: loaded again
        assert cache.get(old, "k", lambda: load(4)) == 4  # an older snapshot is answered from its own reads…
        with factory() as new:
            assert cache.get(new, "k", lambda: load(5)) == 3  # …and does not replace the newer value
    assert len(cache) == 1  # only k: everything of the older generation went


def _watched() -> tuple[str, ...]:
    """The tables migration 0009 puts triggers on."""
    path = Path(__file__).resolve().parents[3] / "migrations" / "versions" / "0009_serving_generation.py"
    spec = importlib.util.spec_from_file_location("migration_0009", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return tuple(module.WATCHED)


WATCHED = _watched()


@pytest.mark.parametrize("table", WATCHED)
def test_the_trigger_of_each_watched_table_exists(database, table):
    """A SQLite batch migration recreates a table without its triggers: a later migration that batch-alters
    one of these tables must create them again (this fails until it does)."""
    url, _ = database
    engine = make_engine(url)
    try:
        assert table in inspect(engine).get_table_names()
        with engine.connect() as connection:
            if engine.dialect.name == "postgresql":
                found = connection.execute(
                    text("SELECT count(*) FROM pg_trigger WHERE tgrelid = CAST(:t AS regclass) AND NOT tgisinternal"),
                    {"t": table},
                ).scalar()
                assert found == 1
            else:
                found = connection.execute(
                    text("SELECT count(*) FROM sqlite_master WHERE type = 'trigger' AND tbl_name = :t"), {"t": table}
                ).scalar()
                assert found == 3  # insert, update, delete
    finally:
        engine.dispose()


def test_a_prefetched_live_trip_is_what_get_live_trip_reads_and_the_counter_is_read_with_it(database):
    """The live-point update's first read: the counter and the trip in one statement; the next
    ``get_live_trip`` and ``generation.current`` of the transaction read nothing more."""
    _, factory = database
    with transaction(factory) as session:
        network = _network(session)
        queries.create_live_trip(session, trip_id="t-1", network_id=network.id, user="u")
    with transaction(factory) as session:
        queries.add_live_points(session, trip_id="t-1", points=[(0, 1.0, 2.0, 3.0), (1, 1.5, 2.5, 4.0)])
    with factory() as session:
        expected, expected_value = queries.get_live_trip(session, trip_id="t-1"), generation.current(session)
    statements: list[str] = []
    engine = factory.kw["bind"]
    listener = lambda *args: statements.append(args[2])  # noqa: E731
    sa_event.listen(engine, "before_cursor_execute", listener)
    try:
        with factory() as session:
            queries.prefetch_live_trip(session, trip_id="t-1")
            assert generation.current(session) == expected_value
            assert queries.get_live_trip(session, trip_id="t-1") == expected
            assert len(statements) == 1
            assert expected.points == 2 and expected.user == "u"
            queries.get_live_trip(session, trip_id="t-1")  # used once: a second call reads again
            assert len(statements) == 2
        with factory() as session:  # no such trip: the counter still comes, the trip is a NotFoundError
            queries.prefetch_live_trip(session, trip_id="t-2")
            assert generation.current(session) == expected_value
            with pytest.raises(queries.NotFoundError):
                queries.get_live_trip(session, trip_id="t-2")
            queries.prefetch_live_trip(session, trip_id="t-2")  # another trip's prefetch is not this one's
            assert queries.get_live_trip(session, trip_id="t-1") == expected
            queries.prefetch_live_trip(session, trip_id="t-1")
            session.rollback()  # forgotten with its transaction
            count = len(statements)
            queries.get_live_trip(session, trip_id="t-1")
            assert len(statements) == count + 1
    finally:
        sa_event.remove(engine, "before_cursor_execute", listener)
