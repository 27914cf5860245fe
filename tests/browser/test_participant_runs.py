"""Whole participant runs and an experimenter's export, in headless Chromium.

Every page is screenshotted into test-artifacts/browser/; participant pages are checked
for leaked answers (held-out class names, dataset ids, which picture is right).
"""

from __future__ import annotations

import csv
import io
import json
import re
import time

import httpx
import pytest
from conftest import click, picks, walk_over_http
from selenium.webdriver.common.by import By
from selenium.webdriver.remote.webdriver import WebDriver

from agents import data

pytestmark = pytest.mark.browser

DATASET_ID = re.compile(r"(test|train)-\d{5}")


def api(server, admin: dict[str, str]) -> httpx.Client:  # type: ignore[no-untyped-def]
    return httpx.Client(base_url=server.url, headers=admin, follow_redirects=True, timeout=30)


def fits_phone(browser: WebDriver) -> bool:
    width = browser.execute_script("return document.documentElement.scrollWidth")
    return int(width) <= int(browser.execute_script("return window.innerWidth"))


def test_token_interpretation_run(live_server, browser, shot, admin, teams) -> None:  # type: ignore[no-untyped-def]
    with api(live_server, admin) as client:
        study = client.post(
            "/api/v1/studies",
            json={
                "name": "Which picture?",
                "kind": "token",
                "trials_per_participant": 3,
                "attention_checks": 1,
                "completion_code": "PC-2021",
                "conditions": [{"name": "Proto-1", "team": teams["human"]}],
            },
        ).json()
    entry = f"{live_server.url}/s/{study['slug']}"
    browser.get(f"{entry}?assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE&hitId=H1")
    assert "Preview" in browser.page_source
    shot("preview")
    browser.get(f"{entry}?workerId=BROWSERW&assignmentId=A1&hitId=H1")
    assert "Consent to take part" in browser.page_source
    shot("consent")
    browser.execute_script("window.sameDocument = true")
    click(browser, "#agree")
    shot("instructions")
    click(browser, "#start")
    pages = []
    for number in range(1, 5):
        assert f"Question {number} of 4" in browser.find_element(By.ID, "progress").text
        assert browser.find_element(By.CSS_SELECTOR, "svg.space")
        images = [
            i.get_attribute("src") for i in browser.find_elements(By.CSS_SELECTOR, ".pick img")
        ]
        assert len(images) == 2
        pages.append((browser.page_source, images))
        shot(f"trial-{number}")
        click(browser, "#pick-1")
    assert browser.find_element(By.ID, "completion-code").text == "PC-2021"
    shot("done")
    # study.js sent every form in the background: no page load from consent to the code.
    assert browser.execute_script("return window.sameDocument === true")
    browser.refresh()  # a reload after finishing shows the code again, records nothing new
    assert "PC-2021" in browser.page_source
    with api(live_server, admin) as client:
        export = client.get(f"/api/v1/studies/{study['id']}/export/responses.csv").text
    rows = list(csv.DictReader(io.StringIO(export)))
    assert len(rows) == 4
    for row, (html, images) in zip(rows, pages):
        visible = browser_text(html)
        for cls in (row["target_class"], row["distractor_class"]):
            if row["attention_check"] == "0":
                assert not re.search(rf"\b{cls}\b", visible, re.IGNORECASE), cls
        assert not DATASET_ID.search(html)
        assert all(not DATASET_ID.search(src) for src in images)
        assert "correct" not in html.lower() and "target" not in html.lower()


def browser_text(html: str) -> str:
    return re.sub(r"<[^>]+>", " ", html)


