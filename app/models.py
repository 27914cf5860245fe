"""Database tables (SQLAlchemy 2). Migrations in app/migrations mirror these exactly.

A participant's trials are generated when they start the task and stored with
everything needed to reproduce what was shown (provenance): the team id and its
checkpoint hash, the token vectors drawn, the PCA version, and the image pair.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
    false,
    func,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    pass


class Study(Base):
    """A caption-collection, token-interpretation or reference-game study and its design."""

    __tablename__ = "studies"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    slug: Mapped[str] = mapped_column(String(32), unique=True, index=True)
    name: Mapped[str] = mapped_column(String(200))
    kind: Mapped[str] = mapped_column(String(16))
    status: Mapped[str] = mapped_column(String(16), default="open")
    trials_per_participant: Mapped[int] = mapped_column(Integer)
    attention_checks: Mapped[int] = mapped_column(Integer, default=0)
    completion_code: Mapped[str | None] = mapped_column(String(100), nullable=True)
    redirect_url: Mapped[str | None] = mapped_column(String(500), nullable=True)
    config: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    archived_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    """When the study was archived: off the studies list, its data kept (None: listed)."""
    owner_id: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="SET NULL"), nullable=True, index=True
    )
    """The account that created the study (app.services.accounts); None for studies made
    before accounts or with the admin token: admins alone see those."""

    conditions: Mapped[list[Condition]] = relationship(
        back_populates="study", order_by="Condition.position", cascade="all, delete-orphan"
    )
    owner: Mapped[User | None] = relationship()

    @property
    def has_people(self) -> bool:
        """Whether any of the study's groups pairs people (game studies)."""
        return any(c.source == "human" for c in self.conditions)


