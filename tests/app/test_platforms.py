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
from app.services.participation import completion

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
    # A code to copy first: a button back, no leaving by itself after 4 s.
    assert code_on(done) and "http-equiv" not in done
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


# --- re-entry ---------------------------------------------------------------------------
# A worker id is no secret: it resumes a run only from the run's browser (its cookie) or with
# the assignment the run was recorded for. Another TestClient is another browser.

LIVE = "https://www.mturk.com"
REFUSED = "Please continue where you started"


def another_browser(client: TestClient, base_url: str = "http://testserver") -> TestClient:
    return TestClient(client.app, base_url=base_url)


def refused(browser: TestClient, slug: str, secrets: tuple[str, ...], **params: str) -> None:
    """The entry is answered with the refusal page: no run, no code, no cookie, no token."""
    response = browser.get(f"/s/{slug}", params=params, follow_redirects=False)
    assert response.status_code == 409, response.text
    assert REFUSED in response.text and "contact the researcher" in response.text
    assert "location" not in response.headers and "set-cookie" not in response.headers
    assert "/p/" not in response.text and "completion-code" not in response.text
    for secret in secrets:
        assert secret not in response.text
    assert response.headers["cache-control"] == "no-store"


def recorded(client: TestClient, study: dict) -> list[tuple]:
    return [
        (p.worker_key, p.state, p.assignment_id, p.hit_id, p.turk_submit_to)
        for p in participants_of(client, study)
    ]


@pytest.mark.parametrize("state", ["finished", "started"])
def test_mturk_reentry_with_a_known_worker_id_shows_nothing_and_changes_nothing(
    client: TestClient, admin: dict[str, str], caplog: pytest.LogCaptureFixture, state: str
) -> None:
    study = per_participant(
        client, admin, trials_per_participant=2, researcher_contact="Dr Ada <ada@lab.example>"
    )
    slug = study["slug"]
    page = enter(client, slug, workerId="VICTIM", assignmentId="A1", hitId="H1", turkSubmitTo=LIVE)
    if state == "finished":
        code = code_on(finish(client, page, 2))
    else:  # one answer of two
        consent_and_start(client, page)
        answer_token_trial(client, page)
        code = completion.participant_code(
            completion.derive_key(client.app.state.secrets.completion_key),  # type: ignore[attr-defined]
            study["id"],
            "mturk:VICTIM",
        )
    before = recorded(client, study)
    rows = export(client, admin, study, "responses", include_partial="true")
    token = page.removeprefix("/p/")
    attacker = another_browser(client)
    attempts = [
        {"assignmentId": "OTHER", "hitId": "H2", "turkSubmitTo": LIVE},
        {"assignmentId": "OTHER", "hitId": "H1", "turkSubmitTo": SANDBOX},
        {"assignmentId": "OTHER"},
        {"hitId": "H1", "turkSubmitTo": LIVE},
        {},
    ]
    with caplog.at_level("WARNING", logger="app.services.participation.entry"):
        for params in attempts:
            refused(attacker, slug, (code, token), workerId="VICTIM", **params)
    assert caplog.text.count("refused a re-entry") == len(attempts)
    page_shown = attacker.get(f"/s/{slug}", params={"workerId": "VICTIM"})
    assert 'id="researcher-contact"' in page_shown.text and "ada@lab.example" in page_shown.text
    assert recorded(client, study) == before
    assert export(client, admin, study, "responses", include_partial="true") == rows
    assert rows[0]["assignment_id"] == "A1" and rows[0]["hit_id"] == "H1"
    # Nor once the study is closed: the refusal, not the finished run's code.
    set_status(client, admin, study, "closed")
    refused(attacker, slug, (code, token), workerId="VICTIM", assignmentId="OTHER")
    assert recorded(client, study) == before


def test_mturk_worker_returns_in_their_browser_or_with_their_assignment(
    client: TestClient, admin: dict[str, str], caplog: pytest.LogCaptureFixture
) -> None:
    study = per_participant(client, admin, trials_per_participant=1)
    slug = study["slug"]
    page = enter(client, slug, workerId="W", assignmentId="A1", hitId="H1", turkSubmitTo=LIVE)
    done = finish(client, page, 1)
    # The same assignment opened in another browser (say, from the worker's MTurk dashboard
    # on a phone) continues the run; it changes nothing, not even the submit host.
    ids = {"workerId": "W", "assignmentId": "A1", "hitId": "H1"}
    assert enter(another_browser(client), slug, **ids, turkSubmitTo=SANDBOX) == page
    phone = another_browser(client)
    assert enter(phone, slug, **ids, turkSubmitTo=LIVE) == page
    assert code_on(phone.get(page).text) == code_on(done)
    assert recorded(client, study) == [("mturk:W", "done", "A1", "H1", LIVE)]
    # MTurk's return-and-accept in the run's browser: a new assignment, which the run is now
    # submitted to (and exported with).
    with caplog.at_level("INFO", logger="app.services.participation.entry"):
        again = enter(client, slug, workerId="W", assignmentId="A2", hitId="H2", turkSubmitTo=LIVE)
    assert again == page
    assert "now submits to assignment A2 (was A1)" in caplog.text
    assert dict(HIDDEN.findall(client.get(page).text))["assignmentId"] == "A2"
    assert recorded(client, study) == [("mturk:W", "done", "A2", "H2", LIVE)]
    (row,) = export(client, admin, study, "responses")
    assert (row["assignment_id"], row["hit_id"]) == ("A2", "H2")
    # The phone was admitted with A1 and holds the run's cookie too; the old assignment no
    # longer opens the run from a third browser.
    assert enter(phone, slug, workerId="W") == page
    refused(another_browser(client), slug, (code_on(done),), workerId="W", assignmentId="A1")


