"""Experimenter logins in headless Chromium (issue 17): a guesser on the same address does
not lock out a browser that logged in before, and a cookie kept past logout opens nothing."""

from __future__ import annotations

import httpx
import pytest
from conftest import click
from selenium.webdriver.common.by import By
from selenium.webdriver.remote.webdriver import WebDriver

from app.services.auth import COOKIE, DEVICE_COOKIE

pytestmark = pytest.mark.browser


def _submit(browser: WebDriver, css: str) -> str:
    """Click a submit button, wait for the next page; returns its heading."""
    click(browser, css)
    return str(browser.find_element(By.TAG_NAME, "h1").text)


def _log_in(browser: WebDriver, url: str, token: str) -> str:
    """Submit the login form; returns the heading of the page that answers."""
    browser.get(f"{url}/admin/login")
    box = browser.find_element(By.ID, "token")
    box.clear()
    box.send_keys(token)
    return _submit(browser, "#login")


def test_a_known_browser_survives_a_guesser_and_logout_ends_its_session(  # type: ignore[no-untyped-def]
    live_server, browser, shot
) -> None:
    from service_fixtures import ADMIN_TOKEN

    url = live_server.url
    assert _log_in(browser, url, ADMIN_TOKEN) != "Experimenter login"
    assert browser.get_cookie(DEVICE_COOKIE) is not None
    session = browser.get_cookie(COOKIE)
    assert session is not None and session["httpOnly"] and session["sameSite"] == "Strict"
    assert _submit(browser, 'form[action="/admin/logout"] button') == "Experimenter login"
    # The session cookie kept past logout (a copy) opens nothing.
    browser.add_cookie({"name": COOKIE, "value": session["value"], "path": "/"})
    browser.get(f"{url}/admin")
    assert browser.find_element(By.TAG_NAME, "h1").text == "Experimenter login"
    # A guesser on the same address (loopback) locks that address out ...
    for i in range(10):
        httpx.post(f"{url}/admin/login", data={"token": f"guess-{i}"})
    locked = httpx.post(f"{url}/admin/login", data={"token": ADMIN_TOKEN})
    assert locked.status_code == 429 and int(locked.headers["retry-after"]) > 0
    # ... but not this browser, which holds its device cookie.
    assert _log_in(browser, url, ADMIN_TOKEN) != "Experimenter login"
    shot("dashboard-after-guesser")
    # A browser that never logged in here waits like the guesser.
    browser.delete_all_cookies()
    assert _log_in(browser, url, ADMIN_TOKEN) == "Experimenter login"
    assert "too many failed logins" in browser.page_source
    shot("login-locked")
