"""What participants meet beyond a straight run, in headless Chromium: the Back button,
focus and screen-reader announcements, unsent labels across a reload, one heading per page,
the study's own consent and instruction texts, and instructions that match the layout on
a desktop (1280x800) and on a phone (390x844). Every page is screenshotted.
"""

from __future__ import annotations

import re

import httpx
import pytest
from conftest import click
from selenium.webdriver.common.by import By
from selenium.webdriver.remote.webdriver import WebDriver
from selenium.webdriver.support.ui import WebDriverWait
from test_participant_runs import api, fits_phone

pytestmark = pytest.mark.browser

DESKTOP = (1280, 800)
PHONE = (390, 844)
HOSTILE = (
    "# About this study\n\n"
    "We study **pictures**. <script>window.pwned = 1</script>\n\n"
    '<img src="x" onerror="window.pwned = 1">\n\n'
    "[run](javascript:window.pwned=1) and [the lab](https://lab.example.org)\n"
)


def token_study(server, admin, teams, **spec):  # type: ignore[no-untyped-def]
    body = {
        "name": "Which picture?",
        "kind": "token",
        "trials_per_participant": 3,
        "attention_checks": 0,
        "completion_code": "UX-1",
        "conditions": [{"name": "Proto-1", "team": teams["human"]}],
    }
    with api(server, admin) as client:
        response = client.post("/api/v1/studies", json={**body, **spec})
    assert response.status_code == 201, response.text
    return response.json()


def caption_study(server, admin, **spec):  # type: ignore[no-untyped-def]
    body = {
        "name": "Describe pictures",
        "kind": "caption",
        "trials_per_participant": 2,
        "completion_code": "UX-2",
    }
    with api(server, admin) as client:
        response = client.post("/api/v1/studies", json={**body, **spec})
    assert response.status_code == 201, response.text
    return response.json()


def enter(browser: WebDriver, server, study, worker: str) -> None:  # type: ignore[no-untyped-def]
    browser.get(f"{server.url}/s/{study['slug']}?participant={worker}")


def heading(browser: WebDriver) -> str:
    headings = browser.find_elements(By.TAG_NAME, "h1")
    assert len(headings) == 1, [h.text for h in headings]
    return headings[0].text


def back(browser: WebDriver) -> None:
    """The Back button; waits until whatever it shows has settled."""
    browser.execute_script("document.querySelector('main').dataset.old = 'yes'")
    browser.back()
    settled(browser)


def settled(browser: WebDriver) -> None:
    """Wait until study.js has replaced <main> with the current page (or a new document has)."""
    WebDriverWait(browser, 20).until(
        lambda b: b.execute_script(
            "const m = document.querySelector('main');"
            "return document.readyState === 'complete' && m !== null && !m.dataset.old"
        )
    )


def forward(browser: WebDriver) -> None:
    browser.execute_script("document.querySelector('main').dataset.old = 'yes'")
    browser.forward()
    settled(browser)


def visible_text(browser: WebDriver) -> str:
    return browser.find_element(By.TAG_NAME, "main").text


