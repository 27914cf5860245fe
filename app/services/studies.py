"""Creating studies, changing their status, and counting their participants."""

from __future__ import annotations

import secrets

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.models import Condition, Participant, Study, Trial
from app.schemas import GroupCounts, StudyCounts, StudyCreate
from app.services.errors import Invalid, NotFound
from app.services.resources import Resources


def new_slug() -> str:
    """A study's public id: 12 URL-safe characters, never "-" first (a command line such as
    ``protocomm pilot SLUG`` would take it for an option)."""
    while (slug := secrets.token_urlsafe(9)).startswith("-"):
        pass
    return slug


def create_study(session: Session, spec: StudyCreate, resources: Resources) -> Study:
    """Validate the design against what is installed, store the study and commit.

    Raises: Invalid for unknown teams or teams that cannot be plotted in 2-D;
        Unavailable when the baseline's embedder is not installed.
    """
    study = Study(
        slug=new_slug(),
        name=spec.name.strip(),
        kind=spec.kind,
        status="open",
        trials_per_participant=spec.trials_per_participant,
        attention_checks=spec.attention_checks,
        completion_code=spec.completion_code,
        redirect_url=spec.redirect_url,
        config=spec.study_config(),
    )
    conditions = spec.conditions or []
    if spec.kind == "caption" and not conditions:
        study.conditions.append(Condition(name="all", source="none", position=0))
    for position, cond in enumerate(conditions):
        study.conditions.append(
            _condition(cond.name, cond.team, cond.baseline, position, resources)
        )
    session.add(study)
    session.commit()
    return study


def _condition(
    name: str, team_id: str | None, baseline: bool, position: int, res: Resources
) -> Condition:
    if baseline:
        res.baseline_tokens()  # fails now (503) rather than when the first participant starts
        return Condition(name=name, source="baseline", position=position)
    assert team_id is not None
    try:
        team = res.team(team_id)
    except NotFound as exc:
        raise Invalid(str(exc)) from exc
    if team.comm_dim != 2:
        raise Invalid(
            f"team {team_id!r} speaks {team.comm_dim}-D tokens; token interpretation plots 2-D "
            "tokens (the paper's human-study teams, comm_dim 2)"
        )
    return Condition(
        name=name, source="team", team_id=team.id, team_sha256=team.sha256, position=position
    )


MAX_ID = 2**31 - 1  # ids are 32-bit integers; a larger one overflows SQLite's binding


def get_study(session: Session, study_id: int) -> Study:
    study = session.get(Study, study_id) if 1 <= study_id <= MAX_ID else None
    if study is None:
        raise NotFound(f"no study with id {study_id}")
    return study


def get_study_by_slug(session: Session, slug: str) -> Study:
    study = session.scalar(select(Study).where(Study.slug == slug))
    if study is None:
        raise NotFound("this study link is not valid; check the link you were given")
    return study


def list_studies(session: Session) -> list[Study]:
    return list(session.scalars(select(Study).order_by(Study.id.desc())))


def set_status(session: Session, study: Study, status: str) -> Study:
    """Open, pause (no new participants; started ones may finish) or close (nobody)."""
    if status not in ("open", "paused", "closed"):
        raise Invalid(f"status must be open, paused or closed, got {status!r}")
    study.status = status
    session.commit()
    return study


def counts(session: Session, study: Study, include_pilot: bool = False) -> StudyCounts:
    """Live counts per group: started, completed, scored responses and accuracy."""
    groups: dict[str, GroupCounts] = {}
    total = completed_total = 0
    for cond in study.conditions:
        people = select(Participant).where(Participant.condition_id == cond.id)
        if not include_pilot:
            people = people.where(Participant.pilot.is_(False))
        started = session.scalar(select(func.count()).select_from(people.subquery())) or 0
        done = (
            session.scalar(
                select(func.count()).select_from(
                    people.where(Participant.state == "done").subquery()
                )
            )
            or 0
        )
        scored = (
            select(Trial.correct)
            .join(Participant)
            .where(
                Participant.condition_id == cond.id,
                Trial.submitted_at.is_not(None),
                Trial.attention.is_(False),
            )
        )
        if not include_pilot:
            scored = scored.where(Participant.pilot.is_(False))
        answers = list(session.scalars(scored))
        graded = [a for a in answers if a is not None]
        groups[cond.name] = GroupCounts(
            started=started,
            completed=done,
            responses=len(answers),
            accuracy=(sum(graded) / len(graded)) if graded else None,
        )
        total += started
        completed_total += done
    return StudyCounts(
        study_id=study.id,
        status=study.status,
        participants=total,
        completed=completed_total,
        groups=groups,
    )
