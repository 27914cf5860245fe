"""axe-core on the participant pages that the walkthroughs elsewhere do not look at (every
``shot`` runs it: tests/browser/conftest.py), and picture alt texts that name a place, never
what a picture shows. Screenshots go to test-artifacts/browser/."""

from __future__ import annotations

import re

import httpx
import pytest
from conftest import accessibility_findings, click
from game_fixtures import LISTENS_AND_SPEAKS, GameServer
from selenium.webdriver.common.by import By
from selenium.webdriver.remote.webdriver import WebDriver
from test_game_pages import new_game

from agents import language

pytestmark = pytest.mark.browser

CLASS_WORDS = re.compile(
    r"\b("
    + "|".join(sorted({*language.LABELS, *(n for names in language.NAMES.values() for n in names)}))
    + r")s?\b",
    re.I,
)
"""Any class name or synonym: no alt text may say one."""


def alt_texts(browser: WebDriver) -> list[str]:
    return [img.get_attribute("alt") or "" for img in browser.find_elements(By.TAG_NAME, "img")]


def test_axe_reports_what_a_page_gets_wrong(browser: WebDriver) -> None:
    """The check itself can fail: a picture without alt text and a button without a name."""
    browser.get(
        "data:text/html,<html lang=en><title>t</title><main><img src=x.png><button></button></main>"
    )
    found = {f["id"] for f in accessibility_findings(browser)}
    assert {"image-alt", "button-name"} <= found


def test_error_pages_pass_axe(game_server: GameServer, browser: WebDriver, shot, admin) -> None:  # type: ignore[no-untyped-def]
    browser.get(f"{game_server.url}/s/no-such-study?participant=P")
    assert "not found" in browser.title.lower()
    shot("bad-link")
    study = new_game(
        game_server,
        admin,
        roles="speaker",
        trials_per_participant=2,
        conditions=[{"name": "direct", "team": LISTENS_AND_SPEAKS}],
    )
    status = f"{game_server.url}/api/v1/studies/{study['id']}/status"
    for state in ("paused", "closed"):
        assert httpx.post(status, json={"status": state}, headers=admin).status_code == 200
        browser.get(f"{game_server.url}/s/{study['slug']}?participant=P-{state}")
        assert state in browser.title.lower()
        shot(state)


def test_game_rounds_name_pictures_by_place_and_pass_axe(  # type: ignore[no-untyped-def]
    game_server: GameServer, browser: WebDriver, shot, admin
) -> None:
    study = new_game(
        game_server,
        admin,
        roles="alternate",
        block_rounds=1,
        trials_per_participant=2,
        candidates=3,
        conditions=[{"name": "direct", "team": LISTENS_AND_SPEAKS}],
    )
    browser.get(f"{game_server.url}/s/{study['slug']}?participant=P-alt")
    click(browser, "#agree")
    said = browser.find_element(By.ID, "pictures-in-words").text
    assert "named by their place only" in said
    assert "English" in browser.find_element(By.ID, "game-language").text
    click(browser, "#start")
    for _ in range(2):
        alts = alt_texts(browser)
        assert not [a for a in alts if CLASS_WORDS.search(a)], alts
        if browser.find_elements(By.ID, "message-form"):
            marked = [a for a in alts if a.endswith(", your picture (marked)")]
            assert len(marked) == 1, alts
            places = [a.removesuffix(", your picture (marked)") for a in alts]
            assert places == ["Picture 1 of 3", "Picture 2 of 3", "Picture 3 of 3"], alts
            # A message the agent cannot read comes back once, asking for English.
            browser.find_element(By.ID, "message").send_keys("кошка на снегу")
            click(browser, "#send")
            assert "English" in browser.find_element(By.ID, "error").text
            shot("asked-for-english")
            click(browser, "#send")  # the same again: played as it is
        else:
            names = [b.accessible_name for b in browser.find_elements(By.CSS_SELECTOR, ".pick")]
            assert names == ["Picture 1 of 3", "Picture 2 of 3", "Picture 3 of 3"]
            shot("listen")
            click(browser, "#pick-1")
        assert browser.find_element(By.ID, "result")
        assert not [a for a in alt_texts(browser) if CLASS_WORDS.search(a)]
        shot("feedback")
        click(browser, "#next")
    assert browser.find_elements(By.ID, "completion-code")
    shot("done")