def test_back_stays_in_the_study_on_the_current_page(live_server, browser, admin, teams) -> None:  # type: ignore[no-untyped-def]
    study = token_study(live_server, admin, teams)
    browser.get("data:text/html,<title>platform</title><p>the recruiting platform</p>")
    enter(browser, live_server, study, "back-1")
    page = browser.current_url
    assert heading(browser) == "Which picture?"
    back(browser)
    assert browser.current_url == page and browser.find_element(By.ID, "agree")
    click(browser, "#agree")
    assert heading(browser) == "Instructions"
    back(browser)
    assert heading(browser) == "Instructions" and browser.current_url == page
    click(browser, "#start")
    click(browser, "#pick-1")
    assert "Question 2 of 3" in browser.find_element(By.ID, "progress").text
    second = browser.find_element(By.ID, "choice-form").get_attribute("action")
    for _ in range(2):  # back over both entries left in the study: each shows question 2
        back(browser)
        assert browser.current_url == page
        assert "Question 2 of 3" in browser.find_element(By.ID, "progress").text
        assert browser.find_element(By.ID, "choice-form").get_attribute("action") == second
        assert not browser.find_elements(By.CSS_SELECTOR, ".error")
    # Question 2 answered in another tab: Forward shows what is current now, question 3.
    choice = browser.find_element(By.ID, "pick-2").get_attribute("value")
    assert httpx.post(str(second), data={"choice": choice}).status_code in (200, 303)
    forward(browser)
    assert "Question 3 of 3" in browser.find_element(By.ID, "progress").text
    click(browser, "#pick-1")  # the shown question answers normally
    assert browser.find_element(By.ID, "completion-code").text
    back(browser)
    assert browser.find_element(By.ID, "completion-code").text  # done stays done


def history_length(browser: WebDriver) -> int:
    return len(browser.execute_cdp_cmd("Page.getNavigationHistory", {})["entries"])


def test_without_javascript_forms_post_and_back_shows_the_current_question(
    live_server, browser, admin, teams
) -> None:  # type: ignore[no-untyped-def]
    study = token_study(live_server, admin, teams)
    browser.execute_cdp_cmd("Emulation.setScriptExecutionDisabled", {"value": True})
    before = history_length(browser)
    enter(browser, live_server, study, "nojs-1")
    assert history_length(browser) == before + 1  # study.js would have added its own entry
    click(browser, "#agree")  # each a post and a redirect: a new document
    assert heading(browser) == "Instructions"
    click(browser, "#start")
    click(browser, "#pick-1")
    assert "Question 2 of 3" in browser.find_element(By.ID, "progress").text
    assert history_length(browser) == before + 4
    back(browser)  # to the page of question 1: the server shows question 2
    assert "Question 2 of 3" in browser.find_element(By.ID, "progress").text
    assert not browser.find_elements(By.CSS_SELECTOR, ".error")


def announced(browser: WebDriver) -> str:
    WebDriverWait(browser, 5).until(
        lambda b: b.find_element(By.ID, "announce").get_attribute("textContent")
    )
    return str(browser.find_element(By.ID, "announce").get_attribute("textContent"))


def focused_id(browser: WebDriver) -> str:
    return str(browser.execute_script("return document.activeElement.id"))


def test_focus_moves_to_the_new_question_and_it_is_announced(
    live_server, browser, admin, teams
) -> None:  # type: ignore[no-untyped-def]
    study = token_study(live_server, admin, teams)
    enter(browser, live_server, study, "focus-1")
    click(browser, "#agree")
    assert (
        focused_id(browser) == ""
        and browser.execute_script("return document.activeElement.tagName") == "H1"
    )
    assert announced(browser) == "Instructions"
    click(browser, "#start")
    for number in (1, 2, 3):
        assert focused_id(browser) == "question"
        assert announced(browser) == f"Question {number} of 3"
        live = browser.find_element(By.ID, "announce")
        assert live.get_attribute("aria-live") == "polite"
        assert live.find_element(By.XPATH, "..").tag_name == "body"  # outside the swapped <main>
        click(browser, "#pick-1")
    assert browser.execute_script("return document.activeElement.tagName") == "H1"
    assert announced(browser) == "Thank you"


def test_a_refused_label_is_focused_and_announced(live_server, browser, admin) -> None:  # type: ignore[no-untyped-def]
    study = caption_study(live_server, admin)
    enter(browser, live_server, study, "focus-2")
    click(browser, "#agree")
    click(browser, "#start")
    for i, label in enumerate(["cat", "cat", "grey"], start=1):
        browser.find_element(By.ID, f"label_{i}").send_keys(label)
    browser.find_element(By.ID, "label_2").clear()
    browser.find_element(By.ID, "label_2").send_keys("   ")  # passes `required`, not the server
    click(browser, "#submit")
    assert focused_id(browser) == "error"
    message = browser.find_element(By.ID, "error").text
    assert "label 2" in message and announced(browser) == message


