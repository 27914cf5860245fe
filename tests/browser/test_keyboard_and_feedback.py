"""A participant with the keyboard alone (Tab, Shift+Tab, Enter, typing) through a caption,
a token and a game study entered from MTurk, to the done page's Submit HIT; and a game's
feedback page that a reload and Back show again (study.js keeps the address honest).

Screenshots go to test-artifacts/browser/.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlencode

import pytest
from conftest import click
from game_fixtures import LISTENS_AND_SPEAKS, GameServer
from live_server import serve_in_thread
from selenium.common.exceptions import WebDriverException
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys
from selenium.webdriver.remote.webdriver import WebDriver
from selenium.webdriver.support.ui import WebDriverWait
from service_fixtures import make_settings
from test_game_pages import marked_label, new_game
from test_mturk_frame import StandIn, _serve_stand_in
from test_participant_runs import api
from test_participant_ux import back, settled

pytestmark = pytest.mark.browser


@pytest.fixture
def mturk() -> Iterator[StandIn]:
    with _serve_stand_in() as stand_in:
        yield stand_in


@pytest.fixture
def server(installed, game_models, embedder, teams, tmp_path: Path, mturk: StandIn):  # type: ignore[no-untyped-def]
    """The app on the game models, accepting the stand-in as MTurk's ``turkSubmitTo``."""
    from app.main import create_app

    settings = make_settings(
        installed,
        f"sqlite:///{tmp_path / 'keys.db'}",
        models_dir=game_models,
        extra_turk_submit_origins=[mturk.origin],
    )
    app = create_app(settings)
    app.state.resources._embedder = embedder
    with serve_in_thread(app) as url:
        yield GameServer(url, app)


def focused(browser: WebDriver) -> str:
    return str(browser.execute_script("return document.activeElement.id"))


def tab_to(browser: WebDriver, element_id: str, backwards: bool = False) -> None:
    """Press Tab (or Shift+Tab) until the element has the focus; at most 30 presses."""
    for _ in range(30):
        if focused(browser) == element_id:
            return
        keys = ActionChains(browser)
        if backwards:
            keys.key_down(Keys.SHIFT).send_keys(Keys.TAB).key_up(Keys.SHIFT)
        else:
            keys.send_keys(Keys.TAB)
        keys.perform()
    raise AssertionError(f"Tab never reached #{element_id} (focus on #{focused(browser)})")


def press(browser: WebDriver, element_id: str, key: str = Keys.ENTER) -> None:
    """Tab to the control and press Enter on it; wait until the next page has settled."""
    tab_to(browser, element_id)
    browser.execute_script("document.querySelector('main').dataset.old = 'yes'")
    ActionChains(browser).send_keys(key).perform()
    settled(browser)


def type_in(browser: WebDriver, element_id: str, text: str) -> None:
    tab_to(browser, element_id)
    ActionChains(browser).send_keys(text).perform()


def enter_from_mturk(browser: WebDriver, server: GameServer, mturk: StandIn, study: dict) -> None:
    ids = {"workerId": f"KEYS-{study['kind']}", "assignmentId": "A1", "hitId": "H1"}
    browser.get(
        f"{server.url}/s/{study['slug']}?{urlencode({**ids, 'turkSubmitTo': mturk.origin})}"
    )
    press(browser, "agree")
    press(browser, "start")


def submit_hit(browser: WebDriver, mturk: StandIn, shot, kind: str) -> None:  # type: ignore[no-untyped-def]
    """On the done page (shown inline): the focused Submit HIT stays in the Tab order."""
    assert browser.find_element(By.ID, "completion-code").text
    assert focused(browser) == "submit-hit"
    assert browser.find_element(By.ID, "submit-hit").get_attribute("tabindex") is None
    shot(f"done-{kind}")
    ActionChains(browser).send_keys(Keys.TAB).perform()
    tab_to(browser, "submit-hit", backwards=True)  # away and back again
    ActionChains(browser).send_keys(Keys.ENTER).perform()
    WebDriverWait(browser, 20, ignored_exceptions=(WebDriverException,)).until(
        lambda b: "HIT submitted" in b.page_source
    )
    assert mturk.submissions[-1]["assignmentId"] == ["A1"]


def test_a_caption_study_with_the_keyboard_alone(server, browser, shot, admin, mturk) -> None:  # type: ignore[no-untyped-def]
    with api(server, admin) as client:
        study = client.post(
            "/api/v1/studies",
            json={
                "name": "Keys",
                "kind": "caption",
                "trials_per_participant": 2,
                "attention_checks": 0,
            },
        ).json()
    enter_from_mturk(browser, server, mturk, study)
    while not browser.find_elements(By.ID, "completion-code"):
        for i, word in enumerate(("small", "furry", "animal"), start=1):
            type_in(browser, f"label_{i}", word)
        press(browser, "submit")
    submit_hit(browser, mturk, shot, "caption")


