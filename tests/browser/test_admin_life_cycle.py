"""The experimenter's study page in Chromium: the life-cycle buttons (pause, open, close,
duplicate, archive, put back, delete), the Excel-friendly download opening with the right
characters, and the token study's team picker (searchable, sortable, readable at 1280 px).
Screenshots go to test-artifacts/browser/; every one is checked by axe-core too."""

from __future__ import annotations

import csv
import io
import re
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from conftest import click, walk_over_http
from game_fixtures import REPO, GameServer
from live_server import serve_in_thread
from selenium.webdriver.common.by import By
from selenium.webdriver.remote.webdriver import WebDriver
from service_fixtures import make_settings
from test_admin_pages import type_into
from test_participant_runs import api

pytestmark = pytest.mark.browser

NON_LATIN = ("鳥", "Лошадь", "🐸")
"""Labels Excel shows garbled from a CSV without a byte-order mark."""


def log_in(browser: WebDriver, url: str) -> None:
    from service_fixtures import ADMIN_TOKEN

    browser.get(f"{url}/admin")
    type_into(browser, "token", ADMIN_TOKEN)
    click(browser, "#login")


def entry_title(url: str, slug: str, worker: str) -> str:
    """The title of the page a new participant of ``slug`` meets."""
    page = httpx.get(f"{url}/s/{slug}", params={"participant": worker}, follow_redirects=True)
    found = re.search(r"<title>([^<]*)</title>", page.text)
    assert found, page.text
    return found.group(1)


def studies_listed(browser: WebDriver) -> str:
    return str(browser.find_element(By.TAG_NAME, "table").text)


def test_the_life_cycle_buttons_do_what_they_say(live_server, browser, shot, admin, teams) -> None:  # type: ignore[no-untyped-def]
    with api(live_server, admin) as client:
        study = client.post(
            "/api/v1/studies",
            json={
                "name": "Life cycle",
                "kind": "token",
                "trials_per_participant": 2,
                "conditions": [{"name": "Proto-1", "team": teams["human"]}],
            },
        ).json()
    log_in(browser, live_server.url)
    browser.get(f"{live_server.url}/admin/studies/{study['id']}")
    status = browser.find_element(By.ID, "study-status")
    assert status.text == "open" and not browser.find_elements(By.ID, "status-open")
    click(browser, "#status-paused")
    assert browser.find_element(By.ID, "study-status").text == "paused"
    assert "paused" in entry_title(live_server.url, study["slug"], "W-paused").lower()
    shot("paused")
    click(browser, "#status-open")
    assert browser.find_element(By.ID, "study-status").text == "open"
    assert "consent" in entry_title(live_server.url, study["slug"], "W-open").lower()
    click(browser, "#status-closed")
    assert browser.find_element(By.ID, "study-status").text == "closed"
    assert "closed" in entry_title(live_server.url, study["slug"], "W-closed").lower()
    shot("closed")

    # Duplicate: a new study with the same settings, opened at its settings form.
    click(browser, "#duplicate")
    assert browser.find_element(By.TAG_NAME, "h1").text == "Life cycle (copy)"
    assert f"/admin/studies/{study['id']}" in (
        browser.find_element(By.CSS_SELECTOR, "#copied a").get_attribute("href") or ""
    )
    copy_url = browser.current_url.split("?")[0]
    assert copy_url != f"{live_server.url}/admin/studies/{study['id']}"
    assert browser.find_element(By.ID, "study-status").text == "open"  # a fresh study
    shot("duplicated")

    # Archive the copy: off the list, on the archived list, its page still there; put back.
    click(browser, "#archive")
    assert "off the studies list" in browser.find_element(By.ID, "archived").text
    shot("archived")
    browser.get(f"{live_server.url}/admin")
    listed = studies_listed(browser)
    assert "Life cycle (copy)" not in listed and "Life cycle" in listed
    click(browser, "#show-archived")
    assert "Life cycle (copy)" in studies_listed(browser)
    browser.get(copy_url)
    click(browser, "#unarchive")
    assert not browser.find_elements(By.ID, "archived")
    browser.get(f"{live_server.url}/admin")
    assert "Life cycle (copy)" in studies_listed(browser)

    # Delete asks for the name: another name is refused with a sentence, the name deletes.
    browser.get(copy_url)
    type_into(browser, "delete-confirm", "Life cycle")
    click(browser, "#delete")
    assert "Life cycle (copy)" in browser.find_element(By.ID, "life-error").text
    shot("delete-refused")
    type_into(browser, "delete-confirm", "Life cycle (copy)")
    click(browser, "#delete")
    assert "Life cycle (copy)" in browser.find_element(By.ID, "deleted").text
    assert "Life cycle (copy)" not in studies_listed(browser)
    copy_id = copy_url.rsplit("/", 1)[1]
    with api(live_server, admin) as client:
        assert client.get(f"/api/v1/studies/{copy_id}").status_code == 404
        assert client.get(f"/api/v1/studies/{study['id']}").status_code == 200
    shot("deleted")


def downloaded(browser: WebDriver, name: str) -> Path:
    target: Path = browser.downloads / name  # type: ignore[attr-defined]
    deadline = time.monotonic() + 20  # a bound on the wait, not a timed assertion
    while not target.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert target.exists(), sorted(p.name for p in target.parent.iterdir())
    return target