def labels(browser: WebDriver) -> list[str]:
    return [
        str(browser.find_element(By.ID, f"label_{i}").get_attribute("value")) for i in (1, 2, 3)
    ]


def test_typed_labels_survive_a_reload_until_they_are_sent(live_server, browser, admin) -> None:  # type: ignore[no-untyped-def]
    study = caption_study(live_server, admin)
    enter(browser, live_server, study, "reload-1")
    click(browser, "#agree")
    click(browser, "#start")
    browser.find_element(By.ID, "label_1").send_keys("small cat")
    browser.find_element(By.ID, "label_2").send_keys("grey")
    browser.refresh()
    assert labels(browser) == ["small cat", "grey", ""]
    browser.find_element(By.ID, "label_3").send_keys("fluffy")
    click(browser, "#submit")
    assert "Picture 2 of 2" in browser.find_element(By.ID, "progress").text
    assert labels(browser) == ["", "", ""]
    browser.refresh()
    assert labels(browser) == ["", "", ""]  # the accepted ones were cleared
    kept = browser.execute_script(
        "return Object.keys(sessionStorage).filter(k => k.startsWith('protocomm:'))"
    )
    assert kept == []


def count_h1(browser: WebDriver) -> int:
    return len(browser.find_elements(By.TAG_NAME, "h1"))


def pictures_beside_the_map(browser: WebDriver) -> bool:
    """True when the pictures sit to the right of the map, False when below it."""
    space = browser.find_element(By.CSS_SELECTOR, ".space-wrap").rect
    pictures = browser.find_element(By.CSS_SELECTOR, ".choices").rect
    if pictures["x"] >= space["x"] + space["width"] - 1:
        return True
    assert pictures["y"] >= space["y"] + space["height"] - 1, (space, pictures)
    return False


@pytest.mark.parametrize("size", [DESKTOP, PHONE], ids=["desktop", "phone"])
def test_every_token_page_on_desktop_and_phone(
    live_server, browser, shot, admin, teams, size
) -> None:  # type: ignore[no-untyped-def]
    """Preview, consent (the study's own Markdown, contact, approval), instructions saying
    where the pictures are and what attention checks ask, the questions, done, declined."""
    browser.set_window_size(*size)
    wide = size == DESKTOP
    study = token_study(
        live_server,
        admin,
        teams,
        attention_checks=1,
        consent_text=HOSTILE,
        researcher_contact="Dr Ada Example <ada@lab.example.org>",
        ethics_approval="Example University ethics board, approval EX-2026-17",
    )
    browser.get(f"{live_server.url}/s/{study['slug']}?assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE")
    assert count_h1(browser) == 1 and fits_phone(browser)
    assert pictures_beside_the_map(browser) == wide
    shot("preview")

    enter(browser, live_server, study, f"pages-{size[0]}")
    assert heading(browser) == "Which picture?" and fits_phone(browser)
    consent = browser.find_element(By.ID, "consent-text")
    assert consent.find_element(By.TAG_NAME, "h2").text == "About this study"
    assert consent.find_element(By.TAG_NAME, "strong").text == "pictures"
    assert "<script>" in consent.text  # shown as text, never run
    assert browser.execute_script("return window.pwned") is None
    links = consent.find_elements(By.TAG_NAME, "a")
    assert [a.get_attribute("href") for a in links if a.get_attribute("href")] == [
        "https://lab.example.org/"
    ]
    assert all(a.get_attribute("rel") == "noopener noreferrer" for a in links)
    assert all(a.get_attribute("target") == "_blank" for a in links)
    contact = browser.find_element(By.ID, "researcher-contact")
    assert contact.find_element(By.TAG_NAME, "a").get_attribute("href") == (
        "mailto:ada@lab.example.org"
    )
    assert "EX-2026-17" in browser.find_element(By.ID, "ethics-approval").text
    shot("consent")

    click(browser, "#agree")
    assert heading(browser) == "Instructions" and fits_phone(browser)
    text = visible_text(browser)
    assert ("to the right of the map" in text) == wide
    assert ("below the map" in text) == (not wide)
    assert "left" not in text and "above" not in text
    assert "attention-check questions one picture is of a named kind" in text
    shot("instructions")

    click(browser, "#start")
    for number in range(1, 5):
        assert f"Question {number} of 4" in browser.find_element(By.ID, "progress").text
        assert count_h1(browser) == 1 and fits_phone(browser)
        assert pictures_beside_the_map(browser) == wide
        shot(f"question-{number}")
        click(browser, "#pick-1")
    assert heading(browser) and browser.find_element(By.ID, "completion-code")
    assert fits_phone(browser)
    shot("done")

    enter(browser, live_server, study, f"declines-{size[0]}")
    click(browser, "#decline")
    assert heading(browser) == "Thank you" and fits_phone(browser)
    shot("declined")
    browser.get(f"{live_server.url}/p/not-a-participant")
    assert heading(browser) == "Sorry" and fits_phone(browser)
    shot("error")


