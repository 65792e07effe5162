"""A trip's kind: a whole trip, or a piece of one seen between entering and leaving the map
(revision 0010, after 0009; 2026-12-24).
"""

import sqlalchemy as sa
from alembic import op

revision, down_revision = "0010", "0009"


def upgrade() -> None:
    # A piece teaches route choice but its ends are not an origin and a destination: the destination priors
    # and the trip-length prior read only whole trips.
    with op.batch_alter_table("trips") as batch:
        batch.add_column(sa.Column("kind", sa.String(length=10), nullable=False, server_default="trip"))


def downgrade() -> None:
    with op.batch_alter_table("trips") as batch:
        batch.drop_column("kind")
