"""Count of trip removals per network (revision 0004, after 0003; 2026-12-15)."""

import sqlalchemy as sa
from alembic import op

revision, down_revision = "0004", "0003"


def upgrade() -> None:
    # Raised whenever stored trips are deleted (a user's data removed): every API process keys its cached
    # trip-end priors by it together with the newest trip id, which a deletion need not change.
    with op.batch_alter_table("networks") as batch:
        batch.add_column(sa.Column("trips_removed", sa.Integer(), nullable=False, server_default="0"))


def downgrade() -> None:
    with op.batch_alter_table("networks") as batch:
        batch.drop_column("trips_removed")
