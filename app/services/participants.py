"""The participant flow: entry, consent, instructions, trials, completion.

A worker takes a study once: the entry link finds their earlier run (by platform
worker id, optionally hashed). A worker id is no secret (every requester the worker worked
for sees it, and it is often public), so it resumes the run only from the browser that
started it (its run cookie) or with the assignment the run was recorded for; anyone else is
refused and sees nothing of it. Every answer is committed before the route
acknowledges it; a repeated submission of an answered trial changes nothing.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from sqlalchemy import Connection, Table, Update, bindparam, func, insert, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, joinedload

from app.config import MTURK_SUBMIT_ORIGINS
from app.models import Participant, Study, Trial, utcnow
from app.services import design, plot
from app.services.assignment import assign_group, lock_group, next_slot
from app.services.completion import turk_submit_origin
from app.services.errors import Conflict, Invalid, NotFound
from app.services.lru import LruCache
from app.services.resources import Resources
from app.services.text import visible_text

log = logging.getLogger(__name__)

MTURK_PREVIEW = "ASSIGNMENT_ID_NOT_AVAILABLE"
MAX_ID_CHARS = 200
STUDY_CLOSED = "this study is closed and no longer accepts responses; nothing was recorded"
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
        raise Conflict(STUDY_CLOSED)
    if study.status == "paused":
        raise Conflict("this study is paused and not taking new participants right now")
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


@dataclass(frozen=True)
class StudyView:
    """What the participant pages show of a study, read with the participant each request."""

    id: int
    name: str
    kind: str
    status: str
    trials_per_participant: int
    attention_checks: int
    completion_code: str | None
    redirect_url: str | None


@dataclass(frozen=True)
class TrialContent:
    """A trial as ``start`` drew it. It never changes afterwards, so workers cache it."""

    id: int
    public_id: str
    attention: bool
    image_ids: list[str]
    image_keys: list[str]
    target_image: str | None
    target_class: str | None
    check_word: str | None
    labelled_tokens: dict[str, list[float]] | None
    token: list[float] | None
    role: str | None
    words: list[str] | None
    team_id: str | None
    team_sha256: str | None
    pca_version: str | None


@dataclass
class Run:
    """A participant's run as the pages need it: its state now and its trials in order.

    Functions below that write keep it in step with what they wrote.
    """

    id: int
    token: str
    state: str
    pilot: bool
    study: StudyView
    trials: tuple[TrialContent, ...]
    answered: list[bool]
    unshown: list[bool]  # no shown time recorded yet
    pair_id: int | None = None
    """Games between people: the participant's pair (app.services.pairs)."""
    outcome: str | None = None


