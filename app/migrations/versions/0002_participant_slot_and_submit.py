"""participant design slot and MTurk submit host

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-15 13:30:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("slot", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("turk_submit_to", sa.String(length=200), nullable=True))
        batch.create_unique_constraint(
            "uq_participants_condition_pilot_slot", ["condition_id", "pilot", "slot"]
        )


def downgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.drop_constraint("uq_participants_condition_pilot_slot", type_="unique")
        batch.drop_column("turk_submit_to")
        batch.drop_column("slot")
