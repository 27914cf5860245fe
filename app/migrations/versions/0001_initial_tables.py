"""initial tables

Revision ID: 0001
Revises:
Create Date: 2026-12-14 11:02:14.546646
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "secrets",
        sa.Column("name", sa.String(length=64), nullable=False),
        sa.Column("value", sa.Text(), nullable=False),
        sa.PrimaryKeyConstraint("name"),
    )
    op.create_table(
        "studies",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("slug", sa.String(length=32), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("trials_per_participant", sa.Integer(), nullable=False),
        sa.Column("attention_checks", sa.Integer(), nullable=False),
        sa.Column("completion_code", sa.String(length=100), nullable=True),
        sa.Column("redirect_url", sa.String(length=500), nullable=True),
        sa.Column("config", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index(op.f("ix_studies_slug"), "studies", ["slug"], unique=True)
    op.create_table(
        "conditions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=100), nullable=False),
        sa.Column("source", sa.String(length=16), nullable=False),
        sa.Column("team_id", sa.String(length=200), nullable=True),
        sa.Column("team_sha256", sa.String(length=64), nullable=True),
        sa.Column("position", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(["study_id"], ["studies.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("study_id", "name"),
    )
    op.create_index(op.f("ix_conditions_study_id"), "conditions", ["study_id"], unique=False)
    op.create_table(
        "participants",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("token", sa.String(length=64), nullable=False),
        sa.Column("worker_key", sa.String(length=200), nullable=False),
        sa.Column("platform", sa.String(length=16), nullable=False),
        sa.Column("assignment_id", sa.String(length=200), nullable=True),
        sa.Column("hit_id", sa.String(length=200), nullable=True),
        sa.Column("condition_id", sa.Integer(), nullable=True),
        sa.Column("state", sa.String(length=16), nullable=False),
        sa.Column("pilot", sa.Boolean(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("consented_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("completed_at", sa.DateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(["condition_id"], ["conditions.id"], ondelete="SET NULL"),
        sa.ForeignKeyConstraint(["study_id"], ["studies.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("study_id", "worker_key"),
    )
    op.create_index(
        op.f("ix_participants_condition_id"), "participants", ["condition_id"], unique=False
    )
    op.create_index(op.f("ix_participants_study_id"), "participants", ["study_id"], unique=False)
    op.create_index(op.f("ix_participants_token"), "participants", ["token"], unique=True)
    op.create_table(
        "trials",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("participant_id", sa.Integer(), nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("public_id", sa.String(length=32), nullable=False),
        sa.Column("attention", sa.Boolean(), nullable=False),
        sa.Column("image_ids", sa.JSON(), nullable=False),
        sa.Column("image_keys", sa.JSON(), nullable=False),
        sa.Column("target_image", sa.String(length=16), nullable=True),
        sa.Column("target_class", sa.String(length=16), nullable=True),
        sa.Column("distractor_class", sa.String(length=16), nullable=True),
        sa.Column("team_id", sa.String(length=200), nullable=True),
        sa.Column("team_sha256", sa.String(length=64), nullable=True),
        sa.Column("pca_version", sa.String(length=64), nullable=True),
        sa.Column("labelled_tokens", sa.JSON(), nullable=True),
        sa.Column("token", sa.JSON(), nullable=True),
        sa.Column("check_word", sa.String(length=32), nullable=True),
        sa.Column("shown_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("submitted_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("chosen_image", sa.String(length=16), nullable=True),
        sa.Column("correct", sa.Boolean(), nullable=True),
        sa.Column("labels", sa.JSON(), nullable=True),
        sa.ForeignKeyConstraint(["participant_id"], ["participants.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("participant_id", "index"),
    )
    op.create_index(op.f("ix_trials_participant_id"), "trials", ["participant_id"], unique=False)
    op.create_index(op.f("ix_trials_public_id"), "trials", ["public_id"], unique=True)


def downgrade() -> None:
    op.drop_index(op.f("ix_trials_public_id"), table_name="trials")
    op.drop_index(op.f("ix_trials_participant_id"), table_name="trials")
    op.drop_table("trials")
    op.drop_index(op.f("ix_participants_token"), table_name="participants")
    op.drop_index(op.f("ix_participants_study_id"), table_name="participants")
    op.drop_index(op.f("ix_participants_condition_id"), table_name="participants")
    op.drop_table("participants")
    op.drop_index(op.f("ix_conditions_study_id"), table_name="conditions")
    op.drop_table("conditions")
    op.drop_index(op.f("ix_studies_slug"), table_name="studies")
    op.drop_table("studies")
    op.drop_table("secrets")