_P: Table = Participant.__table__  # type: ignore[assignment]
_S: Table = Study.__table__  # type: ignore[assignment]
_T: Table = Trial.__table__  # type: ignore[assignment]
_NOW = bindparam("now", type_=_T.c.submitted_at.type)
# The participant pages run on prebuilt Core statements: the ORM's loading, flushing and
# per-query cache keys cost several times the SQL itself on every answer.
_STATE = (
    select(
        _P.c.id,
        _P.c.state,
        _P.c.pilot,
        _P.c.pair_id,
        _P.c.outcome,
        *(_S.c[name].label(f"study_{name}") for name in StudyView.__dataclass_fields__),
        _T.c.id.label("trial_id"),
        _T.c.submitted_at.is_not(None).label("answered"),
        _T.c.shown_at.is_(None).label("unshown"),
    )
    .select_from(
        _P.join(_S, _S.c.id == _P.c.study_id).outerjoin(_T, _T.c.participant_id == _P.c.id)
    )
    .where(_P.c.token == bindparam("token"))
    .order_by(_T.c.index)
)
_CONTENT = (
    select(*(_T.c[name] for name in TrialContent.__dataclass_fields__))
    .where(_T.c.participant_id == bindparam("participant"))
    .order_by(_T.c.index)
)
_CONSENT = (
    update(_P)
    .where(_P.c.id == bindparam("participant"), _P.c.state == "consent")
    .values(state=bindparam("new_state"), consented_at=bindparam("when", type_=_NOW.type))
)
_START = (
    update(_P)
    .where(_P.c.id == bindparam("participant"), _P.c.state == "instructions")
    .values(
        state="task",
        condition_id=bindparam("condition"),
        slot=next_slot(bindparam("condition"), bindparam("is_pilot", type_=_P.c.pilot.type)),
        started_at=_NOW,
    )
    .returning(_P.c.slot)
)
_SHOWN = (
    update(_T).where(_T.c.id == bindparam("trial"), _T.c.shown_at.is_(None)).values(shown_at=_NOW)
)
# Of two simultaneous submissions (double click, two tabs, two workers) only the first
# matches ``submitted_at IS NULL``; the other changes nothing.
_CLAIM = update(_T).where(_T.c.id == bindparam("trial"), _T.c.submitted_at.is_(None))
_STORE = {"submitted_at": _NOW, "shown_at": func.coalesce(_T.c.shown_at, _NOW)}
_CLAIM_CHOICE = _CLAIM.values(
    **_STORE, chosen_image=bindparam("chosen"), correct=bindparam("right")
)
_CLAIM_LABELS = _CLAIM.values(
    **_STORE, labels=bindparam("said", type_=_T.c.labels.type), correct=bindparam("right")
)
_DONE = (
    update(_P).where(_P.c.id == bindparam("participant")).values(state="done", completed_at=_NOW)
)


_contents: LruCache[str, tuple[TrialContent, ...]] = LruCache(2048)
"""The last runs' trial contents by participant token."""
_maps: LruCache[str, str] = LruCache(4096)
"""The last token trials' maps (SVG) by trial id: placing the labels costs more than the rest
of the page."""


def trial_map(trial: TrialContent) -> str:
    """A token trial's map as SVG, drawn once per worker (a trial never changes)."""
    svg = _maps.get(trial.public_id)
    if svg is None:
        assert trial.labelled_tokens is not None and trial.token is not None
        # A game's 3-D agent token is drawn on its first two dimensions, as its map is.
        svg = plot.communication_plot(trial.labelled_tokens, trial.token[:2])
        _maps.put(trial.public_id, svg)
    return svg


def by_token(session: Session, token: str) -> Run:
    """The participant with their study and trials: one query for what changes, the
    trials' contents from the cache (or one more query, the first time)."""
    rows = session.connection().execute(_STATE, {"token": token}).all()
    if not rows:
        raise NotFound("this participant link is not valid; open the study from its entry link")
    first = rows[0]
    trial_rows = [row for row in rows if row.trial_id is not None]  # none before the start
    ids = [row.trial_id for row in trial_rows]
    trials = _trial_contents(session, token, first.id, ids)
    return Run(
        id=first.id,
        token=token,
        state=first.state,
        pilot=bool(first.pilot),
        study=StudyView(
            **{name: first._mapping[f"study_{name}"] for name in StudyView.__dataclass_fields__}
        ),
        trials=trials,
        answered=[bool(row.answered) for row in trial_rows],
        unshown=[bool(row.unshown) for row in trial_rows],
        pair_id=first.pair_id,
        outcome=first.outcome,
    )


def _trial_contents(
    session: Session, token: str, participant_id: int, ids: list[int]
) -> tuple[TrialContent, ...]:
    if not ids:  # not started yet
        return ()
    cached = _contents.get(token)
    if cached is not None and [t.id for t in cached] == ids:
        return cached
    rows = session.connection().execute(_CONTENT, {"participant": participant_id})
    loaded = {row.id: TrialContent(**row._mapping) for row in rows}
    contents = tuple(loaded[i] for i in ids)
    _contents.put(token, contents)
    return contents


def _reload(session: Session, run: Run) -> None:
    """Read ``run`` afresh (after a start, or when another request changed it first)."""
    session.rollback()
    vars(run).update(vars(by_token(session, run.token)))


