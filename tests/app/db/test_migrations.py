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


def test_four_commands_started_at_once_on_a_new_database_all_migrate_it_once(database_url, tmp_path):
    """First use under concurrency: four processes started together on an empty database, each running a
    command that migrates it (SQLite: storing a network, which migrates the file on first use; PostgreSQL:
    ``procab db upgrade``), all exit 0 and the schema is at head, migrated once (one row in
    ``alembic_version``), with every network stored."""
    import subprocess
    import sys

    from sqlalchemy import text

    from tests.conftest import REPO

    data_dir = tmp_path / "data"
    sqlite = database_url.startswith("sqlite")

    def command(k: int) -> list[str]:  # SQLite: four networks stored at once, each into its own artifact files
        cli = [sys.executable, "-c", "from app.cli import main; main()", "--data-dir", str(data_dir)]
        cli += ["--database", database_url]
        return cli + (["network", "synth", "--name", f"city-{k}", "--segments", "300"] if sqlite else ["db", "upgrade"])

    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
    runs = [subprocess.Popen(command(k), cwd=REPO, **pipes) for k in range(4)]
    outcomes = [(*run.communicate(timeout=120), run.returncode) for run in runs]
    assert [code for _, _, code in outcomes] == [0, 0, 0, 0], outcomes
    engine = make_engine(database_url)
    try:
        assert current_revision(engine) == head_revision()
        with engine.connect() as connection:
            assert connection.execute(text("SELECT count(*) FROM alembic_version")).scalar_one() == 1
            if sqlite:
                stored = connection.execute(text("SELECT name FROM networks ORDER BY name")).scalars().all()
                assert stored == [f"city-{k}" for k in range(4)]
    finally:
        engine.dispose()
