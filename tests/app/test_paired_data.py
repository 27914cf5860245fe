"""The experimenter's side of games between people, through HTTP: the admin form creates a
study with a human-human and a human-agent group, the study page shows the lobby and the
pairs as they play, releases everyone waiting, exports rounds, bonuses and events (from
which a replay rebuilds the paired rounds of rounds.csv), and its analysis compares
human-human with human-agent rounds."""

from __future__ import annotations

import csv
import io
import re
from datetime import timedelta

from fastapi.testclient import TestClient
from game_fixtures import (  # noqa: F401 - game_client (client) and game_models are fixtures
    LISTENS_AND_SPEAKS,
    game_client,
    game_models,
)
from study_helpers import ADMIN_TOKEN, CHOICE, TRIAL_FORM
from test_game_study import describe, export, trial_of
from test_paired_games import _age, arrive, other_browser, participant, people_study, play_round

from app.models import Study
from app.services.export import to_csv
from app.services.game.replay import REPLAYED_COLUMNS, replay_rounds, stored_trials

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
GROUPS = f"people = people, fallback {LISTENS_AND_SPEAKS}\nagent = {LISTENS_AND_SPEAKS}"


def create_in_admin_ui(client: TestClient) -> int:
    """The newcomer's study: people play each other, or the agent (the form's fields)."""
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
    form = {
        "name": "People and agents",
        "kind": "game",
        "roles": "alternate",
        "block_rounds": "2",
        "trials_per_participant": "4",
        "conditions": GROUPS,
        "max_wait_s": "60",
        "wait_policy": "fallback",
        "waiting_pay": "0.5",
        "grace_s": "20",
        "dropout_policy": "takeover",
    }
    created = client.post("/admin/studies", data=form)
    assert created.status_code == 200, created.text
    return int(str(created.url).rsplit("/", 1)[1])


def play_the_agent(browser: TestClient, page: str) -> None:
    """Every round of an agent game: describe the target, or pick the first picture."""
    html = browser.get(page).text
    while TRIAL_FORM.search(html):
        trial = trial_of(browser, html)
        action = TRIAL_FORM.search(html)
        assert action
        form = (
            {"message": describe(trial)}
            if trial.role == "speaker"
            else {"choice": CHOICE.findall(html)[0]}
        )
        assert browser.post(action.group(1), data=form).status_code == 200
        html = browser.get(page).text
    assert "completion code" in html


def test_the_admin_form_writes_and_shows_people_groups(client: TestClient) -> None:
    study_id = create_in_admin_ui(client)
    stored = client.get(f"/api/v1/studies/{study_id}", headers=ADMIN).json()
    config = stored["config"]
    groups = [(g["name"], g["partner"], g["team_id"]) for g in stored["conditions"]]
    assert groups == [
        ("people", "human", LISTENS_AND_SPEAKS),
        ("agent", "agent", LISTENS_AND_SPEAKS),
    ]
    assert (config["max_wait_s"], config["wait_policy"], config["waiting_pay"]) == (
        60,
        "fallback",
        0.5,
    )
    assert (config["grace_s"], config["dropout_policy"]) == (20, "takeover")
    page = client.get(f"/admin/studies/{study_id}").text
    assert f"people = people, fallback {LISTENS_AND_SPEAKS}" in page  # the edit form's lines
    assert 'id="live"' in page and "Nobody is waiting." in page
    bad = {"name": "x", "kind": "game", "roles": "alternate", "conditions": "p = people, adapt"}
    refused = client.post("/admin/studies", data=bad)
    assert refused.status_code == 422 and "only “fallback TEAM_ID” may follow" in refused.text
    bad["conditions"] = "p = people, fallback teams/none"
    assert "unknown team" in client.post("/admin/studies", data=bad).text


