"""Games between people: a ``partner: human`` group's participants wait in a lobby, are
paired, and play each other live, the agent condition's rounds but with a person on the
other side; a fallback team plays whoever no partner arrives for, or whose partner left.

- **Lobby.** After the instructions a participant of a human group waits
  (``state = "lobby"``). Whenever anyone of the group shows a sign of life (a page, the
  event stream's heartbeat), :func:`keep_going` pairs the two longest-waiting *live*
  participants (last sign at most ``LIVE_S`` old): one transaction that first takes the
  group's write lock (an UPDATE of its row: PostgreSQL's row lock, SQLite's single
  writer), then moves both out of the lobby only if both are still there, so two workers
  or two hosts never pair one person twice. At ``max_wait_s`` the study's ``wait_policy``
  applies: ``release`` (done, with a code and the waiting pay) or ``fallback`` (the
  group's fallback team's rounds, as in an agent game).
- **Rounds.** Pair n plays the design of slot 2n of an agent game (app.services.design:
  targets, positions and held-out classes balanced over pairs); seat 0 has that slot's
  roles, seat 1 the others. The listener's screen order is the design's (its target
  position balanced), the speaker's a seeded permutation of its own: neither order says
  anything of the other. The speaker's message is committed (an event, once per round)
  before it is announced; the listener's pick claims both people's trials and writes both
  ``rounds`` rows in one commit.
- **Presence and dropouts.** A participant is *away* once their last sign is ``LIVE_S``
  old (a closed event stream counts as ``CLOSED_LAPSE_S`` from the close); the partner is
  told at once (an ``away`` event). Away for ``grace_s``: the ``dropout_policy`` applies,
  ``end`` (the other finishes with a code; pay pro rata of the rounds played) or
  ``takeover`` (the fallback team plays the missing seat for the rest of the game; its
  rounds are redrawn as agent rounds on the same pictures). Whoever left gets a code
  when they come back.

Every step is logged in ``game_events`` (``events.csv``); its id is the sequence number
the pages' event stream resumes from (app.routes.live).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import (
    Connection,
    Integer,
    Table,
    and_,
    bindparam,
    delete,
    func,
    insert,
    literal_column,
    or_,
    select,
    update,
)
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, joinedload

from app.models import Condition, GameEvent, Pair, Participant, Round, Study, Trial, utcnow
from app.services import design
from app.services.assets.lru import LruCache
from app.services.assets.resources import Resources
from app.services.errors import Conflict, Invalid
from app.services.game import play as game
from app.services.game.live import Announced, announcer
from app.services.participation import runs as participants
from app.services.participation.runs import Run, TrialContent

LIVE_S = 30.0
"""A participant is live while their last sign (page, heartbeat, open stream) is this recent."""
ANSWER_S = 60.0
"""A page that waits for the participant's answer (a message, a pick, Next) counts as a sign
of life this much longer: without JavaScript it has no stream and cannot refresh itself
(typing would be lost), and a person may think for a while. A closed stream still counts
as away at once (``closed``)."""
CLOSED_LAPSE_S = 4.0
"""A closed event stream counts as away this long after the close, unless the page opens a
new one (a page that follows an event reconnects within a second)."""
FRESH_S = 2.0
"""A sign of life that would move the recorded one by at most this much later, or earlier,
is not written: a round's half-dozen pages would each write and commit it, for a sign at
most this much older than it could be (against ``LIVE_S``). Nor does a page shorten the
time an answer page gave (``ANSWER_S``): only a closed stream does (``closed``), so a page
without JavaScript keeps that time until its next answer page."""
_FRESH = timedelta(seconds=FRESH_S)

_P: Table = Participant.__table__  # type: ignore[assignment]
_E: Table = GameEvent.__table__  # type: ignore[assignment]
_PAIRS: Table = Pair.__table__  # type: ignore[assignment]
_T: Table = Trial.__table__  # type: ignore[assignment]
_R: Table = Round.__table__  # type: ignore[assignment]
_C: Table = Condition.__table__  # type: ignore[assignment]
# Statements of every page and move, built once (as in participation.runs): building one
# costs the worker about as much CPU as running it.
_LOCK_PAIR = update(_PAIRS).where(_PAIRS.c.id == bindparam("pair")).values(id=_PAIRS.c.id)
_STAMP = bindparam("stamp", type_=_P.c.live_at.type)
_TOUCH = update(_P).where(_P.c.id == bindparam("participant")).values(live_at=_STAMP)
_SEAT_IDS = select(_P.c.id).where(_P.c.pair_id == bindparam("pair"))
# The pair's event before the new one, in the insert's RETURNING (one statement, on both
# PostgreSQL and SQLite), as text: SQLAlchemy renders a subquery correlated to the
# inserted row there with the table in its FROM.
_EVENT_BEFORE = literal_column(
    "(SELECT coalesce(max(b.id), 0) FROM game_events AS b"
    " WHERE b.pair_id = game_events.pair_id AND b.id < game_events.id)",
    Integer,
)
_INSERT_EVENT = insert(_E).returning(_E.c.id, _EVENT_BEFORE)
_INSERT_ROUNDS = insert(_R)
_PICKED_ROUND = (  # a round's message, with its two trials: the pick's and its speaker's
    select(
        _T,
        _E.c.data.label("message"),
        _E.c.at.label("message_at"),
        _E.c.participant_id.label("speaker_id"),
    )
    .join_from(
        _E,
        _T,
        or_(
            _T.c.id == bindparam("trial"),
            and_(_T.c.participant_id == _E.c.participant_id, _T.c.index == bindparam("index")),
        ),
    )
    .where(_E.c.pair_id == bindparam("pair"), _E.c.once == bindparam("once"))
)


@dataclass(frozen=True)
class PeopleSettings:
    """A game study's settings for games between people, read from ``Study.config``."""

    max_wait_s: float
    wait_policy: str
    waiting_pay: float | None
    grace_s: float
    dropout_policy: str


