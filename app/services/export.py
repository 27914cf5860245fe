"""CSV exports of responses, captions and game rounds, safe to open in a spreadsheet.

By default only completed participants' answers are exported (the data a study reports);
``include_partial`` adds unfinished runs, flagged ``completed=0``. Every row names the
participant's platform ids and completion code, for approving their work.

Any text cell that a spreadsheet would read as a formula (starting with ``=``, ``+``,
``-``, ``@``, a tab or a carriage return) is prefixed with a single quote.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterator
from datetime import datetime

from sqlalchemy import Select, select
from sqlalchemy.orm import Session, selectinload

from app.models import Participant, Round, Study, Trial
from app.services.participation import completion

RESPONSE_COLUMNS = (
    "study_id",
    "participant_id",
    "worker_id",
    "group",
    "trial_index",
    "target_image",
    "distractor_image",
    "chosen_image",
    "correct",
    "started_at",
    "submitted_at",
    "duration_ms",
    "attention_check",
    "pilot",
    "platform",
    "assignment_id",
    "hit_id",
    "completed",
    "completion_code",
    "target_class",
    "distractor_class",
    "team_id",
    "team_sha256",
    "pca_version",
    "token",
    "labelled_tokens",
    "image_order",
)
CAPTION_COLUMNS = (
    "study_id",
    "participant_id",
    "worker_id",
    "image_id",
    "class",
    "label_1",
    "label_2",
    "label_3",
    "submitted_at",
    "shown_at",
    "duration_ms",
    "attention_check",
    "check_word",
    "passed_check",
    "pilot",
    "platform",
    "assignment_id",
    "hit_id",
    "completed",
    "completion_code",
)
ROUND_COLUMNS = (
    "study_id",
    "participant_id",
    "worker_id",
    "group",
    "round",
    "role",
    "held_out",
    "target_image",
    "target_class",
    "candidates",
    "candidate_classes",
    "message",
    "message_token",
    "heard",
    "agent_token",
    "probabilities",
    "choice",
    "choice_class",
    "correct",
    "reward",
    "shown_at",
    "submitted_at",
    "duration_ms",
    "team_id",
    "team_sha256",
    "pca_version",
    "adaptation_sha256",
    "pilot",
    "platform",
    "assignment_id",
    "hit_id",
    "completed",
    "completion_code",
)
"""rounds.csv: one row per played game round (``role`` is the participant's)."""
BONUS_COLUMNS = (
    "study_id",
    "participant_id",
    "worker_id",
    "group",
    "rounds",
    "points",
    "bonus_per_point",
    "bonus",
    "pilot",
    "platform",
    "assignment_id",
    "hit_id",
    "completed",
    "completion_code",
)
"""bonuses.csv: one row per game participant, their points and the bonus they earned."""
JSON_ROUND_COLUMNS = (
    "candidates",
    "candidate_classes",
    "message_token",
    "heard",
    "agent_token",
    "probabilities",
)
FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def safe_cell(value: object) -> object:
    """Neutralize spreadsheet formulas in text; numbers and empty cells pass through."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, datetime):  # with its offset, which SQLite does not hand back
        return _aware(value).isoformat(timespec="milliseconds")
    if isinstance(value, str) and value.startswith(FORMULA_START):
        return "'" + value
    return value


def duration_ms(trial: Trial | Round) -> int | None:
    if trial.shown_at is None or trial.submitted_at is None:
        return None
    return round((_aware(trial.submitted_at) - _aware(trial.shown_at)).total_seconds() * 1000)


def _aware(moment: datetime) -> datetime:
    from datetime import UTC

    return moment if moment.tzinfo else moment.replace(tzinfo=UTC)


def worker_id(participant: Participant) -> str:
    """The platform's worker id as stored (raw, or its hash when ids are hashed)."""
    return participant.worker_key.partition(":")[2]


def _submitted_trials(
    session: Session, study: Study, include_pilot: bool, include_partial: bool
) -> Iterator[tuple[dict[str, object], Participant, Trial]]:
    """Each answered trial with its participant and their export columns."""
    query = _participants(study, include_pilot, include_partial).options(
        selectinload(Participant.trials)
    )
    key = completion.code_key(session)
    for participant in session.scalars(query):
        ids = participant_columns(key, study, participant)
        for trial in participant.trials:
            if trial.submitted_at is not None:
                yield ids, participant, trial


def _participants(study: Study, include_pilot: bool, include_partial: bool) -> Select:
    """The study's participants an export holds (real and finished ones by default)."""
    query = (
        select(Participant)
        .where(Participant.study_id == study.id)
        .options(selectinload(Participant.condition))
        .order_by(Participant.id)
    )
    if not include_pilot:
        query = query.where(Participant.pilot.is_(False))
    if not include_partial:
        query = query.where(Participant.state == "done")
    return query


def _played_rounds(
    session: Session, study: Study, include_pilot: bool, include_partial: bool
) -> Iterator[tuple[dict[str, object], Participant, list[Round]]]:
    """Each exported participant with their export columns and played rounds in order."""
    people = list(session.scalars(_participants(study, include_pilot, include_partial)))
    rounds: dict[int, list[Round]] = {p.id: [] for p in people}
    query = select(Round).where(Round.participant_id.in_(rounds)).order_by(Round.index)
    for played in session.scalars(query):
        rounds[played.participant_id].append(played)
    key = completion.code_key(session)
    for participant in people:
        yield participant_columns(key, study, participant), participant, rounds[participant.id]


def participant_columns(key: bytes, study: Study, participant: Participant) -> dict[str, object]:
    """Platform ids, whether the run is complete, and the code it earned (complete only)."""
    done = participant.state == "done"
    return {
        "platform": participant.platform,
        "assignment_id": participant.assignment_id,
        "hit_id": participant.hit_id,
        "completed": done,
        "completion_code": completion.code_for(key, study, participant) if done else None,
    }


def response_rows(
    session: Session, study: Study, include_pilot: bool = False, include_partial: bool = False
) -> Iterator[dict]:
    for ids, p, t in _submitted_trials(session, study, include_pilot, include_partial):
        distractor = next((i for i in t.image_ids if i != t.target_image), None)
        yield {
            "study_id": study.id,
            "participant_id": p.id,
            "worker_id": worker_id(p),
            "group": p.condition.name if p.condition else "",
            "trial_index": t.index,
            "target_image": t.target_image,
            "distractor_image": distractor,
            "chosen_image": t.chosen_image,
            "correct": t.correct,
            "started_at": t.shown_at,
            "submitted_at": t.submitted_at,
            "duration_ms": duration_ms(t),
            "attention_check": t.attention,
            "pilot": p.pilot,
            **ids,
            "target_class": t.target_class,
            "distractor_class": t.distractor_class,
            "team_id": t.team_id,
            "team_sha256": t.team_sha256,
            "pca_version": t.pca_version,
            "token": json.dumps(t.token) if t.token is not None else None,
            "labelled_tokens": json.dumps(t.labelled_tokens) if t.labelled_tokens else None,
            "image_order": json.dumps(t.image_ids),
        }


def caption_rows(
    session: Session, study: Study, include_pilot: bool = False, include_partial: bool = False
) -> Iterator[dict]:
    for ids, p, t in _submitted_trials(session, study, include_pilot, include_partial):
        labels = (t.labels or []) + ["", "", ""]
        yield {
            "study_id": study.id,
            "participant_id": p.id,
            "worker_id": worker_id(p),
            "image_id": t.image_ids[0],
            "class": t.target_class,
            "label_1": labels[0],
            "label_2": labels[1],
            "label_3": labels[2],
            "submitted_at": t.submitted_at,
            "shown_at": t.shown_at,
            "duration_ms": duration_ms(t),
            "attention_check": t.attention,
            "check_word": t.check_word,
            "passed_check": t.correct if t.attention else None,
            "pilot": p.pilot,
            **ids,
        }


def round_rows(
    session: Session, study: Study, include_pilot: bool = False, include_partial: bool = False
) -> Iterator[dict]:
    for ids, p, played in _played_rounds(session, study, include_pilot, include_partial):
        for r in played:
            yield {
                "study_id": study.id,
                "participant_id": p.id,
                "worker_id": worker_id(p),
                "group": p.condition.name if p.condition else "",
                "round": r.index,
                **{c: getattr(r, c) for c in ROUND_COLUMNS if hasattr(Round, c)},
                **{c: _json(getattr(r, c)) for c in JSON_ROUND_COLUMNS},
                "duration_ms": duration_ms(r),
                "pilot": p.pilot,
                **ids,
            }


def _json(value: object) -> str | None:
    return None if value is None else json.dumps(value)


def bonus_rows(
    session: Session, study: Study, include_pilot: bool = False, include_partial: bool = False
) -> Iterator[dict]:
    """Per participant: rounds played, points (the sum of rewards) and the bonus earned."""
    per_point = study.config.get("bonus_per_point")
    for ids, p, played in _played_rounds(session, study, include_pilot, include_partial):
        points = sum(r.reward for r in played)
        yield {
            "study_id": study.id,
            "participant_id": p.id,
            "worker_id": worker_id(p),
            "group": p.condition.name if p.condition else "",
            "rounds": len(played),
            "points": points,
            "bonus_per_point": per_point,
            "bonus": None if per_point is None else round(points * float(per_point), 2),
            "pilot": p.pilot,
            **ids,
        }


def to_csv(rows: Iterator[dict], columns: tuple[str, ...]) -> str:
    """Rows as CSV text with a header; every cell through ``safe_cell``."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([safe_cell(row.get(c)) for c in columns])
    return out.getvalue()


def export_csv(
    session: Session,
    study: Study,
    what: str,
    include_pilot: bool = False,
    include_partial: bool = False,
) -> str:
    """``what`` is "responses" (token studies), "captions" (caption studies), "rounds" or
    "bonuses" (game studies)."""
    if what == "rounds":
        return to_csv(round_rows(session, study, include_pilot, include_partial), ROUND_COLUMNS)
    if what == "bonuses":
        return to_csv(bonus_rows(session, study, include_pilot, include_partial), BONUS_COLUMNS)
    if what == "responses":
        rows = response_rows(session, study, include_pilot, include_partial)
        return to_csv(rows, RESPONSE_COLUMNS)
    if what == "captions":
        return to_csv(caption_rows(session, study, include_pilot, include_partial), CAPTION_COLUMNS)
    raise ValueError(f"export must be 'responses', 'captions', 'rounds' or 'bonuses', got {what!r}")
