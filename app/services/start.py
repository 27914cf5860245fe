"""Starting a participant's run: their consent, then a group, a slot in it and that
slot's trials, drawn by the study's kind (captions, tokens or game rounds).

This sits above both the design and the game: the design draws caption and token trials,
the game (which builds on the design and on the runs) draws game rounds.
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import Integer, Table, bindparam, func, update
from sqlalchemy.orm import Session, joinedload

from app.models import Condition, Participant, Study, Trial, utcnow
from app.services import design
from app.services.assets.resources import Resources
from app.services.errors import Conflict
from app.services.game import play
from app.services.participation import assignment, runs
from app.services.participation.runs import STUDY_CLOSED, STUDY_CLOSED_TITLE, Run

_P: Table = Participant.__table__  # type: ignore[assignment]
_T: Table = Trial.__table__  # type: ignore[assignment]
_NOW = bindparam("now", type_=_T.c.submitted_at.type)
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
        # An abandoned slot given back (assignment.release_abandoned), else a new one.
        slot=func.coalesce(
            bindparam("reused", type_=Integer()),
            assignment.next_slot(
                bindparam("condition"), bindparam("is_pilot", type_=_P.c.pilot.type)
            ),
        ),
        started_at=_NOW,
    )
    .returning(_P.c.slot)
)


def participant_trials(
    study: Study, cond: Condition, slot: int, res: Resources
) -> list[design.TrialSpec]:
    """Every trial of the participant in ``slot`` of group ``cond``, in presentation order."""
    if study.kind == "caption":
        return design.caption_trials(study, cond, slot, res)
    if study.kind == "game":
        return play.round_trials(study, cond, slot, res)
    return design.token_trials(study, cond, slot, res)


def consent(session: Session, run: Run, agree: bool) -> None:
    """Record the participant's consent or refusal. Raises: Conflict when the study is closed."""
    if run.study.status == "closed":
        raise Conflict(STUDY_CLOSED, title=STUDY_CLOSED_TITLE)
    if run.state != "consent":
        return  # a repeated form post: nothing changes
    state = "instructions" if agree else "declined"
    params = {"participant": run.id, "new_state": state, "when": utcnow() if agree else None}
    if session.connection().execute(_CONSENT, params).rowcount != 1:
        runs.reload(session, run)
        return
    session.commit()
    run.state = state


def start(session: Session, run: Run, res: Resources) -> None:
    """Assign a group and a slot of its design (an abandoned one given back, else the next),
    and draw that slot's trials (idempotent once started)."""
    if run.state != "instructions":
        return
    if run.study.status == "closed":
        raise Conflict(STUDY_CLOSED, title=STUDY_CLOSED_TITLE)
    study = session.get(Study, run.study.id, options=[joinedload(Study.conditions)])
    assert study is not None
    claimed = _claim_slot(session, run, study, res)
    if claimed is None:
        runs.reload(session, run)  # a simultaneous start of the same run won the race
        return
    now, specs = claimed
    runs.store_trials(session.connection(), run.id, specs, now)
    session.commit()
    runs.reload(session, run)


def _claim_slot(
    session: Session, run: Run, study: Study, res: Resources
) -> tuple[datetime, list[design.TrialSpec]] | None:
    """Put ``run`` in the emptiest group's lowest abandoned slot, or its next new one, and
    draw that slot's trials (not committed). None when a simultaneous start of the same run
    won the race."""
    now = utcnow()
    cutoff = assignment.abandon_cutoff(study, now)
    condition = assignment.assign_group(session, study, run.pilot, cutoff)
    assignment.lock_group(session, condition)  # until the commit: the group's starters take turns
    params = {"participant": run.id, "condition": condition.id, "is_pilot": run.pilot, "now": now}
    params["reused"] = assignment.release_abandoned(session, condition, run.pilot, cutoff, now)
    slot = session.connection().execute(_START, params).scalar_one_or_none()
    if slot is None:
        session.rollback()  # the slot taken back for this run stays its holder's
        return None
    if condition.source == "human":  # their rounds are drawn when they are paired
        session.connection().execute(
            update(_P).where(_P.c.id == run.id).values(state="lobby", lobby_at=now, live_at=now)
        )
        return now, []
    return now, participant_trials(study, condition, slot, res)
