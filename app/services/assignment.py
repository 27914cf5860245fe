"""Between-subjects assignment: the emptiest group, counting completed participants."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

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
    state = Participant.state == "done" if done else Participant.state == "task"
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
