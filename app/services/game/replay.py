"""Replay of games between people: their rounds rebuilt from the event log (events.csv)
and the rounds as drawn (each seat's trials), as rounds.csv holds them.

A round two people played is two events: the speaker's ``message`` (``data.text``) and the
listener's ``pick`` (``data.choice``, the chosen picture's id, and ``data.correct``), the
pick's time being the round's ``submitted_at``. Each gives two rows, the speaker's and the
listener's, each with that seat's screen order. Rounds played with an agent (the fallback
team, or a takeover) are not in the log: rounds.csv is their record.

Example::

    rows = replay_rounds(csv.DictReader(open("events.csv")), stored_trials(session, study))
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import Participant, Study, Trial

REPLAYED_COLUMNS = (
    "pair_id",
    "round",
    "participant_id",
    "role",
    "speaker_id",
    "listener_id",
    "message",
    "message_at",
    "candidates",
    "target_image",
    "choice",
    "correct",
    "submitted_at",
    "partner_source",
)
"""The rounds.csv columns a replay rebuilds (rows of ``partner_source`` "human")."""


@dataclass(frozen=True)
class SeatTrial:
    """One seat's round as drawn: its role and the pictures in its screen order."""

    role: str
    candidates: list[str]
    target_image: str


SeatTrials = Mapping[tuple[int, int], SeatTrial]
"""Trials by (participant id, round index)."""


def stored_trials(session: Session, study: Study) -> dict[tuple[int, int], SeatTrial]:
    """The study's paired participants' trials as stored."""
    query = (
        select(Trial)
        .join(Participant)
        .where(Participant.study_id == study.id, Participant.pair_id.is_not(None))
    )
    return {
        (t.participant_id, t.index): SeatTrial(t.role or "", t.image_ids, t.target_image or "")
        for t in session.scalars(query)
    }


def replay_rounds(events: Iterable[Mapping[str, str]], trials: SeatTrials) -> list[dict[str, Any]]:
    """The rounds.csv rows (REPLAYED_COLUMNS) of every round the events show played, in
    the order of the picks; the listener's row first.

    Raises: ValueError for a pick without its round's message, or a seat with no trial.
    """
    messages: dict[tuple[int, int], Mapping[str, str]] = {}
    rows: list[dict[str, Any]] = []
    for event in sorted(events, key=lambda e: int(e["seq"])):
        if event["kind"] not in ("message", "pick"):
            continue
        key = (int(event["pair_id"]), int(event["round"]))
        if event["kind"] == "message":
            messages[key] = event
        elif key not in messages:
            raise ValueError(f"event {event['seq']}: a pick of pair {key[0]} round {key[1]} "
                             "without its message")  # fmt: skip
        else:
            rows += _played(messages[key], event, trials)
    return rows


def _played(
    message: Mapping[str, str], pick: Mapping[str, str], trials: SeatTrials
) -> list[dict[str, Any]]:
    """Both seats' rows of the round a message and its pick played."""
    index = int(pick["round"])
    speaker, listener = int(message["participant_id"]), int(pick["participant_id"])
    picked = json.loads(pick["data"])
    shared = {
        "pair_id": int(pick["pair_id"]),
        "round": index,
        "speaker_id": speaker,
        "listener_id": listener,
        "message": json.loads(message["data"])["text"],
        "message_at": message["at"],
        "choice": picked["choice"],
        "correct": bool(picked["correct"]),
        "submitted_at": pick["at"],
        "partner_source": "human",
    }
    rows = []
    for seat in (listener, speaker):
        trial = trials.get((seat, index))
        if trial is None:
            raise ValueError(f"no trial of participant {seat} for round {index}")
        rows.append(
            {
                **shared,
                "participant_id": seat,
                "role": trial.role,
                "candidates": json.dumps(trial.candidates),
                "target_image": trial.target_image,
            }
        )
    return rows
