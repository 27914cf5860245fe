"""The participant flow: who entered, consented, started, finished, was excluded (by which
rule) and analysed, per group. The counts before the analysis come from the database; the
exclusions are the analysis's own (agents.stats.exclusion.flow_counts, through
analysis.screen_responses or game_analysis.screen_rounds), so the flow, the analysis and
flow.csv always agree.

A participant is given a group when they start (after consent), so entered and consented
are counted for the study (the total row) only. MTurk previews record nothing (anyone may
open one, and no row is made for them), so ``previewed`` is empty: MTurk's own dashboard
counts previews.
"""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from agents.stats.exclusion import RULES, Rules
from app.models import Condition, Participant, Study
from app.services import export
from app.services.analysis_view import screen_study

TOTAL = "all groups"
"""The flow's last row: the whole study."""
STAGES = ("entered", "previewed", "consented", "started", "completed")
COLUMNS = ("group", *STAGES, "answered", *(f"excluded_{rule}" for rule in RULES), "analysed")
"""flow.csv's columns: ``answered`` counts the participants with answers in the analysed
export (those who finished, or every run with unfinished runs included)."""


def stage_counts(session: Session, study: Study) -> dict[str, dict[str, int | None]]:
    """Per group (None: not yet assigned) the participants who reached each stage."""
    query = (
        select(
            Condition.name,
            func.count(Participant.id),
            func.count(Participant.consented_at),
            func.count(Participant.started_at),
            func.count(Participant.completed_at),
        )
        .select_from(Participant)
        .outerjoin(Condition, Participant.condition_id == Condition.id)
        .where(Participant.study_id == study.id)
        .group_by(Condition.name)
    )
    return {
        name or "": {
            "entered": entered,
            "previewed": None,
            "consented": consented,
            "started": started,
            "completed": completed,
        }
        for name, entered, consented, started, completed in session.execute(query)
    }


def flow_rows(
    session: Session, study: Study, screened: dict[str, dict[str, int]]
) -> list[dict[str, object]]:
    """One row per group and a total row (COLUMNS), from the analysis's flow ``screened``."""
    stages = stage_counts(session, study)
    rows: list[dict[str, object]] = []
    for c in study.conditions:
        if c.source == "none":
            continue
        counts = stages.get(c.name, {})
        after = screened.get(c.name, {"answered": 0, "analysed": 0, **dict.fromkeys(RULES, 0)})
        rows.append(
            {
                "group": c.name,
                "entered": None,
                "previewed": None,
                "consented": None,
                "started": counts.get("started", 0),
                "completed": counts.get("completed", 0),
                "answered": after["answered"],
                **{f"excluded_{rule}": after[rule] for rule in RULES},
                "analysed": after["analysed"],
            }
        )
    total: dict[str, object] = {"group": TOTAL, "previewed": None}
    for stage in ("entered", "consented"):
        total[stage] = sum(s[stage] or 0 for s in stages.values())
    for column in COLUMNS[4:]:
        total[column] = sum(int(row[column] or 0) for row in rows)  # type: ignore[call-overload]
    return [*rows, total]


def study_flow(
    session: Session, study: Study, rules: Rules, include_partial: bool = False
) -> list[dict[str, object]]:
    """The flow of a token or game study under ``rules`` (no test is computed)."""
    return flow_rows(session, study, screen_study(session, study, rules, include_partial)[1])


def flow_csv(session: Session, study: Study, rules: Rules, include_partial: bool = False) -> str:
    """flow.csv: COLUMNS, one row per group and the total."""
    return export.to_csv(iter(study_flow(session, study, rules, include_partial)), COLUMNS)
