import math
import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from datetime import timedelta

import numpy as np
import pytest
from sqlalchemy import func, select

from app.db import queries
from app.db.engine import transaction
from app.db.tables import TrainingJob, Weights
from app.jobs.executors import DaskExecutor, LocalExecutor
from app.jobs.training import TrainingParameters
from app.jobs.worker import run_worker, train_now
from tests.conftest import REPO

FAST = TrainingParameters(strengths=(4.0, 32.0), max_iter=40)


def active_ids(setup):
    with setup.factory() as session:
        return {k: v.id for k, v in queries.active_weights(session, network_id=setup.network_id).items()}


def test_the_server_and_evaluate_build_the_same_destination_prior(training_setup):
    """After one training run, the destination prior the server answers with (its bandwidth and weight of a
    driver's own ends read from the stored population row) and the one ``procab evaluate``'s destination models
    build from the same trips (``FittedDestinationPrior``, choosing for itself) are one density."""
    from app.db.tables import Network
    from app.services.predictor import Predictor
    from models.maxent.destinations import FittedDestinationPrior, SegmentIndex

    setup = training_setup
    train_now(
        setup.factory, data_dir=setup.data_dir, network_id=setup.network_id, parameters=FAST,
        executor=LocalExecutor(1),
    )  # fmt: skip
    predictor = Predictor(setup.data_dir)
    with setup.factory() as session:
        trips = queries.training_trips(session, network_id=setup.network_id)  # oldest first
        network = session.get(Network, setup.network_id)
        resolved = predictor.registry.resolve(session, network, trips[0].user)
        served = resolved.network
        fitted = FittedDestinationPrior(
            served.network, SegmentIndex(served.network), [np.asarray(t.segment_path) for t in trips],
            [t.user for t in trips],
        )  # fmt: skip
        assert fitted.choice == resolved.prior_choice
        assert fitted.choice.held_out  # chosen on held-out ends, not the defaults
        latest = {t.user: t for t in trips}  # each driver's latest trip
        assert len(latest) == 4
        for trip in latest.values():
            origin = int(trip.segment_path[0])
            resolved = predictor.registry.resolve(session, network, trip.user)
            served_prior = predictor.destinations.prior(
                session, served, trip.user, origin, choice=resolved.prior_choice
            )
            np.testing.assert_allclose(served_prior, fitted.for_trip(origin, trip.user), rtol=1e-12, atol=0.0)
            assert served_prior.sum() == pytest.approx(1.0)


def test_a_training_run_stores_new_rows_and_activates_them_together(training_setup):
    setup = training_setup
    job_id, result = train_now(
        setup.factory, data_dir=setup.data_dir, network_id=setup.network_id, parameters=FAST,
        executor=LocalExecutor(1),
    )  # fmt: skip
    assert result["weights"] == 7 and result["groups"] == 2 and result["users"] == 4
    assert result["train_trips"] == 32 and result["held_out_trips"] == 8  # the latest 2 of each driver's 10
    first = active_ids(setup)
    assert len(first) == 7
    with setup.factory() as session:
        job = session.get(TrainingJob, job_id)
        assert job.status == "succeeded" and job.progress == 1.0 and job.finished_at is not None
        population = session.get(Weights, first[("population", "")])
        user = session.get(Weights, first[("user", "g0-u0")])
    theta = np.asarray(population.theta)
    assert theta @ setup.population / np.linalg.norm(theta) / np.linalg.norm(setup.population) > 0.8
    assert user.metrics["held_out_trips"] == 2 and np.isfinite(user.metrics["held_out_log_likelihood"])
    assert 0.0 <= user.metrics["route_match"] <= 1.0 and "fastest_route_match" in user.metrics
    assert population.metrics["held_out_trips"] == 8 and population.metrics["train_trips"] == 32
    # The destination prior's bandwidth and how much a driver's own past ends count: chosen on the held-out ends
    # among the candidates, and what serving reads.
    held = population.metrics[queries.PRIOR_HELD_OUT_METRIC]
    assert {k for k in held if k.startswith("trust=")} == {f"trust={t}" for t in ("inf", "80", "20", "5", "1.25")}
    assert {k for k in held if k.startswith("bandwidth_m=")} == {f"bandwidth_m={b}" for b in (250, 500, 1000)}
    chosen = population.metrics[queries.USER_TRUST_METRIC]
    bandwidth = population.metrics[queries.BANDWIDTH_METRIC]
    assert held["trust=inf" if chosen is None else f"trust={chosen:g}"] == max(
        v for k, v in held.items() if k.startswith("trust=")
    )
    assert held[f"bandwidth_m={bandwidth:g}"] == max(v for k, v in held.items() if k.startswith("bandwidth_m="))
    with setup.factory() as session:
        served = queries.destination_prior_choice(session, network_id=setup.network_id)
    assert served.user_trust_trips == (math.inf if chosen is None else chosen) and served.bandwidth_m == bandwidth
    # The population row carries the run's per-segment residuals; every other row names it.
    with setup.factory() as session:
        rows = [session.get(Weights, i) for i in first.values()]
        residuals = queries.segment_rewards_of(session, population)
        assert residuals is not None and residuals.ndim == 1 and residuals.shape[0] > 100
        assert np.any(residuals != 0.0) and population.residuals_from is None
        assert all(row.residuals_from == population.id for row in rows if row.id != population.id)
        np.testing.assert_array_equal(queries.segment_rewards_of(session, user), residuals)
        assert all(row.metrics["spectral_radius_bound"] <= 0.95 for row in rows)

    train_now(
        setup.factory, data_dir=setup.data_dir, network_id=setup.network_id, parameters=FAST,
        executor=LocalExecutor(2),
    )  # fmt: skip
    second = active_ids(setup)
    assert second.keys() == first.keys() and all(second[k] > first[k] for k in first)
    with setup.factory() as session:  # the old rows are kept, unchanged, for rollback
        assert session.scalar(select(func.count()).select_from(Weights)) == 14
        assert session.get(Weights, first[("population", "")]).theta == population.theta


