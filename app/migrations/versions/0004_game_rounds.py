"""game studies: the role and words of a round, and the rounds log

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-16 10:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("role", sa.String(length=8), nullable=True))
        batch.add_column(sa.Column("words", sa.JSON(), nullable=True))
    op.create_table(
        "rounds",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("trial_id", sa.Integer(), nullable=False),
        sa.Column("participant_id", sa.Integer(), nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("role", sa.String(length=8), nullable=False),
        sa.Column("candidates", sa.JSON(), nullable=False),
        sa.Column("candidate_classes", sa.JSON(), nullable=False),
        sa.Column("target_image", sa.String(length=16), nullable=False),
        sa.Column("target_class", sa.String(length=16), nullable=False),
        sa.Column("held_out", sa.Boolean(), nullable=False),
        sa.Column("message", sa.Text(), nullable=True),
        sa.Column("message_token", sa.JSON(), nullable=True),
        sa.Column("heard", sa.JSON(), nullable=True),
        sa.Column("agent_token", sa.JSON(), nullable=True),
        sa.Column("probabilities", sa.JSON(), nullable=True),
        sa.Column("choice", sa.String(length=16), nullable=False),
        sa.Column("choice_class", sa.String(length=16), nullable=False),
        sa.Column("correct", sa.Boolean(), nullable=False),
        sa.Column("reward", sa.Float(), nullable=False),
        sa.Column("shown_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("submitted_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("team_id", sa.String(length=200), nullable=True),
        sa.Column("team_sha256", sa.String(length=64), nullable=True),
        sa.Column("pca_version", sa.String(length=64), nullable=True),
        sa.ForeignKeyConstraint(["participant_id"], ["participants.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["trial_id"], ["trials.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("trial_id"),
    )
    op.create_index(op.f("ix_rounds_participant_id"), "rounds", ["participant_id"], unique=False)


def downgrade() -> None:
    op.drop_index(op.f("ix_rounds_participant_id"), table_name="rounds")
    op.drop_table("rounds")
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("words")
        batch.drop_column("role")
