"""Experimenters: login, study creation by form and API, validation, counts, analysis page."""

from __future__ import annotations

import csv
import io

from fastapi.testclient import TestClient
from study_helpers import ADMIN_TOKEN, answer_token_trial, consent_and_start, create_study, enter


def test_admin_pages_need_login(client: TestClient) -> None:
    assert client.get("/admin", follow_redirects=False).headers["location"] == "/admin/login"
    assert client.get("/api/v1/studies").status_code == 401
    bad = client.post("/admin/login", data={"token": "wrong"})
    assert bad.status_code == 401 and "not the admin token" in bad.text
    assert (
        client.get("/api/v1/studies", headers={"Authorization": "Bearer wrong"}).status_code == 401
    )


def test_every_admin_page_redirects_to_the_login_without_one(client: TestClient) -> None:
    """Each page and form of the admin router, with no login and an empty form: a redirect
    to the login page (never a 422 for the missing fields, never the page)."""
    from app.routes import admin

    public = {"/", "/admin/login", "/admin/logout"}
    pages = [r for r in admin.router.routes if getattr(r, "path", "") not in public]
    assert len(pages) >= 9
    for route in pages:
        path = route.path.replace("{study_id}", "1").replace("{key_id}", "k")  # type: ignore[attr-defined]
        for method in route.methods:  # type: ignore[attr-defined]
            answer = client.request(method, path, follow_redirects=False)
            assert (answer.status_code, answer.headers.get("location")) == (
                303,
                "/admin/login",
            ), f"{method} {path}"


def test_create_study_by_form_and_analyze(client: TestClient, admin: dict[str, str]) -> None:
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
    response = client.post(
        "/admin/studies",
        data={
            "name": "Form study",
            "kind": "token",
            "trials_per_participant": "2",
            "completion_code": "DONE",
            "conditions": "BERT = baseline\nBERT2 = baseline",
            "pairs": "cat-truck, dog-ship",
        },
    )
    assert response.status_code == 200 and "Form study" in response.text
    study_id = int(str(response.url).rstrip("/").rsplit("/", 1)[1])
    slug = client.get(f"/api/v1/studies/{study_id}").json()["slug"]
    for worker in ("a", "b", "c", "d"):
        page = enter(client, slug, participant=worker)
        consent_and_start(client, page)
        answer_token_trial(client, page, pick=0)
        answer_token_trial(client, page, pick=1)
    page = client.get(f"/admin/studies/{study_id}", params={"baseline": "BERT"})
    assert page.status_code == 200
    assert "vs pooled others" in page.text and "<svg" in page.text
    data = client.get(f"/api/v1/studies/{study_id}/analysis", params={"baseline": "BERT"}).json()
    assert data["groups"]["BERT"]["samples"] + data["groups"]["BERT2"]["samples"] == 8
    assert data["pooled"]["n"] == 8


def test_form_errors_are_shown(client: TestClient) -> None:
    client.post("/admin/login", data={"token": ADMIN_TOKEN})
    response = client.post(
        "/admin/studies",
        data={"name": "x", "kind": "token", "conditions": "A = teams/none", "completion_code": "C"},
    )
    assert response.status_code == 422 and "unknown team" in response.text
    response = client.post("/admin/studies", data={"name": "x", "kind": "token", "conditions": ""})
    assert response.status_code == 422 and "at least one condition" in response.text


def test_api_validation_is_4xx_with_messages(client: TestClient, admin: dict[str, str]) -> None:
    base = {"name": "x", "kind": "token", "completion_code": "C"}
    cases = [
        ({**base, "conditions": []}, "at least one condition"),
        ({**base, "conditions": [{"name": "A", "team": "teams/missing"}]}, "unknown team"),
        (
            {**base, "conditions": [{"name": "A", "baseline": True}], "pairs": [["cat", "dog"]]},
            "(animal, vehicle)",
        ),
        ({**base, "conditions": [{"name": "A"}]}, "exactly one"),
        (
            {
                "name": "x",
                "kind": "token",
                "completion_codes": "fixed",
                "conditions": [{"name": "A", "baseline": True}],
            },
            "completion_code",
        ),
        ({**base, "kind": "poll"}, "kind"),
    ]
    for body, message in cases:
        response = client.post("/api/v1/studies", json=body, headers=admin)
        assert 400 <= response.status_code < 500, body
        assert message in response.json()["detail"], (message, response.json())
    assert client.get("/api/v1/studies/999", headers=admin).status_code == 404
    study = create_study(client, admin)
    bad = client.post(
        f"/api/v1/studies/{study['id']}/status", json={"status": "gone"}, headers=admin
    )
    assert bad.status_code == 422


def test_unknown_links_are_404_pages(client: TestClient) -> None:
    assert client.get("/s/nope", params={"participant": "x"}).status_code == 404
    assert client.get("/p/nope").status_code == 404
    response = client.get("/s/nope")
    assert response.status_code == 404 and "not valid" in response.text


