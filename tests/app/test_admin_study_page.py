"""The admin study page: every setting and the design, editing until the first start,
pilot runs and "include pilots", the team picker, single-group analysis, the chart."""

from __future__ import annotations

import csv
import io
import re
from dataclasses import replace
from html import unescape

import pytest
from fastapi.testclient import TestClient
from scipy import stats
from study_helpers import (
    ADMIN_TOKEN,
    answer_token_trial,
    consent_and_start,
    create_study,
    enter,
)

from app.models import Study
from app.schemas import StudyCreate
from app.services import design, plot

FULL = {
    "name": "Every setting",
    "kind": "token",
    "trials_per_participant": 5,
    "attention_checks": 1,
    "completion_codes": "fixed",
    "completion_code": "EVERY-CODE-77",
    "redirect_url": "https://app.prolific.com/submissions/complete?cc=EVERY77",
    "pairs": [["cat", "truck"], ["horse", "ship"]],
    "split": "test",
    "seed": 4242,
    "consent_text": "You may stop at any time. Say **stop**.",
    "instructions_text": "Pick the picture the *new point* names.",
    "researcher_contact": "Dr. Ada Example, ada@example.org",
    "ethics_approval": "Example University IRB #2026-0042",
}


def login(client: TestClient) -> None:
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200


def text_of(html: str) -> str:
    return unescape(re.sub(r"<[^>]+>", " ", html))


def setting(html: str, name: str) -> str:
    found = re.search(rf'<td id="setting-{name}">(.*?)</td>', html, re.S)
    assert found, f"setting {name} is not on the page"
    return " ".join(text_of(found.group(1)).split())


def start_participant(client: TestClient, slug: str, worker: str) -> str:
    page = enter(client, slug, participant=worker)
    consent_and_start(client, page)
    return page


def finish(client: TestClient, page: str, picks: list[int]) -> None:
    for pick in picks:
        answer_token_trial(client, page, pick)


