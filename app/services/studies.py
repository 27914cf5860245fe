"""Creating and editing studies, changing their status, and counting their participants."""

from __future__ import annotations

import secrets
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

from pydantic import ValidationError
from sqlalchemy import ColumnElement, delete, func, select
from sqlalchemy.orm import Session

from app.models import Condition, Pair, Participant, Study, Trial, utcnow
from app.schemas import (
    BASELINE,
    STUDY_COLUMNS,
    STUDY_NAME_MAX,
    ConditionCreate,
    GroupCounts,
    StudyCounts,
    StudyCreate,
)
from app.services.assets.resources import Resources
from app.services.errors import Conflict, Invalid, NotFound
from app.services.game import pairs, play


def new_slug() -> str:
    """A study's public id: 12 URL-safe characters, never "-" first (a command line such as
    ``protocomm pilot SLUG`` would take it for an option)."""
    while (slug := secrets.token_urlsafe(9)).startswith("-"):
        pass
    return slug


def create_study(
    session: Session, spec: StudyCreate, resources: Resources, owner_id: int | None = None
) -> Study:
    """Validate the design against what is installed, store the study (owned by the user
    ``owner_id``; None: admins' alone) and commit.

    Raises: Invalid for unknown teams, teams a token study cannot plot in 2-D, or teams
        that cannot play a game study's roles; Unavailable when the baseline's embedder is
        not installed.
    """
    study = Study(slug=new_slug(), status="open", owner_id=owner_id)
    _apply(study, spec)
    study.conditions.extend(_conditions(spec, resources))
    session.add(study)
    session.commit()
    return study


def _apply(study: Study, spec: StudyCreate) -> None:
    """Write the settings of ``spec`` (all but the conditions) onto ``study``."""
    for name in STUDY_COLUMNS:
        setattr(study, name, getattr(spec, name))
    study.name = spec.name.strip()
    study.config = spec.study_config()


def _conditions(spec: StudyCreate, resources: Resources) -> list[Condition]:
    if spec.kind == "caption" and not spec.conditions:
        return [Condition(name="all", source="none", position=0)]
    return [
        _condition(cond, position, resources, spec) for position, cond in enumerate(spec.conditions)
    ]


def spec_of(study: Study) -> StudyCreate:
    """The study's settings as the StudyCreate that would create it again.

    Settings a study made by an older version lacks take their defaults. Not validated
    (a stored study is shown even if today's rules would refuse it); edits validate.
    """
    values = _stored_settings(study)
    values["conditions"] = [ConditionCreate(**c) for c in values["conditions"]]
    return StudyCreate.model_construct(**values)


def _stored_settings(study: Study) -> dict[str, Any]:
    """StudyCreate's arguments as stored (JSON values; conditions as dicts)."""
    values: dict[str, Any] = {
        name: study.config.get(name, field.get_default(call_default_factory=True))
        for name, field in StudyCreate.model_fields.items()
    }
    values.update({name: getattr(study, name) for name in STUDY_COLUMNS})
    values["conditions"] = [_stored_condition(c) for c in study.conditions if c.source != "none"]
    return values


def _stored_condition(c: Condition) -> dict[str, Any]:
    if c.source == "baseline":
        return {"name": c.name, "baseline": True, "adapt": c.adapt}
    if c.source == "human":
        fallback = BASELINE if c.fallback == "baseline" else c.team_id
        return {"name": c.name, "partner": "human", "fallback": fallback}
    return {"name": c.name, "team": c.team_id, "adapt": c.adapt}


def describe(exc: ValidationError, labels: Mapping[str, str] | None = None) -> str:
    """Pydantic's errors as one sentence, e.g. "trials_per_participant must be at least 1";
    ``labels`` names fields as a form does ("Trials per participant must be at least 1")."""
    parts = []
    for err in exc.errors():
        loc = [str(p) for p in err.get("loc", ())]
        if loc and labels and loc[0] in labels:
            loc[0] = labels[loc[0]]
        where = ".".join(loc)
        bound = _bound(err)
        message = str(err["msg"]).removeprefix("Value error, ")
        if not where:
            parts.append(message)
        else:
            parts.append(f"{where} {bound}" if bound else f"{where}: {message}")
    return "; ".join(parts)


def _bound(err: Any) -> str | None:
    """A broken bound in words ("must be at least 1"), or None for another error."""
    ctx = err.get("ctx") or {}
    words = {
        "greater_than_equal": ("ge", "must be at least {}"),
        "less_than_equal": ("le", "must be at most {}"),
        "string_too_short": ("min_length", "must have at least {} character(s)"),
        "string_too_long": ("max_length", "must have at most {} characters"),
    }.get(err["type"])
    return words[1].format(ctx[words[0]]) if words and words[0] in ctx else None


