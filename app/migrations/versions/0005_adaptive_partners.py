"""adaptive partners: a condition's adapt setting, each round's adaptation-state hash

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-17 10:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("conditions") as batch:
        batch.add_column(
            sa.Column("adapt", sa.Boolean(), server_default=sa.false(), nullable=False)
        )
    with op.batch_alter_table("rounds") as batch:
        batch.add_column(sa.Column("adaptation_sha256", sa.String(length=64), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("rounds") as batch:
        batch.drop_column("adaptation_sha256")
    with op.batch_alter_table("conditions") as batch:
        batch.drop_column("adapt")
