"""Live trips (revision 0002, after 0001; 2026-12-13)."""

import sqlalchemy as sa
from alembic import op

revision, down_revision = "0002", "0001"


def upgrade() -> None:
    op.create_table(
        "live_trips",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("network_id", sa.Integer(), nullable=False),
        sa.Column("user_id", sa.Integer(), nullable=False),
        sa.Column("status", sa.String(length=20), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("ended_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("trip_id", sa.Integer(), nullable=True),
        sa.CheckConstraint("status IN ('active', 'ended')", name=op.f("ck_live_trips_status")),
        sa.ForeignKeyConstraint(
            ["network_id"], ["networks.id"], name=op.f("fk_live_trips_network_id_networks"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["trip_id"], ["trips.id"], name=op.f("fk_live_trips_trip_id_trips"), ondelete="SET NULL"
        ),
        sa.ForeignKeyConstraint(
            ["user_id"], ["users.id"], name=op.f("fk_live_trips_user_id_users"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_live_trips")),
    )
    with op.batch_alter_table("live_trips", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_live_trips_user_id"), ["user_id"], unique=False)

    op.create_table(
        "live_points",
        sa.Column("trip_id", sa.String(length=36), nullable=False),
        sa.Column("seq", sa.Integer(), nullable=False),
        sa.Column("lon", sa.Float(), nullable=False),
        sa.Column("lat", sa.Float(), nullable=False),
        sa.Column("t", sa.Float(), nullable=False),
        sa.Column("received_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["trip_id"], ["live_trips.id"], name=op.f("fk_live_points_trip_id_live_trips"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("trip_id", "seq", name=op.f("pk_live_points")),
    )


def downgrade() -> None:
    op.drop_table("live_points")
    with op.batch_alter_table("live_trips", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_live_trips_user_id"))

    op.drop_table("live_trips")
