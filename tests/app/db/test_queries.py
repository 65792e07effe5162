import threading
from datetime import timedelta

import pytest
from sqlalchemy import select

from app.db import queries
from app.db.engine import transaction
from app.db.tables import ActiveWeights, TrainingJob, Weights


def network_row(session, name="town"):
    return queries.register_network(
        session,
        name=name,
        version="v1",
        artifact=f"networks/{name}/v1.npz",
        feature_names=["a", "b"],
        feature_set_version=1,
        n_segments=10,
        n_turns=20,
    )


def test_registering_a_network_twice_gives_one_row(database):
    _, factory = database
    with transaction(factory) as session:
        first = network_row(session).id
    with transaction(factory) as session:
        assert network_row(session).id == first
        assert queries.get_network(session, name="town").id == first
        with pytest.raises(queries.NotFoundError, match="'nowhere' is not registered"):
            queries.get_network(session, name="nowhere")


def test_trips_are_stored_once_and_users_created(database):
    _, factory = database
    trip = queries.NewTrip("ana", "t1", "gpx", [[-8.6, 41.1, 1.7e9], [-8.6, 41.2, 1.7e9 + 15]], [1, 2, 3], 1.0, 0)
    untimed = queries.NewTrip("ana", "t2", "gpx", [[-8.6, 41.1, None]], [4, 5], 0.5, 1)
    with transaction(factory) as session:
        network = network_row(session)
        assert queries.add_trips(session, network=network, trips=[trip, untimed]) == (2, 0)
    with transaction(factory) as session:
        assert queries.add_trips(session, network=network_row(session), trips=[trip]) == (0, 1)
        stored = queries.training_trips(session, network_id=network.id)
    assert [t.segment_path for t in stored] == [[1, 2, 3], [4, 5]]
    assert stored[0].user == "ana" and stored[0].group == "default"
    assert stored[0].started_at is not None and stored[0].started_at.timestamp() == 1.7e9


def test_a_second_job_on_a_busy_scope_is_refused(database):
    _, factory = database
    with transaction(factory) as session:
        network = network_row(session)
        first = queries.enqueue_job(session, network_id=network.id, scope="all").id
    with transaction(factory) as session, pytest.raises(queries.ScopeBusyError, match=f"job {first}"):
        queries.enqueue_job(session, network_id=network.id, scope="all")
    with transaction(factory) as session:  # another scope is free
        queries.enqueue_job(session, network_id=network.id, scope="users")
    with transaction(factory) as session:
        queries.fail_job(session, job_id=first, error="test")
    with transaction(factory) as session:  # the scope is free again once the job ended
        queries.enqueue_job(session, network_id=network.id, scope="all")