def people_settings(config: Mapping[str, Any]) -> PeopleSettings:
    pay = config.get("waiting_pay")
    return PeopleSettings(
        max_wait_s=float(config.get("max_wait_s", 120)),
        wait_policy=str(config.get("wait_policy", "release")),
        waiting_pay=None if pay is None else float(pay),
        grace_s=float(config.get("grace_s", 30)),
        dropout_policy=str(config.get("dropout_policy", "end")),
    )


def other(role: str) -> str:
    return "listener" if role == "speaker" else "speaker"


# --- the event log -----------------------------------------------------------------------------


def lock_pair(connection: Connection, pair_id: int | None) -> None:
    """Hold the pair's row until the commit, before logging one of its events.

    The streams read a pair's events after the last id they sent, so the pair's events must
    commit in the order of their ids: two moves at once (a pick and the partner noted away,
    on two workers) each take an id as they insert, and the later id could commit first; a
    stream that read it then would never send the earlier one. Under the lock, the id is
    taken only after the previous event of the pair has committed, so the insert (a
    statement after the lock's: it sees what committed while the lock was awaited) can
    read the one before it, which an announcement tells (live.Announced's ``after``).
    Every event of a pair is logged under its lock (or under the pair row's own update),
    and a participant playing a person has none outside the pair's (a refusal, the other
    kind, is an agent round's: after a takeover, when the stream no longer follows)."""
    if pair_id is not None:  # an UPDATE, not FOR UPDATE: on SQLite it takes the write lock now
        connection.execute(_LOCK_PAIR, {"pair": pair_id})


def log_event(
    connection: Connection,
    study_id: int,
    kind: str,
    now: datetime,
    *,
    pair_id: int | None = None,
    participant_id: int | None = None,
    round_index: int | None = None,
    once: str | None = None,
    data: dict[str, Any] | None = None,
) -> Announced:
    """Append one event (not committed): as an announcement tells it, with the pair's event
    before it (see lock_pair). ``once``: a key the pair may log only once (IntegrityError on
    a second)."""
    seq, after = connection.execute(
        _INSERT_EVENT,
        {
            "study_id": study_id,
            "pair_id": pair_id,
            "participant_id": participant_id,
            "kind": kind,
            "round": round_index,
            "once": once,
            "at": now,
            "data": data,
        },
    ).one()
    return Announced(int(seq), kind, round_index, None if pair_id is None else int(after))


# A participant's events: their lobby's, and their pair's once they have one. Every page and
# stream wake-up reads them, so the statements are built once (as in participation.runs).
_MINE = _E.c.participant_id == bindparam("participant")
_OURS = or_(_MINE, _E.c.pair_id == bindparam("pair"))
_AFTER = _E.c.id > bindparam("after")
_NEWS = select(_E.c.id, _E.c.kind, _E.c.round).order_by(_E.c.id)
_NEWS_OF = {False: _NEWS.where(_MINE, _AFTER), True: _NEWS.where(_OURS, _AFTER)}


def _scope_params(participant_id: int, pair_id: int | None) -> dict[str, int]:
    return {"participant": participant_id} | ({"pair": pair_id} if pair_id is not None else {})


def events_after(
    session: Session, participant_id: int, pair_id: int | None, after: int
) -> list[Announced]:
    """This participant's events after sequence ``after``, in order."""
    params = _scope_params(participant_id, pair_id) | {"after": after}
    rows = session.connection().execute(_NEWS_OF[pair_id is not None], params)
    return [Announced(int(r.id), str(r.kind), r.round) for r in rows]


# --- presence ------------------------------------------------------------------------------------


