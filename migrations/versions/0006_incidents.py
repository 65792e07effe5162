"""Incidents: closures and slowdowns served without retraining (revision 0006, after 0005; 2026-12-17)."""

import sqlalchemy as sa
from alembic import op

revision, down_revision = "0006", "0005"


def upgrade() -> None:
    op.create_table(
        "incidents",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("network_id", sa.Integer(), sa.ForeignKey("networks.id", ondelete="CASCADE"), nullable=False),
        sa.Column("kind", sa.String(20), nullable=False),
        sa.Column("factor", sa.Float(), nullable=False),
        sa.Column("segments", sa.JSON(), nullable=False),
        sa.Column("starts_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("ends_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("description", sa.String(500), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sqlite_autoincrement=True,  # ids never reused: served caches key by them
    )
    op.create_index("ix_incidents_network_id", "incidents", ["network_id"])
    op.create_index("ix_incidents_ends_at", "incidents", ["ends_at"])


def downgrade() -> None:
    op.drop_index("ix_incidents_ends_at", table_name="incidents")
    op.drop_index("ix_incidents_network_id", table_name="incidents")
    op.drop_table("incidents")
