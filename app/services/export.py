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

from app.models import REFUSAL_EVENT, GameEvent, Participant, Round, Study, Trial
from app.services.errors import NotFound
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
    "slot",
    "slot_reassigned",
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
    "slot",
    "slot_reassigned",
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
    "partner_source",
    "pair_id",
    "speaker_id",
    "listener_id",
    "message_at",
    "wait_s",
    "pilot",
    "platform",
    "assignment_id",
    "hit_id",
    "completed",
    "completion_code",
    "slot",
    "slot_reassigned",
)
"""rounds.csv: one row per played game round (``role`` is the participant's). A round two
people played has two rows, the speaker's and the listener's (each in their screen order);
``speaker_id`` and ``listener_id`` are participant ids as in ``participant_id``, ``wait_s``
the participant's wait in the lobby."""
BONUS_COLUMNS = (
    "study_id",
    "participant_id",
    "worker_id",
    "group",
    "rounds",
    "rounds_total",
    "points",
    "bonus_per_point",
    "bonus",
    "outcome",
    "wait_s",
    "waiting_pay",
    "played_share",
    "pilot",
    "platform",
    "assignment_id",
    "hit_id",
    "completed",
    "completion_code",
)
"""bonuses.csv: one row per game participant, their points and the bonus they earned; for
games between people how the game ended (``outcome``), the lobby's wait, the waiting pay of
those released from it, and for a game that ended early the share of its rounds played
(``rounds`` / ``rounds_total``), for pay pro rata."""
EVENT_COLUMNS = (
    "study_id",
    "seq",
    "at",
    "pair_id",
    "participant_id",
    "group",
    "kind",
    "round",
    "data",
)
"""events.csv: the append-only log of games between people, one row per event in order
(``seq``: its sequence number), enough to replay a game (app.services.game.replay)."""
REFUSAL_COLUMNS = (
    "study_id",
    "participant_id",
    "worker_id",
    "group",
    "round",
    "at",
    "message",
    "similarity",
    "known_words",
    "threshold",
    "pilot",
    "platform",
    "assignment_id",
    "hit_id",
    "completed",
    "completion_code",
)
"""refusals.csv: one row per message sent back because the agent could hardly read it
(app.services.game.reading): the message, its highest cosine to the agent's words
(``similarity``, asked below ``threshold``) and the share of its words MiniLM knows whole.
The round's played message, the participant's second, is in rounds.csv."""
ENDED_EARLY = ("partner_left", "left")
"""Outcomes of a game between people that ended before its last round."""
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
    """Platform ids, whether the run is complete, the code it earned (complete only), and
    the participant's design slot; ``slot_reassigned`` marks a run whose slot went to a later
    starter because it was not finished in time (finished anyway: a late return;
    app.services.participation.assignment)."""
    done = participant.state == "done"
    return {
        "slot": participant.slot,
        "slot_reassigned": participant.slot_released_at is not None,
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
                "partner_source": r.partner_source or "agent",  # rows from before: agents
                "wait_s": p.wait_s,
                "pilot": p.pilot,
                **ids,
            }


def _json(value: object) -> str | None:
    return None if value is None else json.dumps(value)


def bonus_rows(
    session: Session, study: Study, include_pilot: bool = False, include_partial: bool = False
) -> Iterator[dict]:
    """Per participant: rounds played, points (the sum of rewards), the bonus earned, and
    what waiting and pro-rata pay need (see BONUS_COLUMNS)."""
    per_point = study.config.get("bonus_per_point")
    total = study.trials_per_participant
    for ids, p, played in _played_rounds(session, study, include_pilot, include_partial):
        points = sum(r.reward for r in played)
        yield {
            "study_id": study.id,
            "participant_id": p.id,
            "worker_id": worker_id(p),
            "group": p.condition.name if p.condition else "",
            "rounds": len(played),
            "rounds_total": total,
            "points": points,
            "bonus_per_point": per_point,
            "bonus": None if per_point is None else round(points * float(per_point), 2),
            "outcome": p.outcome,
            "wait_s": p.wait_s,
            "waiting_pay": study.config.get("waiting_pay") if p.outcome == "released" else None,
            "played_share": round(len(played) / total, 4) if p.outcome in ENDED_EARLY else None,
            "pilot": p.pilot,
            **ids,
        }


