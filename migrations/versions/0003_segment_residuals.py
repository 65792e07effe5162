"""per-segment residual rewards on weights rows

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # The population row of a training run holds its per-segment residuals (float64 bytes, one per
    # segment); group and user rows fitted on top of them name that row.
    with op.batch_alter_table("weights") as batch:
        batch.add_column(sa.Column("segment_rewards", sa.LargeBinary(), nullable=True))
        batch.add_column(sa.Column("residuals_from", sa.Integer(), nullable=True))
        batch.create_foreign_key(
            op.f("fk_weights_residuals_from_weights"), "weights", ["residuals_from"], ["id"], ondelete="SET NULL"
        )


def downgrade() -> None:
    with op.batch_alter_table("weights") as batch:
        batch.drop_constraint(op.f("fk_weights_residuals_from_weights"), type_="foreignkey")
        batch.drop_column("residuals_from")
        batch.drop_column("segment_rewards")