def consent(session: Session, run: Run, agree: bool) -> None:
    """Record the participant's consent or refusal. Raises: Conflict when the study is closed."""
    if run.study.status == "closed":
        raise Conflict(STUDY_CLOSED)
    if run.state != "consent":
        return  # a repeated form post: nothing changes
    state = "instructions" if agree else "declined"
    params = {"participant": run.id, "new_state": state, "when": utcnow() if agree else None}
    if session.connection().execute(_CONSENT, params).rowcount != 1:
        _reload(session, run)
        return
    session.commit()
    run.state = state


def start(session: Session, run: Run, res: Resources) -> None:
    """Assign a group and the next slot of its design, and draw that slot's trials
    (idempotent once started)."""
    if run.state != "instructions":
        return
    if run.study.status == "closed":
        raise Conflict(STUDY_CLOSED)
    study = session.get(Study, run.study.id, options=[joinedload(Study.conditions)])
    assert study is not None
    claimed = _claim_slot(session, run, study, res)
    if claimed is None:
        _reload(session, run)  # a simultaneous start of the same run won the race
        return
    now, specs = claimed
    store_trials(session.connection(), run.id, specs, now)
    session.commit()
    _reload(session, run)


def store_trials(
    connection: Connection,
    participant_id: int,
    specs: list[design.TrialSpec],
    now: datetime,
    first_index: int = 0,
) -> None:
    """Insert a participant's trials from ``first_index`` on (not committed); the first is
    shown at once (the response that stored it shows it)."""
    rows = [
        {
            **vars(spec),
            "participant_id": participant_id,
            "index": index,
            "public_id": secrets.token_urlsafe(12),
            "shown_at": now if index == first_index else None,
        }
        for index, spec in enumerate(specs, start=first_index)
    ]
    if rows:
        connection.execute(insert(_T), rows)


def _claim_slot(
    session: Session, run: Run, study: Study, res: Resources
) -> tuple[datetime, list[design.TrialSpec]] | None:
    """Put ``run`` in the next free slot of the emptiest group and draw that slot's trials
    (not committed). None when a simultaneous start of the same run won the race."""
    condition = assign_group(session, study, run.pilot)
    lock_group(session, condition)  # until the commit: the group's starters take turns
    now = utcnow()
    params = {"participant": run.id, "condition": condition.id, "is_pilot": run.pilot, "now": now}
    slot = session.connection().execute(_START, params).scalar_one_or_none()
    if slot is None:
        return None
    if condition.source == "human":  # their rounds are drawn when they are paired
        session.connection().execute(
            update(_P).where(_P.c.id == run.id).values(state="lobby", lobby_at=now, live_at=now)
        )
        return now, []
    return now, design.participant_trials(study, condition, slot, res)


def current_trial(session: Session, run: Run) -> TrialContent | None:
    """The first unanswered trial.

    Its shown time is normally set by the commit that sends the participant on to it
    (``start`` or the previous answer), so showing a page writes nothing; a trial without
    one (rows from before that rule) gets it here, on first display (committed).
    """
    index = _first_unanswered(run)
    if index is None:
        return None
    if run.unshown[index]:
        session.connection().execute(_SHOWN, {"trial": run.trials[index].id, "now": utcnow()})
        session.commit()
        run.unshown[index] = False
    return run.trials[index]


def _first_unanswered(run: Run) -> int | None:
    return next((i for i, answered in enumerate(run.answered) if not answered), None)


def answerable(run: Run, trial_id: str) -> int | None:
    """The position of the trial to record, or None when it was already answered.

    Raises: Conflict when the study is closed (the answer is not recorded)."""
    if run.study.status == "closed":
        raise Conflict(STUDY_CLOSED)
    if run.state != "task":
        return None
    index = next((i for i, t in enumerate(run.trials) if t.public_id == trial_id), None)
    if index is None:
        raise NotFound("that trial does not belong to this participant")
    if run.answered[index]:
        return None
    if _first_unanswered(run) != index:
        raise Conflict("answer the trials in order; reload the page to see the current one")
    return index