def test_page_shows_every_setting_and_the_design(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    conditions = [{"name": "BERT", "baseline": True}, {"name": "Proto", "team": teams["human"]}]
    study = create_study(client, admin, **FULL, conditions=conditions)
    login(client)
    html = client.get(f"/admin/studies/{study['id']}").text
    # Every StudyCreate field but the groups has a row, whatever fields exist.
    for name in StudyCreate.model_fields:
        if name != "conditions":
            assert f'id="setting-{name}"' in html, name
    assert setting(html, "completion_codes") == "fixed"
    assert setting(html, "completion_code") == "EVERY-CODE-77"
    assert setting(html, "redirect_url") == FULL["redirect_url"]
    assert setting(html, "pairs") == "cat-truck, horse-ship"
    assert setting(html, "seed") == "4242" and setting(html, "split") == "test"
    assert setting(html, "trials_per_participant") == "5"
    assert setting(html, "attention_checks") == "1"
    assert setting(html, "researcher_contact") == FULL["researcher_contact"]
    assert setting(html, "ethics_approval") == FULL["ethics_approval"]
    assert setting(html, "consent_text") == FULL["consent_text"]
    assert setting(html, "instructions_text") == FULL["instructions_text"]
    # Groups with their team and checkpoint.
    groups = client.get(f"/api/v1/studies/{study['id']}", headers=admin).json()["conditions"]
    counts = re.search(r'<table class="grid" id="counts".*?</table>', html, re.S).group(0)
    for group in groups:
        assert group["name"] in counts
        if group["team_id"]:
            assert group["team_id"] in counts and group["team_sha256"][:12] in counts
    # The design is the one the service draws participants from.
    app = client.app
    with app.state.sessions() as session:  # type: ignore[attr-defined]
        rows = design.plan(session.get(Study, study["id"]), app.state.resources, 12)  # type: ignore[attr-defined]
    table = re.search(r'<table class="grid" id="design">(.*?)</table>', html, re.S).group(1)
    shown = [text_of(r).split() for r in re.findall(r"<tr><td>(.*?)</tr>", table, re.S)]
    assert len(shown) == len(rows) == 24
    for cells, row in zip(shown, rows, strict=True):
        pair = "–".join(row.pair) if row.pair else "–"
        assert cells == [
            row.group,
            str(row.slot + 1),
            pair,
            *[f"{c}," for c in row.classes[:-1]],
            row.classes[-1],
            "–",  # nobody has held the slot yet
        ]


def test_caption_page_shows_its_settings_and_counterbalanced_design(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(
        client,
        admin,
        name="Captions",
        kind="caption",
        trials_per_participant=3,
        classes=["cat", "dog", "ship", "truck", "bird"],
        conditions=[],
    )
    login(client)
    html = client.get(f"/admin/studies/{study['id']}").text
    assert setting(html, "classes") == "cat, dog, ship, truck, bird"
    assert setting(html, "split") == "train"
    table = re.search(r'<table class="grid" id="design">(.*?)</table>', html, re.S).group(1)
    shown = re.findall(r"<tr><td>all</td><td>\d+</td><td>(.*?)</td><td class=", table)
    seen = [c.strip() for row in shown for c in row.split(",")]
    assert len(shown) == 12 and set(seen) == {"cat", "dog", "ship", "truck", "bird"}


def test_new_study_form_offers_every_field_and_stores_them(
    client: TestClient, admin: dict[str, str]
) -> None:
    login(client)
    form_html = client.get("/admin").text
    for name in StudyCreate.model_fields:
        assert f'name="{name}"' in form_html, name
    response = client.post(
        "/admin/studies",
        data={
            "name": "Form with everything",
            "kind": "token",
            "trials_per_participant": "3",
            "attention_checks": "0",
            "completion_codes": "per-participant",
            "completion_code": "",
            "redirect_url": "",
            "conditions": "BERT = baseline",
            "pairs": "dog-automobile",
            "classes": "",
            "split": "",
            "seed": "9",
            "consent_text": "  Consent, with a line\r\nbreak.\r\n",  # as browsers send it
            "instructions_text": "",
            "researcher_contact": "lab@example.org",
            "ethics_approval": "IRB 7",
        },
    )
    assert response.status_code == 200, response.text
    study_id = int(str(response.url).rsplit("/", 1)[1])
    stored = client.get(f"/api/v1/studies/{study_id}", headers=admin).json()
    assert stored["trials_per_participant"] == 3 and stored["completion_code"] is None
    config = stored["config"]
    assert config["completion_codes"] == "per-participant" and config["seed"] == 9
    assert config["pairs"] == [["dog", "automobile"]] and config["split"] == "test"
    assert config["consent_text"] == "Consent, with a line\nbreak."
    assert config["instructions_text"] is None
    assert config["researcher_contact"] == "lab@example.org"
    assert config["ethics_approval"] == "IRB 7"
    bad = client.post("/admin/studies", data={"name": "x", "kind": "token", "seed": "many"})
    assert bad.status_code == 422 and "seed must be a whole number" in bad.text


def test_settings_are_editable_until_the_first_participant_starts(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    study = create_study(client, admin, trials_per_participant=3)
    url = f"/api/v1/studies/{study['id']}"
    # Allowed before anyone started; an entered (not started) worker does not count.
    enter(client, study["slug"], participant="looking")
    edited = client.patch(
        url,
        json={
            "trials_per_participant": 2,
            "researcher_contact": "me@example.org",
            "conditions": [
                {"name": "BERT", "baseline": True},
                {"name": "P", "team": teams["human"]},
            ],
        },
        headers=admin,
    )
    assert edited.status_code == 200, edited.text
    body = edited.json()
    assert body["trials_per_participant"] == 2
    assert body["config"]["researcher_contact"] == "me@example.org"
    assert body["completion_code"] == "CODE-1234"  # untouched settings keep their values
    assert [c["name"] for c in body["conditions"]] == ["BERT", "P"]
    # Invalid edits: 422 with a sentence, and nothing stored.
    for change, message in [
        ({"pairs": [["cat", "dog"]]}, "(animal, vehicle)"),
        ({"trials_per_participant": 0}, "trials_per_participant"),
        ({"conditions": [{"name": "X", "team": "teams/none"}]}, "unknown team"),
        ({"conditions": [{"name": "Y", "team": teams["zero-shot"]}]}, "2-D"),
        ({"color": "red"}, "color"),
        ({"kind": "caption"}, "caption-collection studies have no teams"),
    ]:
        refused = client.patch(url, json=change, headers=admin)
        assert refused.status_code == 422, (change, refused.text)
        assert message in refused.json()["detail"], (message, refused.json())
        assert client.get(url, headers=admin).json() == body
    assert client.patch(url, json=["not", "an", "object"], headers=admin).status_code == 422
    # Pilot runs do not block an edit; the edit deletes them (they followed the old design).
    login(client)
    assert (
        client.post(
            f"/admin/studies/{study['id']}/pilot", data={"participants": "2", "seed": "1"}
        ).status_code
        == 200
    )
    assert (
        client.get(f"{url}/counts", params={"include_pilot": True}, headers=admin).json()[
            "participants"
        ]
        == 2
    )
    assert client.patch(url, json={"seed": 5}, headers=admin).status_code == 200
    assert (
        client.get(f"{url}/counts", params={"include_pilot": True}, headers=admin).json()[
            "participants"
        ]
        == 0
    )
    # The page's form edits the same way.
    page = client.get(f"/admin/studies/{study['id']}").text
    form = dict(re.findall(r'<input name="([a-z_]+)" id="edit-[a-z_]+" value="([^"]*)"', page))
    assert form["researcher_contact"] == "me@example.org"
    saved = client.post(
        f"/admin/studies/{study['id']}/settings",
        data={
            "name": "Renamed",
            "kind": "token",
            "trials_per_participant": "4",
            "completion_codes": "fixed",
            "completion_code": "CODE-1234",
            "conditions": "BERT = baseline",
            "seed": "5",
        },
    )
    assert saved.status_code == 200 and "Settings saved." in saved.text
    assert client.get(url, headers=admin).json()["name"] == "Renamed"
    bad = client.post(
        f"/admin/studies/{study['id']}/settings",
        data={
            "name": "Renamed",
            "kind": "token",
            "conditions": "BERT = baseline",
            "completion_codes": "fixed",
            "completion_code": "",
            "seed": "5",
        },
    )
    assert bad.status_code == 422 and "needs the completion_code" in bad.text
    assert client.get(url, headers=admin).json()["completion_code"] == "CODE-1234"
    # Once a real participant started: 409 with one sentence, and the form is gone.
    start_participant(client, study["slug"], "first")
    late = client.patch(url, json={"seed": 6}, headers=admin)
    assert late.status_code == 409
    assert late.json()["detail"].startswith("participants have started this study")
    assert client.get(url, headers=admin).json()["config"]["seed"] == 5
    page = client.get(f"/admin/studies/{study['id']}").text
    assert 'id="edit-form"' not in page and 'id="settings-fixed"' in page
    late_form = client.post(
        f"/admin/studies/{study['id']}/settings", data={"name": "Late", "kind": "token"}
    )
    assert late_form.status_code == 409 and "can no longer change" in late_form.text


def test_pilot_from_the_page_and_include_pilots(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    study = create_study(
        client,
        admin,
        trials_per_participant=2,
        conditions=[{"name": "A", "baseline": True}, {"name": "B", "team": teams["human"]}],
    )
    login(client)
    url = f"/admin/studies/{study['id']}"
    ran = client.post(
        f"{url}/pilot", data={"participants": "4", "seed": "2", "team": teams["human"]}
    )
    assert ran.status_code == 200 and "4 simulated participant(s) ran" in ran.text
    assert "include_pilot=true" in str(
        ran.url
    ) and 'id="include-pilot" checked' in ran.text.replace('value="true" ', "")
    api = f"/api/v1/studies/{study['id']}"
    with_pilots = client.get(f"{api}/counts", params={"include_pilot": True}, headers=admin).json()
    assert with_pilots["participants"] == 4 and with_pilots["completed"] == 4
    assert client.get(f"{api}/counts", headers=admin).json()["participants"] == 0
    rows = client.get(f"{api}/export/responses.csv", params={"include_pilot": True}, headers=admin)
    assert len(list(csv.DictReader(io.StringIO(rows.text)))) == 8
    # The page's counts follow the switch; so does the analysis.
    assert re.search(r'data-field="started">2<', ran.text)
    plain = client.get(url).text
    assert not re.search(r'data-field="started">2<', plain)
    analyzed = client.get(
        url, params={"baseline": "A", "include_pilot": "true", "time_filter": "off"}
    )
    assert "vs pooled others" in analyzed.text and "pilot runs included" in analyzed.text
    refused = client.get(url, params={"baseline": "A", "time_filter": "off"})
    assert "no scored responses" in refused.text
    # Bad pilot requests: one sentence each, nothing run.
    for form, message in [
        ({"participants": "0"}, "1 to 200 participants"),
        ({"participants": "lots"}, "1 to 200 participants"),
        ({"participants": "2", "team": teams["zero-shot"]}, "reads 3-D tokens"),
        ({"participants": "2", "team": "teams/none"}, "unknown team"),
    ]:
        bad = client.post(f"{url}/pilot", data=form)
        assert bad.status_code in (404, 422), bad.text
        assert message in unescape(bad.text), message
    after = client.get(f"{api}/counts", params={"include_pilot": True}, headers=admin).json()
    assert after["participants"] == 4


def test_single_group_analysis_is_a_binomial_test_against_chance(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(client, admin, trials_per_participant=3)
    for w in range(5):
        page = start_participant(client, study["slug"], f"w{w}")
        finish(client, page, [(w + t) % 2 for t in range(3)])
    api = f"/api/v1/studies/{study['id']}/analysis"
    data = client.get(api, params={"time_filter": False}, headers=admin).json()
    group = data["groups"]["BERT"]
    assert group["samples"] == 15 and data["pooled"] is None and data["per_group"] == {}
    expected = stats.binomtest(group["correct"], 15, 0.5).pvalue
    assert group["binom_p"] == pytest.approx(expected)
    # The baseline named, but alone: the same, not an error.
    alone = client.get(api, params={"baseline": "BERT", "time_filter": False}, headers=admin)
    assert alone.status_code == 200 and alone.json()["pooled"] is None
    login(client)
    page = client.get(
        f"/admin/studies/{study['id']}", params={"baseline": "", "time_filter": "off"}
    )
    assert "No comparison between groups" in page.text and "<svg" in page.text
    assert f"{expected:.3g}" in page.text
    assert "Not time-filtered:" in page.text
    filtered = client.get(f"/admin/studies/{study['id']}", params={"baseline": ""}).text
    assert "Time-filtered:" in filtered and "outside 3 SD" in filtered
    assert "no time filter" in filtered  # the live counts say they are raw
    # An unfinished run counts only when asked for.
    finish(client, start_participant(client, study["slug"], "quitter"), [0])
    params = {"baseline": "", "time_filter": "off"}
    finished = client.get(f"/admin/studies/{study['id']}", params=params).text
    assert "<td>BERT</td><td>15</td>" in finished
    partial = client.get(
        f"/admin/studies/{study['id']}", params={**params, "include_partial": "true"}
    )
    assert "<td>BERT</td><td>16</td>" in partial.text and "of every run" in partial.text


def test_team_picker_lists_only_teams_that_fit_with_their_metrics(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    res = client.app.state.resources  # type: ignore[attr-defined]
    human = res.teams[teams["human"]]
    res.teams[human.id] = replace(human, metrics={"self_in": 0.9137, "train_s": 3.0})
    zero = res.teams[teams["zero-shot"]]
    res.teams[zero.id] = replace(zero, metrics={"caption_in": 0.876, "caption_out": 0.612})
    try:
        login(client)
        picker = re.search(r'id="conditions-teams">(.*?)</table>', client.get("/admin").text, re.S)
        listed = text_of(picker.group(1))
        assert teams["human"] in listed and "self_in" in listed and "0.914" in listed
        assert "train_s" not in listed
        for other in ("zero-shot", "hand"):
            assert teams[other] not in listed, other
        caption = create_study(client, admin, name="C", kind="caption", conditions=[])
        page = client.get(f"/admin/studies/{caption['id']}").text
        options = re.search(r'<select name="team" id="eval-team">(.*?)</select>', page, re.S)
        offered = text_of(options.group(1))
        assert teams["zero-shot"] in offered and "caption_out 0.612" in offered
        for other in ("human", "human-spoken", "hand"):
            assert teams[other] not in offered, other
        token = create_study(client, admin)
        pilot_select = re.search(
            r'id="pilot-team">(.*?)</select>',
            client.get(f"/admin/studies/{token['id']}").text,
            re.S,
        )
        assert teams["human"] in pilot_select.group(1)
        assert teams["zero-shot"] not in pilot_select.group(1)
    finally:
        res.teams[human.id], res.teams[zero.id] = human, zero


def test_chart_values_sit_above_their_intervals_and_chance_is_labelled() -> None:
    groups = {"A": (0.62, 0.48, 0.75), "B": (0.9, 0.8, 0.97), "C": (0.3, 0.1, 0.55)}
    svg = plot.accuracy_chart(groups)
    tops = [float(m) for m in re.findall(r'<path d="M[\d.]+ [\d.]+V([\d.]+)', svg)]
    bars = [float(m) for m in re.findall(r'<rect x="[\d.]+" y="([\d.]+)"', svg)]
    values = re.findall(
        r'<text x="[\d.]+" y="([\d.]+)"[^>]*class="value"[^>]*>([\d.]+%)</text>', svg
    )
    assert [v for _, v in values] == ["62.0%", "90.0%", "30.0%"]
    for (y, _), top, bar in zip(values, tops, bars, strict=True):
        assert float(y) < min(top, bar), "a value label overlaps its bar or interval"
    assert "chance (50%)" in svg
    chance_y = float(re.search(r'y1="([\d.]+)"[^>]*class="chance"', svg).group(1))
    label_y = float(re.search(r'y="([\d.]+)" class="chance-label"', svg).group(1))
    assert abs(label_y - 4 - chance_y) < 1e-6