def touch(session: Session, run: Run, answer: bool = False, seats: Seats | None = None) -> None:
    """Note a sign of life of a participant who waits or plays a person (committed).
    ``answer``: the page shown asks for an answer, so it counts ``ANSWER_S`` longer.
    ``seats``: the pair as this request read it; a recorded sign at most ``FRESH_S``
    older than the new one, or later, stays as it is."""
    if run.state == "lobby" or (run.pair_id is not None and run.state == "task"):
        stamp = utcnow() + timedelta(seconds=ANSWER_S if answer else 0)
        recorded = seats.me.live_at if seats is not None and seats.me.id == run.id else None
        if recorded is None or stamp - _aware(recorded) > _FRESH:
            session.connection().execute(_TOUCH, {"participant": run.id, "stamp": stamp})
        # Committed either way: the page's reads end here, in its thread, not at the close.
        session.commit()


def closed(session: Session, run_id: int, pair_id: int | None) -> None:
    """A page's live link closed: away in ``CLOSED_LAPSE_S`` unless a new one opens. The
    partner's link is woken to look again (its next look finds that moment due, next_due_s),
    else it would learn of the close only at its next heartbeat."""
    gone = utcnow() - timedelta(seconds=LIVE_S - CLOSED_LAPSE_S)
    connection = session.connection()
    connection.execute(
        update(_P).where(_P.c.id == run_id, _P.c.live_at > gone).values(live_at=gone)
    )
    seats = [] if pair_id is None else connection.execute(_SEAT_IDS, {"pair": pair_id}).all()
    session.commit()
    announcer.announce((row.id for row in seats if row.id != run_id), look=True)


def _aware(moment: datetime) -> datetime:
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=utcnow().tzinfo)


# --- keeping games going -----------------------------------------------------------------------


@dataclass(frozen=True)
class Seat:
    """One seat of a pair as :func:`seats_of` reads it."""

    id: int
    live_at: datetime | None
    state: str
    noted_away: bool
    """The pair's log says this person is away (their latest away/back event is an away)."""

    @property
    def away_since(self) -> datetime:
        return _away_since(self.live_at)


@dataclass(frozen=True)
class RoundLog:
    """What the pair's log says of one round so far, read with the seats."""

    index: int | None
    message: str | None
    """The message sent (None: not yet)."""
    read: bool
    """The listener has seen the message (their page showed it)."""


@dataclass(frozen=True)
class Seats:
    """A pair's state, both seats' presence and a round's log, read in one query."""

    pair_state: str
    me: Seat
    partner: Seat | None
    round: RoundLog

    @property
    def partner_away(self) -> bool:
        """The partner's last sign of life has lapsed (told as soon as it has, before the
        log says so)."""
        return self.partner is not None and self.partner.away_since <= utcnow()

    @property
    def ids(self) -> list[int]:
        """Both seats' participant ids (one, before a partner is seated)."""
        return [self.me.id] + ([self.partner.id] if self.partner is not None else [])


# Not ``kind.in_(("away", "back"))``: an IN of literals is an expanding parameter, rendered
# again at every execution, and seats_of runs on every page and stream tick.
_PRESENCE_KIND = or_(_E.c.kind == "away", _E.c.kind == "back")
_PRESENCE = (
    select(_E.c.kind)
    .where(_E.c.pair_id == _P.c.pair_id, _E.c.participant_id == _P.c.id, _PRESENCE_KIND)
    .order_by(_E.c.id.desc())
    .limit(1)
    .correlate(_P)
    .scalar_subquery()
)


def _logged_once(column: Any, once: str) -> Any:
    """``column`` of the seat's pair's event logged once as the parameter ``once`` names."""
    key = _E.c.once == bindparam(once)
    return select(column).where(_E.c.pair_id == _P.c.pair_id, key).correlate(_P)


_ROUND_MESSAGE = _logged_once(_E.c.data, "message").scalar_subquery().label("message")
_ROUND_READ = _logged_once(_E.c.id, "read").exists().label("read")
_SEATS = (
    select(
        _P.c.id,
        _P.c.live_at,
        _P.c.state,
        _PAIRS.c.state.label("pair_state"),
        _PRESENCE.label("presence"),
        _ROUND_MESSAGE,
        _ROUND_READ,
    )
    .join_from(_P, _PAIRS, _PAIRS.c.id == _P.c.pair_id)
    .where(_P.c.pair_id == bindparam("pair"))
)


def seats_of(connection: Connection, run: Run, index: int | None = None) -> Seats:
    """``run``'s pair: its state, each seat's last sign of life and noted presence, and the
    log of round ``index`` (None: the run's current round), in one query: the pages of a
    round need both, and this runs on every page and stream tick."""
    if index is None:
        index = participants.current_index(run)
    at = "" if index is None else str(index)  # "message:" is no round's
    onces = {"pair": run.pair_id, "message": f"message:{at}", "read": f"read:{at}"}
    rows = connection.execute(_SEATS, onces).all()
    seats = {
        int(r.id): Seat(int(r.id), r.live_at, str(r.state), r.presence == "away") for r in rows
    }
    partner = next((seat for pid, seat in seats.items() if pid != run.id), None)
    first = rows[0]
    message = None if first.message is None else str(first.message["text"])
    logged = RoundLog(index, message, bool(first.read))
    return Seats(str(first.pair_state), seats[run.id], partner, logged)


