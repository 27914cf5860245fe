"""What participant pages say (issue 33's words): the consent's count for each kind, the
bonus's currency, the game's done page repeating the final bonus, a study closed mid-run,
the titles of the paused, closed and bad-link pages."""

from __future__ import annotations

import re

import pytest
from fastapi.testclient import TestClient
from game_fixtures import game_client, game_models  # noqa: F401 - fixtures, by name
from study_helpers import CHOICE, create_study, enter
from test_game_study import create_game, describe, send, start, trial_of

sqlite_only = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
TITLE = re.compile(r"<title>([^<]*)</title>")


def title(html: str) -> str:
    found = TITLE.search(html)
    assert found, html
    return found.group(1)


@sqlite_only
def test_the_default_consent_counts_what_each_kind_asks(
    client: TestClient, admin: dict[str, str]
) -> None:
    game = create_game(client, admin, trials_per_participant=6)
    consent = client.get(enter(client, game["slug"], participant="g")).text
    assert "You will play 6 rounds of a picture game" in consent
    assert "short questions" not in consent
    caption = create_study(
        client, admin, kind="caption", trials_per_participant=3, attention_checks=1, conditions=[]
    )
    consent = client.get(enter(client, caption["slug"], participant="c")).text
    assert "You will describe 4 pictures" in consent  # with the attention check


@sqlite_only
def test_bonuses_name_the_currency_and_the_done_page_repeats_the_final_bonus(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_game(
        client, admin, trials_per_participant=2, bonus_per_point=0.5, currency="GBP"
    )
    assert study["config"]["currency"] == "GBP"
    page, html = start(client, study["slug"], "bonus")
    feedback = send(client, html, message=describe(trial_of(client, html)))
    assert re.search(r"a bonus of \d+\.\d\d GBP so far", feedback)
    html = client.get(page).text
    send(client, html, message=describe(trial_of(client, html)))
    done = client.get(page).text
    final = re.search(r'id="final-score">(.*?)</p>', done, re.DOTALL)
    assert final, done
    assert "in 2 rounds" in final.group(1) and re.search(r"\d+\.\d\d GBP", final.group(1))
    without = create_game(client, admin, trials_per_participant=1, bonus_per_point=0.1)
    assert without["config"]["currency"] == "USD"  # the default


@sqlite_only
def test_a_study_closed_mid_run_says_the_earlier_answers_are_kept(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(client, admin, trials_per_participant=3)
    page = enter(client, study["slug"], participant="mid")
    client.post(f"{page}/consent", data={"agree": "yes"})
    html = client.post(f"{page}/start").text
    action = re.search(r'action="(/p/[^"]+/trial/[^"]+)"', html)
    assert action
    html = client.post(action.group(1), data={"choice": CHOICE.findall(html)[0]}).text
    action = re.search(r'action="(/p/[^"]+/trial/[^"]+)"', html)
    assert action
    url = f"/api/v1/studies/{study['id']}/status"
    assert client.post(url, json={"status": "closed"}, headers=admin).status_code == 200
    refused = client.post(action.group(1), data={"choice": CHOICE.findall(html)[0]})
    assert refused.status_code == 409
    assert "earlier answers are kept" in refused.text and "nothing was recorded" not in refused.text
    assert "write to the researcher" in refused.text
    assert title(refused.text) == "Study closed"
    shown = client.get(page)
    assert "The answers you gave before it closed are kept." in shown.text
    late = client.get(f"/s/{study['slug']}", params={"participant": "late"})
    assert title(late.text) == "Study closed" and "nothing was recorded" in late.text


@sqlite_only
def test_paused_and_bad_link_pages_have_their_own_titles(
    client: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(client, admin, trials_per_participant=1)
    url = f"/api/v1/studies/{study['id']}/status"
    assert client.post(url, json={"status": "paused"}, headers=admin).status_code == 200
    paused = client.get(f"/s/{study['slug']}", params={"participant": "new"})
    assert paused.status_code == 409 and title(paused.text) == "Study paused"
    assert "try the link again later" in paused.text
    assert title(client.get("/s/no-such-study").text) == "Link not found"
    assert title(client.get("/p/no-such-token").text) == "Link not found"
