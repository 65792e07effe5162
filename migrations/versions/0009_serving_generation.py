"""serving_generation: one counter that every write to what serving resolves from raises (revision 0009,
after 0008; 2026-12-17).

API processes cache their key lookups, weights pointers, travel-time and incident rows, and check one counter
per request instead of querying each (issue 19). Triggers raise it on every insert, update and delete of the
tables those lookups read, whoever writes them (the API, a job, the CLI, another machine), in the writer's
transaction. On SQLite a batch migration that recreates one of these tables drops its triggers: such a
migration must create them again (``tests/app/db/test_migrations.py`` checks that every table has them).
"""

import sqlalchemy as sa
from alembic import op

revision, down_revision = "0009", "0008"

#: the tables serving resolves a request from (the key, the user's weights, durations, incidents, networks)
WATCHED = ("api_keys", "users", "active_weights", "travel_times", "incidents", "networks")
EVENTS = ("insert", "update", "delete")


def upgrade() -> None:
    op.create_table(
        "serving_generation",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=False),
        sa.Column("value", sa.BigInteger(), nullable=False),
        sa.CheckConstraint("id = 1", name=op.f("ck_serving_generation_one_row")),
    )
    op.execute(sa.text("INSERT INTO serving_generation (id, value) VALUES (1, 1)"))
    if op.get_bind().dialect.name == "postgresql":
        op.execute(
            sa.text(
                "CREATE FUNCTION procab_raise_serving_generation() RETURNS trigger LANGUAGE plpgsql AS $$ "
                "BEGIN UPDATE serving_generation SET value = value + 1 WHERE id = 1; RETURN NULL; END $$"
            )
        )
        for table in WATCHED:
            op.execute(
                sa.text(
                    f"CREATE TRIGGER {table}_serving_generation AFTER INSERT OR UPDATE OR DELETE ON {table} "
                    "FOR EACH STATEMENT EXECUTE FUNCTION procab_raise_serving_generation()"
                )
            )
        return
    for table in WATCHED:
        for event in EVENTS:
            op.execute(
                sa.text(
                    f"CREATE TRIGGER {table}_{event}_serving_generation AFTER {event.upper()} ON {table} "
                    "BEGIN UPDATE serving_generation SET value = value + 1 WHERE id = 1; END"
                )
            )


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        for table in WATCHED:
            op.execute(sa.text(f"DROP TRIGGER IF EXISTS {table}_serving_generation ON {table}"))
        op.execute(sa.text("DROP FUNCTION IF EXISTS procab_raise_serving_generation()"))
    else:
        for table in WATCHED:
            for event in EVENTS:
                op.execute(sa.text(f"DROP TRIGGER IF EXISTS {table}_{event}_serving_generation"))
    op.drop_table("serving_generation")