@dataclass(frozen=True)
class Kept:
    """What :func:`keep_going` did: ``changed``, the run may have changed (read it again);
    else ``seats``, the pair as it is now (None: not in a pair)."""

    changed: bool
    seats: Seats | None = None


def keep_going(session: Session, run: Run, res: Resources, note_life: bool = True) -> Kept:
    """Whatever is due for this participant now: pair them or apply the wait policy (in the
    lobby), tell them their partner is away or back, or apply the dropout policy. Called on
    every page and on the event stream's ticks, so nobody waits on anything that is due.

    The call is the participant's sign of life: noted here (``note_life``; in the lobby
    always, before pairing), or by the caller's :func:`touch` once its page knows whether it
    asks for an answer. A playing participant's is noted after the checks, in a transaction
    of its own: a pair's row lock is never taken while holding a participant's."""
    if run.state == "lobby":
        touch(session, run)
        study = _study(session, run)
        if not _pair_up(session, study, run, res):
            _check_wait(session, study, run, res)
        return Kept(changed=True)
    if run.state != "task" or run.pair_id is None:
        return Kept(changed=False)
    kept = _check_partner(session, run, res)
    if note_life:
        touch(session, run, seats=kept.seats)
    return kept


def _study(session: Session, run: Run) -> Study:
    study = session.get(Study, run.study.id, options=[joinedload(Study.conditions)])
    assert study is not None
    return study


def _condition(study: Study, condition_id: int | None) -> Condition:
    return next(c for c in study.conditions if c.id == condition_id)


def _lock_group(connection: Connection, condition_id: int) -> None:
    """The group's write lock until the commit: a no-op UPDATE of its row takes PostgreSQL's
    row lock and SQLite's write lock before anything is read (a SQLite read first could see
    a snapshot another worker's pairing has already changed)."""
    connection.execute(update(_C).where(_C.c.id == condition_id).values(id=_C.c.id))


def _pair_up(session: Session, study: Study, run: Run, res: Resources) -> bool:
    """Pair the group's two longest-waiting live participants (this one among them or not);
    True when this participant was paired. One transaction (see the module docstring)."""
    cond_id = _condition_of(session, run.id)
    connection = session.connection()
    waiting_now = (
        select(_P.c.id, _P.c.lobby_at)
        .where(
            _P.c.condition_id == cond_id,
            _P.c.pilot.is_(run.pilot),
            _P.c.state == "lobby",
            _P.c.live_at >= utcnow() - timedelta(seconds=LIVE_S),
        )
        .order_by(_P.c.lobby_at, _P.c.id)
        .limit(2)
    )
    enough = len(connection.execute(waiting_now).all()) == 2  # a read first: no lock alone
    session.commit()  # ends the read (a SQLite snapshot could not take the write lock)
    if not enough:
        return False
    connection = session.connection()
    _lock_group(connection, cond_id)
    now = utcnow()
    waiting = connection.execute(waiting_now).all()
    if len(waiting) < 2:
        session.commit()  # ends the lock
        return False
    seats = [int(w.id) for w in waiting]
    number = connection.execute(
        select(func.coalesce(func.max(_PAIRS.c.number) + 1, 0)).where(
            _PAIRS.c.condition_id == cond_id, _PAIRS.c.pilot.is_(run.pilot)
        )
    ).scalar_one()
    pair_id = connection.execute(
        insert(_PAIRS).returning(_PAIRS.c.id),
        {
            "study_id": study.id,
            "condition_id": cond_id,
            "pilot": run.pilot,
            "number": number,
            "state": "playing",
            "created_at": now,
        },
    ).scalar_one()
    for seat, (pid, lobby_at) in enumerate(zip(seats, (w.lobby_at for w in waiting))):
        wait = (now - _aware(lobby_at)).total_seconds()
        moved = connection.execute(
            update(_P)
            .where(_P.c.id == pid, _P.c.state == "lobby", _P.c.pair_id.is_(None))
            .values(state="task", pair_id=pair_id, seat=seat, wait_s=wait, outcome="paired")
        ).rowcount
        if moved != 1:  # cannot happen under the lock; never pair anyone twice if it does
            session.rollback()
            return False
    specs = pair_trials(study, _condition(study, cond_id), number, res)
    for pid, seat_specs in zip(seats, specs, strict=True):
        participants.store_trials(connection, pid, seat_specs, now)
        log_event(connection, study.id, "paired", now, pair_id=pair_id, participant_id=pid)
    session.commit()
    announcer.announce(seats)
    return run.id in seats


def _condition_of(session: Session, participant_id: int) -> int:
    found = session.connection().execute(select(_P.c.condition_id).where(_P.c.id == participant_id))
    return int(found.scalar_one())


