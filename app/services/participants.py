"""The participant flow: entry, consent, instructions, trials, completion.

A worker takes a study once: the entry link finds their earlier run (by platform
worker id, optionally hashed) and resumes it. Every answer is committed before the
route acknowledges it; a repeated submission of an answered trial changes nothing.
"""

from __future__ import annotations

import hashlib
import logging
import secrets
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, joinedload
from sqlalchemy.orm.attributes import set_committed_value

from app.models import Participant, Study, Trial, utcnow
from app.services import design
from app.services.assignment import assign_group
from app.services.errors import Conflict, Invalid, NotFound
from app.services.resources import Resources
from app.services.text import plain_text

log = logging.getLogger(__name__)

MTURK_PREVIEW = "ASSIGNMENT_ID_NOT_AVAILABLE"
MAX_ID_CHARS = 200


@dataclass(frozen=True)
class PlatformIds:
    """Who is entering, as the recruiting platform names them."""

    platform: str  # "mturk" | "prolific" | "direct" | "pilot"
    worker: str
    assignment: str | None = None
    hit: str | None = None

    @property
    def preview(self) -> bool:
        return self.platform == "mturk" and self.assignment == MTURK_PREVIEW


def parse_entry(params: Mapping[str, str]) -> PlatformIds | None:
    """Read MTurk (workerId, assignmentId, hitId), Prolific (PROLIFIC_PID, STUDY_ID,
    SESSION_ID) or direct (participant) ids from the query string.

    Returns None for an MTurk preview without a worker id. Raises Invalid when no id is given.
    """

    def get(name: str) -> str | None:
        value = (params.get(name) or "").strip()
        if len(value) > MAX_ID_CHARS:
            raise Invalid(f"{name} is longer than {MAX_ID_CHARS} characters")
        return value or None

    if get("assignmentId") == MTURK_PREVIEW:
        return PlatformIds("mturk", get("workerId") or "", MTURK_PREVIEW, get("hitId"))
    if worker := get("workerId"):
        return PlatformIds("mturk", worker, get("assignmentId"), get("hitId"))
    if worker := get("PROLIFIC_PID"):
        return PlatformIds("prolific", worker, get("SESSION_ID"), get("STUDY_ID"))
    if worker := get("participant"):
        return PlatformIds("direct", worker)
    raise Invalid(
        "this link lacks a participant id: open it from MTurk (workerId), Prolific "
        "(PROLIFIC_PID) or add ?participant=YOUR_ID"
    )


def hash_id(value: str, salt: str) -> str:
    """A salted SHA-256 of a platform id (hex, 32 chars) for studies that store no raw ids."""
    return hashlib.sha256(f"{salt}:{value}".encode()).hexdigest()[:32]


def enter(
    session: Session, study: Study, ids: PlatformIds, salt: str | None, pilot: bool = False
) -> Participant:
    """Find this worker's run of the study or start a new one (committed).

    Args:
        salt: hash platform ids with this salt; None stores them raw.
    Raises: Conflict when the study is closed, or paused for a new worker.
    """
    if ids.preview:
        raise Invalid("preview mode records nothing; there is no participant to create")
    if study.status == "closed":
        raise Conflict("this study is closed and no longer accepts responses; thank you")

    def protect(value: str | None) -> str | None:
        return hash_id(value, salt) if (value and salt is not None) else value

    key = f"{ids.platform}:{protect(ids.worker)}"
    existing = _find(session, study, key)
    if existing is not None:
        return existing
    if study.status == "paused":
        raise Conflict("this study is paused and not taking new participants right now")
    participant = Participant(
        study_id=study.id,
        token=secrets.token_urlsafe(24),
        worker_key=key,
        platform=ids.platform,
        assignment_id=protect(ids.assignment),
        hit_id=protect(ids.hit),
        state="consent",
        pilot=pilot,
    )
    session.add(participant)
    try:
        session.commit()
    except IntegrityError:  # the same worker entered twice at once: resume the other run
        session.rollback()
        existing = _find(session, study, key)
        if existing is None:
            raise
        return existing
    return participant


def _find(session: Session, study: Study, key: str) -> Participant | None:
    return session.scalar(
        select(Participant).where(Participant.study_id == study.id, Participant.worker_key == key)
    )


def by_token(session: Session, token: str) -> Participant:
    """The participant with their study and trials in one query (every page needs all three)."""
    query = (
        select(Participant)
        .where(Participant.token == token)
        .options(joinedload(Participant.study), joinedload(Participant.trials))
    )
    participant = session.scalar(query)
    if participant is None:
        raise NotFound("this participant link is not valid; open the study from its entry link")
    return participant


def consent(session: Session, participant: Participant, agree: bool) -> None:
    if participant.state != "consent":
        return  # a repeated form post: nothing changes
    participant.state = "instructions" if agree else "declined"
    participant.consented_at = utcnow() if agree else None
    session.commit()


