"""The participant flow of a hand-made token study with each kind of exclusion, on SQLite
and PostgreSQL: one participant declines, one consents and leaves, one quits mid-way, a
pilot run, a worker who enters twice (from two platforms), one who fails the attention
check and one whose every answer took an hour (the time rule). The page, the API,
flow.csv and `protocomm analyze` on the export all count them alike."""

from __future__ import annotations

import csv
import io
import json
from datetime import timedelta
from html import unescape
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update
from sqlalchemy.orm import Session
from study_helpers import ADMIN_TOKEN, answer_token_trial, consent_and_start, create_study, enter

from agents import cli
from app.models import Participant, Trial

TRIALS = 3  # and one attention check


def finish(client: TestClient, slug: str, **ids: str) -> None:
    page = enter(client, slug, **ids)
    consent_and_start(client, page)
    for _ in range(TRIALS + 1):
        answer_token_trial(client, page, pick=0)


def hand_made_study(client: TestClient, admin: dict[str, str]) -> dict:
    study = create_study(
        client,
        admin,
        trials_per_participant=TRIALS,
        attention_checks=1,
        conditions=[{"name": "BERT", "baseline": True}, {"name": "BERT2", "baseline": True}],
        exclude_failed_checks="yes",
        # 3 hour-long answers among 15: each lies 2 SD out, beyond 1.5 SD (3 SD needs more).
        time_filter_sds=1.5,
    )
    slug = study["slug"]
    declines = enter(client, slug, participant="declines")
    assert client.post(f"{declines}/consent", data={"agree": "no"}).status_code == 200
    consents = enter(client, slug, participant="consents")
    assert client.post(f"{consents}/consent", data={"agree": "yes"}).status_code == 200
    quits = enter(client, slug, participant="quits")
    consent_and_start(client, quits)
    answer_token_trial(client, quits)
    for worker in ("a", "b", "c", "checkfail", "dup", "slow"):
        finish(client, slug, participant=worker)
    finish(client, slug, PROLIFIC_PID="dup", STUDY_ID="s", SESSION_ID="x")  # a later run
    client.post("/admin/login", data={"token": ADMIN_TOKEN})
    pilot = client.post(f"/admin/studies/{study['id']}/pilot", data={"participants": "1"})
    assert pilot.status_code == 200, pilot.text
    with Session(client.app.state.engine) as session:  # type: ignore[attr-defined]
        ids = {p.worker_key: p.id for p in session.scalars(select(Participant))}
        # Everyone passes the check but checkfail, whose check answer is wrong.
        session.execute(update(Trial).where(Trial.attention).values(correct=True))
        session.execute(
            update(Trial)
            .where(Trial.attention, Trial.participant_id == ids["direct:checkfail"])
            .values(correct=False)
        )
        for trial in session.scalars(
            select(Trial).where(Trial.participant_id == ids["direct:slow"])
        ):
            trial.shown_at = trial.submitted_at - timedelta(hours=1)
        session.commit()
    return study


def group_of(rows: list[dict[str, str]], worker: str, participant: str | None = None) -> str:
    return next(
        r["group"]
        for r in rows
        if r["worker_id"] == worker and participant in (None, r["participant_id"])
    )


def test_the_flow_counts_each_exclusion(
    client: TestClient, admin: dict[str, str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    study = hand_made_study(client, admin)
    api = f"/api/v1/studies/{study['id']}"
    text = client.get(f"{api}/export/flow.csv", headers=admin).text
    flow = list(csv.DictReader(io.StringIO(text)))
    total = flow[-1]
    assert total == {
        "group": "all groups",
        "entered": "11",  # 10 people and the pilot
        "previewed": "",  # MTurk previews record nothing
        "consented": "10",
        "started": "9",
        "completed": "8",
        "answered": "8",
        "excluded_pilot": "1",
        "excluded_duplicate": "1",
        "excluded_failed_check": "1",
        "excluded_time": "1",
        "analysed": "4",
    }
    # Per group: each excluded participant counts in their own group.
    export = client.get(
        f"{api}/export/responses.csv", params={"include_pilot": True}, headers=admin
    ).text
    rows = list(csv.DictReader(io.StringIO(export)))
    dup_runs = sorted({int(r["participant_id"]) for r in rows if r["worker_id"] == "dup"})
    excluded = {
        "excluded_pilot": next(r["group"] for r in rows if r["pilot"] == "1"),
        "excluded_duplicate": group_of(rows, "dup", str(dup_runs[1])),
        "excluded_failed_check": group_of(rows, "checkfail"),
        "excluded_time": group_of(rows, "slow"),
    }
    by_group = {row["group"]: row for row in flow[:-1]}
    assert set(by_group) == {"BERT", "BERT2"}
    for column, group in excluded.items():
        assert by_group[group][column] == "1"
        other = "BERT2" if group == "BERT" else "BERT"
        assert by_group[other][column] == "0"
    for row in flow[:-1]:
        answered = int(row["answered"])
        assert answered == int(row["completed"])
        dropped = sum(int(row[c]) for c in row if c.startswith("excluded_"))
        assert int(row["analysed"]) == answered - dropped

    # The API's analysis: the same flow, and the same exclusions as the command's on the
    # export (pilots included in it, the study's rules given as flags).
    analysis = client.get(f"{api}/analysis", params={"baseline": "BERT"}, headers=admin).json()
    assert analysis.pop("participant_flow") == [
        {k: (None if v == "" else (v if k == "group" else int(v))) for k, v in row.items()}
        for row in flow
    ]
    exported = tmp_path / "responses.csv"
    exported.write_text(export)
    argv = ["analyze", str(exported), "--json", "--baseline", "BERT", "--drop-failed-checks"]
    assert cli.main([*argv, "--sd", "1.5"]) == 0
    assert json.loads(capsys.readouterr().out) == analysis
    assert analysis["kept"] == 4 * TRIALS
    assert analysis["pooled_clustered"]["test"].startswith("GEE")

    # The page shows the flow and the primary test in the command's words.
    page = unescape(client.get(f"/admin/studies/{study['id']}", params={"baseline": "BERT"}).text)
    assert '<table class="grid" id="flow">' in page
    assert '<td data-column="analysed">4</td>' in page
    assert cli.main(argv[:2] + argv[3:] + ["--sd", "1.5"]) == 0
    report = capsys.readouterr().out
    primary = [line.split("primary: ", 1)[1] for line in report.splitlines() if "primary: " in line]
    assert primary and all(line in page for line in primary)
    assert "paper's test (treats answers as independent)" in page
