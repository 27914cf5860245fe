"""Simulated participants, run through a study before paying anyone (``protocomm pilot``).

Each simulated participant goes through the same service calls as a real one
(entry, consent, start, one answer per trial or round, completion) against the
configured database, flagged ``pilot`` so exports and counts leave them out unless asked.
Token trials, and game rounds where the agent speaks, are answered by a seeded random
guesser or by a registered listener team that reads the token shown and the pictures'
features. In game rounds where the simulated participant speaks, they write a caption of
the target's class drawn from a ``class,text`` file (``DEFAULT_CAPTIONS`` unless given).
"""

from __future__ import annotations

import logging
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from agents import data
from agents.errors import DataError
from agents.evaluation import load_captions
from app.models import Participant, Study, Trial
from app.services import design, start
from app.services.assets.resources import Resources
from app.services.errors import Invalid, NotFound, ServiceError, Unavailable
from app.services.game import play
from app.services.participation import entry, runs
from app.services.participation.runs import Run, TrialContent

log = logging.getLogger(__name__)

DEFAULT_CAPTIONS = Path(__file__).resolve().parents[2] / "bench" / "data" / "captions-test.csv"
"""The project's held-out caption set (10 everyday captions per class): what a simulated
participant writes in game rounds where they speak, unless the pilot names another file."""


@dataclass
class PilotReport:
    """What the pilot run did, per group: participants, answered trials, correct."""

    study_id: int
    participants: int = 0
    trials: int = 0
    groups: dict[str, dict[str, int]] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "study_id": self.study_id,
            "participants": self.participants,
            "trials": self.trials,
            "groups": {
                name: {**g, "accuracy": (g["correct"] / g["scored"]) if g["scored"] else None}
                for name, g in self.groups.items()
            },
        }


def find_study(session: Session, ref: str) -> Study:
    """A study by numeric id or by its slug."""
    study = session.get(Study, int(ref)) if ref.isdigit() else None
    study = study or session.scalar(select(Study).where(Study.slug == ref))
    if study is None:
        raise NotFound(f"no study {ref!r}: give its id or slug (see the admin page)")
    return study


@dataclass(frozen=True)
class Answers:
    """How the simulated participants answer."""

    team: Any | None
    """The listener team that picks where a token is shown; None: a random guesser."""
    captions: dict[int, list[str]]
    """Game studies: captions by class index, for the rounds where they speak."""


def _choose(trial: Any, res: Resources, team: Any | None, rng: np.random.Generator) -> str:
    """The opaque image key a simulated participant picks: at random, or the picture a
    listener team reading the trial's token picks (of two, or of k by ``play.pairwise_choice``)."""
    if team is None:
        return str(trial.image_keys[int(rng.integers(len(trial.image_keys)))])
    candidates = res.image_features(list(trial.image_ids))  # (k, 10)
    probabilities = play.pairwise_choice(team, np.asarray(trial.token), candidates)  # (k,)
    return str(trial.image_keys[int(np.argmax(probabilities))])


def _answers(study: Study, res: Resources, team_id: str | None, captions: Path | None) -> Answers:
    """The pilot's answers for ``study``, checked against it.

    Raises: Invalid for a team that cannot read the tokens the study shows, or a caption
        file that cannot be read or lacks a class; Unavailable when the default caption
        file is not installed.
    """
    team = res.team(team_id) if team_id else None
    if team is not None:
        _check_listener(study, res, team)
    speaks = study.kind == "game" and study.config["roles"] != "listener"
    return Answers(team, _captions(captions) if speaks else {})


def _check_listener(study: Study, res: Resources, team: Any) -> None:
    """Refuse a listener team that cannot read the tokens the study shows (Invalid)."""
    if study.kind == "token":
        if team.comm_dim != 2:
            raise Invalid(
                f"team {team.id!r} reads {team.comm_dim}-D tokens; the study shows 2-D ones"
            )
        return
    if study.kind != "game":
        raise Invalid("a listener team can only answer token-interpretation and game studies")
    if study.config["roles"] == "speaker":
        raise Invalid(
            "in a game study with roles 'speaker' the agent picks every picture, so a pilot "
            "team has nothing to answer; leave it out (the simulated participants write captions)"
        )
    for cond in study.conditions:
        speaker = design.condition_team(cond, res)  # listener rounds need a team, no baseline
        if speaker.comm_dim != team.comm_dim:
            raise Invalid(
                f"team {team.id!r} reads {team.comm_dim}-D tokens, but the agent of group "
                f"{cond.name!r} speaks {speaker.comm_dim}-D ones; choose a team of its kind"
            )


