"""Per-segment residual rewards on weights rows (revision 0003, after 0002; 2026-12-15)."""

import sqlalchemy as sa
from alembic import op

revision, down_revision = "0003", "0002"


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
