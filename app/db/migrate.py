"""Running the Alembic migrations in ``migrations/`` from procab (CLI, ``make run``, test fixtures)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from filelock import FileLock
from sqlalchemy import Connection, Engine, text
from sqlalchemy.engine import make_url

from app.db.engine import make_engine

MIGRATIONS = Path(__file__).resolve().parents[2] / "migrations"


def alembic_config(url: str) -> Config:
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    config.attributes["url"] = url
    config.attributes["configure_logging"] = False
    return config


#: the PostgreSQL advisory lock that serialises migrations (any 64-bit key no other lock of the database uses)
MIGRATION_LOCK_KEY = 0x70726F636162  # "procab"


@contextmanager
def migration_lock(url: str) -> Iterator[Connection | None]:
    """Holds the database's migration lock: one process migrates at a time, and whoever comes second finds the
    schema at its revision and goes on. SQLite: a lock file beside the database file (``filelock``; an
    in-memory database needs none); PostgreSQL: a session advisory lock on a connection of its own, which the
    migration then runs on (yielded); other backends: none."""
    parsed = make_url(url)
    backend = parsed.get_backend_name()
    if backend == "sqlite":
        database = parsed.database
        if not database or database == ":memory:" or database.startswith("file:"):
            yield None
            return
        path = Path(database)
        path.parent.mkdir(parents=True, exist_ok=True)
        with FileLock(str(path.with_name(path.name + ".migrate.lock"))):
            yield None
        return
    if backend != "postgresql":
        yield None
        return
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            connection.execute(text("SELECT pg_advisory_lock(:key)"), {"key": MIGRATION_LOCK_KEY})
            connection.commit()  # the lock is the session's: it outlives this transaction
            try:
                yield connection
                connection.commit()  # what the migration left in an open transaction of this connection
            except BaseException:
                connection.rollback()
                raise
            finally:
                connection.execute(text("SELECT pg_advisory_unlock(:key)"), {"key": MIGRATION_LOCK_KEY})
                connection.commit()
    finally:
        engine.dispose()


def _locked(url: str, run: Callable[[Config], None]) -> None:
    with migration_lock(url) as connection:
        config = alembic_config(url)
        if connection is not None:
            config.attributes["connection"] = connection  # migrations/env.py runs on it
        run(config)


def upgrade(url: str, revision: str = "head") -> None:
    """Migrate the database to ``revision``, safe to run from several processes at once (``migration_lock``)."""
    _locked(url, lambda config: command.upgrade(config, revision))


def downgrade(url: str, revision: str) -> None:
    _locked(url, lambda config: command.downgrade(config, revision))


def head_revision() -> str:
    head = ScriptDirectory.from_config(alembic_config("")).get_current_head()
    assert head is not None
    return head


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()


def is_current(url: str) -> bool:
    """Whether the database is migrated to the newest revision."""
    engine = make_engine(url)
    try:
        return current_revision(engine) == head_revision()
    finally:
        engine.dispose()