def event_rows(
    session: Session, study: Study, include_pilot: bool = False, include_partial: bool = False
) -> Iterator[dict]:
    """The game events of the exported participants and of their pairs, in sequence."""
    query = _participants(study, include_pilot, include_partial)
    people = {p.id: p for p in session.scalars(query)}
    pairs = {p.pair_id for p in people.values() if p.pair_id is not None}
    events = select(GameEvent).where(GameEvent.study_id == study.id).order_by(GameEvent.id)
    for event in session.scalars(events):
        if event.participant_id in people or event.pair_id in pairs:
            who = people.get(event.participant_id or 0)
            yield {
                "study_id": study.id,
                "seq": event.id,
                "at": event.at,
                "pair_id": event.pair_id,
                "participant_id": event.participant_id,
                "group": who.condition.name if who and who.condition else "",
                "kind": event.kind,
                "round": event.round,
                "data": _json(event.data),
            }


def refusal_rows(
    session: Session, study: Study, include_pilot: bool = False, include_partial: bool = False
) -> Iterator[dict]:
    """The messages sent back to the exported participants, in order."""
    people = {
        p.id: p for p in session.scalars(_participants(study, include_pilot, include_partial))
    }
    refusals = (
        select(GameEvent)
        .where(GameEvent.study_id == study.id, GameEvent.kind == REFUSAL_EVENT)
        .order_by(GameEvent.id)
    )
    key = completion.code_key(session)
    for event in session.scalars(refusals):
        who = people.get(event.participant_id or 0)
        if who is None:
            continue
        yield {
            "study_id": study.id,
            "participant_id": who.id,
            "worker_id": worker_id(who),
            "group": who.condition.name if who.condition else "",
            "round": event.round,
            "at": event.at,
            **{c: (event.data or {}).get(c) for c in ("message", "similarity", "known_words")},
            "threshold": (event.data or {}).get("threshold"),
            "pilot": who.pilot,
            **participant_columns(key, study, who),
        }


def to_csv(rows: Iterator[dict], columns: tuple[str, ...]) -> str:
    """Rows as CSV text with a header; every cell through ``safe_cell``."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([safe_cell(row.get(c)) for c in columns])
    return out.getvalue()


EXPORTS = {
    "responses": (response_rows, RESPONSE_COLUMNS),
    "captions": (caption_rows, CAPTION_COLUMNS),
    "rounds": (round_rows, ROUND_COLUMNS),
    "bonuses": (bonus_rows, BONUS_COLUMNS),
    "events": (event_rows, EVENT_COLUMNS),
    "refusals": (refusal_rows, REFUSAL_COLUMNS),
}
"""Each export's rows and columns, by name."""


EXCEL_BOM = "\ufeff"
"""Starts the Excel-friendly download: Excel reads a CSV as UTF-8 only after this mark."""


def exports_of(study: Study) -> tuple[str, ...]:
    """The exports a study has, by name (``caption-texts`` is ``loop.caption_texts_csv``,
    ``flow`` app.services.study_analysis.flow's)."""
    if study.kind == "game":
        played = ("rounds", "bonuses", "refusals")
        return (*played, "events", "flow") if study.has_people else (*played, "flow")
    return ("captions", "caption-texts") if study.kind == "caption" else ("responses", "flow")


def row_count(body: str) -> int:
    """The rows of a CSV that ``to_csv`` wrote, its header aside (a cell may hold a newline)."""
    return sum(1 for _ in csv.reader(io.StringIO(body))) - 1


def identifies_workers(what: str) -> bool:
    """Whether the export names workers (a viewer may not download it): every export but
    ``events``, ``caption-texts`` and ``flow`` (counts); an unknown name counts as one."""
    if what in ("caption-texts", "flow"):
        return False
    return "worker_id" in EXPORTS.get(what, ((), ("worker_id",)))[1]


def export_csv(
    session: Session,
    study: Study,
    what: str,
    include_pilot: bool = False,
    include_partial: bool = False,
) -> str:
    """``what`` is "responses" (token studies), "captions" (caption studies), "rounds",
    "bonuses", "refusals" or "events" (game studies)."""
    if what not in EXPORTS or what not in exports_of(study):
        names = ", ".join(f"{name}.csv" for name in exports_of(study))
        raise NotFound(f"{what}.csv is not an export of this {study.kind} study; it has {names}")
    rows, columns = EXPORTS[what]
    return to_csv(rows(session, study, include_pilot, include_partial), columns)
