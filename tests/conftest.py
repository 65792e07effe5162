"""Shared test fixtures: where the shared data lives, and tiny networks written out by hand."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FIXTURES = Path(__file__).resolve().parent / "fixtures"
# ``procab worker`` lowers its own CPU priority: run in process by a test it would lower the test worker's
# for the rest of the session (tests/app/test_cli.py checks the setting itself).
os.environ.setdefault("PROCAB_WORKER_NICE", "0")


def shared_data_dir() -> Path:
    """``$PROCAB_SHARED_DATA_DIR`` or ``../shared/data`` beside the repository."""
    return Path(os.environ.get("PROCAB_SHARED_DATA_DIR", REPO.parent / "shared" / "data"))


def require_shared(relative: str) -> Path:
    """Path of a shared data file; skips the test when it is absent, or fails in CI
    (``PROCAB_REQUIRE_SHARED_DATA=1``), where the data must be present."""
    path = shared_data_dir() / relative
    if not path.exists():
        reason = f"shared data file {path} is not present"
        if os.environ.get("PROCAB_REQUIRE_SHARED_DATA") == "1":
            pytest.fail(f"{reason}, and PROCAB_REQUIRE_SHARED_DATA=1 requires it")
        pytest.skip(reason)
    return path


# -- scheduling ------------------------------------------------------------------------------------------
# The test files that take longest (``--durations``), started first: the two xdist workers take files in
# collection order (``--no-loadscope-reorder``), and a long file started last held CI's whole tail (xdist's
# own order, by the number of tests in a file, ran the two one-test schemathesis files at the very end).
SLOWEST_FIRST = (  # seconds in one run on this machine, 2026-12-21
    "tests/reliability/test_soak.py",  # 150 (two minutes of load by the clock, whatever else runs)
    "tests/app/db/test_upgrade_while_serving.py",  # 90 (the previous release's demo, on both backends)
    "tests/app/api/test_api.py",  # 126
    "tests/app/api/test_serving_caches.py",  # 60 (two servers' caches, on both backends)
    "tests/reliability/test_schemathesis_postgresql.py",  # 100
    "tests/app/test_evaluate.py",  # 94
    "tests/app/jobs/test_training.py",  # 88
    "tests/app/test_cli.py",  # 82
    "tests/reliability/test_schemathesis_sqlite.py",  # 71
    "tests/reliability/test_crash.py",  # 51
    "tests/web/test_map_page.py",  # 35 (and Chromium's install where it is missing)
    "tests/models/test_learning.py",  # 34
    "tests/models/test_stochastic.py",  # 31
    "tests/models/test_attributes.py",  # 25
    "tests/app/test_docker.py",  # 30 (the demo, built and served by the image's entrypoint)
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))  # stable: the rest as collected


@pytest.fixture
def osm_fixture():
    def path(name: str) -> Path:
        return FIXTURES / "osm" / name

    return path


# -- databases ---------------------------------------------------------------------------------------------
BACKENDS = ["sqlite", "postgresql"]


def _fresh_postgres(base_url: str) -> tuple[str, object]:
    """A new, empty PostgreSQL database on the server of ``base_url``: (its URL, a function dropping it)."""
    import uuid

    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    name = f"procab_test_{uuid.uuid4().hex[:12]}"
    admin = create_engine(base_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as connection:
        connection.execute(text(f'CREATE DATABASE "{name}"'))
    url = make_url(base_url).set(database=name).render_as_string(hide_password=False)

    def drop() -> None:
        with admin.connect() as connection:
            connection.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()

    return url, drop


@contextmanager
def empty_database(backend: str, folder: Path) -> Iterator[str]:
    """The URL of an empty database of ``backend``: a SQLite file in ``folder``, or — when ``PROCAB_TEST_PG_URL``
    is set (CI sets it; the test is skipped otherwise) — a fresh PostgreSQL database, dropped afterwards."""
    if backend == "sqlite":
        yield f"sqlite:///{folder / 'procab.db'}"
        return
    base = os.environ.get("PROCAB_TEST_PG_URL")
    if not base:
        pytest.skip("PostgreSQL tests need PROCAB_TEST_PG_URL (e.g. postgresql+psycopg://postgres@127.0.0.1/test)")
    url, drop = _fresh_postgres(base)
    try:
        yield url
    finally:
        drop()


@pytest.fixture(params=BACKENDS)
def database_url(request, tmp_path):
    """An empty database of each backend, its own for this test."""
    with empty_database(request.param, tmp_path) as url:
        yield url


@pytest.fixture
def database(database_url):
    """A migrated database: (url, session factory)."""
    from app.db.engine import make_engine, session_factory
    from app.db.migrate import upgrade

    upgrade(database_url)
    engine = make_engine(database_url)
    try:
        yield database_url, session_factory(engine)
    finally:
        engine.dispose()
