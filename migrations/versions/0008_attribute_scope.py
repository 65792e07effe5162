"""weights of drivers described by their attributes: scope "attribute"

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-17
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None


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