def started_participants(session: Session, study: Study) -> int:
    """Real (not pilot) participants who started the task: once there is one, the design
    they were given is fixed."""
    query = select(func.count()).where(
        Participant.study_id == study.id,
        Participant.pilot.is_(False),
        Participant.started_at.is_not(None),
    )
    return session.scalar(query) or 0


def update_study(
    session: Session,
    study: Study,
    changes: dict[str, Any],
    resources: Resources,
    labels: Mapping[str, str] | None = None,
) -> Study:
    """Change settings of a study nobody has started yet, validated as a new study would be.

    ``changes`` maps StudyCreate fields to new values; the others keep theirs. Pilot runs
    do not block an edit, but are deleted by it: they were drawn from the old design.

    Raises: Conflict once a real participant started; Invalid (nothing stored) for
        settings a new study could not have, naming the fields by ``labels`` if given.
    """
    if started_participants(session, study):
        raise Conflict(
            "participants have started this study, so its settings can no longer change; "
            "create a new study for a different design"
        )
    merged = {**_stored_settings(study), **changes}
    try:
        spec = StudyCreate.model_validate(merged)
    except ValidationError as exc:
        raise Invalid(describe(exc, labels)) from exc
    conditions = _conditions(spec, resources)  # raises Invalid before anything changes
    _delete_pilots(session, study)
    _apply(study, spec)
    if _condition_keys(study.conditions) != _condition_keys(conditions):
        study.conditions.clear()
        session.flush()  # the old rows go before new ones reuse their (study, name)
        study.conditions.extend(conditions)
    session.commit()
    return study


def _delete_pilots(session: Session, study: Study) -> int:
    """Delete the study's pilot runs (their trials, rounds, pairs and events); how many."""
    pilots = select(Participant.id).where(
        Participant.study_id == study.id, Participant.pilot.is_(True)
    )
    count = session.scalar(select(func.count()).select_from(pilots.subquery())) or 0
    session.execute(delete(Trial).where(Trial.participant_id.in_(pilots)))
    session.execute(delete(Participant).where(Participant.id.in_(pilots.scalar_subquery())))
    session.execute(delete(Pair).where(Pair.study_id == study.id, Pair.pilot.is_(True)))
    return count


def clear_pilots(session: Session, study: Study) -> int:
    """Delete the study's pilot runs, its settings unchanged; how many were deleted."""
    count = _delete_pilots(session, study)
    session.commit()
    return count


def duplicate_study(
    session: Session, study: Study, resources: Resources, owner_id: int | None = None
) -> Study:
    """A new study with ``study``'s settings and groups, a new slug and no participants,
    named "NAME (copy)", owned by ``owner_id``; its settings stay editable until its first
    participant starts.

    Raises: Invalid where the settings are refused today (or their teams are gone).
    """
    settings = {**_stored_settings(study), "name": f"{study.name[: STUDY_NAME_MAX - 7]} (copy)"}
    try:
        spec = StudyCreate.model_validate(settings)
    except ValidationError as exc:
        raise Invalid(f"this study cannot be copied as it is: {describe(exc)}") from exc
    return create_study(session, spec, resources, owner_id)


def archive_study(session: Session, study: Study, archived: bool = True) -> Study:
    """Take the study off the studies list (or put it back); its data stay."""
    study.archived_at = (study.archived_at or utcnow()) if archived else None
    session.commit()
    return study


def delete_study(session: Session, study: Study, confirm: str) -> None:
    """Delete the study with every participant and answer, once ``confirm`` is its name.

    Raises: Invalid when ``confirm`` is not the study's name.
    """
    if confirm.strip() != study.name:
        raise Invalid(f"type the study's name, {study.name!r}, to delete it and all its data")
    session.execute(delete(Study).where(Study.id == study.id))
    session.commit()
    session.expunge_all()


def _condition_keys(
    conditions: list[Condition],
) -> list[tuple[str, str, str | None, str | None, bool, str | None]]:
    return [
        (c.name, c.source, c.team_id, c.team_sha256, bool(c.adapt), c.fallback) for c in conditions
    ]


