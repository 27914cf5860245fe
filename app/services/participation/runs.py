"""A participant's run: its trials, the one to answer now, and recording the answers.

Every answer is committed before the route acknowledges it; a repeated submission of an
answered trial changes nothing.
"""

from __future__ import annotations

import secrets
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import Connection, Table, Update, bindparam, func, insert, or_, select, update
from sqlalchemy.orm import Session

from app.models import GameEvent, Participant, Study, Trial, utcnow
from app.services import plot
from app.services.assets.lru import LruCache
from app.services.design import TrialSpec
from app.services.errors import Conflict, Invalid, NotFound
from app.services.text.plain import visible_text

STUDY_CLOSED = "this study is closed and no longer accepts responses; nothing was recorded"
"""Said to someone who enters (or consents, or starts) after the study closed."""
CLOSED_MID_RUN = (
    "this study is closed: it closed while you were taking part, so this answer was not "
    "recorded; your earlier answers are kept. You may close this page; if your platform asks "
    "for a completion code, write to the researcher and say that the study closed"
)
"""Said to a participant whose answer arrives after the study closed."""
STUDY_CLOSED_TITLE = "Study closed"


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
    """Games between people: the participant's pair (app.services.game.pairs)."""
    outcome: str | None = None
    last_seq: int = 0
    """The latest event of the participant's and their pair's log, read with the rest: a page
    built from this read reflects every event up to it (0: none yet)."""


_P: Table = Participant.__table__  # type: ignore[assignment]
_S: Table = Study.__table__  # type: ignore[assignment]
_T: Table = Trial.__table__  # type: ignore[assignment]
_E: Table = GameEvent.__table__  # type: ignore[assignment]
_NOW = bindparam("now", type_=_T.c.submitted_at.type)
_ME = _P.alias("me")
# In the statement that reads the state, so in its snapshot: an event committed after it is
# not counted, though the page's later reads may show it (its stream then sends it, and the
# page takes a second look); counted but unseen, a page would wait for it for ever.
_LATEST_SEQ = (
    select(func.coalesce(func.max(_E.c.id), 0))
    .select_from(_ME.join(_E, or_(_E.c.participant_id == _ME.c.id, _E.c.pair_id == _ME.c.pair_id)))
    .where(_ME.c.token == bindparam("token"))
    .scalar_subquery()
)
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
        _LATEST_SEQ.label("last_seq"),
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
        last_seq=int(first.last_seq),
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


def reload(session: Session, run: Run) -> None:
    """Read ``run`` afresh (after a start, or when another request changed it first)."""
    session.rollback()
    vars(run).update(vars(by_token(session, run.token)))


def current_trial(session: Session, run: Run, record_shown: bool = True) -> TrialContent | None:
    """The first unanswered trial.

    Its shown time is normally set by the commit that sends the participant on to it
    (``start`` or the previous answer), so showing a page writes nothing; a trial without
    one (a round between people, or rows from before that rule) gets it here, on first
    display (committed), unless ``record_shown`` is False: the caller's page records it
    with :func:`note_shown`, in a transaction it commits anyway.
    """
    index = current_index(run)
    if index is None:
        return None
    if record_shown and run.unshown[index]:
        note_shown(session, run, index)
        session.commit()
    return run.trials[index]


def note_shown(session: Session, run: Run, index: int) -> None:
    """Record the first display of trial ``index``, if it has none (not committed)."""
    if run.unshown[index]:
        session.connection().execute(_SHOWN, {"trial": run.trials[index].id, "now": utcnow()})
        run.unshown[index] = False


def current_index(run: Run) -> int | None:
    """The position of the first unanswered trial (None: every trial is answered)."""
    return next((i for i, answered in enumerate(run.answered) if not answered), None)


def answerable(run: Run, trial_id: str) -> int | None:
    """The position of the trial to record, or None when it was already answered.

    Raises: Conflict when the study is closed (the answer is not recorded)."""
    if run.study.status == "closed":
        raise Conflict(CLOSED_MID_RUN, title=STUDY_CLOSED_TITLE)
    if run.state != "task":
        return None
    index = next((i for i, t in enumerate(run.trials) if t.public_id == trial_id), None)
    if index is None:
        raise NotFound("that trial does not belong to this participant")
    if run.answered[index]:
        return None
    if current_index(run) != index:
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
    row, which ``log(connection, now)`` writes in the same commit (app.services.game.play).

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
        reload(session, run)  # another request recorded this trial first
        return
    if log is not None:
        log(connection, now)
    run.answered[index] = True
    following = current_index(run)
    if following is None:
        finish_participant(connection, run.id, now)
        run.state = "done"
    elif run.unshown[following] and log is None:
        # The answer's response shows the next trial at once (a game round's shows its
        # feedback first); recording that here spares the page view a write of its own.
        connection.execute(_SHOWN, {"trial": run.trials[following].id, "now": now})
        run.unshown[following] = False
    session.commit()


def claim_choice(
    connection: Connection, trial_id: int, chosen: str, right: bool, now: datetime
) -> bool:
    """Record a pick on a trial not answered yet (not committed); False: another request
    recorded it first. For a game round's other seat, which its partner's pick answers."""
    params = {"trial": trial_id, "chosen": chosen, "right": right, "now": now}
    return connection.execute(_CLAIM_CHOICE, params).rowcount == 1


def finish_participant(connection: Connection, participant_id: int, now: datetime) -> None:
    """The participant has done every trial (not committed)."""
    connection.execute(_DONE, {"participant": participant_id, "now": now})


def store_trials(
    connection: Connection,
    participant_id: int,
    specs: list[TrialSpec],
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


def progress(run: Run) -> tuple[int, int]:
    """(answered, total) trials."""
    return sum(run.answered), len(run.trials)
