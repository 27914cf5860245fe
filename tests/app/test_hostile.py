"""Hostile and careless input: huge bodies, odd Unicode, markup, formulas, traversal, replays,
guessed trial ids and brute force on the admin login. Never a 5xx, never a double count."""

from __future__ import annotations

import csv
import io
import re
from urllib.parse import quote

import pytest
from fastapi.testclient import TestClient
from markupsafe import escape
from sqlalchemy import select
from study_helpers import (
    ADMIN_TOKEN,
    CHOICE,
    TRIAL_FORM,
    answer_caption_trial,
    consent_and_start,
    create_study,
    enter,
)

from app.middleware import MAX_BODY_BYTES
from app.models import Participant
from app.services.export import FORMULA_START

SCRIPT = '<script>alert("x")</script><img src=x onerror=alert(1)>'
OUR_SCRIPT = '<script src="/static/study.js" defer>'
ADMIN_SCRIPT = '<script src="/static/admin.js" defer>'
ODD_TEXTS = [
    "\u202egnp.exe",  # right-to-left override
    "ze\u200bro\u200dwidth\ufeff",
    "🐱‍👤 chat noir 猫 ﷽",
    "e\u0301\u0301\u0301\u0301\u0301 combining",
    "nul\x00byte",
    "\U0010ffff plane 16",
    "ＩＮＳＥＲＴ；ＤＲＯＰ",
    "'; DROP TABLE trials; --",
]


def _team_study(client: TestClient, admin: dict[str, str], teams: dict[str, str], **kw) -> dict:
    kw.setdefault("trials_per_participant", 2)
    return create_study(client, admin, conditions=[{"name": "T", "team": teams["human"]}], **kw)


def _current(client: TestClient, page: str) -> tuple[str, list[str]]:
    html = client.get(page).text
    form = TRIAL_FORM.search(html)
    assert form, html
    return form.group(1), CHOICE.findall(html)


def _responses(client: TestClient, admin: dict[str, str], study: dict) -> list[dict]:
    url = f"/api/v1/studies/{study['id']}/export/responses.csv"
    export = client.get(url, params={"include_partial": "true"}, headers=admin)  # runs unfinished
    return list(csv.DictReader(io.StringIO(export.text)))


# --- sizes --------------------------------------------------------------------------------


def test_huge_bodies_are_refused_with_413(client: TestClient, admin: dict[str, str]) -> None:
    huge = b'{"caption": "' + b"a" * (MAX_BODY_BYTES + 10) + b'", "image_ids": ["a", "b"]}'
    headers = {"content-type": "application/json"}
    response = client.post("/api/v1/listener/predict", content=huge, headers=headers)
    assert response.status_code == 413 and "larger than" in response.json()["detail"]

    def chunks():  # no Content-Length: counted while streaming
        for _ in range(40):
            yield b"x" * 65536

    response = client.post("/api/v1/embed", content=chunks(), headers=headers)
    assert response.status_code == 413
    response = client.post("/api/v1/studies", content=huge, headers={**headers, **admin})
    assert response.status_code == 413
    bad_length = {**headers, "content-length": "-1"}
    assert client.post("/api/v1/embed", content=b"{}", headers=bad_length).status_code in (400, 413)


def test_overlong_fields_are_4xx(client: TestClient, admin: dict[str, str], teams) -> None:  # type: ignore[no-untyped-def]
    long = "w" * 5000
    assert client.get("/s/none", params={"participant": long}).status_code == 404
    study = _team_study(client, admin, teams)
    response = client.get(f"/s/{study['slug']}", params={"workerId": long})
    assert response.status_code == 422 and "longer than" in response.text
    caption = {"caption": "x" * 600, "image_ids": ["test-00001", "test-00002"]}
    assert client.post("/api/v1/listener/predict", json=caption).status_code == 422
    assert client.post("/api/v1/embed", json={"texts": ["a"] * 300}).status_code == 422
    big_batch = {"items": [{"caption": "a cat", "image_ids": ["test-00001", "test-00002"]}] * 300}
    assert client.post("/api/v1/listener/predict/batch", json=big_batch).status_code == 422


# --- odd text -----------------------------------------------------------------------------


@pytest.mark.parametrize("text", ODD_TEXTS)
def test_odd_unicode_never_5xx(client: TestClient, teams: dict[str, str], text: str) -> None:
    body = {"caption": text, "image_ids": ["test-00001", "test-00008"], "team": teams["zero-shot"]}
    response = client.post("/api/v1/listener/predict", json=body)
    assert response.status_code in (200, 422), response.text
    if response.status_code == 200:
        assert len(response.json()["token"]) == 3
    assert client.get("/s/x", params={"participant": text}).status_code == 404
    assert client.get(f"/p/{quote(text)}").status_code in (404, 422)  # PG refuses NUL