def test_each_job_is_claimed_exactly_once_by_concurrent_workers(database):
    _, factory = database
    with transaction(factory) as session:
        network = network_row(session)
        jobs = [queries.enqueue_job(session, network_id=network.id, scope=f"scope-{i}").id for i in range(6)]
    claims: list[tuple[str, int]] = []
    lock = threading.Lock()
    start = threading.Barrier(4)

    def worker(name):
        start.wait()
        while True:
            try:
                with transaction(factory) as session:
                    job = queries.claim_job(session, worker=name)
            except Exception:  # SQLite may report the other writer as busy: try again
                continue
            if job is None:
                return
            with lock:
                claims.append((name, job))

    threads = [threading.Thread(target=worker, args=(f"w{i}",)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(job for _, job in claims) == jobs
    with factory() as session:
        rows = session.scalars(select(TrainingJob)).all()
    assert all(row.status == "running" and row.attempts == 1 for row in rows)
    assert {row.id: row.worker for row in rows} == {job: name for name, job in claims}


def test_stale_jobs_are_requeued_then_failed(database):
    _, factory = database
    with transaction(factory) as session:
        network = network_row(session)
        job = queries.enqueue_job(session, network_id=network.id).id
    for expected in ("requeued", "failed"):
        with transaction(factory) as session:
            assert queries.claim_job(session, worker="dead") == job
        with transaction(factory) as session:
            assert queries.reap_stale_jobs(session, older_than=timedelta(0), max_attempts=2) == [(job, expected)]
    with factory() as session:
        row = session.get(TrainingJob, job)
        assert row.status == "failed" and "no heartbeat" in row.error


def test_progress_is_refused_to_a_worker_that_lost_its_job(database):
    _, factory = database
    with transaction(factory) as session:
        job = queries.enqueue_job(session, network_id=network_row(session).id).id
    with transaction(factory) as session:
        queries.claim_job(session, worker="a")
    with transaction(factory) as session:
        assert queries.report_progress(session, job_id=job, worker="a", progress=0.5, stage="half")
        assert not queries.report_progress(session, job_id=job, worker="b", progress=0.9, stage="not mine")
    with factory() as session:
        assert session.get(TrainingJob, job).progress == 0.5


def _weights(scope, key, value):
    return queries.NewWeights(scope, key, [value, -value], {"train_trips": 3})


def test_weights_activate_together_and_roll_back(database):
    _, factory = database
    with transaction(factory) as session:
        network = network_row(session)
        first = queries.store_and_activate(
            session,
            network=network,
            job_id=None,
            feature_names=["a", "b"],
            feature_set_version=1,
            weights=[_weights("population", "", 1.0), _weights("group", "g", 2.0), _weights("user", "ana", 3.0)],
        )
    # A training run that fails before its transaction ends activates nothing.
    with pytest.raises(RuntimeError), transaction(factory) as session:
        queries.store_and_activate(
            session,
            network=session.merge(network),
            job_id=None,
            feature_names=["a", "b"],
            feature_set_version=1,
            weights=[_weights("population", "", 9.0), _weights("user", "ana", 9.0)],
        )
        raise RuntimeError("killed mid-way")
    with factory() as session:
        active = queries.active_weights(session, network_id=network.id)
        assert {k: v.id for k, v in active.items()} == {(r.scope, r.scope_key): r.id for r in first}
        assert [9.0, -9.0] not in [row.theta for row in session.scalars(select(Weights))]
    with transaction(factory) as session:
        second = queries.store_and_activate(
            session,
            network=session.merge(network),
            job_id=None,
            feature_names=["a", "b"],
            feature_set_version=1,
            weights=[_weights("user", "ana", 4.0)],
        )
    with transaction(factory) as session:
        row, scope = queries.weights_for_user(session, network_id=network.id, user="ana")
        assert (row.id, scope) == (second[0].id, "user")
        queries.activate_weights(session, weights_id=first[2].id)  # roll back
    with factory() as session:
        row, scope = queries.weights_for_user(session, network_id=network.id, user="ana")
        assert (row.id, row.theta) == (first[2].id, [3.0, -3.0])
        assert len(session.scalars(select(ActiveWeights)).all()) == 3
        listed = queries.list_weights(session, network_id=network.id)
        assert [active for _, active in listed].count(True) == 3 and len(listed) == 4


def test_users_fall_back_to_their_group_then_the_population(database):
    _, factory = database
    with transaction(factory) as session:
        network = network_row(session)
        with pytest.raises(queries.NotFoundError, match="no trained weights"):
            queries.weights_for_user(session, network_id=network.id, user="ana")
        queries.upsert_users(session, rows=[("bea", "g", {"age": "30-39"})])
        queries.store_and_activate(
            session,
            network=network,
            job_id=None,
            feature_names=["a", "b"],
            feature_set_version=1,
            weights=[_weights("population", "", 1.0), _weights("group", "g", 2.0)],
        )
    with factory() as session:
        assert queries.weights_for_user(session, network_id=network.id, user="bea")[1] == "group"
        assert queries.weights_for_user(session, network_id=network.id, user="stranger")[1] == "population"
        assert queries.weights_for_user(session, network_id=network.id, user=None)[1] == "population"
