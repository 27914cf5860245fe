"""Reference games in headless Chromium: a participant plays alternating blocks (both roles)
with a committed team on a desktop and on a phone, and a 2-D team speaks on a phone.

Every page is screenshotted into test-artifacts/browser/.
"""

from __future__ import annotations

import csv
import io
from typing import Any

import pytest
from conftest import click
from game_fixtures import LISTENS_AND_SPEAKS, SPEAKS_2D, GameServer
from selenium.webdriver.common.by import By
from selenium.webdriver.remote.webdriver import WebDriver
from sqlalchemy import select
from test_participant_runs import DATASET_ID, api, fits_phone

from agents import data, language
from app.models import Trial

pytestmark = pytest.mark.browser

PHONE = (390, 844)


def new_game(server: GameServer, admin: dict[str, str], **spec: object) -> dict:
    body: dict[str, object] = {"name": "Picture game", "kind": "game", "completion_code": "G-1"}
    body.update(spec)
    with api(server, admin) as client:
        response = client.post("/api/v1/studies", json=body)
    assert response.status_code == 201, response.text
    return response.json()


def marked_label(browser: WebDriver, server: GameServer) -> str:
    """The label word of the round's marked picture: what a person looking at it writes
    (the test reads the picture's class from the database; the page names no class)."""
    action = browser.find_element(By.ID, "message-form").get_attribute("action") or ""
    with server.app.state.sessions() as session:
        trial = session.scalars(
            select(Trial).where(Trial.public_id == action.rsplit("/", 1)[1])
        ).one()
        return language.LABELS[data.CLASSES.index(str(trial.target_class))]


def play(
    browser: WebDriver, server: GameServer, shot: Any, rounds: int, tag: str, first: int = 1
) -> list[str]:
    """Play every round (from round ``first``) as its page asks: write the marked picture's
    label word, or pick the first picture; look at each feedback page. Returns the
    participant's roles."""
    roles = []
    for number in range(first, rounds + 1):
        assert f"Round {number} of {rounds}" in browser.find_element(By.ID, "progress").text
        assert fits_phone(browser) or tag == "desktop"
        if browser.find_elements(By.ID, "message-form"):
            roles.append("speaker")
            assert len(browser.find_elements(By.CSS_SELECTOR, "figure.candidate.target")) == 1
            shot(f"speak-{number}-{tag}")
            browser.find_element(By.ID, "message").send_keys(marked_label(browser, server))
            click(browser, "#send")
        else:
            roles.append("listener")
            assert browser.find_element(By.CSS_SELECTOR, "svg.space")
            assert not DATASET_ID.search(browser.page_source)
            assert "target" not in browser.page_source.lower()
            shot(f"listen-{number}-{tag}")
            click(browser, "#pick-1")
        assert browser.find_element(By.ID, "result").text in ("Right!", "Not this time")
        assert "Your score" in browser.find_element(By.ID, "score").text
        shot(f"feedback-{number}-{tag}")
        click(browser, "#next")
    return roles


@pytest.mark.parametrize("screen", ["desktop", "phone"])
def test_alternating_blocks_in_both_roles(game_server, browser, shot, admin, screen) -> None:  # type: ignore[no-untyped-def]
    if screen == "phone":
        browser.set_window_size(*PHONE)
    study = new_game(
        game_server,
        admin,
        roles="alternate",
        block_rounds=2,
        trials_per_participant=4,
        candidates=3,
        bonus_per_point=0.1,
        conditions=[{"name": "direct", "team": LISTENS_AND_SPEAKS}],
    )
    browser.get(f"{game_server.url}/s/{study['slug']}?participant=P-{screen}")
    shot(f"consent-{screen}")
    click(browser, "#agree")
    assert "rounds of a picture game" in browser.find_element(By.ID, "game-rules").text
    shot(f"instructions-{screen}")
    click(browser, "#start")
    roles = play(browser, game_server, shot, 4, screen)
    assert roles == ["speaker", "speaker", "listener", "listener"]
    assert browser.find_element(By.ID, "completion-code").text == "G-1"
    shot(f"done-{screen}")
    with api(game_server, admin) as client:
        exported = client.get(f"/api/v1/studies/{study['id']}/export/rounds.csv").text
        bonuses = client.get(f"/api/v1/studies/{study['id']}/export/bonuses.csv").text
    rows = list(csv.DictReader(io.StringIO(exported)))
    assert [r["role"] for r in rows] == roles
    assert [r["message"] for r in rows[:2]] == [
        language.LABELS[data.CLASSES.index(r["target_class"])] for r in rows[:2]
    ]
    (bonus,) = csv.DictReader(io.StringIO(bonuses))
    points = sum(float(r["reward"]) for r in rows)
    assert float(bonus["points"]) == points and float(bonus["bonus"]) == round(points / 10, 2)


