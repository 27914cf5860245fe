"""Simulated participants, run through a study before paying anyone (``protocomm pilot``).

Each simulated participant goes through the same service calls as a real one
(entry, consent, start, one answer per trial, completion) against the configured
database, flagged ``pilot`` so exports and counts leave them out unless asked.
Answers come from a seeded random guesser, or from a registered 2-D listener team
that reads the unlabelled token shown and the two images' features.
"""

from __future__ import annotations

import logging
import uuid
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from app.models import Participant, Study, Trial
from app.services import participants
from app.services.errors import Invalid, NotFound, ServiceError
from app.services.resources import Resources

log = logging.getLogger(__name__)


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


def _choose(trial: Any, res: Resources, team: Any | None, rng: np.random.Generator) -> str:
    """The opaque image key a simulated participant picks."""
    if team is None:
        return str(trial.image_keys[int(rng.integers(2))])
    message = np.asarray([trial.token], dtype=np.float32)  # (1, 2)
    candidates = res.image_features(list(trial.image_ids))[None]  # (1, 2, 10)
    probs = np.asarray(team.listen(message, candidates))  # (1, 2)
    return str(trial.image_keys[int(np.argmax(probs[0]))])


def run_pilot(
    session: Session,
    study: Study,
    res: Resources,
    n: int = 10,
    team_id: str | None = None,
    seed: int = 0,
) -> PilotReport:
    """Run ``n`` simulated participants through ``study``; returns per-group tallies.

    Raises: Invalid for a bad count or team; any service error of a run (a closed study,
        a missing model) after deleting this pilot's participants, so none is left half-run.
    """
    if n < 1:
        raise Invalid("a pilot needs at least one simulated participant")
    if study.kind == "game":  # simulated players for live games are not written yet
        raise Invalid("pilots run caption and token studies; game studies cannot be piloted yet")
    team = res.team(team_id) if team_id else None
    if team is not None and team.comm_dim != 2:
        raise Invalid(f"team {team_id!r} reads {team.comm_dim}-D tokens; the study shows 2-D ones")
    if team is not None and study.kind != "token":
        raise Invalid("a listener team can only answer token-interpretation studies")
    rng = np.random.default_rng(seed)
    report = PilotReport(study.id)
    batch = uuid.uuid4().hex[:8]
    try:
        for i in range(n):
            _run_one(session, study, res, team, rng, f"pilot-{batch}-{i:03d}", report)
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
    team: Any | None,
    rng: np.random.Generator,
    worker: str,
    report: PilotReport,
) -> None:
    """One simulated participant from entry to completion."""
    ids = participants.PlatformIds("pilot", worker)
    p = participants.enter(session, study, ids, salt=None, pilot=True)
    run = participants.by_token(session, p.token)
    participants.consent(session, run, agree=True)
    participants.start(session, run, res)
    while (trial := participants.current_trial(session, run)) is not None:
        if study.kind == "token":
            participants.submit_choice(
                session, run, trial.public_id, _choose(trial, res, team, rng)
            )
        else:
            labels = _pilot_labels(trial, rng)
            limit = res.settings.max_label_chars
            participants.submit_labels(session, run, trial.public_id, labels, limit)
    session.refresh(p)  # the answers were written past the ORM
    _tally(report, p)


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


def pilot_from_settings(ref: str, n: int, team_id: str | None, seed: int) -> PilotReport:
    """Run a pilot against the database and models the ``PROTOCOMM_*`` settings name."""
    from app.services.standalone import service_session

    with service_session() as (session, res):
        return run_pilot(session, find_study(session, ref), res, n, team_id, seed)