def pair_trials(
    study: Study, cond: Condition, number: int, res: Resources
) -> tuple[list[design.TrialSpec], list[design.TrialSpec]]:
    """Both seats' rounds of pair ``number`` (see the module docstring)."""
    slot = 2 * number
    planned = design.game_order(study, cond.position, slot, design.condition_holdout(cond, res))
    draw = design.participant_images(study, cond, slot, res)
    rng = design.design_rng(design.study_seed(study), cond.position, slot, design.SPEAKER_ORDER)
    seats: tuple[list[design.TrialSpec], list[design.TrialSpec]] = ([], [])
    for r in planned:
        listening = [draw(c) for c in r.classes]  # the design's order: its position balanced
        speaking = [listening[int(i)] for i in rng.permutation(len(listening))]
        target = listening[r.target_position]
        for seat, role in enumerate((r.role, other(r.role))):
            shown = speaking if role == "speaker" else listening
            spec = design.TrialSpec(
                list(shown), target_image=target, target_class=r.target, role=role
            )
            seats[seat].append(spec)
    return seats


# --- the lobby's wait ----------------------------------------------------------------------------


def seconds_left(study: Study | Mapping[str, Any], lobby_at: datetime | None) -> float:
    """How long a participant who entered the lobby at ``lobby_at`` may still wait."""
    config = study.config if isinstance(study, Study) else study
    waited = (utcnow() - _aware(lobby_at or utcnow())).total_seconds()
    return max(0.0, people_settings(config).max_wait_s - waited)


def _check_wait(session: Session, study: Study, run: Run, res: Resources) -> None:
    row = (
        session.connection()
        .execute(select(_P.c.lobby_at, _P.c.condition_id, _P.c.slot).where(_P.c.id == run.id))
        .one()
    )
    if seconds_left(study, row.lobby_at) > 0:
        return
    settings = people_settings(study.config)
    cond = _condition(study, row.condition_id)
    if settings.wait_policy == "fallback" and cond.fallback is not None:
        _play_fallback(session, study, cond, run, int(row.slot), res, row.lobby_at)
    else:
        release(session, study, [run.id])


def release(session: Session, study: Study, ids: Iterable[int], why: str = "waited") -> int:
    """Finish these lobby participants with a code and the waiting pay (committed); how
    many were still waiting."""
    connection = session.connection()
    now = utcnow()
    released = []
    for pid in ids:
        lobby_at = connection.execute(
            select(_P.c.lobby_at).where(_P.c.id == pid, _P.c.state == "lobby")
        ).scalar_one_or_none()
        if lobby_at is None:
            continue
        wait = (now - _aware(lobby_at)).total_seconds()
        moved = connection.execute(
            update(_P)
            .where(_P.c.id == pid, _P.c.state == "lobby")
            .values(state="done", completed_at=now, wait_s=wait, outcome="released")
        ).rowcount
        if moved == 1:
            log_event(connection, study.id, "released", now, participant_id=pid, data={"why": why})
            released.append(pid)
    session.commit()
    announcer.announce(released)
    return len(released)


def release_everyone(session: Session, study: Study, why: str = "experimenter") -> int:
    """Release everyone waiting in the study's lobby (the experimenter's button; closing)."""
    waiting = session.connection().execute(
        select(_P.c.id).where(_P.c.study_id == study.id, _P.c.state == "lobby")
    )
    return release(session, study, [int(w.id) for w in waiting], why=why)


def _fallback_condition(cond: Condition) -> Condition:
    """The human group's fallback team (or the baseline) as an agent condition (never
    stored)."""
    return Condition(
        name=cond.name,
        source="baseline" if cond.fallback == "baseline" else "team",
        team_id=cond.team_id,
        team_sha256=cond.team_sha256,
        position=cond.position,
    )


def _play_fallback(
    session: Session,
    study: Study,
    cond: Condition,
    run: Run,
    slot: int,
    res: Resources,
    lobby_at: datetime,
) -> None:
    specs = game.round_trials(study, _fallback_condition(cond), slot, res)
    connection = session.connection()
    now = utcnow()
    wait = (now - _aware(lobby_at)).total_seconds()
    moved = connection.execute(
        update(_P)
        .where(_P.c.id == run.id, _P.c.state == "lobby")
        .values(state="task", wait_s=wait, outcome="fallback")
    ).rowcount
    if moved != 1:
        session.rollback()
        return
    participants.store_trials(connection, run.id, specs, now)
    log_event(connection, study.id, "fallback", now, participant_id=run.id)
    session.commit()
    announcer.announce([run.id])


# --- a round between people -------------------------------------------------------------------


def follows_live(run: Run) -> bool:
    """The participant waits in the lobby or plays their partner: their pages follow the
    event stream (an agent game, or the fallback after a takeover, has nothing to follow)."""
    playing = run.state == "task" and run.pair_id is not None and run.outcome != "takeover"
    return run.state == "lobby" or playing


def plays_a_person(run: Run, trial: TrialContent) -> bool:
    """A round against the partner (not the fallback after a takeover)."""
    return run.pair_id is not None and run.outcome != "takeover"


def round_seats(session: Session, run: Run, index: int, seats: Seats | None = None) -> Seats:
    """The pair with round ``index``'s log, as its pages show them (``seats``: the pair as
    just read, used if they carry that round's log, else read here)."""
    if seats is None or seats.round.index != index:
        seats = seats_of(session.connection(), run, index)
    return seats


