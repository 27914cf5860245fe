"""Entering a study: the platform's ids, finding a returning worker's run, the browser's
run cookie.

A worker takes a study once: the entry link finds their earlier run (by platform
worker id, optionally hashed). A worker id is no secret (every requester the worker worked
for sees it, and it is often public), so it resumes the run only from the browser that
started it (its run cookie) or with the assignment the run was recorded for; anyone else is
refused and sees nothing of it.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.config import MTURK_SUBMIT_ORIGINS
from app.models import Participant, Study
from app.services.errors import Conflict, Invalid
from app.services.participation.completion import turk_submit_origin
from app.services.participation.runs import STUDY_CLOSED, STUDY_CLOSED_TITLE

log = logging.getLogger(__name__)

MTURK_PREVIEW = "ASSIGNMENT_ID_NOT_AVAILABLE"
MAX_ID_CHARS = 200
RUN_COOKIE_PREFIX = "protocomm_run_"
RUN_COOKIE_MAX_AGE = 30 * 24 * 3600
"""Seconds a browser keeps a run's cookie: longer than any HIT or Prolific session lasts."""
RUN_COOKIE_LABEL = b"protocomm run cookies"
"""Domain separation: the signing key's HMACs for run cookies are used for nothing else."""


@dataclass(frozen=True)
class PlatformIds:
    """Who is entering, as the recruiting platform names them."""

    platform: str  # "mturk" | "prolific" | "direct" | "pilot"
    worker: str
    assignment: str | None = None
    hit: str | None = None
    submit_to: str | None = None
    """MTurk's ``turkSubmitTo`` origin, where the finished assignment is posted."""

    @property
    def preview(self) -> bool:
        return self.platform == "mturk" and self.assignment == MTURK_PREVIEW


def parse_entry(
    params: Mapping[str, str], submit_origins: Collection[str] = MTURK_SUBMIT_ORIGINS
) -> PlatformIds | None:
    """Read MTurk (workerId, assignmentId, hitId, turkSubmitTo), Prolific (PROLIFIC_PID,
    STUDY_ID, SESSION_ID) or direct (participant) ids from the query string.

    Args:
        submit_origins: the origins accepted as ``turkSubmitTo``.
    Returns None for an MTurk preview without a worker id. Raises Invalid when no id is
    given, or for a ``turkSubmitTo`` outside ``submit_origins``.
    """

    def get(name: str) -> str | None:
        value = (params.get(name) or "").strip()
        if len(value) > MAX_ID_CHARS:
            raise Invalid(f"{name} is longer than {MAX_ID_CHARS} characters")
        return value or None

    submit_to = get("turkSubmitTo")
    if submit_to is not None:
        submit_to = turk_submit_origin(submit_to, submit_origins)
    if get("assignmentId") == MTURK_PREVIEW:
        return PlatformIds("mturk", get("workerId") or "", MTURK_PREVIEW, get("hitId"), submit_to)
    if worker := get("workerId"):
        return PlatformIds("mturk", worker, get("assignmentId"), get("hitId"), submit_to)
    if worker := get("PROLIFIC_PID"):
        return PlatformIds("prolific", worker, get("SESSION_ID"), get("STUDY_ID"))
    if worker := get("participant"):
        return PlatformIds("direct", worker)
    raise Invalid(
        "this link lacks a participant id: open it from MTurk (workerId), Prolific "
        "(PROLIFIC_PID) or add ?participant=YOUR_ID"
    )


class NotThisBrowser(Conflict):
    """A re-entry that proves neither the run's browser nor its assignment: someone who knows
    the worker id, or the worker in another browser without their assignment."""


@dataclass(frozen=True)
class Browser:
    """The run cookies an entering browser holds. Each marks a run as started (or continued)
    in this browser; its name and value are an HMAC of the run's token, which only the
    redirect from an admitted entry reveals, so no one can make one for another run.
    One cookie per run: several people (a lab computer) or several studies can share a
    browser without one run's cookie replacing another's."""

    signing_key: str
    cookies: Mapping[str, str] = field(default_factory=dict)

    def cookie(self, token: str) -> tuple[str, str]:
        """The name and value of the cookie that marks this browser as ``token``'s run's."""
        key = hmac.new(self.signing_key.encode(), RUN_COOKIE_LABEL, hashlib.sha256).digest()
        digest = hmac.new(key, token.encode(), hashlib.sha256).hexdigest()
        return RUN_COOKIE_PREFIX + digest[:16], digest[16:]

    def started(self, token: str) -> bool:
        """Whether this browser holds ``token``'s run cookie."""
        name, value = self.cookie(token)
        return hmac.compare_digest(self.cookies.get(name, ""), value)