def test_analysis_page_can_drop_workers_who_failed_a_check(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(
        client,
        admin,
        trials_per_participant=3,
        attention_checks=1,
        conditions=[{"name": "BERT", "baseline": True}, {"name": "BERT2", "baseline": True}],
    )
    for w, worker in enumerate("abcdefgh"):
        page = enter(client, study["slug"], participant=worker)
        consent_and_start(client, page)
        for t in range(4):  # 3 trials and the check
            answer_token_trial(client, page, pick=(w + t) % 2)
    export = client.get(f"/api/v1/studies/{study['id']}/export/responses.csv", headers=admin)
    rows = list(csv.DictReader(io.StringIO(export.text)))
    failed = {r["worker_id"] for r in rows if r["attention_check"] == "1" and r["correct"] == "0"}
    assert failed, "no worker failed the check; pick another answering pattern"
    scored_of_failed = sum(r["worker_id"] in failed and r["attention_check"] == "0" for r in rows)
    client.post("/admin/login", data={"token": ADMIN_TOKEN})
    url = f"/admin/studies/{study['id']}"
    kept = client.get(url, params={"baseline": "BERT", "time_filter": "off"}).text
    assert f"{len(failed)} worker(s) failed an attention check." in kept
    assert '<option value="false" selected>keep their trials' in kept  # the study's rule
    params = {"baseline": "BERT", "time_filter": "off", "drop_failed_checks": "true"}
    dropped = client.get(url, params=params).text
    assert f"their {scored_of_failed} trial(s) were dropped" in dropped
    api = client.get(f"/api/v1/studies/{study['id']}/analysis", params=params, headers=admin)
    assert api.json()["dropped_by_checks"] == scored_of_failed
    assert f"kept {api.json()['kept']} trials" in dropped


def test_the_pages_words(client: TestClient, admin: dict[str, str]) -> None:
    """Counts agree with their nouns, hints show no raw backticks, and a refused form names
    its labels ("Trials per participant must be at least 1"), not pydantic's field names."""
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
    one = create_study(client, admin, trials_per_participant=4, attention_checks=1)
    none = create_study(client, admin, trials_per_participant=1)
    page = client.get(f"/admin/studies/{one['id']}").text
    assert "4 trials + 1 attention check<" in page and "`" not in page
    assert "1 trial<" in client.get(f"/admin/studies/{none['id']}").text
    assert "`" not in client.get("/admin").text
    created = client.post(
        "/admin/studies",
        data={
            "name": "x",
            "kind": "token",
            "trials_per_participant": "0",
            "conditions": "B = baseline",
        },
    )
    assert created.status_code == 422
    assert "Trials per participant must be at least 1" in created.text
    edited = client.post(
        f"/admin/studies/{one['id']}/settings", data={"trials_per_participant": "0"}
    )
    assert edited.status_code == 422
    assert "Trials per participant must be at least 1" in edited.text
    assert "trials_per_participant" not in edited.text.split('id="edit-error"')[1][:200]
    api = client.patch(
        f"/api/v1/studies/{one['id']}", json={"trials_per_participant": 0}, headers=admin
    )
    assert api.json()["detail"] == "trials_per_participant must be at least 1"


def test_token_analysis_shows_by_itself_like_a_games(
    client: TestClient, admin: dict[str, str]
) -> None:
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
    study = create_study(
        client,
        admin,
        trials_per_participant=1,
        conditions=[{"name": "A", "baseline": True}, {"name": "B", "baseline": True}],
    )
    before = client.get(f"/admin/studies/{study['id']}").text
    assert 'id="analysis-waits"' in before and 'id="analysis-table"' not in before
    page = enter(client, study["slug"], participant="w")
    consent_and_start(client, page)
    answer_token_trial(client, page)
    after = client.get(f"/admin/studies/{study['id']}").text
    assert 'id="analysis-table"' in after and 'id="analysis-waits"' not in after
    assert "<option selected>A</option>" in after  # the first group is the baseline


def test_the_form_marks_each_setting_with_its_kinds(client: TestClient) -> None:
    """static/admin.js hides a setting whose kinds leave out the chosen one."""
    import re

    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
    page = client.get("/admin").text
    kinds = {
        label.strip(): kind
        for kind, label in re.findall(
            r'<div class="field" data-for-kind="([a-z ]+)">\s*<label>([^<]+)', page
        )
    }
    assert kinds["Held-out pairs (token studies)"] == "token"
    assert kinds["Classes (caption studies)"] == "caption"
    assert kinds["Channel noise σ (game studies)"] == "game"
    assert kinds["Attention checks"] == "token caption"
    assert not any(label.startswith("Trials per participant") for label in kinds)


def test_the_game_team_picker_is_searchable_and_sortable(client: TestClient) -> None:
    """One column per metric (sortable by its heading), a search box (static/admin.js)."""
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
    page = client.get("/admin").text
    picker = page.split('id="conditions-game-teams"')[1].split("</table>")[0]
    assert 'data-filter="conditions-game-teams"' in page
    for column, metric in enumerate(("self_in", "self_out", "caption_in", "caption_out"), 3):
        assert f'data-sort="{column}">{metric}</button>' in picker