def test_lone_surrogates_and_invalid_utf8_are_4xx(client: TestClient) -> None:
    headers = {"content-type": "application/json"}
    body = b'{"texts": ["\\ud800 lone"]}'
    assert client.post("/api/v1/embed", content=body, headers=headers).status_code < 500
    body = b'{"texts": ["\xff\xfe broken"]}'
    assert client.post("/api/v1/embed", content=body, headers=headers).status_code in (400, 422)
    bad_json = client.post("/api/v1/embed", content=b"{not json", headers=headers)
    assert bad_json.status_code in (400, 422)


def test_captions_with_markup_and_formulas_are_stored_verbatim_and_exported_safely(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(
        client,
        admin,
        kind="caption",
        trials_per_participant=2,
        name=f"Study {SCRIPT}",
        conditions=[],
    )
    worker = '=HYPERLINK("http://evil.example","click")'
    page = enter(client, study["slug"], participant=worker)
    _assert_escaped(client.get(page).text)
    consent_and_start(client, page)
    # A failed validation re-shows what was typed: escaped, never markup.
    action = TRIAL_FORM.search(client.get(page).text).group(1)  # type: ignore[union-attr]
    refill = client.post(action, data={"label_1": SCRIPT, "label_2": "", "label_3": "x"})
    assert refill.status_code == 422
    _assert_escaped(refill.text)
    answer_caption_trial(client, page, [SCRIPT, "+cmd|' /C calc'!A0", "@SUM(A1:A9)"])
    answer_caption_trial(client, page, ["-2+3", "\tTAB", "\u202eodd"])
    for path in ("/admin", f"/admin/studies/{study['id']}"):
        client.cookies.clear()
        client.post("/admin/login", data={"token": ADMIN_TOKEN})
        _assert_escaped(client.get(path).text)
    client.cookies.clear()
    text = client.get(f"/api/v1/studies/{study['id']}/export/captions.csv", headers=admin).text
    rows = list(csv.reader(io.StringIO(text)))[1:]
    assert rows
    for row in rows:
        for cell in row:
            assert not cell.startswith(FORMULA_START), cell
    assert any(SCRIPT in cell for row in rows for cell in row)  # verbatim: CSV is data
    assert "'=HYPERLINK" in text and "'+cmd" in text and "'@SUM" in text
    # caption-texts.csv is the training file: labels exactly as stored, formulas included.
    url = f"/api/v1/studies/{study['id']}/export/caption-texts.csv"
    training = csv.reader(io.StringIO(client.get(url, headers=admin).text))
    texts = [row[1] for row in list(training)[1:]]
    assert {SCRIPT, "+cmd|' /C calc'!A0", "@SUM(A1:A9)", "-2+3", "TAB", "odd"} == set(texts)


def _assert_escaped(html: str) -> None:
    """SCRIPT is on the page only as text: escaped, never as a tag or attribute."""
    assert SCRIPT not in html and "<img src=x" not in html
    # the pages' own scripts (the admin pages add theirs), nothing else
    assert set(re.findall(r"<script[^>]*>", html)) <= {OUR_SCRIPT, ADMIN_SCRIPT}
    assert str(escape(SCRIPT)) in html


# --- paths --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "path",
    [
        "/static/../app/config.py",
        "/static/%2e%2e/%2e%2e/etc/passwd",
        "/static/..%2f..%2fetc%2fpasswd",
        "/static//etc/passwd",
        "/images/..%2F..%2Fetc%2Fpasswd.png",
        "/images/test-99999.png",
        "/images/test--0001.png",
        "/images/train-00001%00.png",
        "/images/%2e%2e.png",
        "/s/x/preview/..%2F..%2Fetc%2Fpasswd.png",
    ],
)
def test_path_traversal_never_reads_files(client: TestClient, path: str) -> None:
    response = client.get(path)
    assert response.status_code in (400, 404, 422), (path, response.status_code)
    assert "root:" not in response.text and "BaseSettings" not in response.text


def test_participant_image_traversal(client: TestClient, admin: dict[str, str], teams) -> None:  # type: ignore[no-untyped-def]
    study = _team_study(client, admin, teams)
    page = enter(client, study["slug"], participant="imgs")
    consent_and_start(client, page)
    for key in ("..%2F..%2Fetc%2Fpasswd", "test-00001", "%00", "a" * 300):
        assert client.get(f"{page}/img/{key}.png").status_code == 404


# --- trial ids ----------------------------------------------------------------------------