def test_caption_run_on_a_phone(live_server, browser, shot, admin) -> None:  # type: ignore[no-untyped-def]
    browser.set_window_size(390, 844)
    with api(live_server, admin) as client:
        study = client.post(
            "/api/v1/studies",
            json={
                "name": "Describe pictures",
                "kind": "caption",
                "trials_per_participant": 2,
                "attention_checks": 1,
                "redirect_url": "https://app.prolific.com/submissions/complete?cc=ABC123",
            },
        ).json()
    browser.get(f"{live_server.url}/s/{study['slug']}?PROLIFIC_PID=PHONE1&STUDY_ID=S&SESSION_ID=X")
    assert fits_phone(browser)
    shot("consent-phone")
    click(browser, "#agree")
    shot("instructions-phone")
    click(browser, "#start")
    for number in range(1, 4):
        assert f"Picture {number} of 3" in browser.page_source
        assert fits_phone(browser)
        assert not DATASET_ID.search(browser.page_source)
        shot(f"picture-{number}")
        check = re.search(r"type the word <strong>(\w+)</strong>", browser.page_source)
        first = check.group(1) if check else "kitten"
        if number == 1:  # spaces pass the browser's `required`, the server refuses them
            fill(browser, [first, "   ", "grey"])
            assert "label 2 is empty" in browser.find_element(By.ID, "error").text
            shot("label-error")
        fill(browser, [first, "small", "grey"])
    link = browser.find_element(By.ID, "continue")
    assert link.get_attribute("href").endswith("cc=ABC123")
    shot("done-phone")
    with api(live_server, admin) as client:
        export = client.get(f"/api/v1/studies/{study['id']}/export/captions.csv").text
    rows = list(csv.DictReader(io.StringIO(export)))
    assert len(rows) == 3 and {r["worker_id"] for r in rows} == {"PHONE1"}
    assert all(r["class"] in data.CLASSES for r in rows)


def fill(browser: WebDriver, labels: list[str]) -> None:
    for i, label in enumerate(labels, start=1):
        box = browser.find_element(By.ID, f"label_{i}")
        box.clear()
        box.send_keys(label)
    click(browser, "#submit")


def test_experimenter_creates_analyses_and_exports(
    live_server, browser, shot, admin, teams
) -> None:  # type: ignore[no-untyped-def]
    from service_fixtures import ADMIN_TOKEN

    browser.get(f"{live_server.url}/admin")
    shot("login")
    browser.find_element(By.ID, "token").send_keys("not-the-token")
    click(browser, "#login")
    assert "not the admin token" in browser.page_source
    browser.find_element(By.ID, "token").send_keys(ADMIN_TOKEN)
    click(browser, "#login")
    shot("dashboard")
    browser.find_element(By.ID, "name").send_keys("Human study")
    browser.find_element(By.ID, "completion_code").send_keys("HS-1")
    browser.find_element(By.ID, "trials").clear()
    browser.find_element(By.ID, "trials").send_keys("2")
    browser.find_element(By.ID, "conditions").send_keys(
        f"BERT = baseline\nProto-1 = {teams['human']}"
    )
    shot("new-study-form")
    click(browser, "#create")
    assert "Human study" in browser.find_element(By.TAG_NAME, "h1").text
    slug = re.search(r"/s/([\w-]+)\?participant", browser.page_source).group(1)
    for i in range(4):
        walk_over_http(live_server.url, slug, f"worker-{i}", picks(i % 2))
    browser.refresh()
    counts = browser.find_element(By.ID, "counts").text
    assert "BERT" in counts and "Proto-1" in counts
    shot("study")
    click(browser, "#analyze")
    assert "vs pooled others" in browser.find_element(By.ID, "analysis").text
    shot("analysis")
    browser.find_element(By.ID, "export-responses").click()  # a download: no new page
    target = browser.downloads / "study-1-responses.csv"  # type: ignore[attr-defined]
    deadline = time.monotonic() + 15
    while not target.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    rows = list(csv.DictReader(io.StringIO(target.read_text())))
    assert len(rows) == 8 and {r["group"] for r in rows} == {"BERT", "Proto-1"}
    required = (
        "study_id, participant_id, worker_id, group, trial_index, target_image, "
        "distractor_image, chosen_image, correct, started_at, submitted_at, duration_ms"
    )
    assert set(required.split(", ")) <= set(rows[0])
    click(browser, "#status-paused")
    assert browser.find_element(By.ID, "study-status").text == "paused"
    shot("paused")
    assert json.loads(httpx.get(f"{live_server.url}/health").text)["status"] in ("ok", "degraded")
