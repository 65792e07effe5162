from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect

from app.db.base import Base
from app.db.engine import make_engine
from app.db.migrate import current_revision, downgrade, head_revision, upgrade

TABLES = {
    "networks",
    "users",
    "trips",
    "training_jobs",
    "weights",
    "active_weights",
    "api_keys",
    "live_trips",
    "live_points",
}


def test_migrations_go_up_and_down_and_match_the_tables(database_url):
    engine = make_engine(database_url)
    try:
        upgrade(database_url)
        assert current_revision(engine) == head_revision()
        assert TABLES <= set(inspect(engine).get_table_names())
        with engine.connect() as connection:
            drift = compare_metadata(MigrationContext.configure(connection), Base.metadata)
        assert drift == [], f"the tables and the migrations disagree: {drift}"
        downgrade(database_url, "base")
        assert current_revision(engine) is None
        assert not TABLES & set(inspect(engine).get_table_names())
        upgrade(database_url)  # and back up: downgrades leave nothing behind that blocks it
        assert TABLES <= set(inspect(engine).get_table_names())
    finally:
        engine.dispose()


def test_sqlite_runs_in_wal_mode_with_foreign_keys(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'x.db'}")
    with engine.connect() as connection:
        assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert connection.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    engine.dispose()