def start(session: Session, participant: Participant, res: Resources) -> None:
    """Assign a group and draw the trials (idempotent once started)."""
    if participant.state != "instructions":
        return
    study = participant.study
    if study.status == "closed":
        raise Conflict("this study is closed and no longer accepts responses; thank you")
    condition = assign_group(session, study, participant.pilot)
    rng = design.rng_for(study, participant.id)
    if study.kind == "caption":
        specs = design.caption_trials(study, res, rng)
    else:
        specs = design.token_trials(study, condition, res, rng)
    for index, spec in enumerate(specs):
        participant.trials.append(
            Trial(
                index=index,
                public_id=secrets.token_urlsafe(12),
                attention=spec.attention,
                image_ids=spec.image_ids,
                image_keys=spec.image_keys,
                target_image=spec.target_image,
                target_class=spec.target_class,
                distractor_class=spec.distractor_class,
                team_id=spec.team_id,
                team_sha256=spec.team_sha256,
                pca_version=spec.pca_version,
                labelled_tokens=spec.labelled_tokens,
                token=spec.token,
                check_word=spec.check_word,
            )
        )
    participant.condition_id = condition.id
    participant.state = "task"
    participant.started_at = utcnow()
    if participant.trials:
        participant.trials[0].shown_at = participant.started_at  # the redirect shows it next
    try:
        session.commit()
    except IntegrityError:  # a second, simultaneous start of the same run won the race
        session.rollback()
        session.refresh(participant)


def current_trial(session: Session, participant: Participant) -> Trial | None:
    """The first unanswered trial.

    Its shown time is normally set by the commit that sends the participant on to it
    (``start`` or the previous answer), so showing a page writes nothing; a trial without
    one (rows from before that rule) gets it here, on first display (committed).
    """
    trial = _first_unanswered(participant)
    if trial is not None and trial.shown_at is None:
        trial.shown_at = utcnow()
        session.commit()
    return trial


def _first_unanswered(participant: Participant) -> Trial | None:
    return next((t for t in participant.trials if t.submitted_at is None), None)


def _answerable(participant: Participant, trial_id: str) -> Trial | None:
    """The trial to record, or None when it was already answered (a resubmission)."""
    if participant.state != "task":
        return None
    trial = next((t for t in participant.trials if t.public_id == trial_id), None)
    if trial is None:
        raise NotFound("that trial does not belong to this participant")
    if trial.submitted_at is not None:
        return None
    if _first_unanswered(participant) is not trial:
        raise Conflict("answer the trials in order; reload the page to see the current one")
    return trial


def submit_choice(session: Session, participant: Participant, trial_id: str, key: str) -> None:
    """Record a token-interpretation answer (``key`` is one of the trial's opaque image keys)."""
    trial = _answerable(participant, trial_id)
    if trial is None:
        return
    if participant.study.kind != "token":
        raise Invalid("this study asks for labels, not a choice")
    if key not in trial.image_keys:
        raise Invalid("choose one of the two images shown")
    chosen = trial.image_ids[trial.image_keys.index(key)]
    _finish_trial(
        session, participant, trial, chosen_image=chosen, correct=chosen == trial.target_image
    )


def clean_labels(labels: list[str], max_chars: int) -> list[str]:
    """Trim three labels; each must be non-empty and at most ``max_chars`` characters."""
    if len(labels) != 3:
        raise Invalid("give exactly three labels")
    cleaned = [plain_text(label, f"label {n}") for n, label in enumerate(labels, start=1)]
    for number, label in enumerate(cleaned, start=1):
        if not label:
            raise Invalid(f"label {number} is empty: type a word or short phrase")
        if len(label) > max_chars:
            raise Invalid(f"label {number} is longer than {max_chars} characters")
    return cleaned


def submit_labels(
    session: Session, participant: Participant, trial_id: str, labels: list[str], max_chars: int
) -> None:
    """Record a caption trial's three labels (validated and trimmed)."""
    trial = _answerable(participant, trial_id)
    if trial is None:
        return
    if participant.study.kind != "caption":
        raise Invalid("this study asks for a choice, not labels")
    cleaned = clean_labels(labels, max_chars)
    passed = None if trial.check_word is None else cleaned[0].lower() == trial.check_word
    _finish_trial(session, participant, trial, labels=cleaned, correct=passed)


def _finish_trial(session: Session, participant: Participant, trial: Trial, **answer: Any) -> None:
    """Store ``answer`` (Trial columns) and move the participant on, in one commit."""
    now = utcnow()
    values = {**answer, "submitted_at": now, "shown_at": trial.shown_at or now}
    # Claim the trial in the database: of two simultaneous submissions (double click, two
    # tabs, two workers) only the first is recorded; the other rolls back, changing nothing.
    # One UPDATE claims and stores; the loaded row is told what it now holds.
    claim = (
        update(Trial)
        .where(Trial.id == trial.id, Trial.submitted_at.is_(None))
        .values(**values)
        .execution_options(synchronize_session=False)
    )
    if session.execute(claim).rowcount != 1:  # type: ignore[attr-defined]
        session.rollback()
        return
    for column, value in values.items():
        set_committed_value(trial, column, value)
    following = _first_unanswered(participant)
    if following is None:
        participant.state = "done"
        participant.completed_at = now
    elif following.shown_at is None:
        # The answer's response shows the next trial at once; recording that here spares
        # the page view a second write (and fsync) of its own.
        following.shown_at = now
    session.commit()


def progress(participant: Participant) -> tuple[int, int]:
    """(answered, total) trials."""
    done = sum(t.submitted_at is not None for t in participant.trials)
    return done, len(participant.trials)