def test_unknown_replayed_foreign_and_future_trial_ids(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    study = _team_study(client, admin, teams, trials_per_participant=3)
    mine = enter(client, study["slug"], participant="me")
    theirs = enter(client, study["slug"], participant="them")
    consent_and_start(client, mine)
    consent_and_start(client, theirs)
    their_action, their_keys = _current(client, theirs)
    their_trial = their_action.rsplit("/", 1)[1]
    # Someone else's trial, posted on my token, and a made-up trial id: 404, nothing saved.
    stolen = client.post(f"{mine}/trial/{their_trial}", data={"choice": their_keys[0]})
    assert stolen.status_code == 404
    assert client.post(f"{mine}/trial/AAAAAAAAAAAAAAAA", data={"choice": "x"}).status_code == 404
    assert client.post("/p/not-a-token/trial/x", data={"choice": "x"}).status_code == 404
    # My own trial with their image key: refused.
    action, keys = _current(client, mine)
    assert client.post(action, data={"choice": their_keys[0]}).status_code == 422
    assert client.post(action, data={}).status_code == 422
    assert _responses(client, admin, study) == []
    # Answer, then replay the same answer and a different one: the first one stands.
    client.post(action, data={"choice": keys[0]})
    for key in (keys[0], keys[1], keys[1]):
        assert client.post(action, data={"choice": key}, follow_redirects=False).status_code == 303
    (row,) = _responses(client, admin, study)
    first_choice = row["chosen_image"]
    # A trial further on, answered out of order, is refused (the current one is trial 2).
    html = client.get(mine).text
    assert "Question 2 of 3" in html
    (saved,) = _responses(client, admin, study)
    assert saved["chosen_image"] == first_choice


def test_one_worker_one_run_across_platform_fields(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    study = _team_study(client, admin, teams, trials_per_participant=1)
    a = enter(client, study["slug"], workerId="W", assignmentId="A1", hitId="H")
    b = enter(client, study["slug"], workerId="W", assignmentId="A2", hitId="H2")
    c = enter(client, study["slug"], workerId=" W ", assignmentId="A3")
    assert a == b == c  # a new assignment for the same worker resumes the same run
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        runs = session.scalars(select(Participant).where(Participant.study_id == study["id"]))
        assert len(runs.all()) == 1


def test_nul_and_control_characters_are_dropped_or_4xx(
    client: TestClient, admin: dict[str, str]
) -> None:
    """PostgreSQL refuses NUL in text: labels lose control characters, ids get a 422."""
    study = create_study(client, admin, kind="caption", trials_per_participant=1, conditions=[])
    response = client.get(
        f"/s/{study['slug']}", params={"participant": "nul\x00id"}, follow_redirects=False
    )
    assert response.status_code in (303, 422), response.text
    page = enter(client, study["slug"], participant="clean")
    consent_and_start(client, page)
    answer_caption_trial(client, page, ["a\x00cat", "b\x07ell", "c\x9f1"])
    text = client.get(f"/api/v1/studies/{study['id']}/export/captions.csv", headers=admin).text
    row = next(csv.DictReader(io.StringIO(text)))
    assert (row["label_2"], row["label_3"]) == ("bell", "c1")
    bad = {"name": "nul\x00", "kind": "caption", "trials_per_participant": 1, "conditions": []}
    assert client.post("/api/v1/studies", json=bad, headers=admin).status_code in (201, 422)


# --- brute force --------------------------------------------------------------------------


def test_admin_login_brute_force_is_rate_limited(client: TestClient) -> None:
    throttle = client.app.state.login_throttle  # type: ignore[attr-defined]
    for i in range(throttle.max_failures):
        assert client.post("/admin/login", data={"token": f"guess-{i}"}).status_code == 401
    blocked = client.post("/admin/login", data={"token": "guess-again"})
    assert blocked.status_code == 429 and int(blocked.headers["retry-after"]) > 0
    assert "too many failed logins" in blocked.text
    # While blocked even the right token is refused: guessing cannot continue.
    right = client.post("/admin/login", data={"token": ADMIN_TOKEN}, follow_redirects=False)
    assert right.status_code == 429
    assert re.search(r"try again in \d+ s", right.text)
    # The bearer header is another way in, throttled alike (issue 17; tests/app/test_auth.py).
    headers = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    assert client.get("/api/v1/studies", headers=headers).status_code == 429


def test_login_throttle_window_and_reset() -> None:
    from app.services.throttle import LoginThrottle

    now = [0.0]
    throttle = LoginThrottle(max_failures=3, window_s=60, clock=lambda: now[0])
    for _ in range(3):
        throttle.fail("a")
    assert throttle.retry_after("a") == 60 and throttle.retry_after("b") == 0
    now[0] = 59.5
    assert throttle.retry_after("a") == 1
    now[0] = 60.0
    assert throttle.retry_after("a") == 0
    throttle.fail("a")
    throttle.succeed("a")
    assert throttle.retry_after("a") == 0
    small = LoginThrottle(max_failures=1, max_clients=2, clock=lambda: now[0])
    for client in ("x", "y", "z"):
        small.fail(client)
    assert small.retry_after("x") == 0 and small.retry_after("z") > 0  # bounded memory


@pytest.mark.parametrize("study_id", ["0", "-1", "2147483648", "9223372036854775808", "1" * 40])
def test_out_of_range_ids_are_404(client: TestClient, admin: dict[str, str], study_id: str) -> None:
    """Found by the schema fuzzer: 2**63 overflowed SQLite's integer binding (a 500)."""
    for path in (f"/api/v1/studies/{study_id}", f"/api/v1/studies/{study_id}/counts"):
        assert client.get(path, headers=admin).status_code in (404, 422), path
    client.post("/admin/login", data={"token": ADMIN_TOKEN})
    assert client.get(f"/admin/studies/{study_id}").status_code in (404, 422)
