"""Weights of latent driver types: scope "type" (revision 0007, after 0006; 2026-12-17)."""

import sqlalchemy as sa
from alembic import op

revision, down_revision = "0007", "0006"


def upgrade() -> None:
    with op.batch_alter_table("weights") as batch:
        batch.drop_constraint(op.f("ck_weights_scope"), type_="check")
        batch.create_check_constraint(op.f("ck_weights_scope"), "scope IN ('population', 'group', 'user', 'type')")


def downgrade() -> None:
    # Types do not exist before this revision: their rows (and the pointers to them) go.
    op.execute(sa.text("DELETE FROM active_weights WHERE scope = 'type'"))
    op.execute(sa.text("DELETE FROM weights WHERE scope = 'type'"))
    with op.batch_alter_table("weights") as batch:
        batch.drop_constraint(op.f("ck_weights_scope"), type_="check")
        batch.create_check_constraint(op.f("ck_weights_scope"), "scope IN ('population', 'group', 'user')")
