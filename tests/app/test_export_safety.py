"""Exports are safe to open in a spreadsheet: no cell can start a formula."""

from __future__ import annotations

import csv
import io

from hypothesis import given
from hypothesis import strategies as st

from app.services.export import FORMULA_START, safe_cell, to_csv


@given(st.text(max_size=40))
def test_no_text_cell_starts_a_formula(text: str) -> None:
    cell = safe_cell(text)
    assert isinstance(cell, str)
    assert not cell.startswith(FORMULA_START)
    assert cell.removeprefix("'") == text or cell == text


def test_csv_round_trip_keeps_text_and_numbers() -> None:
    rows = [{"a": "=1+1", "b": 3, "c": None, "d": True, "e": "-5"}]
    parsed = next(csv.DictReader(io.StringIO(to_csv(iter(rows), ("a", "b", "c", "d", "e")))))
    assert parsed == {"a": "'=1+1", "b": "3", "c": "", "d": "1", "e": "'-5"}


def test_hostile_platform_ids_are_exported_neutralized(client, admin) -> None:  # type: ignore[no-untyped-def]
    from study_helpers import answer_token_trial, consent_and_start, create_study, enter

    study = create_study(client, admin, completion_code=None, trials_per_participant=1)
    ids = {"workerId": '=HYPERLINK("https://evil.example")', "assignmentId": "+1", "hitId": "@S"}
    page = enter(client, study["slug"], **ids)
    consent_and_start(client, page)
    answer_token_trial(client, page)
    export = client.get(f"/api/v1/studies/{study['id']}/export/responses.csv", headers=admin)
    (row,) = csv.DictReader(io.StringIO(export.text))
    assert row["worker_id"] == "'" + ids["workerId"]
    assert (row["assignment_id"], row["hit_id"]) == ("'+1", "'@S")
    assert row["completed"] == "1" and not row["completion_code"].startswith(FORMULA_START)