class _FailingExecutor:
    """Fails after the population fit, while the per-member fits are under way."""

    name = "failing"

    @contextmanager
    def bind(self, graph, on_done=None):
        def fan_out(tasks):
            raise RuntimeError("the cluster went away")

        yield fan_out


def test_a_failing_job_is_marked_failed_and_the_old_weights_stay_active(training_setup):
    setup = training_setup
    train_now(setup.factory, data_dir=setup.data_dir, network_id=setup.network_id, parameters=FAST)
    before = active_ids(setup)
    with pytest.raises(RuntimeError, match="went away"):
        train_now(
            setup.factory, data_dir=setup.data_dir, network_id=setup.network_id, parameters=FAST,
            executor=_FailingExecutor(),
        )  # fmt: skip
    assert active_ids(setup) == before
    with setup.factory() as session:
        job = session.scalars(select(TrainingJob).order_by(TrainingJob.id.desc())).first()
        assert job.status == "failed" and "RuntimeError: the cluster went away" in job.error
    # The scope is free again, and rerunning works.
    train_now(setup.factory, data_dir=setup.data_dir, network_id=setup.network_id, parameters=FAST)
    assert all(active_ids(setup)[k] > before[k] for k in before)


def test_a_killed_worker_leaves_the_old_weights_active_and_its_job_is_noticed(training_setup):
    setup = training_setup
    train_now(setup.factory, data_dir=setup.data_dir, network_id=setup.network_id, parameters=FAST)
    before = active_ids(setup)
    slow = TrainingParameters(strengths=(2.0, 8.0, 32.0, 128.0), max_iter=100)
    with transaction(setup.factory) as session:
        job_id = queries.enqueue_job(session, network_id=setup.network_id, parameters=slow.to_json()).id
    script = (
        "from pathlib import Path; from app.db.engine import make_engine, session_factory;"
        "from app.jobs.executors import LocalExecutor; from app.jobs.worker import run_worker;"
        f"run_worker(session_factory(make_engine({setup.url!r})), data_dir=Path({str(setup.data_dir)!r}),"
        " executor=LocalExecutor(1), once=True, heartbeat_s=0.1)"
    )
    worker = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while True:  # wait until the job is well into its fits
            with setup.factory() as session:
                job = session.get(TrainingJob, job_id)
                if job.status == "running" and job.progress >= 0.1:
                    break
                assert job.status in ("queued", "running"), job.error
            assert time.monotonic() < deadline and worker.poll() is None, "the worker never got going"
            time.sleep(0.05)
        os.killpg(worker.pid, signal.SIGKILL)
        worker.wait()
    finally:
        if worker.poll() is None:
            os.killpg(worker.pid, signal.SIGKILL)
    assert active_ids(setup) == before
    with transaction(setup.factory) as session:
        assert session.get(TrainingJob, job_id).status == "running"
        assert queries.reap_stale_jobs(session, older_than=timedelta(0), max_attempts=1) == [(job_id, "failed")]
    assert active_ids(setup) == before


