"""The experimenter's view of games between people as they run: who waits in the lobby and
for how long, the pairs playing and their current round, and the latest dropouts,
takeovers and releases (from the event log). The admin study page shows it and refreshes
it by itself; ``GET /api/v1/studies/ID/live`` returns it as JSON."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.models import GameEvent, Pair, Participant, Study, Trial, utcnow
from app.services.export import worker_id
from app.services.game import pairs

INCIDENT_KINDS = ("away", "back", "gone", "takeover", "ended", "released", "fallback")
"""Events the view lists: presence, dropouts, takeovers, the lobby's releases and fallbacks."""
INCIDENTS_SHOWN = 20
"""The latest incidents listed, newest first."""


@dataclass(frozen=True)
class Waiting:
    """A participant in the lobby."""

    participant_id: int
    worker_id: str
    group: str
    waited_s: float
    left_s: float
    """How long they may still wait (``max_wait_s`` less the wait)."""
    live: bool
    """Their page showed a sign of life in the last ``pairs.LIVE_S`` seconds."""


@dataclass(frozen=True)
class LivePair:
    """A pair still playing (``state`` "playing", or "takeover": the fallback team plays
    the seat of whoever left)."""

    pair_id: int
    group: str
    state: str
    participant_ids: list[int]
    round: int
    """The round being played, from 1."""
    rounds: int
    away: list[int]
    """Participants of the pair away now (their partner was told)."""


@dataclass(frozen=True)
class Incident:
    seq: int
    at: datetime
    kind: str
    pair_id: int | None
    participant_id: int | None


@dataclass(frozen=True)
class LiveGames:
    waiting: list[Waiting]
    pairs: list[LivePair]
    incidents: list[Incident]


def live_games(session: Session, study: Study, include_pilot: bool = False) -> LiveGames:
    """The lobby, the live pairs and the latest incidents of ``study``."""
    return LiveGames(
        waiting=_waiting(session, study, include_pilot),
        pairs=_live_pairs(session, study, include_pilot),
        incidents=_incidents(session, study, include_pilot),
    )


def _group_names(study: Study) -> dict[int | None, str]:
    return {c.id: c.name for c in study.conditions}


def _waiting(session: Session, study: Study, include_pilot: bool) -> list[Waiting]:
    query = select(Participant).where(
        Participant.study_id == study.id, Participant.state == "lobby"
    )
    if not include_pilot:
        query = query.where(Participant.pilot.is_(False))
    now, names = utcnow(), _group_names(study)
    live_since = now - timedelta(seconds=pairs.LIVE_S)
    return [
        Waiting(
            participant_id=p.id,
            worker_id=worker_id(p),
            group=names.get(p.condition_id, ""),
            waited_s=round((now - _aware(p.lobby_at or now)).total_seconds(), 1),
            left_s=round(pairs.seconds_left(study, p.lobby_at), 1),
            live=p.live_at is not None and _aware(p.live_at) >= live_since,
        )
        for p in session.scalars(query.order_by(Participant.lobby_at, Participant.id))
    ]


def _live_pairs(session: Session, study: Study, include_pilot: bool) -> list[LivePair]:
    query = select(Pair).where(Pair.study_id == study.id, Pair.state.in_(("playing", "takeover")))
    if not include_pilot:
        query = query.where(Pair.pilot.is_(False))
    found = list(session.scalars(query.order_by(Pair.id)))
    seats = _seats(session, [p.id for p in found])
    names, rounds = _group_names(study), study.trials_per_participant
    return [
        LivePair(
            pair_id=p.id,
            group=names.get(p.condition_id, ""),
            state=p.state,
            participant_ids=[pid for pid, _ in seats.get(p.id, [])],
            round=min(max((n for _, n in seats.get(p.id, [])), default=0) + 1, rounds),
            rounds=rounds,
            away=_away(session, p.id),
        )
        for p in found
    ]


def _seats(session: Session, pair_ids: list[int]) -> dict[int, list[tuple[int, int]]]:
    """Per pair: each seat's participant id and how many rounds they have played."""
    played = (
        select(Participant.pair_id, Participant.id, func.count(Trial.submitted_at))
        .outerjoin(Trial, Trial.participant_id == Participant.id)
        .where(Participant.pair_id.in_(pair_ids))
        .group_by(Participant.pair_id, Participant.id)
        .order_by(Participant.seat)
    )
    seats: dict[int, list[tuple[int, int]]] = {}
    for pair_id, pid, n in session.execute(played):
        seats.setdefault(pair_id or 0, []).append((pid, n))  # every row has a pair
    return seats


def _away(session: Session, pair_id: int) -> list[int]:
    """Who of the pair is away as the log says: their latest away/back event is "away"."""
    latest: dict[int, str] = {}
    query = (
        select(GameEvent.participant_id, GameEvent.kind)
        .where(GameEvent.pair_id == pair_id, GameEvent.kind.in_(("away", "back")))
        .order_by(GameEvent.id)
    )
    for pid, kind in session.execute(query):
        if pid is not None:
            latest[pid] = kind
    return sorted(pid for pid, kind in latest.items() if kind == "away")


def _incidents(session: Session, study: Study, include_pilot: bool) -> list[Incident]:
    query = (
        select(GameEvent)
        .outerjoin(Participant, Participant.id == GameEvent.participant_id)
        .where(GameEvent.study_id == study.id, GameEvent.kind.in_(INCIDENT_KINDS))
    )
    if not include_pilot:
        query = query.where(Participant.pilot.is_not(True))
    latest = session.scalars(query.order_by(GameEvent.id.desc()).limit(INCIDENTS_SHOWN))
    return [Incident(e.id, _aware(e.at), e.kind, e.pair_id, e.participant_id) for e in latest]


def _aware(moment: datetime) -> datetime:
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=utcnow().tzinfo)