@pytest.mark.parametrize("size", [DESKTOP, PHONE], ids=["desktop", "phone"])
def test_every_caption_page_on_desktop_and_phone(live_server, browser, shot, admin, size) -> None:  # type: ignore[no-untyped-def]
    """The default consent text, the study's own instructions (Markdown), the attention
    check, a refused label, done."""
    browser.set_window_size(*size)
    study = caption_study(
        live_server,
        admin,
        attention_checks=1,
        instructions_text="Describe each picture in **three** words.\n\n- be quick\n- be honest",
    )
    browser.get(f"{live_server.url}/s/{study['slug']}?assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE")
    assert count_h1(browser) == 1 and fits_phone(browser)
    assert "be honest" in visible_text(browser)
    shot("preview")
    enter(browser, live_server, study, f"captions-{size[0]}")
    assert "This is a research study" in browser.find_element(By.ID, "consent-text").text
    assert not browser.find_elements(By.ID, "study-details")  # no contact or approval given
    assert count_h1(browser) == 1 and fits_phone(browser)
    shot("consent")
    click(browser, "#agree")
    assert heading(browser) == "Instructions" and fits_phone(browser)
    items = browser.find_elements(By.CSS_SELECTOR, "#instructions-text li")
    assert [li.text for li in items] == ["be quick", "be honest"]
    assert "they name a word to type in the first box" in visible_text(browser)
    shot("instructions")
    click(browser, "#start")
    for number in range(1, 4):
        check = re.search(r"type the word (\w+) in the first box", visible_text(browser))
        title = "Attention check" if check else "Describe this picture"
        assert heading(browser) == title and fits_phone(browser)
        first = check.group(1) if check else "kitten"
        shot(f"picture-{number}" + ("-check" if check else ""))
        if number == 1:
            for i, label in enumerate([first, "Kitten", "grey"], start=1):
                browser.find_element(By.ID, f"label_{i}").send_keys(label)
            browser.find_element(By.ID, "label_2").clear()
            browser.find_element(By.ID, "label_2").send_keys(" ")
            click(browser, "#submit")
            assert count_h1(browser) == 1 and browser.find_element(By.ID, "error")
            shot("refused-label")
            browser.find_element(By.ID, "label_2").clear()
        else:
            browser.find_element(By.ID, "label_1").send_keys(first)
        browser.find_element(By.ID, "label_2").send_keys("small")
        browser.find_element(By.ID, "label_3").clear()
        browser.find_element(By.ID, "label_3").send_keys("grey")
        click(browser, "#submit")
    assert count_h1(browser) == 1 and fits_phone(browser)
    shot("done")
