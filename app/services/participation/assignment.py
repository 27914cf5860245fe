"""Between-subjects assignment: the emptiest group, counting completed participants, and
the participant's slot in it (their row of the counterbalanced design)."""

from __future__ import annotations

from typing import Any

from sqlalchemy import ScalarSelect, func, select
from sqlalchemy.orm import Session, aliased

from app.models import Condition, Participant, Study


def assign_group(session: Session, study: Study, pilot: bool = False) -> Condition:
    """The condition with the fewest completed participants.

    Ties go to the group with fewer participants still in progress (so a burst of
    simultaneous starters spreads out), then to the earlier group. Pilot runs are
    balanced among themselves and never shift the real participants' balance.
    """
    completed = _per_condition(session, study, pilot, done=True)
    in_progress = _per_condition(session, study, pilot, done=False)
    return min(
        study.conditions,
        key=lambda c: (completed.get(c.id, 0), in_progress.get(c.id, 0), c.position),
    )


def _per_condition(session: Session, study: Study, pilot: bool, done: bool) -> dict[int, int]:
    state = Participant.state == "done" if done else Participant.state.in_(("task", "lobby"))
    rows = session.execute(
        select(Participant.condition_id, func.count())
        .where(
            Participant.study_id == study.id,
            Participant.pilot.is_(pilot),
            Participant.condition_id.is_not(None),
            state,
        )
        .group_by(Participant.condition_id)
    )
    return {int(cid): int(n) for cid, n in rows if cid is not None}


def next_slot(condition_id: Any, pilot: Any) -> ScalarSelect[int]:
    """The next free design slot of a group, as a subquery: 0 for its first participant,
    then 1, 2, ... Pilot runs count their own slots.

    Evaluated inside the statement that stores the slot, after ``lock_group``, so two
    participants starting at once never read the same number.
    """
    other = aliased(Participant)
    return (
        select(func.coalesce(func.max(other.slot) + 1, 0))
        .where(other.condition_id == condition_id, other.pilot == pilot)
        .scalar_subquery()
    )


def lock_group(session: Session, condition: Condition) -> None:
    """Hold the group's row until the transaction ends, so its starters take slots in turn.

    PostgreSQL locks the row; SQLite admits one writer at a time anyway (no-op there).
    """
    session.execute(select(Condition.id).where(Condition.id == condition.id).with_for_update())
