"""Accessibility of a token trial in headless Chromium: the map's text alternative names the
labelled points nearest the "?" (as a sighted person reads them off the map), and the
unselected picture buttons' edge has a contrast of at least 3:1 (WCAG 1.4.11)."""

from __future__ import annotations

import re

import pytest
from conftest import click
from selenium.webdriver.common.by import By
from test_participant_runs import api

pytestmark = pytest.mark.browser

RGB = re.compile(r"rgba?\((\d+), (\d+), (\d+)")


def luminance(css: str) -> float:
    found = RGB.match(css)
    assert found, css
    channels = [int(c) / 255 for c in found.groups()]
    linear = [c / 12.92 if c <= 0.03928 else ((c + 0.055) / 1.055) ** 2.4 for c in channels]
    return 0.2126 * linear[0] + 0.7152 * linear[1] + 0.0722 * linear[2]


def contrast(a: str, b: str) -> float:
    high, low = sorted((luminance(a), luminance(b)), reverse=True)
    return (high + 0.05) / (low + 0.05)


def test_a_token_trial_tells_its_map_in_words_and_its_buttons_stand_out(
    live_server, browser, shot, admin, teams
) -> None:  # type: ignore[no-untyped-def]
    with api(live_server, admin) as client:
        study = client.post(
            "/api/v1/studies",
            json={
                "name": "Access",
                "kind": "token",
                "trials_per_participant": 1,
                "conditions": [{"name": "Proto-1", "team": teams["human"]}],
            },
        ).json()
    browser.get(f"{live_server.url}/s/{study['slug']}?participant=P-access")
    click(browser, "#agree")
    click(browser, "#start")
    space = browser.find_element(By.CSS_SELECTOR, "svg.space")
    said = space.get_attribute("aria-label") or ""
    labels = {t.text for t in space.find_elements(By.CSS_SELECTOR, "text.label tspan, text.label")}
    nearest = said.split("Nearest the ?: ")[1].rstrip(".").split(", then ")
    assert said.startswith("A map of messages: ") and 1 <= len(nearest) <= 3
    shown = " ".join(labels)
    for names in nearest:  # only names the map shows
        for name in names.removesuffix(" (one point)").split(" and "):
            assert name in shown, (name, shown)
    page = browser.execute_script("return getComputedStyle(document.body).backgroundColor")
    pick = browser.find_element(By.ID, "pick-2")  # not focused, not hovered
    edge = pick.value_of_css_property("border-top-color")
    inside = pick.value_of_css_property("background-color")
    assert min(contrast(edge, page), contrast(edge, inside)) >= 3
    shot("token-trial")