def _captions(path: Path | None) -> dict[int, list[str]]:
    """Captions by class index from a ``class,text`` file (the default's, if None)."""
    if path is None and not DEFAULT_CAPTIONS.is_file():
        raise Unavailable(
            f"the default caption file {DEFAULT_CAPTIONS} is not installed; give a class,text "
            "file with `protocomm pilot --captions PATH`"
        )
    path = path or DEFAULT_CAPTIONS
    try:
        captions = load_captions(path)
    except DataError as exc:
        raise Invalid(str(exc)) from exc
    missing = [c for i, c in enumerate(data.CLASSES) if i not in captions]
    if missing:
        raise Invalid(
            f"the caption file {path} has no caption of {', '.join(missing)}: a simulated "
            "participant needs some for every class"
        )
    return captions


def run_pilot(
    session: Session,
    study: Study,
    res: Resources,
    n: int = 10,
    team_id: str | None = None,
    seed: int = 0,
    captions: Path | None = None,
) -> PilotReport:
    """Run ``n`` simulated participants through ``study``; returns per-group tallies.

    Args:
        team_id: the listener team that answers token trials and the game rounds where the
            agent speaks; None: a random guesser.
        captions: game studies, a ``class,text`` file of what simulated participants write
            where they speak; None: ``DEFAULT_CAPTIONS``.
    Raises: Invalid for a bad count, team or caption file; any service error of a run (a
        closed study, a missing model) after deleting this pilot's participants, so none
        is left half-run.
    """
    if n < 1:
        raise Invalid("a pilot needs at least one simulated participant")
    answers = _answers(study, res, team_id, captions)
    rng = np.random.default_rng(seed)
    report = PilotReport(study.id)
    batch = uuid.uuid4().hex[:8]
    try:
        for i in range(n):
            _run_one(session, study, res, answers, rng, f"pilot-{batch}-{i:03d}", report)
    except ServiceError:
        session.rollback()
        _delete_batch(session, study, batch)
        raise
    return report


def _delete_batch(session: Session, study: Study, batch: str) -> None:
    runs = select(Participant.id).where(
        Participant.study_id == study.id, Participant.worker_key.like(f"pilot:pilot-{batch}-%")
    )
    session.execute(delete(Trial).where(Trial.participant_id.in_(runs)))
    session.execute(delete(Participant).where(Participant.id.in_(runs)))
    session.commit()


def _run_one(
    session: Session,
    study: Study,
    res: Resources,
    answers: Answers,
    rng: np.random.Generator,
    worker: str,
    report: PilotReport,
) -> None:
    """One simulated participant from entry to completion."""
    ids = entry.PlatformIds("pilot", worker)
    p = entry.enter(session, study, ids, salt=None, pilot=True)
    run = runs.by_token(session, p.token)
    start.consent(session, run, agree=True)
    start.start(session, run, res)
    while (trial := runs.current_trial(session, run)) is not None:
        if study.kind == "game":
            _play_round(session, run, trial, res, answers, rng)
        elif study.kind == "token":
            choice = _choose(trial, res, answers.team, rng)
            runs.submit_choice(session, run, trial.public_id, choice)
        else:
            labels = _pilot_labels(trial, rng)
            limit = res.settings.max_label_chars
            runs.submit_labels(session, run, trial.public_id, labels, limit)
    session.refresh(p)  # the answers were written past the ORM
    _tally(report, p)


def _play_round(
    session: Session,
    run: Run,
    trial: TrialContent,
    res: Resources,
    answers: Answers,
    rng: np.random.Generator,
) -> None:
    """A game round as the pages play it: a caption of the target's class where the
    simulated participant speaks, a pick where the agent does."""
    if trial.role == "speaker":
        said = answers.captions[data.CLASSES.index(str(trial.target_class))]
        caption = said[int(rng.integers(len(said)))]
        play.play(session, run, trial.public_id, res, message=caption)
    else:
        choice = _choose(trial, res, answers.team, rng)
        play.play(session, run, trial.public_id, res, choice=choice)


def _pilot_labels(trial: Any, rng: np.random.Generator) -> list[str]:
    if trial.check_word:
        return [trial.check_word, "pilot", "check"]
    return [str(trial.target_class), "pilot", f"label {int(rng.integers(1000))}"]


def _tally(report: PilotReport, p: Participant) -> None:
    group = p.condition.name if p.condition else ""
    g = report.groups.setdefault(group, {"participants": 0, "trials": 0, "scored": 0, "correct": 0})
    g["participants"] += 1
    report.participants += 1
    for trial in p.trials:
        g["trials"] += 1
        report.trials += 1
        if not trial.attention and trial.correct is not None:
            g["scored"] += 1
            g["correct"] += int(trial.correct)


def pilot_from_settings(
    ref: str, n: int, team_id: str | None, seed: int, captions: Path | None = None
) -> PilotReport:
    """Run a pilot against the database and models the ``PROTOCOMM_*`` settings name."""
    from app.services.assets.standalone import service_session

    with service_session() as (session, res):
        return run_pilot(session, find_study(session, ref), res, n, team_id, seed, captions)
