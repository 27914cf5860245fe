"""games between people: pairs, their event log, lobby and presence times, round partners

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-22 19:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

_PARTICIPANT_TIMES = ("lobby_at", "live_at")


def upgrade() -> None:
    op.create_table(
        "pairs",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column(
            "study_id",
            sa.Integer(),
            sa.ForeignKey("studies.id", ondelete="CASCADE"),
            nullable=False,
            index=True,
        ),
        sa.Column(
            "condition_id",
            sa.Integer(),
            sa.ForeignKey("conditions.id", ondelete="CASCADE"),
            nullable=False,
        ),
        sa.Column("pilot", sa.Boolean(), nullable=False),
        sa.Column("number", sa.Integer(), nullable=False),
        sa.Column("state", sa.String(length=16), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("ended_at", sa.DateTime(timezone=True), nullable=True),
        sa.UniqueConstraint("condition_id", "pilot", "number"),
    )
    op.create_table(
        "game_events",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column(
            "study_id",
            sa.Integer(),
            sa.ForeignKey("studies.id", ondelete="CASCADE"),
            nullable=False,
            index=True,
        ),
        sa.Column(
            "pair_id",
            sa.Integer(),
            sa.ForeignKey("pairs.id", ondelete="CASCADE"),
            nullable=True,
            index=True,
        ),
        sa.Column(
            "participant_id",
            sa.Integer(),
            sa.ForeignKey("participants.id", ondelete="CASCADE"),
            nullable=True,
            index=True,
        ),
        sa.Column("kind", sa.String(length=24), nullable=False),
        sa.Column("round", sa.Integer(), nullable=True),
        sa.Column("once", sa.String(length=32), nullable=True),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("data", sa.JSON(), nullable=True),
        sa.UniqueConstraint("pair_id", "once"),
    )
    with op.batch_alter_table("conditions") as batch:
        batch.add_column(sa.Column("fallback", sa.String(length=16), nullable=True))
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("pair_id", sa.Integer(), nullable=True))
        batch.create_foreign_key(
            "fk_participants_pair_id", "pairs", ["pair_id"], ["id"], ondelete="SET NULL"
        )
        batch.create_index("ix_participants_pair_id", ["pair_id"])
        batch.add_column(sa.Column("seat", sa.Integer(), nullable=True))
        for name in _PARTICIPANT_TIMES:
            batch.add_column(sa.Column(name, sa.DateTime(timezone=True), nullable=True))
        batch.add_column(sa.Column("wait_s", sa.Float(), nullable=True))
        batch.add_column(sa.Column("outcome", sa.String(length=16), nullable=True))
    with op.batch_alter_table("rounds") as batch:
        batch.add_column(sa.Column("partner_source", sa.String(length=16), nullable=True))
        batch.add_column(sa.Column("pair_id", sa.Integer(), nullable=True))
        batch.create_index("ix_rounds_pair_id", ["pair_id"])
        batch.add_column(sa.Column("speaker_id", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("listener_id", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("message_at", sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("rounds") as batch:
        batch.drop_index("ix_rounds_pair_id")
        for name in ("message_at", "listener_id", "speaker_id", "pair_id", "partner_source"):
            batch.drop_column(name)
    with op.batch_alter_table("participants") as batch:
        batch.drop_index("ix_participants_pair_id")
        batch.drop_constraint("fk_participants_pair_id", type_="foreignkey")
        for name in ("outcome", "wait_s", *_PARTICIPANT_TIMES, "seat", "pair_id"):
            batch.drop_column(name)
    with op.batch_alter_table("conditions") as batch:
        batch.drop_column("fallback")
    op.drop_table("game_events")
    op.drop_table("pairs")