def mark_read(session: Session, run: Run, index: int, seats: Seats | None = None) -> None:
    """The listener's page shows the partner's message: the speaker may see that they are
    reading (logged once per round; shown before: nothing to tell). ``seats``: the pair as
    the page read it, if it did."""
    _log_once(session, run, "read", index, seats=seats)


def _log_once(
    session: Session,
    run: Run,
    kind: str,
    index: int,
    data: dict[str, Any] | None = None,
    seats: Seats | None = None,
) -> None:
    """Log the pair's ``kind`` of round ``index`` unless it is logged already (a repeat
    changes nothing), commit and tell the partner (``seats``, if read already)."""
    try:
        lock_pair(session.connection(), run.pair_id)
        logged = log_event(
            session.connection(),
            run.study.id,
            kind,
            utcnow(),
            pair_id=run.pair_id,
            participant_id=run.id,
            round_index=index,
            once=f"{kind}:{index}",
            data=data,
        )
        session.commit()
    except IntegrityError:
        session.rollback()
        return
    ids = seats.ids if seats is not None else _seats(session, run)
    _tell_move(run, ids, logged)


def _tell_move(run: Run, ids: Iterable[int], event: Announced) -> None:
    """Wake the partner's stream with the mover's event (committed). The mover's own keeps
    it without waking: the page that answers the move shows it (``run`` reflects it now),
    a wake-up saved, and the stream sends it with the next event it is woken for."""
    run.last_seq = max(run.last_seq, event.seq)
    partner = [pid for pid in ids if pid != run.id]
    announcer.announce(partner, events=[event], quiet=[run.id])


def play(
    session: Session,
    run: Run,
    trial_id: str,
    res: Resources,
    message: str | None = None,
    choice: str | None = None,
) -> None:
    """The participant's move in a round against their partner: the speaker's message, the
    listener's pick (which plays the round for both). A repeat changes nothing.

    Raises: Invalid (nothing stored) for a bad message or a picture that is not a candidate;
        Conflict for a pick before the message, or a round that is not current.
    """
    index = participants.answerable(run, trial_id)
    if index is None:
        return
    trial = run.trials[index]
    if trial.role == "speaker":
        text = game.check_message(message, res.settings.max_caption_chars)
        _send(session, run, index, text)
    else:
        _pick(session, run, index, trial, choice, res)


def _send(session: Session, run: Run, index: int, text: str) -> None:
    """The round's message (a second send changes nothing: the first stands)."""
    _log_once(session, run, "message", index, {"text": text})


def _pick(
    session: Session,
    run: Run,
    index: int,
    trial: TrialContent,
    choice: str | None,
    res: Resources,
) -> None:
    connection = session.connection()
    lock_pair(connection, run.pair_id)  # first: the pick's claims of both trials come after it
    onces = {"pair": run.pair_id, "once": f"message:{index}", "trial": trial.id, "index": index}
    both = connection.execute(_PICKED_ROUND, onces).all()  # none: no message yet
    if not both or choice is None or choice not in trial.image_keys:
        session.rollback()  # the pair's lock goes at once, not after the error page
        if not both:
            raise Conflict("your partner has not sent their message yet; wait for it")
        raise Invalid("choose one of the pictures shown")
    chosen = trial.image_ids[trial.image_keys.index(choice)]
    sent = both[0]
    partner_trial = next(row for row in both if row.id != trial.id)
    classes = [res.image_class(i) for i in trial.image_ids]
    log = _PairedLog(
        run=run,
        index=index,
        listener_row=_paired_row(run.id, run, index, trial, classes, chosen),
        speaker_trial=partner_trial,
        speaker_classes=[res.image_class(i) for i in partner_trial.image_ids],
        speaker_id=int(sent.speaker_id),
        message=str(sent.message["text"]),
        message_at=sent.message_at,
        shown=next(row.shown_at for row in both if row.id == trial.id),
    )
    participants.submit_round(session, run, index, chosen, log)
    if log.logged is not None:
        _tell_move(run, [log.speaker_id], log.logged)


def _paired_row(
    participant_id: int,
    run: Run,
    index: int,
    trial: Any,
    classes: list[str],
    chosen: str,
) -> dict[str, Any]:
    assert trial.target_image is not None and trial.target_class is not None
    chosen_class = classes[list(trial.image_ids).index(chosen)]
    return {
        "trial_id": trial.id,
        "participant_id": participant_id,
        "index": index,
        "role": trial.role,
        "candidates": list(trial.image_ids),
        "candidate_classes": classes,
        "target_image": trial.target_image,
        "target_class": trial.target_class,
        "held_out": False,
        "choice": chosen,
        "choice_class": chosen_class,
        "correct": chosen == trial.target_image,
        "reward": game.reward(trial.target_class, chosen_class),
        "partner_source": "human",
        "pair_id": run.pair_id,
    }


