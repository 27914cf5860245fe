"""Crowdsourcing platforms end to end: framing, MTurk's external submit, Prolific's redirect,
per-participant completion codes, exports for approving work, paused and closed studies."""

from __future__ import annotations

import csv
import html
import io
import json
import re
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from service_fixtures import make_settings
from sqlalchemy import func, select
from study_helpers import (
    ADMIN_TOKEN,
    answer_caption_trial,
    answer_token_trial,
    consent_and_start,
    create_study,
    enter,
)

from app import cli
from app.config import Settings
from app.main import create_app
from app.models import Participant, Study, Trial
from app.services import completion

SANDBOX = "https://workersandbox.mturk.com"
MTURK_FRAMERS = "frame-ancestors 'self' https://worker.mturk.com https://workersandbox.mturk.com"
PROLIFIC_DONE = "https://app.prolific.com/submissions/complete?cc=C1ABCDEF"
HIDDEN = re.compile(r'<input type="hidden" name="(\w+)" value="([^"]*)">')


def per_participant(client: TestClient, admin: dict[str, str], **spec: object) -> dict:
    """A study with the default code scheme: each finisher gets their own code."""
    return create_study(client, admin, completion_code=None, **spec)


def finish(client: TestClient, page: str, trials: int) -> str:
    """Consent, start, answer every trial; returns the done page."""
    consent_and_start(client, page)
    for _ in range(trials):
        answer_token_trial(client, page)
    done = client.get(page)
    assert done.status_code == 200 and "Thank you!" in done.text, done.text
    return done.text


def code_on(page: str) -> str:
    found = re.search(r'id="completion-code"[^>]*>([^<]+)<', page)
    assert found, page
    return found.group(1)


def export(client: TestClient, admin: dict[str, str], study: dict, what: str, **params) -> list:
    url = f"/api/v1/studies/{study['id']}/export/{what}.csv"
    response = client.get(url, params=params, headers=admin)
    assert response.status_code == 200, response.text
    return list(csv.DictReader(io.StringIO(response.text)))


def participants_of(client: TestClient, study: dict) -> list[Participant]:
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        query = select(Participant).where(Participant.study_id == study["id"])
        return list(session.scalars(query.order_by(Participant.id)))


def answers_of(client: TestClient, study: dict) -> int:
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        query = (
            select(func.count())
            .select_from(Trial)
            .join(Participant)
            .where(Participant.study_id == study["id"], Trial.submitted_at.is_not(None))
        )
        return int(session.scalar(query) or 0)


# --- framing ----------------------------------------------------------------------------


def test_participant_pages_may_be_framed_by_mturk_and_nothing_else_may(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(client, admin, trials_per_participant=1)
    slug = study["slug"]
    entry = client.get(f"/s/{slug}", params={"workerId": "W1"}, follow_redirects=False)
    page = entry.headers["location"]
    preview = client.get(f"/s/{slug}", params={"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE"})
    framable = [entry, client.get(page), preview, client.get("/static/study.js")]
    framable.append(client.post(f"{page}/consent", data={"agree": "yes"}))
    framable.append(client.get("/p/no-such-token"))  # an error inside the HIT's frame
    for response in framable:
        assert response.headers.get_list("content-security-policy") == [MTURK_FRAMERS]
        assert "x-frame-options" not in response.headers, response.url
    never = [client.get("/admin/login"), client.get("/"), client.get("/health")]
    never += [client.get("/api/v1/studies", headers=admin), client.get("/docs")]
    never.append(client.get(f"/admin/studies/{study['id']}", headers=admin))
    for response in never:
        # Pages may send a policy of their own (the API docs do); framing is refused apart.
        assert "frame-ancestors 'none'" in response.headers.get_list("content-security-policy")
        assert response.headers["x-frame-options"] == "DENY", response.url


def test_who_may_frame_is_a_setting(installed, database_url, embedder) -> None:  # type: ignore[no-untyped-def]
    settings = make_settings(installed, database_url, frame_ancestors=["https://lab.example.org"])
    app = create_app(settings)
    with TestClient(app) as client:
        response = client.get("/s/nothing-here")
    app.state.engine.dispose()
    assert response.status_code == 404
    assert response.headers["content-security-policy"] == "frame-ancestors https://lab.example.org"


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("frame_ancestors", ["https://a.example; script-src *"]),
        ("frame_ancestors", ["*.example.org 'unsafe-inline'"]),
        ("frame_ancestors", []),
        ("extra_turk_submit_origins", ["http://localhost:81/mturk"]),
        ("extra_turk_submit_origins", ["javascript:alert(1)"]),
    ],
)
def test_framing_and_submit_settings_refuse_what_is_not_an_origin(name: str, value: list) -> None:
    with pytest.raises(ValidationError, match="PROTOCOMM_"):
        Settings(**{name: value})  # type: ignore[arg-type]