def test_a_worker_runs_queued_jobs_and_refuses_a_second_on_the_same_scope(training_setup):
    setup = training_setup
    with transaction(setup.factory) as session:
        queries.enqueue_job(session, network_id=setup.network_id, parameters=FAST.to_json())
    with pytest.raises(queries.ScopeBusyError):
        train_now(setup.factory, data_dir=setup.data_dir, network_id=setup.network_id, parameters=FAST)
    said = []
    assert run_worker(setup.factory, data_dir=setup.data_dir, once=True, say=said.append) == 1
    assert any("succeeded, 7 weights rows active" in line for line in said)
    assert len(active_ids(setup)) == 7


def test_refitting_some_users_keeps_everyone_else(training_setup):
    setup = training_setup
    train_now(setup.factory, data_dir=setup.data_dir, network_id=setup.network_id, parameters=FAST)
    before = active_ids(setup)
    only = TrainingParameters(strengths=FAST.strengths, max_iter=40, users=["g0-u1"])
    _, result = train_now(
        setup.factory, data_dir=setup.data_dir, network_id=setup.network_id, scope="users", parameters=only
    )
    assert result["weights"] == 1 and result["users"] == 1
    after = active_ids(setup)
    assert after[("user", "g0-u1")] > before[("user", "g0-u1")]
    assert {k: v for k, v in after.items() if k != ("user", "g0-u1")} == {
        k: v for k, v in before.items() if k != ("user", "g0-u1")
    }


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_a_dask_local_cluster_fits_what_the_local_pool_fits(training_setup):
    from distributed import Client, LocalCluster

    setup = training_setup
    train_now(
        setup.factory, data_dir=setup.data_dir, network_id=setup.network_id, parameters=FAST,
        executor=LocalExecutor(2),
    )  # fmt: skip
    local = active_ids(setup)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with Client(cluster) as client:
            _, result = train_now(
                setup.factory, data_dir=setup.data_dir, network_id=setup.network_id, parameters=FAST,
                executor=DaskExecutor(client),
            )  # fmt: skip
    assert result["executor"] == "dask"
    dask = active_ids(setup)
    with setup.factory() as session:
        for key in local:
            a, b = session.get(Weights, local[key]).theta, session.get(Weights, dask[key]).theta
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-8)


@pytest.mark.parametrize(
    "bad, message",
    [
        ({"user_steps": -1}, "user_steps"),
        ({"group_steps": 1.5}, "group_steps"),
        ({"user_steps": True}, "user_steps"),
        ({"newton": 2}, "unknown training parameters: newton"),
    ],
)
def test_training_parameters_name_what_is_wrong(bad, message):
    from app.jobs.training import TrainingError

    with pytest.raises(TrainingError, match=message):
        TrainingParameters.from_json(bad)
    assert TrainingParameters.from_json({"user_steps": 0, "group_steps": 3}).user_steps == 0


def test_dask_batches_many_small_fits_and_keeps_their_order():
    from distributed import Client, LocalCluster

    from models.evaluation.drivers import planted_drivers, simulate_trips
    from models.maxent.graph import TurnGraph
    from models.maxent.hierarchy import FitTask, pooled_fisher, run_fit_task
    from models.maxent.learning import MaxEntIRL, trip_data
    from models.network.features import turn_features
    from models.network.synthetic import synthetic_city

    network, _ = synthetic_city(800, np.random.default_rng(5))
    graph = TurnGraph(network, turn_features(network))
    rng = np.random.default_rng(6)
    _, _, drivers = planted_drivers(graph, 1, 40, rng)
    trips = simulate_trips(graph, drivers, 3, rng)
    data = trip_data(graph, [t.segments for t in trips])
    group = MaxEntIRL(l2=1.0).fit(graph, data).theta_
    fisher = pooled_fisher(graph, data, group)
    users = [t.user for t in trips]
    tasks = [
        FitTask(data.subset(np.array([i for i, u in enumerate(users) if u == d.user])), group, 8.0, 100, 1, fisher)
        for d in drivers
    ]
    seen: list[tuple[int, int]] = []
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with (
            Client(cluster) as client,
            DaskExecutor(client).bind(graph, on_done=lambda i, n: seen.append((i, n))) as fits,
        ):
            thetas = fits(tasks)  # 40 fits in batches of 5 (8 batches per worker thread)
    assert len(seen) == 8 and seen[-1] == (40, 40)
    for task, theta in zip(tasks, thetas, strict=True):
        np.testing.assert_allclose(theta, run_fit_task(graph, task), rtol=0, atol=1e-10)