def test_a_2d_team_speaks_to_a_phone(game_server, browser, shot, admin) -> None:  # type: ignore[no-untyped-def]
    browser.set_window_size(*PHONE)
    study = new_game(
        game_server,
        admin,
        roles="listener",
        trials_per_participant=2,
        candidates=5,
        conditions=[{"name": "human-study", "team": SPEAKS_2D}],
    )
    browser.get(f"{game_server.url}/s/{study['slug']}?participant=P-2d")
    click(browser, "#agree")
    click(browser, "#start")
    assert len(browser.find_elements(By.CSS_SELECTOR, ".pick")) == 5
    assert not browser.find_elements(By.ID, "words")  # 2-D tokens: the map alone
    assert play(browser, game_server, shot, 2, "phone-2d") == ["listener", "listener"]


def test_a_newcomer_creates_a_game_study_with_two_groups(game_server, browser, shot) -> None:  # type: ignore[no-untyped-def]
    from selenium.webdriver.support.ui import Select
    from service_fixtures import ADMIN_TOKEN
    from test_admin_pages import type_into

    browser.get(f"{game_server.url}/admin")
    type_into(browser, "token", ADMIN_TOKEN)
    click(browser, "#login")
    Select(browser.find_element(By.ID, "kind")).select_by_value("game")
    assert browser.find_element(By.ID, "conditions-game-teams").is_displayed()
    assert not browser.find_element(By.ID, "conditions-teams").is_displayed()
    picker = browser.find_element(By.ID, "conditions-game-teams").text
    assert LISTENS_AND_SPEAKS in picker and SPEAKS_2D in picker
    assert not browser.find_element(By.ID, "pairs").is_displayed()  # a token study's setting
    rows = "#conditions-game-teams tbody tr"
    search = browser.find_element(By.ID, "conditions-game-search")
    search.send_keys(SPEAKS_2D.rsplit("/", 1)[-1])
    shown = [r.text for r in browser.find_elements(By.CSS_SELECTOR, rows) if r.is_displayed()]
    assert len(shown) == 1 and SPEAKS_2D in shown[0]
    search.clear()
    search.send_keys(" ")  # an empty search shows every team again
    browser.find_element(By.CSS_SELECTOR, '#conditions-game-teams [data-sort="3"]').click()
    first = browser.find_elements(By.CSS_SELECTOR, rows)[0]
    assert first.find_elements(By.CSS_SELECTOR, "td")[3].get_attribute("data-value")  # highest
    shot("game-team-picker")
    type_into(browser, "name", "Newcomer game")
    type_into(browser, "trials", "6")
    Select(browser.find_element(By.ID, "roles")).select_by_value("listener")
    type_into(browser, "candidates", "3")
    type_into(browser, "bonus_per_point", "0.02")
    for team in (LISTENS_AND_SPEAKS, SPEAKS_2D):
        line = f"{team.rsplit('/', 1)[-1]} = {team}"
        picker_button = f'#conditions-game-teams [data-add-group="{line}"]'
        browser.find_element(By.CSS_SELECTOR, picker_button).click()
    shot("new-game-study")
    click(browser, "#create")
    assert browser.find_element(By.TAG_NAME, "h1").text == "Newcomer game"
    assert "reference game" in browser.page_source
    assert browser.find_element(By.ID, "setting-bonus_per_point").text == "0.02"
    assert len(browser.find_elements(By.CSS_SELECTOR, "#design tr")) == 1 + 2 * 12
    assert browser.find_element(By.ID, "export-rounds").is_displayed()
    shot("game-study")
    # A pilot from the page: simulated participants pick at random where the agent speaks.
    type_into(browser, "pilot-participants", "2")
    click(browser, "#run-pilot")
    assert "2 simulated participant(s) ran" in browser.find_element(By.ID, "piloted").text
