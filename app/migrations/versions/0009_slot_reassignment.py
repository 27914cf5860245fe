"""slot reassignment: when an abandoned participant's design slot was given back, and one
holder per slot instead of one participant per slot

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-22 22:30:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None

_HOLDER = sa.text("slot_released_at IS NULL")


def upgrade() -> None:
    _keep_slots_of_existing_studies()
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("slot_released_at", sa.DateTime(timezone=True), nullable=True))
        batch.drop_constraint("uq_participants_condition_pilot_slot", type_="unique")
    op.create_index(
        "uq_participants_slot_holder",
        "participants",
        ["condition_id", "pilot", "slot"],
        unique=True,
        sqlite_where=_HOLDER,
        postgresql_where=_HOLDER,
    )


def _keep_slots_of_existing_studies() -> None:
    """Studies made before keep their slots (``abandon_after`` empty): giving slots back
    mid-study would change how a running study assigns its participants."""
    studies = sa.table("studies", sa.column("id", sa.Integer), sa.column("config", sa.JSON))
    connection = op.get_bind()
    for study_id, config in connection.execute(sa.select(studies.c.id, studies.c.config)).all():
        if "abandon_after" in (config or {}):
            continue
        kept = {**(config or {}), "abandon_after": None}
        connection.execute(studies.update().where(studies.c.id == study_id).values(config=kept))


def downgrade() -> None:
    # The old constraint allows one participant per slot: the holders who gave theirs back
    # keep no slot number (their trials are stored, so nothing they saw or answered is lost).
    op.execute(sa.text("UPDATE participants SET slot = NULL WHERE slot_released_at IS NOT NULL"))
    op.drop_index("uq_participants_slot_holder", table_name="participants")
    with op.batch_alter_table("participants") as batch:
        batch.drop_column("slot_released_at")
        batch.create_unique_constraint(
            "uq_participants_condition_pilot_slot", ["condition_id", "pilot", "slot"]
        )
