"""Two experimenters on one server, in headless Chromium (issue 34): an admin makes their
accounts on the users page, each logs in and makes a study, and neither sees the other's."""

from __future__ import annotations

import pytest
from conftest import click
from selenium.webdriver.common.by import By
from selenium.webdriver.remote.webdriver import WebDriver
from selenium.webdriver.support.ui import Select
from test_admin_pages import type_into

pytestmark = pytest.mark.browser

PASSWORD = "owl-bench-lantern-7731"


def _heading(browser: WebDriver) -> str:
    return str(browser.find_element(By.TAG_NAME, "h1").text)


def _log_in(browser: WebDriver, url: str, name: str) -> None:
    browser.get(f"{url}/admin/login")
    type_into(browser, "name", name)
    type_into(browser, "password", PASSWORD)
    click(browser, "#login-password")
    assert _heading(browser) == "Studies"
    assert browser.find_element(By.ID, "signed-in").text == f"{name} (experimenter)"


def _make_study(browser: WebDriver, name: str) -> str:
    """A token study from the dashboard's form; returns its page's URL."""
    type_into(browser, "name", name)
    type_into(browser, "trials", "3")
    browser.find_element(By.CSS_SELECTOR, '[data-add-group="BERT = baseline"]').click()
    click(browser, "#create")
    assert _heading(browser) == name
    assert browser.find_element(By.ID, "study-owner").text.startswith("Owner: ")
    return str(browser.current_url)


def _listed(browser: WebDriver, url: str) -> list[str]:
    browser.get(f"{url}/admin")
    return [a.text for a in browser.find_elements(By.CSS_SELECTOR, "#studies td a")]


def test_two_experimenters_each_see_only_their_own_study(  # type: ignore[no-untyped-def]
    live_server, browser, shot
) -> None:
    from service_fixtures import ADMIN_TOKEN

    url = live_server.url
    browser.get(f"{url}/admin/login")
    type_into(browser, "token", ADMIN_TOKEN)
    click(browser, "#login")
    click(browser, "#users-link")
    assert _heading(browser) == "Users"
    for name in ("alice", "bob"):
        type_into(browser, "new-user-name", name)
        type_into(browser, "new-user-password", PASSWORD)
        Select(browser.find_element(By.ID, "new-user-role")).select_by_value("experimenter")
        click(browser, "#create-user")
        assert f"{name} can log in now" in browser.find_element(By.ID, "notice").text
    shot("users")
    click(browser, 'form[action="/admin/logout"] button')

    _log_in(browser, url, "alice")
    alice_study = _make_study(browser, "Alice study")
    shot("alice-study")
    click(browser, 'form[action="/admin/logout"] button')

    _log_in(browser, url, "bob")
    _make_study(browser, "Bob study")
    assert _listed(browser, url) == ["Bob study"]
    shot("bob-dashboard")
    browser.get(alice_study)  # Alice's study's own address: as if it did not exist
    assert "no study with id" in browser.page_source
    assert "Alice study" not in browser.page_source
    shot("bob-on-alice-study")
    browser.get(f"{url}/admin")
    click(browser, 'form[action="/admin/logout"] button')

    _log_in(browser, url, "alice")
    assert _listed(browser, url) == ["Alice study"]
    # The admin sees both, and the audit trail says who made which.
    browser.delete_all_cookies()
    browser.get(f"{url}/admin/login")
    type_into(browser, "token", ADMIN_TOKEN)
    click(browser, "#login")
    assert sorted(_listed(browser, url)) == ["Alice study", "Bob study"]
    click(browser, "#audit-link")
    rows = [r.text for r in browser.find_elements(By.CSS_SELECTOR, "#audit tr")]
    assert any("alice study_created" in r and "name=Alice study" in r for r in rows), rows
    assert any("bob study_created" in r and "name=Bob study" in r for r in rows), rows
    shot("audit")