def non_latin_labels(html: str) -> dict:
    """An ``answer`` for ``walk_over_http``: every picture labelled with non-Latin words."""
    return {f"label_{i}": word for i, word in enumerate(NON_LATIN, start=1)}


def test_the_excel_download_opens_with_the_right_characters(  # type: ignore[no-untyped-def]
    live_server, browser, shot, admin
) -> None:
    with api(live_server, admin) as client:
        study = client.post(
            "/api/v1/studies",
            json={"name": "Words", "kind": "caption", "trials_per_participant": 2},
        ).json()
    walk_over_http(live_server.url, study["slug"], "W-words", non_latin_labels)
    log_in(browser, live_server.url)
    browser.get(f"{live_server.url}/admin/studies/{study['id']}")
    shot("caption-study")
    browser.find_element(By.ID, "export-captions-excel").click()  # a download: no new page
    raw = downloaded(browser, f"study-{study['id']}-captions-excel.csv").read_bytes()
    assert raw.startswith(b"\xef\xbb\xbf")  # UTF-8's byte-order mark: Excel reads UTF-8
    rows = list(csv.DictReader(io.StringIO(raw.decode("utf-8-sig"))))
    assert len(rows) == 2 and "study_id" in rows[0]  # one row a picture; the header is clean
    assert all([row[f"label_{i}"] for i in (1, 2, 3)] == list(NON_LATIN) for row in rows)
    browser.find_element(By.ID, "export-captions").click()
    plain = downloaded(browser, f"study-{study['id']}-captions.csv").read_bytes()
    assert not plain.startswith(b"\xef\xbb\xbf") and raw[3:] == plain  # the same file


TWO_D_TEAMS = tuple(
    f"teams/proto-free{how}-all-s{seed}" for how in ("", "-direct") for seed in range(5)
)
"""The committed 2-D teams (the paper's human-study recipe, trained and direct), with metrics."""


@pytest.fixture
def picker_server(installed, game_models, embedder, tmp_path: Path) -> Iterator[GameServer]:  # type: ignore[no-untyped-def]
    """The app on the game models and every committed 2-D team."""
    from app.main import create_app

    models = tmp_path / "models"
    shutil.copytree(game_models, models)
    for team in TWO_D_TEAMS:
        if not (models / team).exists():
            shutil.copytree(REPO / "models" / team, models / team)
    settings = make_settings(installed, f"sqlite:///{tmp_path / 'picker.db'}", models_dir=models)
    app = create_app(settings)
    app.state.resources._embedder = embedder
    with serve_in_thread(app) as url:
        yield GameServer(url, app)


def test_the_token_team_picker_finds_sorts_and_fits_1280_px(picker_server, browser, shot) -> None:  # type: ignore[no-untyped-def]
    log_in(browser, picker_server.url)  # a 1280 px wide window
    rows = "#conditions-teams tbody tr"
    search = browser.find_element(By.ID, "conditions-token-search")
    assert search.is_displayed()  # the form opens on a token study
    every = [r.text for r in browser.find_elements(By.CSS_SELECTOR, rows)]
    assert len(every) == 1 + len(TWO_D_TEAMS)  # and the baseline
    search.send_keys("direct s3")  # words of the id, in any order
    shown = [r.text for r in browser.find_elements(By.CSS_SELECTOR, rows) if r.is_displayed()]
    assert len(shown) == 1 and "proto-free-direct-all-s3" in shown[0]
    search.clear()
    search.send_keys(" ")  # an empty search shows every team again
    assert sum(r.is_displayed() for r in browser.find_elements(By.CSS_SELECTOR, rows)) == len(every)
    headings = browser.find_elements(By.CSS_SELECTOR, "#conditions-teams button.sort")
    assert [h.text for h in headings] == ["self_in", "self_out", "train_reward"]
    for order in ("high", "low"):  # highest first, pressed again: lowest first
        headings[0].click()
        values = [
            float(v)
            for v in browser.execute_script(
                "return [...document.querySelectorAll('#conditions-teams tbody tr')]"
                ".map((row) => row.cells[2].dataset.value).filter((v) => v !== undefined)"
            )
        ]
        assert len(values) == len(TWO_D_TEAMS)
        assert values == sorted(values, reverse=order == "high"), (order, values)
    # Readable without sideways scroll: the table fits its box, and no metric wraps.
    fits = browser.execute_script(
        "const box = document.getElementById('conditions-teams').parentElement;"
        "return box.scrollWidth <= box.clientWidth"
        " && document.documentElement.scrollWidth <= window.innerWidth"
    )
    assert fits
    lines = browser.execute_script(
        "return [...document.querySelectorAll('#conditions-teams td.num, #conditions-teams th')]"
        ".map((cell) => { const tops = new Set();"
        " const text = document.createTreeWalker(cell, NodeFilter.SHOW_TEXT);"
        " while (text.nextNode()) { const range = document.createRange();"
        "  range.selectNodeContents(text.currentNode);"
        "  for (const box of range.getClientRects()) tops.add(Math.round(box.top)); }"
        " return tops.size; })"
    )
    assert max(lines) == 1, lines
    shot("token-team-picker")