def test_a_training_with_attributes_serves_drivers_without_trips_from_their_attributes(training_setup):
    """``attributes`` learns the effects of users' attributes from everybody's trips and
    stores a weights row per combination of levels the known users have — users without trips included —
    which serves any of them without their own row; users' own rows shrink toward their combination's; a
    full run without attributes takes the combinations out of service; a column nobody has fails the job."""
    from app.jobs.training import TrainingError

    setup = training_setup
    vehicles = {str(d.user): ("car" if i % 2 else "van") for i, d in enumerate(setup.drivers)}
    with transaction(setup.factory) as session:
        queries.upsert_users(
            session,
            rows=[(u, u.split("-")[0], {"vehicle": v, "age": "40"}) for u, v in vehicles.items()]
            + [(f"new-{v}-{j}", "default", {"vehicle": v}) for v in ("car", "van") for j in range(2)]
            + [("new-blank", "default", {"vehicle": ""})],
        )
    parameters = TrainingParameters(strengths=(4.0, 32.0), max_iter=40, attributes=["vehicle"], residuals=False)
    _, result = train_now(
        setup.factory, data_dir=setup.data_dir, network_id=setup.network_id, parameters=parameters,
        executor=LocalExecutor(1),
    )  # fmt: skip
    found = result["attributes"]
    assert found["columns"] == ["vehicle"] and found["levels"] == ["vehicle=car", "vehicle=van"]
    assert found["combinations"] == 2
    assert set(found["held_out_drivers_log_likelihood"]) == {"10", "100", "1000", "1e+09"}
    assert found["features"] and set(found["effects"]) == {"vehicle=car", "vehicle=van"}
    with setup.factory() as session:
        active = queries.active_weights(session, network_id=setup.network_id)
        car = active[("attribute", "vehicle=car")]
        assert car.metrics["users"] == 4 and car.metrics["encoding"]["columns"][0]["name"] == "vehicle"
        assert car.metrics["spectral_radius_bound"] <= 0.95
        for user, vehicle in vehicles.items():
            assert active[("user", user)].metrics["prior"] == f"attribute vehicle={vehicle}"
        _, scope, key = queries.active_weights_id_for_user(session, network_id=setup.network_id, user="new-van-1")
        assert (scope, key) == ("attribute", "vehicle=van")
        # no level known: served as if without attributes (their group "default" has no row: the population)
        assert queries.active_weights_id_for_user(session, network_id=setup.network_id, user="new-blank")[1] == (
            "population"
        )
        assert queries.active_weights_id_for_user(session, network_id=setup.network_id, user="g0-u0")[1] == "user"
    # A users refit shrinks toward the user's combination.
    train_now(
        setup.factory, data_dir=setup.data_dir, network_id=setup.network_id, scope="users",
        parameters=TrainingParameters(users=["g0-u0"]), executor=LocalExecutor(1),
    )  # fmt: skip
    with setup.factory() as session:
        row = queries.active_weights(session, network_id=setup.network_id)[("user", "g0-u0")]
        assert row.metrics["prior"] == f"attribute vehicle={vehicles['g0-u0']}"
    # A full run without attributes: no combination serves anyone any more.
    train_now(setup.factory, data_dir=setup.data_dir, network_id=setup.network_id, parameters=FAST)
    with setup.factory() as session:
        assert not [k for k in queries.active_weights(session, network_id=setup.network_id) if k[0] == "attribute"]
        assert queries.active_weights_id_for_user(session, network_id=setup.network_id, user="new-van-1")[1] in (
            "group", "population",
        )  # fmt: skip
    with pytest.raises(TrainingError, match="no user has the attribute height"):
        train_now(
            setup.factory, data_dir=setup.data_dir, network_id=setup.network_id,
            parameters=TrainingParameters(strengths=(4.0,), max_iter=10, attributes=["height"]),
        )  # fmt: skip
