"""Backup and restore round-trip a trained deployment on both backends (and SQLite into PostgreSQL): the same
weights rows and active pointers, the same routes and predictions, the same keys, and new rows continue after the
restored ids; a database that holds rows already, or a file that is not a backup, is refused in one line."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.api import create_app
from app.auth import new_key
from app.db.backup import BackupError, restore
from app.db.engine import make_engine, session_factory, transaction
from app.db.tables import ActiveWeights, ApiKey, Weights
from tests.app.api.conftest import build_world
from tests.conftest import REPO, _fresh_postgres


def _answers(world, url, data_dir):
    """A personalised route with alternatives and a prediction, as the served API gives them."""
    settings = world.settings(database_url=url, data_dir=data_dir, preload_networks=False)
    segments = world.fresh_trips[0]
    line = world.timed_points(segments)
    with TestClient(create_app(settings)) as client:
        route = client.get(
            "/v1/routes",
            params={"origin": f"{line[0][0]},{line[0][1]}", "destination": f"{line[-1][0]},{line[-1][1]}",
                    "user_id": world.user, "alternatives": 2},
            headers=world.headers(),
        )  # fmt: skip
        predict = client.post(
            "/v1/destinations/predict", json={"user_id": world.user, "points": line[: len(line) // 2]},
            headers=world.headers(),
        )  # fmt: skip
        assert route.status_code == 200 and predict.status_code == 200, (route.text, predict.text)
        trip = client.post("/v1/trips", json={"user_id": world.user}, headers=world.headers())
        assert trip.status_code == 201, trip.text
    return route.json(), predict.json()


def _weights(url):
    from app.db.engine import make_engine

    engine = make_engine(url)
    with engine.connect() as connection:
        rows = connection.execute(select(Weights.id, Weights.scope, Weights.scope_key, Weights.theta)).all()
        active = connection.execute(
            select(ActiveWeights.scope, ActiveWeights.scope_key, ActiveWeights.weights_id)
        ).all()
    engine.dispose()
    return sorted(map(tuple, rows)), sorted(map(tuple, active))


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_a_trained_deployment_round_trips_through_a_backup(backend, tmp_path):
    base = os.environ.get("PROCAB_TEST_PG_URL")
    drops = []
    if backend == "postgresql":
        if not base:
            pytest.skip("PostgreSQL tests need PROCAB_TEST_PG_URL")
        source_url, drop = _fresh_postgres(base)
        drops.append(drop)
    else:
        source_url = f"sqlite:///{tmp_path / 'source' / 'procab.db'}"
    try:
        world = build_world(source_url, tmp_path / "source")
        before = _weights(source_url)
        route, predict = _answers(world, source_url, world.data_dir)
        file = tmp_path / "procab.backup"
        env = {**os.environ, "PROCAB_DATA_DIR": str(world.data_dir), "PROCAB_DATABASE_URL": source_url}
        done = subprocess.run([sys.executable, "-c", "from app.cli import main; main()", "db", "backup", str(file)],
                              env=env, cwd=REPO, capture_output=True, text=True, timeout=300)  # fmt: skip
        assert done.returncode == 0, done.stderr
        assert "table weights:" in done.stdout and "wrote" in done.stdout
        targets = [(f"sqlite:///{tmp_path / 'restored' / 'procab.db'}", tmp_path / "restored")]
        if base:  # and into PostgreSQL, whichever backend it came from
            url, drop = _fresh_postgres(base)
            drops.append(drop)
            targets.append((url, tmp_path / "restored-pg"))
        for url, data_dir in targets:
            restore(url, data_dir, file)
            assert _weights(url) == before
            again_route, again_predict = _answers(world, url, data_dir)
            assert again_route["routes"] == route["routes"] and again_route["weights"] == route["weights"]
            assert again_predict["destinations"] == predict["destinations"]
            with pytest.raises(BackupError, match="already holds rows"):
                restore(url, data_dir, file)
            engine = make_engine(url)  # new rows continue after the restored ids
            try:
                with transaction(session_factory(engine)) as session:
                    highest = session.scalar(select(func.max(ApiKey.id)))
                    _, key_id = new_key(session, role="client")
                    assert key_id > highest
            finally:
                engine.dispose()
    finally:
        for drop in drops:
            drop()


def test_what_is_not_a_backup_is_refused_in_one_line(tmp_path):
    stray = tmp_path / "notes.txt"
    stray.write_text("not a backup")
    with pytest.raises(BackupError, match="not a procab backup"):
        restore(f"sqlite:///{tmp_path / 'x.db'}", tmp_path, stray)
    env = {**os.environ, "PROCAB_DATA_DIR": str(tmp_path)}
    command = [sys.executable, "-c", "from app.cli import main; main()", "db", "restore", str(tmp_path / "missing")]
    done = subprocess.run(command, env=env, cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 2 and done.stderr.strip().startswith("error:") and "no such backup" in done.stderr