@dataclass
class _PairedLog:
    """Writes both people's ``rounds`` rows, claims the speaker's trial and logs the pick,
    in the commit that claims the listener's trial (a ``participants.RoundLog``)."""

    run: Run
    index: int
    listener_row: dict[str, Any]
    speaker_trial: Any
    speaker_classes: list[str]
    speaker_id: int
    message: str
    message_at: datetime
    shown: datetime | None
    logged: Announced | None = None
    """The pick's event, once written."""

    def __call__(self, connection: Connection, now: datetime) -> None:
        chosen = self.listener_row["choice"]
        speaker_row = _paired_row(
            self.speaker_id, self.run, self.index, self.speaker_trial, self.speaker_classes, chosen
        )
        shared = {
            "message": self.message,
            "message_at": self.message_at,
            "speaker_id": self.speaker_id,
            "listener_id": self.run.id,
            "submitted_at": now,
        }
        rows = [
            {**self.listener_row, **shared, "shown_at": self.shown or now},
            {**speaker_row, **shared, "shown_at": self.speaker_trial.shown_at or self.message_at},
        ]
        right = speaker_row["correct"]
        if not participants.claim_choice(connection, self.speaker_trial.id, chosen, right, now):
            raise Conflict("this round was already played; reload the page")
        connection.execute(_INSERT_ROUNDS, rows)
        self.logged = log_event(
            connection,
            self.run.study.id,
            "pick",
            now,
            pair_id=self.run.pair_id,
            participant_id=self.run.id,
            round_index=self.index,
            once=f"pick:{self.index}",
            data={"choice": chosen, "correct": right},
        )
        if self.index + 1 == len(self.run.trials):  # the last round: both are done
            participants.finish_participant(connection, self.speaker_id, now)
            connection.execute(
                update(_PAIRS)
                .where(_PAIRS.c.id == self.run.pair_id)
                .values(state="done", ended_at=now)
            )


# --- partners who leave ------------------------------------------------------------------------


_PAIRED: LruCache[str, tuple[int, ...]] = LruCache(4096)
"""Both seats' participant ids by the token of either: a pair's seats never change once it
is made, and each message would otherwise read them again to announce itself."""


def _seats(session: Session, run: Run) -> list[int]:
    ids = _PAIRED.get(run.token)
    if ids is None:
        found = session.connection().execute(_SEAT_IDS, {"pair": run.pair_id})
        ids = tuple(int(r.id) for r in found)
        if len(ids) == 2:  # both seated (a pair is always made whole: kept)
            _PAIRED.put(run.token, ids)
    return list(ids)


def _away_since(live_at: datetime | None) -> datetime:
    if live_at is None:
        return utcnow()
    return _aware(live_at) + timedelta(seconds=LIVE_S)


def partner_left(session: Session, run: Run) -> bool:
    """The partner went away and has not come back (as the event log says)."""
    partner = seats_of(session.connection(), run).partner
    return partner is not None and partner.noted_away


def _noted_away(connection: Connection, run: Run, pid: int) -> bool:
    """The pair's log says ``pid`` is away (their latest away/back event is an away)."""
    latest = connection.execute(
        select(_E.c.kind)
        .where(_E.c.pair_id == run.pair_id, _PRESENCE_KIND, _E.c.participant_id == pid)
        .order_by(_E.c.id.desc())
        .limit(1)
    ).scalar_one_or_none()
    return latest == "away"


def _log_presence(session: Session, run: Run, pid: int, kind: str, now: datetime) -> None:
    """Log ``pid`` away or back, once: both seats' pages look, maybe on two workers at once,
    so under the pair's row lock and only if the log does not already say so."""
    connection = session.connection()
    lock_pair(connection, run.pair_id)
    if _noted_away(connection, run, pid) == (kind == "away"):
        session.commit()
        return
    logged = log_event(connection, run.study.id, kind, now, pair_id=run.pair_id, participant_id=pid)
    session.commit()
    announcer.announce(_seats(session, run), events=[logged])


def _check_partner(session: Session, run: Run, res: Resources) -> Kept:
    """The presence checks of a playing participant, who has just shown a sign of life: one
    read when nothing is due (the usual case), the log and the policy when something is."""
    seats = seats_of(session.connection(), run)
    me, partner = seats.me, seats.partner
    if seats.pair_state != "playing" or partner is None:
        return Kept(changed=False, seats=seats)
    now = utcnow()
    # This participant's own return first: whoever comes back says so at once, rather than
    # when the partner's page next looks.
    if me.noted_away:
        _log_presence(session, run, me.id, "back", now)
        me = replace(me, noted_away=False)
    if now < partner.away_since:
        if partner.noted_away:
            _log_presence(session, run, partner.id, "back", now)
            partner = replace(partner, noted_away=False)
        return Kept(changed=False, seats=replace(seats, me=me, partner=partner))
    if not partner.noted_away:
        _log_presence(session, run, partner.id, "away", now)
        partner = replace(partner, noted_away=True)
    grace = people_settings(_study(session, run).config).grace_s
    if now >= partner.away_since + timedelta(seconds=grace):
        _partner_gone(session, run, partner.id, res)
        return Kept(changed=True)
    return Kept(changed=False, seats=replace(seats, me=me, partner=partner))


