"""A newcomer's first session on the admin pages, in headless Chromium.

Log in, create a token study with the team picker, edit a setting, run a pilot, watch
the counts update without a reload as a participant answers, analyze, and create a
caption study. Every page is screenshotted into test-artifacts/browser/.
"""

from __future__ import annotations

import re

import pytest
from conftest import click, picks, walk_over_http
from selenium.webdriver.common.by import By
from selenium.webdriver.remote.webdriver import WebDriver
from selenium.webdriver.support.ui import Select, WebDriverWait

pytestmark = pytest.mark.browser


def type_into(browser: WebDriver, element_id: str, text: str) -> None:
    box = browser.find_element(By.ID, element_id)
    box.clear()
    box.send_keys(text)


def started(browser: WebDriver, group: str) -> str:
    row = browser.find_element(By.CSS_SELECTOR, f'#counts tr[data-group="{group}"]')
    return str(row.find_element(By.CSS_SELECTOR, '[data-field="started"]').text)


def test_newcomer_creates_edits_pilots_and_watches_counts(  # type: ignore[no-untyped-def]
    live_server, browser, shot, teams
) -> None:
    from service_fixtures import ADMIN_TOKEN

    browser.get(f"{live_server.url}/admin")
    assert browser.find_element(By.TAG_NAME, "h1").text == "Experimenter login"
    shot("login")
    type_into(browser, "token", ADMIN_TOKEN)
    click(browser, "#login")
    shot("dashboard")

    # A token study: the picker offers the 2-D team (not the caption readers) and adds groups.
    picker = browser.find_element(By.ID, "conditions-teams").text
    assert teams["human"] in picker and teams["zero-shot"] not in picker
    type_into(browser, "name", "Newcomer token study")
    type_into(browser, "trials", "3")
    browser.find_element(By.CSS_SELECTOR, '[data-add-group="BERT = baseline"]').click()
    team_line = f"{teams['human'].rsplit('/', 1)[-1]} = {teams['human']}"
    browser.find_element(By.CSS_SELECTOR, f'[data-add-group="{team_line}"]').click()
    groups = browser.find_element(By.ID, "conditions").get_attribute("value")
    assert groups == f"BERT = baseline\n{team_line}"
    type_into(browser, "researcher_contact", "newcomer@example.org")
    shot("new-token-study")
    click(browser, "#create")
    assert browser.find_element(By.TAG_NAME, "h1").text == "Newcomer token study"
    assert browser.find_element(By.ID, "setting-completion_codes").text == "per-participant"
    assert len(browser.find_elements(By.CSS_SELECTOR, "#design tr")) == 1 + 2 * 12
    shot("token-study")
    study_url = browser.current_url

    # Edit a setting before anyone started.
    browser.find_element(By.CSS_SELECTOR, "#edit summary").click()
    type_into(browser, "edit-trials", "2")
    type_into(browser, "edit-ethics_approval", "Example IRB 2026-7")
    shot("edit-form")
    click(browser, "#save-settings")
    assert "Settings saved." in browser.find_element(By.ID, "edited").text
    assert browser.find_element(By.ID, "setting-trials_per_participant").text == "2"
    assert browser.find_element(By.ID, "setting-ethics_approval").text == "Example IRB 2026-7"
    shot("edited")

    # A pilot run from the page, answered by the team's listener; the counts include it.
    type_into(browser, "pilot-participants", "4")
    Select(browser.find_element(By.ID, "pilot-team")).select_by_value(teams["human"])
    click(browser, "#run-pilot")
    assert "4 simulated participant(s) ran" in browser.find_element(By.ID, "piloted").text
    assert started(browser, "BERT") == "2"
    shot("after-pilot")

    # Without pilots the counts are zero, and update live when a real participant starts.
    browser.get(study_url.split("?")[0])
    assert started(browser, "BERT") == "0"
    slug = re.search(r"/s/([\w-]+)\?participant", browser.page_source).group(1)
    walk_over_http(live_server.url, slug, "real-1", picks(0))
    WebDriverWait(browser, 20).until(lambda b: b.find_element(By.ID, "total-started").text == "1")
    assert "Updated" in browser.find_element(By.ID, "counts-updated").text
    shot("counts-live")
    # A single group's analysis is a binomial test against chance.
    Select(browser.find_element(By.ID, "baseline")).select_by_value("")
    click(browser, "#analyze")
    assert "No comparison between groups" in browser.find_element(By.ID, "analysis").text
    assert "Time-filtered" in browser.find_element(By.ID, "filter-note").text
    assert browser.find_elements(By.ID, "settings-fixed")  # a participant started
    browser.find_element(By.ID, "analysis").location_once_scrolled_into_view  # noqa: B018
    shot("analysis")

    # A caption study: the team picker is for token studies only.
    browser.get(f"{live_server.url}/admin")
    Select(browser.find_element(By.ID, "kind")).select_by_value("caption")
    assert not browser.find_element(By.ID, "conditions-teams").is_displayed()
    # Only the caption study's settings show: no held-out pairs, no game settings.
    assert browser.find_element(By.ID, "classes").is_displayed()
    for other in ("pairs", "sigma", "roles"):
        assert not browser.find_element(By.ID, other).is_displayed(), other
    type_into(browser, "name", "Newcomer caption study")
    type_into(browser, "trials", "3")
    type_into(browser, "classes", "cat, dog, ship")
    type_into(browser, "consent_text", "Your captions are **anonymous**.")
    shot("new-caption-study")
    click(browser, "#create")
    assert browser.find_element(By.TAG_NAME, "h1").text == "Newcomer caption study"
    assert browser.find_element(By.ID, "setting-classes").text == "cat, dog, ship"
    offered = browser.find_element(By.ID, "eval-team").text
    assert teams["zero-shot"] in offered and teams["human"] not in offered
    type_into(browser, "pilot-participants", "3")
    click(browser, "#run-pilot")
    assert started(browser, "all") == "3"
    shot("caption-study")