def _condition(
    cond: ConditionCreate, position: int, res: Resources, spec: StudyCreate
) -> Condition:
    name, team_id, adapt = cond.name, cond.team, cond.adapt
    if cond.partner == "human":
        return _people(cond, position, res)
    if cond.baseline:
        res.baseline_tokens()  # fails now (503) rather than when the first participant starts
        if spec.kind == "game":
            play.check_condition(None, str(spec.roles))
        return Condition(name=name, source="baseline", position=position, adapt=adapt)
    assert team_id is not None
    try:
        team = res.team(team_id)
    except NotFound as exc:
        raise Invalid(str(exc)) from exc
    if spec.kind == "game":
        play.check_condition(team, str(spec.roles))
    elif team.comm_dim != 2:
        raise Invalid(
            f"team {team_id!r} speaks {team.comm_dim}-D tokens; token interpretation plots 2-D "
            "tokens (the paper's human-study teams, comm_dim 2)"
        )
    return Condition(
        name=name,
        source="team",
        team_id=team.id,
        team_sha256=team.sha256,
        position=position,
        adapt=adapt,
    )


def _people(cond: ConditionCreate, position: int, res: Resources) -> Condition:
    """A group whose participants play each other; its team is the fallback, which plays
    either role in their place (so it must both speak and listen)."""
    made = Condition(name=cond.name, source="human", position=position)
    if cond.fallback == BASELINE:
        res.baseline_tokens()  # fails now (503) rather than when the first one waits too long
        made.fallback = "baseline"
    elif cond.fallback is not None:
        try:
            team = res.team(cond.fallback)
        except NotFound as exc:
            raise Invalid(f"fallback of {cond.name!r}: {exc}") from exc
        play.check_condition(team, "alternate")
        made.team_id, made.team_sha256, made.fallback = team.id, team.sha256, "team"
    return made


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


def list_studies(
    session: Session, archived: bool = False, where: ColumnElement[bool] | None = None
) -> list[Study]:
    """The studies, newest first: those not archived, or (``archived``) the archived ones;
    ``where``: only those (app.services.accounts.membership: the ones a user may see)."""
    shown = Study.archived_at.is_not(None) if archived else Study.archived_at.is_(None)
    query = select(Study).where(shown)
    if where is not None:
        query = query.where(where)
    return list(session.scalars(query.order_by(Study.id.desc())))


def set_status(session: Session, study: Study, status: str) -> Study:
    """Open, pause (no new participants; started ones may finish) or close (nobody)."""
    if status not in ("open", "paused", "closed"):
        raise Invalid(f"status must be open, paused or closed, got {status!r}")
    study.status = status
    session.commit()
    if status == "closed":  # nobody may start playing now: whoever waits leaves with a code
        pairs.release_everyone(session, study, why="closed")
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


@dataclass(frozen=True)
class TeamChoice:
    """A registered team as the admin pages offer it: what it is and how well it did."""

    id: str
    method: str
    holdout: tuple[str, str] | None
    metrics: dict[str, float]
    roles: tuple[str, ...] = ()
    """Game studies: the participant roles it can partner (play.partner_roles)."""


TOKEN_METRICS = ("self_in", "self_out", "train_reward")
"""What `protocomm models list` reports of the 2-D teams: self-play accuracy, reward."""
CAPTION_METRICS = ("caption_in", "caption_out", "label_in", "label_out")
"""Listening to captions and label words of seen (in) and held-out (out) classes."""


def token_teams(res: Resources) -> list[TeamChoice]:
    """Teams a token-interpretation study can show: those speaking 2-D tokens."""
    return _choices(res, lambda t: t.comm_dim == 2, TOKEN_METRICS)


GAME_METRICS = ("self_in", "self_out", "caption_in", "caption_out")
"""Its speaker heard by its own listener, and its listener reading captions (in, out)."""


def game_teams(res: Resources) -> list[TeamChoice]:
    """Teams a game study can pair people with, and in which of their roles."""
    return [
        replace(choice, roles=play.partner_roles(res.team(choice.id)))
        for choice in _choices(res, lambda t: bool(play.partner_roles(t)), GAME_METRICS)
    ]


def caption_teams(res: Resources) -> list[TeamChoice]:
    """Teams that can be evaluated with collected captions: they read Sentence-BERT."""
    return _choices(res, lambda t: t.embedder == "bert" and t.lexicon is not None, CAPTION_METRICS)


def _choices(res: Resources, fits: Any, keys: tuple[str, ...]) -> list[TeamChoice]:
    return [
        TeamChoice(
            team.id,
            team.method,
            team.holdout,
            {
                k: float(team.metrics[k])
                for k in keys
                if isinstance(team.metrics.get(k), int | float)
            },
        )
        for team in sorted(res.teams.values(), key=lambda t: t.id)
        if fits(team)
    ]
