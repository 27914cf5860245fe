"""Between-subjects assignment: the emptiest group, counting those who finished or may
still finish, and the participant's slot in it (their row of the counterbalanced design).

Slots of participants who abandon go back: a participant who has not finished within the
study's ``abandon_after`` minutes of their start gives their slot to the next starter of
their group (``release_abandoned``), so the slots of those who finish stay consecutive
and the design's balance holds among them. The first holder keeps their trials and
answers and may still finish them (a late return: their slot number, so their design,
stays theirs; exports mark them ``slot_reassigned``). A slot some participant finished is
never given out again. Groups of games between people keep their slots: a pair's design
is drawn when it forms, and a partner who leaves is handled by the study's
``dropout_policy`` (app.services.game.pairs), so both seats finish.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy import ColumnElement, Table, exists, func, select, update
from sqlalchemy.orm import Session

from app.models import Condition, Participant, Study, utcnow
from app.schemas import ABANDON_AFTER_MIN

_P: Table = Participant.__table__  # type: ignore[assignment]


def abandon_cutoff(study: Study, now: datetime) -> datetime | None:
    """Runs started before this moment and not finished count as abandoned; None when the
    study never gives slots back (``abandon_after`` empty)."""
    minutes = study.config.get("abandon_after", ABANDON_AFTER_MIN)
    return None if minutes is None else now - timedelta(minutes=int(minutes))


def assign_group(
    session: Session, study: Study, pilot: bool = False, cutoff: datetime | None = None
) -> Condition:
    """The condition with the fewest participants who finished or may still finish: those
    completed and those in progress, less any who started before ``cutoff`` (abandoned).
    This is psiTurk's rule: counting completed participants alone sends every starter to
    the group whose participants happen to be slower until they finish, and the groups of
    those who finish drift apart.

    Ties go to the group with fewer completed participants, then to the earlier group.
    Pilot runs are balanced among themselves and never shift the real participants' balance.
    """
    completed = _per_condition(session, study, pilot, Participant.state == "done")
    active = Participant.state.in_(("task", "lobby")) & Participant.slot_released_at.is_(None)
    if cutoff is not None:
        active = active & (Participant.started_at >= cutoff)
    in_progress = _per_condition(session, study, pilot, active)

    def fill(c: Condition) -> tuple[int, int, int]:
        done = completed.get(c.id, 0)
        return (done + in_progress.get(c.id, 0), done, c.position)

    return min(study.conditions, key=fill)


def _per_condition(
    session: Session, study: Study, pilot: bool, which: ColumnElement[bool]
) -> dict[int, int]:
    rows = session.execute(
        select(Participant.condition_id, func.count())
        .where(
            Participant.study_id == study.id,
            Participant.pilot.is_(pilot),
            Participant.condition_id.is_not(None),
            which,
        )
        .group_by(Participant.condition_id)
    )
    return {int(cid): int(n) for cid, n in rows if cid is not None}


def next_slot(condition_id: Any, pilot: Any) -> Any:
    """The next new design slot of a group, as a subquery: 0 for its first participant,
    then 1, 2, ... Pilot runs count their own slots.

    Evaluated inside the statement that stores the slot, after ``lock_group``, so two
    participants starting at once never read the same number.
    """
    other = _P.alias("other")
    return (
        select(func.coalesce(func.max(other.c.slot) + 1, 0))
        .where(other.c.condition_id == condition_id, other.c.pilot == pilot)
        .scalar_subquery()
    )


def lock_group(session: Session, condition: Condition) -> None:
    """Hold the group's row until the transaction ends, so its starters take slots in turn.

    PostgreSQL locks the row; SQLite admits one writer at a time anyway (no-op there).
    """
    session.execute(select(Condition.id).where(Condition.id == condition.id).with_for_update())


def release_abandoned(
    session: Session, condition: Condition, pilot: bool, cutoff: datetime | None, now: datetime
) -> int | None:
    """Take back the group's lowest abandoned slot for a new starter (not committed).

    Its holder is marked ``slot_released_at = now`` in one statement that picks and claims
    the slot together, after ``lock_group``: PostgreSQL's row lock and SQLite's single
    writer let one starter at a time in, and a holder who finished meanwhile is no longer
    ``task`` and keeps their slot.

    Returns: the slot, or None when the group has none to give back (or ``cutoff`` is None,
        or the group's participants play each other).
    """
    if cutoff is None or condition.source == "human":
        return None
    holder = _P.alias("holder")
    finished = _P.alias("finished")
    someone_finished = exists().where(
        finished.c.condition_id == holder.c.condition_id,
        finished.c.pilot == holder.c.pilot,
        finished.c.slot == holder.c.slot,
        finished.c.state == "done",
    )
    lowest = (
        select(holder.c.id)
        .where(
            holder.c.condition_id == condition.id,
            holder.c.pilot == pilot,
            holder.c.state == "task",
            holder.c.slot_released_at.is_(None),
            holder.c.started_at < cutoff,
            ~someone_finished,
        )
        .order_by(holder.c.slot)
        .limit(1)
        .scalar_subquery()
    )
    claim = (
        update(_P)
        .where(_P.c.id == lowest, _P.c.state == "task", _P.c.slot_released_at.is_(None))
        .values(slot_released_at=now)
        .returning(_P.c.slot)
    )
    return session.connection().execute(claim).scalar_one_or_none()


# --- the history of each slot, for the plan ---------------------------------------------


@dataclass(frozen=True)
class Holding:
    """One participant's time in a design slot."""

    participant_id: int
    state: str
    started_at: datetime | None
    released_at: datetime | None
    """When the slot went to the next holder (they had not finished in time)."""
    completed_at: datetime | None
    abandoned: bool
    """Not finished within ``abandon_after``: the next starter of the group takes the slot
    (already given back when ``released_at`` is set)."""

    @property
    def late(self) -> bool:
        """Finished after their slot went to someone else."""
        return self.released_at is not None and self.state == "done"


SlotKey = tuple[str, int]
"""(group name, slot), as ``app.services.design.PlanRow`` names a slot."""


def slot_history(
    session: Session, study: Study, pilot: bool = False, now: datetime | None = None
) -> dict[SlotKey, list[Holding]]:
    """Every holder of every slot of the study's groups, in order of starting (real runs,
    or pilot runs with ``pilot``)."""
    cutoff = abandon_cutoff(study, now or utcnow())
    kept = {c.id for c in study.conditions if c.source == "human"}  # never given back
    names = {c.id: c.name for c in study.conditions}
    rows = session.execute(
        select(Participant)
        .where(
            Participant.study_id == study.id,
            Participant.pilot.is_(pilot),
            Participant.slot.is_not(None),
            Participant.condition_id.is_not(None),
        )
        .order_by(Participant.condition_id, Participant.slot, Participant.started_at)
    ).scalars()
    history: dict[SlotKey, list[Holding]] = {}
    for p in rows:
        assert p.condition_id is not None and p.slot is not None
        holding = _holding(p, None if p.condition_id in kept else cutoff)
        history.setdefault((names[p.condition_id], p.slot), []).append(holding)
    return history


def _holding(p: Participant, cutoff: datetime | None) -> Holding:
    started = p.started_at
    stale = cutoff is not None and started is not None and _aware(started) < cutoff
    return Holding(
        p.id,
        p.state,
        started,
        p.slot_released_at,
        p.completed_at,
        abandoned=p.state == "task" and (p.slot_released_at is not None or stale),
    )


def _aware(moment: datetime) -> datetime:
    """SQLite returns stored times without their zone (they are UTC)."""
    return moment if moment.tzinfo else moment.replace(tzinfo=UTC)


def slots_in_use(history: Iterable[SlotKey]) -> int:
    """How many slots the busiest group has used (its highest slot + 1; 0 for none)."""
    return max((slot + 1 for _, slot in history), default=0)