def submit_choice(session: Session, run: Run, trial_id: str, key: str) -> None:
    """Record a token-interpretation answer (``key`` is one of the trial's opaque image keys)."""
    index = answerable(run, trial_id)
    if index is None:
        return
    if run.study.kind != "token":
        raise Invalid("this study asks for labels, not a choice")
    trial = run.trials[index]
    if key not in trial.image_keys:
        raise Invalid("choose one of the two images shown")
    chosen = trial.image_ids[trial.image_keys.index(key)]
    answer = {"chosen": chosen, "right": chosen == trial.target_image}
    _finish_trial(session, run, index, _CLAIM_CHOICE, answer)


def clean_labels(labels: list[str], max_chars: int) -> list[str]:
    """Three labels as a reader sees them (``visible_text``: NFKC, no invisible characters),
    each non-empty, at most ``max_chars`` characters and different from the others when
    case is ignored.

    Example:
        >>> clean_labels(["Cat", "cat\\u200b", "kitten"], 60)
        Traceback (most recent call last):
        app.services.errors.Invalid: label 2 repeats label 1: give three different words
    """
    if len(labels) != 3:
        raise Invalid("give exactly three labels")
    cleaned = [visible_text(label, f"label {n}") for n, label in enumerate(labels, start=1)]
    seen: dict[str, int] = {}
    for number, label in enumerate(cleaned, start=1):
        if not label:
            raise Invalid(f"label {number} is empty: type a word or short phrase")
        if len(label) > max_chars:
            raise Invalid(f"label {number} is longer than {max_chars} characters")
        if (first := seen.setdefault(label.casefold(), number)) != number:
            raise Invalid(f"label {number} repeats label {first}: give three different words")
    return cleaned


def submit_labels(
    session: Session, run: Run, trial_id: str, labels: list[str], max_chars: int
) -> None:
    """Record a caption trial's three labels (validated and trimmed)."""
    index = answerable(run, trial_id)
    if index is None:
        return
    if run.study.kind != "caption":
        raise Invalid("this study asks for a choice, not labels")
    cleaned = clean_labels(labels, max_chars)
    check = run.trials[index].check_word
    passed = None if check is None else cleaned[0].casefold() == check
    _finish_trial(session, run, index, _CLAIM_LABELS, {"said": cleaned, "right": passed})


RoundLog = Callable[[Connection, datetime], object]
"""Writes a game round's log row, given the connection and the answer's time."""


def submit_round(session: Session, run: Run, index: int, chosen: str, log: RoundLog) -> None:
    """Record a game round's pick (``chosen``: one of the trial's image ids) with its log
    row, which ``log(connection, now)`` writes in the same commit (app.services.game).

    The next round's shown time is left to its display: the round's feedback page comes
    between them.
    """
    answer = {"chosen": chosen, "right": chosen == run.trials[index].target_image}
    _finish_trial(session, run, index, _CLAIM_CHOICE, answer, log)


def _finish_trial(
    session: Session,
    run: Run,
    index: int,
    claim: Update,
    answer: dict[str, Any],
    log: RoundLog | None = None,
) -> None:
    """Claim and store the answer (and a game round's ``log``) and move the participant on,
    in one commit."""
    now = utcnow()
    connection = session.connection()
    params = {**answer, "trial": run.trials[index].id, "now": now}
    if connection.execute(claim, params).rowcount != 1:
        _reload(session, run)  # another request recorded this trial first
        return
    if log is not None:
        log(connection, now)
    run.answered[index] = True
    following = _first_unanswered(run)
    if following is None:
        connection.execute(_DONE, {"participant": run.id, "now": now})
        run.state = "done"
    elif run.unshown[following] and log is None:
        # The answer's response shows the next trial at once (a game round's shows its
        # feedback first); recording that here spares the page view a write of its own.
        connection.execute(_SHOWN, {"trial": run.trials[following].id, "now": now})
        run.unshown[following] = False
    session.commit()


def progress(run: Run) -> tuple[int, int]:
    """(answered, total) trials."""
    return sum(run.answered), len(run.trials)