class Condition(Base):
    """One between-subjects group: a registered team, or the Sentence-BERT-PCA baseline."""

    __tablename__ = "conditions"
    __table_args__ = (UniqueConstraint("study_id", "name"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(100))
    source: Mapped[str] = mapped_column(String(16))  # "team" | "baseline" | "none"
    team_id: Mapped[str | None] = mapped_column(String(200), nullable=True)
    team_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    position: Mapped[int] = mapped_column(Integer, default=0)
    adapt: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    """Game studies: the agent learns each participant's words (app.services.game.adaptation).
    """
    fallback: Mapped[str | None] = mapped_column(String(16), nullable=True)
    """A human group's fallback partner: "team" (``team_id``), "baseline", or None."""

    study: Mapped[Study] = relationship(back_populates="conditions")


class Participant(Base):
    """One worker's run through one study. ``token`` is the opaque key in their URLs."""

    __tablename__ = "participants"
    __table_args__ = (
        UniqueConstraint("study_id", "worker_key"),
        # One holder per design slot of a group (real and pilot runs apart): the slot picks
        # the participant's row of the counterbalanced design (app.services.design). A holder
        # who abandoned gives the slot back (``slot_released_at``) and keeps its number, so a
        # late return still knows its design (app.services.participation.assignment).
        Index(
            "uq_participants_slot_holder",
            "condition_id",
            "pilot",
            "slot",
            unique=True,
            sqlite_where=text("slot_released_at IS NULL"),
            postgresql_where=text("slot_released_at IS NULL"),
        ),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    token: Mapped[str] = mapped_column(String(64), unique=True, index=True)
    worker_key: Mapped[str] = mapped_column(String(200))
    platform: Mapped[str] = mapped_column(String(16))  # "mturk" | "prolific" | "direct" | "pilot"
    assignment_id: Mapped[str | None] = mapped_column(String(200), nullable=True)
    hit_id: Mapped[str | None] = mapped_column(String(200), nullable=True)
    turk_submit_to: Mapped[str | None] = mapped_column(String(200), nullable=True)
    """MTurk's ``turkSubmitTo`` (sandbox or live host) where the finished assignment is posted."""
    condition_id: Mapped[int | None] = mapped_column(
        ForeignKey("conditions.id", ondelete="SET NULL"), nullable=True, index=True
    )
    state: Mapped[str] = mapped_column(String(16), default="consent")
    slot: Mapped[int | None] = mapped_column(Integer, nullable=True)
    """The participant's row in their group's design: 0, 1, 2, ... in order of starting, or
    an abandoned slot given back (see ``slot_released_at``)."""
    slot_released_at: Mapped[datetime | None] = mapped_column(
        DateTime(timezone=True), nullable=True
    )
    """When the participant's slot went to a later starter because they had not finished
    within the study's ``abandon_after``; they may still finish (a late return)."""
    pilot: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    consented_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    completed_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    # Games between people (app.services.game.pairs): the pair and seat once paired, when the
    # participant entered the lobby and was last seen live, how long they waited, and how
    # their game ended ("paired", "released", "fallback", "partner_left", "left").
    pair_id: Mapped[int | None] = mapped_column(
        ForeignKey("pairs.id", ondelete="SET NULL"), nullable=True, index=True
    )
    seat: Mapped[int | None] = mapped_column(Integer, nullable=True)
    lobby_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    live_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    wait_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    outcome: Mapped[str | None] = mapped_column(String(16), nullable=True)

    study: Mapped[Study] = relationship()
    condition: Mapped[Condition | None] = relationship()
    trials: Mapped[list[Trial]] = relationship(
        back_populates="participant", order_by="Trial.index", cascade="all, delete-orphan"
    )


class Trial(Base):
    """One trial as shown, with its answer (server-side only) and the response."""

    __tablename__ = "trials"
    __table_args__ = (UniqueConstraint("participant_id", "index"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[int] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True
    )
    index: Mapped[int] = mapped_column(Integer)
    public_id: Mapped[str] = mapped_column(String(32), unique=True, index=True)
    attention: Mapped[bool] = mapped_column(Boolean, default=False)
    # The images in display order; the participant only ever sees the opaque keys.
    image_ids: Mapped[list[str]] = mapped_column(JSON)
    image_keys: Mapped[list[str]] = mapped_column(JSON)
    target_image: Mapped[str | None] = mapped_column(String(16), nullable=True)
    target_class: Mapped[str | None] = mapped_column(String(16), nullable=True)
    distractor_class: Mapped[str | None] = mapped_column(String(16), nullable=True)
    # Provenance of the communication shown (token studies).
    team_id: Mapped[str | None] = mapped_column(String(200), nullable=True)
    team_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    pca_version: Mapped[str | None] = mapped_column(String(64), nullable=True)
    labelled_tokens: Mapped[dict[str, list[float]] | None] = mapped_column(JSON, nullable=True)
    token: Mapped[list[float] | None] = mapped_column(JSON, nullable=True)
    # Attention-check instruction for caption trials (the word to type).
    check_word: Mapped[str | None] = mapped_column(String(32), nullable=True)
    # Game rounds: the participant's role, and the words nearest a 3-D agent token.
    role: Mapped[str | None] = mapped_column(String(8), nullable=True)
    words: Mapped[list[str] | None] = mapped_column(JSON, nullable=True)
    # The response.
    shown_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    submitted_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    chosen_image: Mapped[str | None] = mapped_column(String(16), nullable=True)
    correct: Mapped[bool | None] = mapped_column(Boolean, nullable=True)
    labels: Mapped[list[str] | None] = mapped_column(JSON, nullable=True)

    participant: Mapped[Participant] = relationship(back_populates="trials")


class Round(Base):
    """One played round of a game study, as logged when it was played (app.services.game.play):
    who saw what, what was said and heard, who picked what, and the reward."""

    __tablename__ = "rounds"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id", ondelete="CASCADE"), unique=True)
    """The round as drawn; unique: a round is played once."""
    participant_id: Mapped[int] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True
    )
    index: Mapped[int] = mapped_column(Integer)
    role: Mapped[str] = mapped_column(String(8))
    """The participant's: "speaker" (they wrote, the agent picked) or "listener"."""
    candidates: Mapped[list[str]] = mapped_column(JSON)
    """Image ids in the order shown."""
    candidate_classes: Mapped[list[str]] = mapped_column(JSON)
    target_image: Mapped[str] = mapped_column(String(16))
    target_class: Mapped[str] = mapped_column(String(16))
    held_out: Mapped[bool] = mapped_column(Boolean)
    """The target's class is one the team never saw in training."""
    message: Mapped[str | None] = mapped_column(Text, nullable=True)
    """Speaker rounds: the participant's message, as the listener read it."""
    message_token: Mapped[list[float] | None] = mapped_column(JSON, nullable=True)
    """Speaker rounds: the message's 3-D language token."""
    heard: Mapped[list[float] | None] = mapped_column(JSON, nullable=True)
    """Speaker rounds: what the agent's listener received (its channel, with the noise)."""
    agent_token: Mapped[list[float] | None] = mapped_column(JSON, nullable=True)
    """Listener rounds: the token the agent's speaker sent about the target."""
    probabilities: Mapped[list[float] | None] = mapped_column(JSON, nullable=True)
    """Speaker rounds: the agent listener's probability of each candidate."""
    choice: Mapped[str] = mapped_column(String(16))
    choice_class: Mapped[str] = mapped_column(String(16))
    correct: Mapped[bool] = mapped_column(Boolean)
    reward: Mapped[float] = mapped_column(Float)
    """The paper's: 1 right, 0.75 wrong but the same group (animal, vehicle), else 0."""
    shown_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    submitted_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    team_id: Mapped[str | None] = mapped_column(String(200), nullable=True)
    team_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    pca_version: Mapped[str | None] = mapped_column(String(64), nullable=True)
    adaptation_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    partner_source: Mapped[str | None] = mapped_column(String(16), nullable=True)
    """Who the partner was: "agent" (an agent condition), "human", "fallback" (the fallback
    team after the lobby's wait) or "takeover" (the fallback team after the partner left)."""
    pair_id: Mapped[int | None] = mapped_column(Integer, nullable=True, index=True)
    speaker_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    """Games between people: the participant who spoke, and the one who listened."""
    listener_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    message_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    """Games between people: when the speaker's message was sent."""


class Pair(Base):
    """Two participants of a ``partner: human`` group playing each other
    (app.services.game.pairs). ``number`` is the pair's row of the group's design."""

    __tablename__ = "pairs"
    __table_args__ = (UniqueConstraint("condition_id", "pilot", "number"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    condition_id: Mapped[int] = mapped_column(ForeignKey("conditions.id", ondelete="CASCADE"))
    pilot: Mapped[bool] = mapped_column(Boolean, default=False)
    number: Mapped[int] = mapped_column(Integer)
    state: Mapped[str] = mapped_column(String(16), default="playing")
    """"playing", "done", "takeover" (the fallback team plays the missing seat) or "ended"."""
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    ended_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


class GameEvent(Base):
    """The append-only log of games between people: lobby, pairing, messages, picks,
    presence, takeovers. ``id`` is the sequence number a reconnecting page resumes from."""

    __tablename__ = "game_events"
    __table_args__ = (UniqueConstraint("pair_id", "once"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    pair_id: Mapped[int | None] = mapped_column(
        ForeignKey("pairs.id", ondelete="CASCADE"), nullable=True, index=True
    )
    participant_id: Mapped[int | None] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), nullable=True, index=True
    )
    kind: Mapped[str] = mapped_column(String(24))
    round: Mapped[int | None] = mapped_column(Integer, nullable=True)
    once: Mapped[str | None] = mapped_column(String(32), nullable=True)
    """A key that may occur once per pair ("message:3", "pick:3"): a second submit fails."""
    at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    data: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    """Adaptive conditions: the hash of the partner's memory this round was played with."""


REFUSAL_EVENT = "refusal"
"""The ``GameEvent`` kind of a message sent back to its writer, unread: the agent could
hardly read it (app.services.game.reading). Agent games log it too, without a pair."""


class Secret(Base):
    """Values generated once per deployment (admin token hash, session key, id salt)."""

    __tablename__ = "secrets"

    name: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text)


class AdminSession(Base):
    """A logged-in experimenter's browser. Only the SHA-256 of the cookie's id is stored, so
    a copy of the database opens no session; logout deletes the row."""

    __tablename__ = "admin_sessions"

    id_sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    credential: Mapped[str] = mapped_column(String(64))
    """Fingerprint of the admin token it was opened with: a changed token ends the session."""
    user_id: Mapped[int | None] = mapped_column(
        ForeignKey("users.id", ondelete="CASCADE"), nullable=True, index=True
    )
    """The account logged in; None: a login with the admin token (break-glass admin)."""
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    expires_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), index=True)


class User(Base):
    """An experimenter's account (app.services.accounts.users): a name, an Argon2id password
    hash and a role ("admin", "experimenter" or "viewer")."""

    __tablename__ = "users"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    """Unique whatever its case too (the index below): "Ada" and "ada" are one user."""
    password_hash: Mapped[str] = mapped_column(String(200))
    role: Mapped[str] = mapped_column(String(16))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    disabled_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    """When an admin disabled the account: it logs in no more (None: active)."""

    __table_args__ = (Index("uq_users_name_lower", func.lower(name), unique=True),)


class StudyMember(Base):
    """A user the study's owner let into the study; what they may do there follows their role."""

    __tablename__ = "study_members"

    study_id: Mapped[int] = mapped_column(
        ForeignKey("studies.id", ondelete="CASCADE"), primary_key=True
    )
    user_id: Mapped[int] = mapped_column(
        ForeignKey("users.id", ondelete="CASCADE"), primary_key=True, index=True
    )
    added_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class UserToken(Base):
    """A personal API token: only its SHA-256 is stored; it acts as its user (role and
    memberships) until it expires or is revoked."""

    __tablename__ = "user_tokens"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(100))
    token_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    expires_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


class AuditEntry(Base):
    """One line of the append-only audit trail (app.services.accounts.audit): who did what,
    when, from where. No foreign keys: a line outlives the user and the study it names."""

    __tablename__ = "audit_log"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    user_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    actor: Mapped[str] = mapped_column(String(64))
    """The user's name then, or "admin token" (break-glass), or the name a failed login gave."""
    action: Mapped[str] = mapped_column(String(32))
    study_id: Mapped[int | None] = mapped_column(Integer, nullable=True, index=True)
    detail: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    address: Mapped[str | None] = mapped_column(String(64), nullable=True)
