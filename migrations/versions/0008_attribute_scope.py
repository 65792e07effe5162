"""Weights of drivers described by their attributes: scope "attribute" (revision 0008, after 0007; 2026-12-17)."""

import sqlalchemy as sa
from alembic import op

revision, down_revision = "0008", "0007"


def upgrade() -> None:
    with op.batch_alter_table("weights") as batch:
        batch.drop_constraint(op.f("ck_weights_scope"), type_="check")
        batch.create_check_constraint(
            op.f("ck_weights_scope"), "scope IN ('population', 'group', 'user', 'type', 'attribute')"
        )


def downgrade() -> None:
    # Attribute rows do not exist before this revision: they (and the pointers to them) go.
    op.execute(sa.text("DELETE FROM active_weights WHERE scope = 'attribute'"))
    op.execute(sa.text("DELETE FROM weights WHERE scope = 'attribute'"))
    with op.batch_alter_table("weights") as batch:
        batch.drop_constraint(op.f("ck_weights_scope"), type_="check")
        batch.create_check_constraint(op.f("ck_weights_scope"), "scope IN ('population', 'group', 'user', 'type')")