def hash_id(value: str, salt: str) -> str:
    """A salted SHA-256 of a platform id (hex, 32 chars) for studies that store no raw ids."""
    return hashlib.sha256(f"{salt}:{value}".encode()).hexdigest()[:32]


def enter(
    session: Session,
    study: Study,
    ids: PlatformIds,
    salt: str | None,
    browser: Browser | None = None,
    pilot: bool = False,
) -> Participant:
    """Find this worker's run of the study or start a new one (committed).

    Args:
        salt: hash platform ids with this salt; None stores them raw. MTurk's assignment
            and HIT ids stay raw: the submit back to MTurk and approving the work need them.
        browser: the entering browser's run cookies; None for none (a pilot's simulated
            participants need none: the service itself enters them).
    Raises: Conflict for a new worker when the study is closed or paused (a returning one
        finds their run: their code, or a page saying the study is closed); NotThisBrowser
        for a returning worker id from another browser without the run's assignment.
    """
    if ids.preview:
        raise Invalid("preview mode records nothing; there is no participant to create")

    def protect(value: str | None) -> str | None:
        return hash_id(value, salt) if (value and salt is not None) else value

    # MTurk's assignment and HIT ids name a task, and the submit back to MTurk needs them.
    task_id = (lambda value: value) if ids.platform == "mturk" else protect

    key = f"{ids.platform}:{protect(ids.worker)}"
    existing = _find(session, study, key)
    if existing is not None:
        return _resume(session, existing, ids, task_id(ids.assignment), browser)
    if study.status == "closed":
        raise Conflict(STUDY_CLOSED, title=STUDY_CLOSED_TITLE)
    if study.status == "paused":
        raise Conflict(
            "this study is paused and not taking new participants right now; try the link "
            "again later",
            title="Study paused",
        )
    participant = Participant(
        study_id=study.id,
        token=secrets.token_urlsafe(24),
        worker_key=key,
        platform=ids.platform,
        assignment_id=task_id(ids.assignment),
        hit_id=task_id(ids.hit),
        turk_submit_to=ids.submit_to,
        state="consent",
        pilot=pilot,
    )
    session.add(participant)
    try:
        session.commit()
    except IntegrityError:
        # The same worker entered twice at once (a double click): the other request's run,
        # made a moment ago and still untouched, is this browser's run too. Only a request
        # in flight at the run's first instant gets here, and never a finished run.
        session.rollback()
        existing = _find(session, study, key)
        if existing is None:
            raise
        return existing
    return participant


def _resume(
    session: Session,
    participant: Participant,
    ids: PlatformIds,
    assignment: str | None,
    browser: Browser | None,
) -> Participant:
    """The run for a returning worker id, when the entry proves it is theirs: the browser
    holds the run's cookie, or the entry carries the (non-empty) assignment the run was
    recorded for (MTurk's assignmentId, Prolific's SESSION_ID, hashed as it was stored).

    Args:
        assignment: the entry's assignment as the run would store it.
    Raises: NotThisBrowser otherwise; nothing is shown or changed.
    """
    recorded = participant.assignment_id
    same_browser = browser is not None and browser.started(participant.token)
    same_assignment = bool(assignment and recorded and hmac.compare_digest(assignment, recorded))
    if not (same_browser or same_assignment or ids.platform == "pilot"):
        log.warning(
            "refused a re-entry of participant %d of study %d: neither its browser nor its "
            "assignment",
            participant.id,
            participant.study_id,
        )
        raise NotThisBrowser(
            "this study was started in another browser: continue it there, or contact the "
            "researcher"
        )
    if same_browser:
        _keep_assignment(session, participant, ids)
    return participant


def _keep_assignment(session: Session, participant: Participant, ids: PlatformIds) -> None:
    """A worker back in their run's browser may hold a new MTurk assignment (they returned
    the HIT and took it again): the finished run is submitted to that one. Only the run's
    own browser may do this, or anyone who knows the worker id would take over the run."""
    if ids.platform == "mturk" and ids.assignment and ids.submit_to:
        held = (participant.assignment_id, participant.turk_submit_to)
        if held != (ids.assignment, ids.submit_to):
            log.info(
                "participant %d of study %d, back in its browser, now submits to assignment "
                "%s (was %s)",
                participant.id,
                participant.study_id,
                ids.assignment,
                participant.assignment_id,
            )
            participant.assignment_id, participant.hit_id = ids.assignment, ids.hit
            participant.turk_submit_to = ids.submit_to
            session.commit()


def _find(session: Session, study: Study, key: str) -> Participant | None:
    return session.scalar(
        select(Participant).where(Participant.study_id == study.id, Participant.worker_key == key)
    )