def next_due_s(session: Session, run: Run, seats: Seats | None = None) -> float | None:
    """Seconds until something falls due for this participant that no announcement will
    tell: the lobby's wait ends, the partner's sign of life lapses (away), the grace period
    ends. The event stream looks again then rather than at its next timer tick. ``seats``:
    the pair as just read, else read here."""
    connection = session.connection()
    now = utcnow()
    if run.state == "lobby":
        lobby_at = connection.execute(select(_P.c.lobby_at).where(_P.c.id == run.id)).scalar()
        return seconds_left(_study(session, run), lobby_at)
    if run.state != "task" or run.pair_id is None:
        return None
    partner = (seats or seats_of(connection, run)).partner
    if partner is None or partner.state != "task":
        return None
    due = partner.away_since
    if partner.noted_away:
        due += timedelta(seconds=people_settings(_study(session, run).config).grace_s)
    return max(0.0, (due - now).total_seconds())


def _partner_gone(session: Session, run: Run, gone_id: int, res: Resources) -> None:
    """Apply the dropout policy once (the pair's state moves from "playing" only once)."""
    study = _study(session, run)
    settings = people_settings(study.config)
    cond = _condition(study, _condition_of(session, run.id))
    takeover = settings.dropout_policy == "takeover" and cond.fallback is not None
    connection = session.connection()
    now = utcnow()
    moved = connection.execute(
        update(_PAIRS)
        .where(_PAIRS.c.id == run.pair_id, _PAIRS.c.state == "playing")
        .values(state="takeover" if takeover else "ended", ended_at=now)
    ).rowcount
    if moved != 1:
        session.rollback()
        return
    connection.execute(
        update(_P)
        .where(_P.c.id == gone_id, _P.c.state == "task")
        .values(state="done", completed_at=now, outcome="left")
    )
    log_event(connection, study.id, "gone", now, pair_id=run.pair_id, participant_id=gone_id)
    if takeover:
        _take_over(connection, study, cond, run, res, now)
        log_event(connection, study.id, "takeover", now, pair_id=run.pair_id, participant_id=run.id)
    else:
        connection.execute(
            update(_P)
            .where(_P.c.id == run.id, _P.c.state == "task")
            .values(state="done", completed_at=now, outcome="partner_left")
        )
        log_event(connection, study.id, "ended", now, pair_id=run.pair_id, participant_id=run.id)
    session.commit()
    announcer.announce([run.id, gone_id])
    if takeover:
        _play_sent_message(session, run, res)


def _play_sent_message(session: Session, run: Run, res: Resources) -> None:
    """A message the remaining speaker sent before the takeover goes to the fallback team,
    which picks at once (the participant does not type it again, so it is not sent back
    as unreadable: a person read it when it was sent)."""
    fresh = participants.by_token(session, run.token)
    index = next((i for i, done in enumerate(fresh.answered) if not done), None)
    if index is None or fresh.trials[index].role != "speaker":
        return
    sent = (
        session.connection()
        .execute(
            select(_E.c.data).where(_E.c.pair_id == run.pair_id, _E.c.once == f"message:{index}")
        )
        .scalar_one_or_none()
    )
    if sent is not None:
        public_id, text = fresh.trials[index].public_id, str(sent["text"])
        game.play(session, fresh, public_id, res, message=text, ask_unreadable=False)


def _take_over(
    connection: Connection,
    study: Study,
    cond: Condition,
    run: Run,
    res: Resources,
    now: datetime,
) -> None:
    """Redraw the rest of ``run``'s rounds as rounds with the fallback team: the same
    pictures, order and target; the team's token where the participant listens."""
    agent = _fallback_condition(cond)
    team = design.condition_team(agent, res) if agent.source == "team" else None
    view = game.speaker_view(study, agent, res)
    language = game.language_version(team, res)
    left = [i for i, answered in enumerate(run.answered) if not answered]
    specs = []
    for i in left:
        trial = run.trials[i]
        spec = design.TrialSpec(
            list(trial.image_ids),
            target_image=trial.target_image,
            target_class=trial.target_class,
            team_id=team.id if team is not None else None,
            team_sha256=team.sha256 if team is not None else None,
            pca_version=language,
            role=trial.role,
        )
        if trial.role == "listener":
            assert trial.target_image is not None
            spec.token = view.speak(res, trial.target_image)
            spec.labelled_tokens = view.labeled
            spec.words = view.words(spec.token)
            spec.pca_version = view.pca_version
        specs.append(spec)
    ids = [run.trials[i].id for i in left]
    connection.execute(delete(_T).where(_T.c.id.in_(ids)))
    participants.store_trials(connection, run.id, specs, now, first_index=left[0] if left else 0)
    connection.execute(update(_P).where(_P.c.id == run.id).values(outcome="takeover"))