@pytest.mark.parametrize("hashed", [False, True])
def test_prolific_reentry_needs_the_session_or_the_browser(
    installed,
    database_url,
    embedder,
    hashed: bool,  # type: ignore[no-untyped-def]
) -> None:
    app = create_app(make_settings(installed, database_url, hash_worker_ids=hashed))
    app.state.resources._embedder = embedder
    admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    with TestClient(app) as client:
        study = per_participant(client, admin, trials_per_participant=1, redirect_url=PROLIFIC_DONE)
        slug = study["slug"]
        ids = {"PROLIFIC_PID": "PID1", "STUDY_ID": "ST1", "SESSION_ID": "SESS1"}
        page = enter(client, slug, **ids)
        code = code_on(finish(client, page, 1))
        before = recorded(client, study)
        rows = export(client, admin, study, "responses")
        attacker = another_browser(client)
        for params in ({"SESSION_ID": "SESS2", "STUDY_ID": "ST1"}, {"STUDY_ID": "ST1"}, {}):
            refused(attacker, slug, (code, page, PROLIFIC_DONE), PROLIFIC_PID="PID1", **params)
        assert recorded(client, study) == before
        assert export(client, admin, study, "responses") == rows
        # The same session (the participant opening the study again from Prolific) continues
        # from any browser; compared hashed when the ids are stored hashed.
        assert enter(another_browser(client), slug, **ids) == page
        assert enter(client, slug, PROLIFIC_PID="PID1") == page  # the run's own browser
        assert recorded(client, study) == before
    app.state.engine.dispose()
    (row,) = rows
    if hashed:
        assert "SESS1" not in {row["assignment_id"], row["worker_id"]}
    else:
        assert (row["worker_id"], row["assignment_id"], row["hit_id"]) == ("PID1", "SESS1", "ST1")


def test_a_direct_link_resumes_only_in_its_browser(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = per_participant(client, admin, trials_per_participant=2)
    slug = study["slug"]
    alice = enter(client, slug, participant="alice")
    consent_and_start(client, alice)
    answer_token_trial(client, alice)
    bob = enter(client, slug, participant="bob")  # the same lab computer, the next person
    refused(another_browser(client), slug, (alice,), participant="alice")
    assert enter(client, slug, participant="alice") == alice  # each run keeps its cookie
    assert enter(client, slug, participant="bob") == bob
    assert "Question 2 of 2" in client.get(alice).text
    assert [state for _, state, *_ in recorded(client, study)] == ["task", "consent"]


def test_run_cookies_are_kept_in_mturks_frame_on_https(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(client, admin, trials_per_participant=1)
    slug = study["slug"]
    framed = another_browser(client, "https://testserver")
    ids = {"workerId": "W", "assignmentId": "A1", "hitId": "H1", "turkSubmitTo": LIVE}
    entry = framed.get(f"/s/{slug}", params=ids, follow_redirects=False)
    assert entry.status_code == 303
    (cookie,) = entry.headers.get_list("set-cookie")
    name, *attributes = [part.strip() for part in cookie.split(";")]
    assert name.startswith("protocomm_run_")
    assert {a.lower() for a in attributes} == {
        "httponly",
        "max-age=2592000",
        f"path=/s/{slug}".lower(),
        "samesite=none",
        "secure",
        "partitioned",
    }
    # The cookie comes back to the entry link only: a new assignment in this browser is
    # MTurk's return-and-accept.
    page = entry.headers["location"]
    assert "protocomm_run_" not in framed.get(page).request.headers.get("cookie", "")
    again = {**ids, "assignmentId": "A2"}
    assert (
        framed.get(f"/s/{slug}", params=again, follow_redirects=False).headers["location"] == page
    )
    assert recorded(client, study)[0][2] == "A2"
    # On plain http (local use) browsers refuse SameSite=None without Secure: Lax.
    local = another_browser(client).get(
        f"/s/{slug}", params={"participant": "P"}, follow_redirects=False
    )
    attributes = {a.strip().lower() for a in local.headers["set-cookie"].split(";")[1:]}
    assert "samesite=lax" in attributes and not {"secure", "partitioned"} & attributes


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