def test_a_token_study_with_the_keyboard_alone(server, browser, shot, admin, mturk, teams) -> None:  # type: ignore[no-untyped-def]
    with api(server, admin) as client:
        study = client.post(
            "/api/v1/studies",
            json={
                "name": "Keys",
                "kind": "token",
                "trials_per_participant": 2,
                "conditions": [{"name": "Proto-1", "team": teams["human"]}],
            },
        ).json()
    enter_from_mturk(browser, server, mturk, study)
    while not browser.find_elements(By.ID, "completion-code"):
        press(browser, "pick-2")
    submit_hit(browser, mturk, shot, "token")


def test_a_game_with_the_keyboard_alone(server, browser, shot, admin, mturk) -> None:  # type: ignore[no-untyped-def]
    study = new_game(
        server,
        admin,
        roles="alternate",
        block_rounds=1,
        trials_per_participant=2,
        candidates=3,
        conditions=[{"name": "direct", "team": LISTENS_AND_SPEAKS}],
    )
    enter_from_mturk(browser, server, mturk, study)
    for _ in range(2):
        if browser.find_elements(By.ID, "message-form"):
            type_in(browser, "message", marked_label(browser, server))
            press(browser, "send")
        else:
            press(browser, "pick-1")
        assert browser.find_element(By.ID, "result").text in ("Right!", "Not this time")
        assert focused(browser) == "next"  # focused, and still in the Tab order:
        ActionChains(browser).send_keys(Keys.TAB).perform()
        tab_to(browser, "next", backwards=True)
        shot("feedback")
        press(browser, "next")
    submit_hit(browser, mturk, shot, "game")


def test_reload_and_back_show_the_same_feedback(game_server, browser, shot, admin) -> None:  # type: ignore[no-untyped-def]
    study = new_game(
        game_server,
        admin,
        roles="listener",
        trials_per_participant=2,
        candidates=3,
        conditions=[{"name": "direct", "team": LISTENS_AND_SPEAKS}],
    )
    browser.get(f"{game_server.url}/s/{study['slug']}?participant=P-reload")
    click(browser, "#agree")
    click(browser, "#start")
    browser.execute_script("window.sameDocument = true")
    click(browser, "#pick-1")  # sent in the background: the feedback is shown inline
    assert browser.execute_script("return window.sameDocument === true")
    result = browser.find_element(By.ID, "result").text
    picked = browser.find_element(By.CSS_SELECTOR, "#picked img").get_attribute("src")
    assert "/feedback/" in browser.current_url  # the page's own address
    feedback_url = browser.current_url
    browser.refresh()
    settled(browser)
    assert browser.current_url == feedback_url
    assert browser.find_element(By.ID, "result").text == result
    assert browser.find_element(By.CSS_SELECTOR, "#picked img").get_attribute("src") == picked
    shot("feedback-reloaded")
    click(browser, "#next")
    assert "Round 2 of 2" in browser.find_element(By.ID, "progress").text
    back(browser)  # Back from round 2: the same feedback of round 1
    assert browser.current_url == feedback_url
    assert browser.find_element(By.ID, "result").text == result
    assert "Round 1 of 2" in browser.find_element(By.ID, "progress").text
    shot("feedback-after-back")


def counter(browser: WebDriver, element_id: str) -> str:
    shown = browser.find_element(By.ID, element_id)
    return str(shown.text) if shown.is_displayed() else ""


def test_text_boxes_say_their_limit_and_count_near_it(game_server, browser, shot, admin) -> None:  # type: ignore[no-untyped-def]
    with api(game_server, admin) as client:
        caption = client.post(
            "/api/v1/studies",
            json={"name": "Count", "kind": "caption", "trials_per_participant": 1},
        ).json()
    browser.get(f"{game_server.url}/s/{caption['slug']}?participant=P-count")
    click(browser, "#agree")
    click(browser, "#start")
    assert "Each label may have up to 60 characters." in browser.page_source
    box = browser.find_element(By.ID, "label_2")
    box.send_keys("a" * 47)
    assert counter(browser, "label_2-count") == ""  # far from the limit: no counter
    box.send_keys("b")
    assert counter(browser, "label_2-count") == "48 of 60 characters"
    box.send_keys("c" * 20)  # the box takes 60, and says so
    assert len(box.get_attribute("value") or "") == 60
    assert counter(browser, "label_2-count") == "60 of 60 characters: the limit, nothing more fits"
    assert "full" in (browser.find_element(By.ID, "label_2-count").get_attribute("class") or "")
    shot("label-at-limit")

    game = new_game(
        game_server,
        admin,
        roles="speaker",
        trials_per_participant=1,
        conditions=[{"name": "direct", "team": LISTENS_AND_SPEAKS}],
    )
    browser.get(f"{game_server.url}/s/{game['slug']}?participant=P-count")
    click(browser, "#agree")
    click(browser, "#start")
    assert counter(browser, "message-count") == "Up to 500 characters."
    message = browser.find_element(By.ID, "message")
    assert "message-count" in (message.get_attribute("aria-describedby") or "")
    message.send_keys("a cat " * 70)  # 420 characters
    assert counter(browser, "message-count") == "420 of 500 characters"
    message.send_keys("x" * 100)
    assert counter(browser, "message-count").startswith("500 of 500 characters: the limit")
    shot("message-at-limit")