def test_the_experimenter_watches_two_people_and_an_agent_game_then_exports_and_replays(
    client: TestClient,
) -> None:
    study_id = create_in_admin_ui(client)
    slug = client.get(f"/api/v1/studies/{study_id}", headers=ADMIN).json()["slug"]
    a, b, c = other_browser(client), other_browser(client), other_browser(client)
    page_a = arrive(a, slug, "A")
    a_id = participant(a, page_a).id
    lobby = client.get(f"/admin/studies/{study_id}/live").text
    assert f'data-participant="{a_id}"' in lobby and "1 waiting in the lobby" in lobby
    live = client.get(f"/api/v1/studies/{study_id}/live", headers=ADMIN).json()
    assert [w["participant_id"] for w in live["waiting"]] == [a_id] and live["pairs"] == []
    assert live["waiting"][0]["live"] and 0 < live["waiting"][0]["left_s"] <= 60
    page_c = arrive(c, slug, "C")  # the agent's group, the emptiest
    page_b = arrive(b, slug, "B")
    live = client.get(f"/api/v1/studies/{study_id}/live", headers=ADMIN).json()
    assert live["waiting"] == [] and len(live["pairs"]) == 1
    (pair,) = live["pairs"]
    assert pair["round"] == 1 and pair["rounds"] == 4 and a_id in pair["participant_ids"]
    play_round(a, page_a, b, page_b)
    page = client.get(f"/admin/studies/{study_id}").text
    assert f'data-pair="{pair["pair_id"]}"' in page and "2 of 4" in page
    for _ in range(3):
        play_round(a, page_a, b, page_b)
    play_the_agent(c, page_c)
    assert client.get(f"/api/v1/studies/{study_id}/live", headers=ADMIN).json()["pairs"] == []

    rounds = export(client, ADMIN, {"id": study_id}, "rounds")
    paired = [r for r in rounds if r["partner_source"] == "human"]
    assert len(paired) == 8 and {r["pair_id"] for r in paired} == {str(pair["pair_id"])}
    assert all(r["speaker_id"] and r["listener_id"] and r["message_at"] for r in paired)
    assert all(float(r["wait_s"]) >= 0 for r in paired)
    agent = [r for r in rounds if r["group"] == "agent"]
    assert len(agent) == 4 and {r["partner_source"] for r in agent} == {"agent"}
    assert {r["pair_id"] for r in agent} == {""}
    events = export(client, ADMIN, {"id": study_id}, "events")
    kinds = [e["kind"] for e in events]
    assert kinds.count("paired") == 2 and kinds.count("message") == kinds.count("pick") == 4
    assert [int(e["seq"]) for e in events] == sorted(int(e["seq"]) for e in events)
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        study = session.get(Study, study_id)
        assert study is not None
        replayed = replay_rounds(events, stored_trials(session, study))
    as_csv = csv.DictReader(io.StringIO(to_csv(iter(replayed), REPLAYED_COLUMNS)))
    exported = sorted(tuple(r[c] for c in REPLAYED_COLUMNS) for r in paired)
    assert sorted(tuple(r[c] for c in REPLAYED_COLUMNS) for r in as_csv) == exported

    page = client.get(f"/admin/studies/{study_id}").text
    people_row = re.search(
        r'data-condition="people" data-role="speaker" data-block="all">(.*?)</tr>', page, re.S
    )
    agent_row = re.search(
        r'data-condition="agent" data-role="speaker" data-block="all">(.*?)</tr>', page, re.S
    )
    assert people_row and "human–human" in people_row.group(1)
    assert agent_row and "human–agent" in agent_row.group(1)
    analysis = client.get(f"/api/v1/studies/{study_id}/analysis", headers=ADMIN).json()
    assert analysis["partners"] == {"people": "human", "agent": "agent"}
    assert analysis["tests"]["speaker"]["conditions"] or analysis["tests"]["speaker"]["note"]


def test_release_everyone_waiting_pays_them_for_the_wait(client: TestClient) -> None:
    study = people_study(client, waiting_pay=0.5, max_wait_s=60)
    a = other_browser(client)
    page_a = arrive(a, study["slug"], "A")
    release = f"/admin/studies/{study['id']}/release"
    assert client.post(release, follow_redirects=False).headers["location"] == "/admin/login"
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
    forged = client.post(release, headers={"Sec-Fetch-Site": "cross-site"})
    assert forged.status_code == 403 and participant(a, page_a).state == "lobby"
    page = client.post(release).text
    assert re.search(r'id="released" role="status">1 participant\(s\) released', page)
    assert "completion code" in a.get(page_a).text
    row = participant(a, page_a)
    assert row.state == "done" and row.outcome == "released"
    api = f"/api/v1/studies/{study['id']}/release"
    assert client.post(api, headers=ADMIN).json() == {"released": 0}
    (bonus,) = export(client, ADMIN, study, "bonuses")
    assert (bonus["outcome"], bonus["waiting_pay"], bonus["rounds"]) == ("released", "0.5", "0")
    assert float(bonus["wait_s"]) >= 0 and bonus["played_share"] == ""
    (event,) = export(client, ADMIN, study, "events")
    assert (event["kind"], event["pair_id"], event["data"]) == (
        "released",
        "",
        '{"why": "experimenter"}',
    )
    page = client.get(f"/admin/studies/{study['id']}").text
    assert 'data-kind="released"' in page and "released from the lobby" in page


def test_a_game_that_ended_early_exports_its_share_of_rounds(client: TestClient) -> None:
    study = people_study(client, dropout_policy="end", grace_s=5)
    b = other_browser(client)
    page_a, page_b = arrive(client, study["slug"], "A"), arrive(b, study["slug"], "B")
    play_round(client, page_a, b, page_b)
    _age(b, page_b, live_at=timedelta(seconds=31))
    client.get(page_a)  # B is away
    assert client.get(f"/api/v1/studies/{study['id']}/live", headers=ADMIN).json()["pairs"][0][
        "away"
    ] == [participant(b, page_b).id]
    _age(b, page_b, live_at=timedelta(seconds=37))
    assert "Your partner left" in client.get(page_a).text
    bonuses = {r["outcome"]: r for r in export(client, ADMIN, study, "bonuses")}
    assert set(bonuses) == {"partner_left", "left"}
    for row in bonuses.values():
        assert (row["rounds"], row["rounds_total"], row["played_share"]) == ("1", "4", "0.25")
    kinds = [e["kind"] for e in export(client, ADMIN, study, "events")]
    assert kinds[-3:] == ["away", "gone", "ended"]