# --- MTurk ------------------------------------------------------------------------------


def test_mturk_run_submits_the_assignment_back_with_its_code(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = per_participant(client, admin, trials_per_participant=2)
    ids = {"workerId": "AWORKER1", "assignmentId": "ASSIGN1", "hitId": "HIT1"}
    page = enter(client, study["slug"], **ids, turkSubmitTo=SANDBOX + "/")
    done = finish(client, page, 2)
    form = re.search(r'<form id="mturk-submit" method="post" action="([^"]+)">', done)
    assert form and form.group(1) == f"{SANDBOX}/mturk/externalSubmit"
    fields = dict(HIDDEN.findall(done))
    code = code_on(done)
    assert fields == {"assignmentId": "ASSIGN1", "completion_code": code}
    assert 'id="submit-hit"' in done and "http-equiv" not in done  # a button, no redirect
    (row, *_) = export(client, admin, study, "responses")
    assert row["platform"] == "mturk" and row["worker_id"] == "AWORKER1"
    assert (row["assignment_id"], row["hit_id"]) == ("ASSIGN1", "HIT1")
    assert (row["completed"], row["completion_code"]) == ("1", code)
    (stored,) = participants_of(client, study)
    assert stored.turk_submit_to == SANDBOX


def test_live_mturk_and_a_returned_then_retaken_assignment(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = per_participant(client, admin, trials_per_participant=1)
    live = "https://www.mturk.com"
    first = enter(client, study["slug"], workerId="W9", assignmentId="OLD", turkSubmitTo=live)
    consent_and_start(client, first)
    again = enter(client, study["slug"], workerId="W9", assignmentId="NEW", turkSubmitTo=live)
    assert again == first  # the same run, now for the assignment the worker holds
    answer_token_trial(client, again)
    done = client.get(again).text
    assert f'action="{live}/mturk/externalSubmit"' in done
    assert dict(HIDDEN.findall(done))["assignmentId"] == "NEW"


@pytest.mark.parametrize(
    "submit_to",
    [
        "https://evil.example",
        "https://www.mturk.com.evil.example",
        "https://www.mturk.com@evil.example",
        "https://www.mturk.com/mturk/externalSubmit",
        "http://www.mturk.com",
        "javascript:alert(1)",
        "https://workersandbox.mturk.com/?next=https://evil.example",
    ],
)
def test_a_foreign_turk_submit_to_is_refused_and_stores_nothing(
    client: TestClient, admin: dict[str, str], submit_to: str
) -> None:
    study = create_study(client, admin, trials_per_participant=1)
    for params in (
        {"workerId": "W1", "assignmentId": "A1", "hitId": "H1", "turkSubmitTo": submit_to},
        {"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE", "turkSubmitTo": submit_to},
    ):
        response = client.get(f"/s/{study['slug']}", params=params, follow_redirects=False)
        assert response.status_code == 422, response.text
        assert "turkSubmitTo must be MTurk's submit host" in html.unescape(response.text)
        assert "Traceback" not in response.text
    assert participants_of(client, study) == []


def test_extra_submit_origins_admit_a_stand_in(installed, database_url, embedder) -> None:  # type: ignore[no-untyped-def]
    stand_in = "http://localhost:8199"
    app = create_app(
        make_settings(installed, database_url, extra_turk_submit_origins=[stand_in.upper()])
    )
    app.state.resources._embedder = embedder
    admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    with TestClient(app) as client:
        study = per_participant(client, admin, trials_per_participant=1)
        page = enter(client, study["slug"], workerId="W", assignmentId="A", turkSubmitTo=stand_in)
        done = finish(client, page, 1)
        refused = client.get(
            f"/s/{study['slug']}",
            params={"workerId": "X", "assignmentId": "B", "turkSubmitTo": "http://localhost:8200"},
        )
    app.state.engine.dispose()
    assert f'action="{stand_in}/mturk/externalSubmit"' in done
    assert refused.status_code == 422


def test_mturk_preview_with_submit_host_records_nothing(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(client, admin)
    params = {"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE", "hitId": "H", "turkSubmitTo": SANDBOX}
    response = client.get(f"/s/{study['slug']}", params=params)
    assert response.status_code == 200 and "Preview" in response.text
    with_worker = client.get(f"/s/{study['slug']}", params={**params, "workerId": "PEEK"})
    assert with_worker.status_code == 200 and "Preview" in with_worker.text
    assert participants_of(client, study) == []


def test_hashed_ids_keep_mturk_task_ids_for_the_submit(installed, database_url, embedder) -> None:  # type: ignore[no-untyped-def]
    app = create_app(make_settings(installed, database_url, hash_worker_ids=True))
    app.state.resources._embedder = embedder
    admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    with TestClient(app) as client:
        study = per_participant(client, admin, trials_per_participant=1)
        ids = {"workerId": "RAWWORKER", "assignmentId": "RAWASSIGN", "hitId": "RAWHIT"}
        done = finish(client, enter(client, study["slug"], **ids, turkSubmitTo=SANDBOX), 1)
        prolific = {"PROLIFIC_PID": "RAWPID", "STUDY_ID": "RAWSTUDY", "SESSION_ID": "RAWSESSION"}
        finish(client, enter(client, study["slug"], **prolific), 1)
        text = client.get(f"/api/v1/studies/{study['id']}/export/responses.csv", headers=admin)
    app.state.engine.dispose()
    assert dict(HIDDEN.findall(done))["assignmentId"] == "RAWASSIGN"
    assert "RAWWORKER" not in text.text and "RAWPID" not in text.text
    assert "RAWSESSION" not in text.text
    mturk, prolific_row = csv.DictReader(io.StringIO(text.text))
    assert (mturk["assignment_id"], mturk["hit_id"]) == ("RAWASSIGN", "RAWHIT")
    assert mturk["completion_code"] == code_on(done)
    assert len(prolific_row["worker_id"]) == len(prolific_row["assignment_id"]) == 32


# --- Prolific ---------------------------------------------------------------------------


def test_prolific_completes_by_redirect(client: TestClient, admin: dict[str, str]) -> None:
    study = per_participant(client, admin, trials_per_participant=1, redirect_url=PROLIFIC_DONE)
    ids = {"PROLIFIC_PID": "5f0c0ffee", "STUDY_ID": "S1", "SESSION_ID": "SESS1"}
    done = finish(client, enter(client, study["slug"], **ids), 1)
    escaped = html.escape(PROLIFIC_DONE)
    assert f'<meta http-equiv="refresh" content="4;url={escaped}">' in done
    assert f'id="continue" href="{escaped}"' in done
    assert "mturk-submit" not in done
    (row,) = export(client, admin, study, "responses")
    assert (row["platform"], row["assignment_id"], row["hit_id"]) == ("prolific", "SESS1", "S1")
    assert row["completion_code"] == code_on(done)


def test_an_mturk_worker_is_not_sent_to_the_prolific_redirect(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = per_participant(client, admin, trials_per_participant=1, redirect_url=PROLIFIC_DONE)
    page = enter(client, study["slug"], workerId="W", assignmentId="A", turkSubmitTo=SANDBOX)
    done = finish(client, page, 1)
    assert "mturk-submit" in done and "prolific" not in done


# --- completion codes -------------------------------------------------------------------


def test_every_participant_gets_their_own_verifiable_code(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = per_participant(client, admin, trials_per_participant=1)
    codes = {}
    for worker in ("alice", "bob", "carol"):
        codes[worker] = code_on(finish(client, enter(client, study["slug"], participant=worker), 1))
    assert len(set(codes.values())) == 3
    assert all(re.fullmatch(r"[A-Z2-7]{4}-[A-Z2-7]{4}-[A-Z2-7]{4}", c) for c in codes.values())
    again = client.get(enter(client, study["slug"], participant="alice")).text
    assert code_on(again) == codes["alice"]  # a reload shows the same code
    rows = export(client, admin, study, "responses")
    assert {r["worker_id"]: r["completion_code"] for r in rows} == codes
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        key = completion.code_key(session)
        stored = session.get(Study, study["id"])
        alice, bob = session.scalars(select(Participant).order_by(Participant.id)).all()[:2]
        assert completion.verify(key, stored, alice, codes["alice"].lower().replace("-", " - "))
        assert not completion.verify(key, stored, bob, codes["alice"])
        assert not completion.verify(key, stored, alice, "")


def test_codes_depend_on_the_deployment_key_study_and_worker() -> None:
    key, other_key = b"k" * 32, b"o" * 32
    code = completion.participant_code(key, 1, "mturk:W1")
    assert code == completion.participant_code(key, 1, "mturk:W1")
    others = {
        completion.participant_code(other_key, 1, "mturk:W1"),
        completion.participant_code(key, 2, "mturk:W1"),
        completion.participant_code(key, 1, "mturk:W2"),
        completion.participant_code(key, 1, "prolific:W1"),
    }
    assert code not in others and len(others) == 4


def test_a_fixed_code_is_shown_to_everyone(client: TestClient, admin: dict[str, str]) -> None:
    study = create_study(
        client, admin, trials_per_participant=1, completion_codes="fixed", completion_code="ALL-1"
    )
    assert study["config"]["completion_codes"] == "fixed"
    for worker in ("x", "y"):
        assert code_on(finish(client, enter(client, study["slug"], participant=worker), 1)) == (
            "ALL-1"
        )
    assert {r["completion_code"] for r in export(client, admin, study, "responses")} == {"ALL-1"}


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ({"completion_codes": "fixed"}, "needs the completion_code"),
        ({"completion_codes": "fixed", "completion_code": ""}, "needs the completion_code"),
        (
            {"completion_codes": "per-participant", "completion_code": "C"},
            "leave it empty for per-participant codes",
        ),
        ({"completion_codes": "everyone"}, "per-participant"),
    ],
)
def test_code_scheme_is_validated(
    client: TestClient, admin: dict[str, str], spec: dict, message: str
) -> None:
    body = {"name": "S", "kind": "token", "conditions": [{"name": "B", "baseline": True}], **spec}
    response = client.post("/api/v1/studies", json=body, headers=admin)
    assert response.status_code == 422 and message in response.text, response.text
    assert client.get("/api/v1/studies", headers=admin).json() == []


def test_a_study_needs_no_code_or_redirect(client: TestClient, admin: dict[str, str]) -> None:
    body = {"name": "S", "kind": "token", "conditions": [{"name": "B", "baseline": True}]}
    response = client.post("/api/v1/studies", json=body, headers=admin)
    assert response.status_code == 201, response.text
    assert response.json()["config"]["completion_codes"] == "per-participant"
    named = {**body, "completion_code": "OLD-STYLE"}  # one code named: everyone's, as before
    assert client.post("/api/v1/studies", json=named, headers=admin).json()["config"][
        "completion_codes"
    ] == ("fixed")


def test_studies_made_before_the_scheme_keep_their_one_code() -> None:
    old = Study(completion_code="HS-1", config={"split": "test"})
    assert completion.scheme(old) == "fixed"
    assert completion.scheme(Study(completion_code=None, config={})) == "per-participant"


# --- exports and analysis ---------------------------------------------------------------


def test_exports_hold_completed_participants_unless_partial_runs_are_asked_for(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = per_participant(
        client,
        admin,
        trials_per_participant=2,
        conditions=[{"name": "BERT", "baseline": True}, {"name": "BERT2", "baseline": True}],
    )
    finished = []
    for worker in ("f1", "f2", "f3", "f4"):
        finished.append(
            code_on(finish(client, enter(client, study["slug"], participant=worker), 2))
        )
    partial = enter(client, study["slug"], participant="quitter")
    consent_and_start(client, partial)
    answer_token_trial(client, partial)
    rows = export(client, admin, study, "responses")
    assert {r["worker_id"] for r in rows} == {"f1", "f2", "f3", "f4"}
    assert {r["completed"] for r in rows} == {"1"}
    assert {r["completion_code"] for r in rows} == set(finished)
    every = export(client, admin, study, "responses", include_partial="true")
    quitter = [r for r in every if r["worker_id"] == "quitter"]
    assert len(quitter) == 1 and quitter[0]["completed"] == "0"
    assert quitter[0]["completion_code"] == ""  # no code for unfinished work
    for key in ("platform", "assignment_id", "hit_id", "completed", "completion_code"):
        assert key in rows[0]

    url = f"/api/v1/studies/{study['id']}/analysis"
    params = {"baseline": "BERT", "time_filter": "false"}
    default = client.get(url, params=params, headers=admin).json()
    widened = client.get(url, params={**params, "include_partial": "true"}, headers=admin).json()
    assert sum(g["samples"] for g in default["groups"].values()) == 8
    assert sum(g["unique_workers"] for g in default["groups"].values()) == 4
    assert sum(g["samples"] for g in widened["groups"].values()) == 9


def test_caption_exports_carry_platform_ids_and_codes(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = per_participant(client, admin, kind="caption", conditions=[], trials_per_participant=1)
    page = enter(client, study["slug"], workerId="CW", assignmentId="CA", hitId="CH")
    consent_and_start(client, page)
    answer_caption_trial(client, page, ["fluffy", "small", "pet"])
    code = code_on(client.get(page).text)
    unfinished = enter(client, study["slug"], participant="later")
    consent_and_start(client, unfinished)
    (row,) = export(client, admin, study, "captions")
    assert (row["platform"], row["assignment_id"], row["hit_id"]) == ("mturk", "CA", "CH")
    assert (row["completed"], row["completion_code"]) == ("1", code)


def test_protocomm_analyze_reads_the_new_export(
    client: TestClient, admin: dict[str, str], tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    study = per_participant(
        client,
        admin,
        trials_per_participant=2,
        conditions=[{"name": "BERT", "baseline": True}, {"name": "Other", "baseline": True}],
    )
    for worker in ("a", "b", "c", "d"):
        finish(client, enter(client, study["slug"], workerId=worker, assignmentId=f"A-{worker}"), 2)
    response = client.get(f"/api/v1/studies/{study['id']}/export/responses.csv", headers=admin)
    path = tmp_path / "responses.csv"
    path.write_text(response.text)
    assert cli.main(["analyze", str(path), "--baseline", "BERT", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert sum(g["samples"] for g in printed["groups"].values()) == 8


# --- paused and closed studies ----------------------------------------------------------


def set_status(client: TestClient, admin: dict[str, str], study: dict, status: str) -> None:
    url = f"/api/v1/studies/{study['id']}/status"
    assert client.post(url, json={"status": status}, headers=admin).status_code == 200


def test_a_paused_study_lets_started_participants_finish(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = per_participant(client, admin, trials_per_participant=2)
    entered = enter(client, study["slug"], participant="entered")
    started = enter(client, study["slug"], participant="started")
    consent_and_start(client, started)
    set_status(client, admin, study, "paused")
    refused = client.get(f"/s/{study['slug']}", params={"participant": "new"})
    assert refused.status_code == 409 and "paused" in refused.text
    assert code_on(finish(client, entered, 2))
    for _ in range(2):
        answer_token_trial(client, started)
    assert "Thank you!" in client.get(started).text
    assert len(participants_of(client, study)) == 2


def test_a_closed_study_refuses_every_answer_and_stores_nothing(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = per_participant(client, admin, trials_per_participant=2)
    at_consent = enter(client, study["slug"], participant="c")
    at_instructions = enter(client, study["slug"], participant="i")
    client.post(f"{at_instructions}/consent", data={"agree": "yes"})
    in_task = enter(client, study["slug"], participant="t")
    consent_and_start(client, in_task)
    trial_page = client.get(in_task).text
    action = re.search(r'action="(/p/[^"]+/trial/[^"]+)"', trial_page).group(1)  # type: ignore[union-attr]
    key = re.search(r'name="choice" value="([^"]+)"', trial_page).group(1)  # type: ignore[union-attr]
    finished = enter(client, study["slug"], participant="d")
    done = finish(client, finished, 2)
    states = {p.worker_key: p.state for p in participants_of(client, study)}
    answered = answers_of(client, study)
    set_status(client, admin, study, "closed")

    posts = [
        client.post(f"{at_consent}/consent", data={"agree": "yes"}),
        client.post(f"{at_consent}/consent", data={"agree": "no"}),
        client.post(f"{at_instructions}/start"),
        client.post(action, data={"choice": key}),
        client.post(action, data={"choice": key}, headers={"X-Next-Page": "inline"}),
    ]
    for response in posts:
        assert response.status_code == 409, response.text
        assert "this study is closed" in response.text and "Traceback" not in response.text
    for page in (at_consent, at_instructions, in_task):
        shown = client.get(page)
        assert shown.status_code == 409 and "This study is closed" in shown.text
        assert "<form" not in shown.text
    assert {p.worker_key: p.state for p in participants_of(client, study)} == states
    assert answers_of(client, study) == answered
    new = client.get(f"/s/{study['slug']}", params={"participant": "late"})
    assert new.status_code == 409 and "closed" in new.text
    assert len(participants_of(client, study)) == 4
    # Who finished before the close still sees their code (to claim their payment), also
    # through the entry link; who had not finished is told the study is closed.
    assert code_on(client.get(finished).text) == code_on(done)
    assert code_on(client.get(enter(client, study["slug"], participant="d")).text) == code_on(done)
    returning = client.get(f"/s/{study['slug']}", params={"participant": "t"})
    assert returning.status_code == 409 and "This study is closed" in returning.text
