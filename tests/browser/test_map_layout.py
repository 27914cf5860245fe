"""The communication-space maps in Chromium, measured with the browser's own text boxes.

Maps of every committed 2-D team and the baseline (every map a design can draw), and
random maps with hostile label text, are put on a page styled by static/style.css in the
participant pages' wrapper. Each label line's real box (``getBBox``, in the font the page
renders with) must lie inside the width estimate placement relies on
(``plot.label_width``), and with the real boxes the map must have no overlap at all
(``plot.legibility``, the benchmark's measure). A few maps are saved as PNGs in
test-artifacts/browser/.
"""

from __future__ import annotations

import dataclasses
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
from registered_maps import registered_maps
from selenium.webdriver.common.by import By
from selenium.webdriver.remote.webdriver import WebDriver
from selenium.webdriver.support.ui import WebDriverWait

from app.services import plot

pytestmark = pytest.mark.browser

REPO = Path(__file__).resolve().parents[2]
ARTIFACTS = REPO / "test-artifacts" / "browser"
STYLE = (REPO / "static" / "style.css").read_text(encoding="utf-8")

# Per map: the box of every line of label text, in document order (a line is a <tspan>
# when a label wraps, else its <text>).
READ_BOXES = """
return Array.from(document.querySelectorAll('svg.space')).map(svg =>
  Array.from(svg.querySelectorAll('text.label')).flatMap(text => {
    const spans = text.querySelectorAll('tspan');
    return Array.from(spans.length ? spans : [text]).map(line => {
      const box = line.getBBox();
      return [box.x, box.y, box.x + box.width, box.y + box.height];
    });
  }));
"""


def show(browser: WebDriver, tmp_path: Path, svgs: list[str]) -> list[list[list[float]]]:
    """Put the maps on one page, as the participant pages wrap them; their real line boxes."""
    maps = "".join(f'<div class="space-wrap" style="width:360px">{svg}</div>' for svg in svgs)
    page = tmp_path / "maps.html"
    page.write_text(
        f'<!doctype html><html><head><meta charset="utf-8"><style>{STYLE}</style></head>'
        f'<body><main class="page" style="display:flex;flex-wrap:wrap;gap:8px;max-width:none">'
        f"{maps}</main></body></html>",
        encoding="utf-8",
    )
    browser.get(page.as_uri())
    return real_boxes(browser)


def real_boxes(browser: WebDriver) -> list[list[list[float]]]:
    return browser.execute_script(READ_BOXES)


def check(svgs: list[str], real: list[list[list[float]]], where: str) -> None:
    for number, (svg, boxes) in enumerate(zip(svgs, real, strict=True)):
        drawn = plot.read_map(svg)
        assert len(boxes) == len(drawn.lines), (where, number)
        for (_, text, estimate), box in zip(drawn.lines, boxes, strict=True):
            inside = all(box[k] >= estimate[k] - 0.01 for k in (0, 1)) and all(
                box[k] <= estimate[k] + 0.01 for k in (2, 3)
            )
            assert inside, f"{where} map {number}: {text!r} renders as {box}, estimated {estimate}"
        lines = [
            (i, text, tuple(box)) for (i, text, _), box in zip(drawn.lines, boxes, strict=True)
        ]
        measured = plot.legibility(dataclasses.replace(drawn, lines=lines))  # type: ignore[arg-type]
        assert measured.overlaps == 0, (where, number, measured, svg)


def save_maps(browser: WebDriver, indices: list[int], name: str) -> None:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    elements = browser.find_elements(By.CSS_SELECTOR, "svg.space")
    for index in indices:
        elements[index].screenshot(str(ARTIFACTS / f"map-{name}-{index:03d}.png"))


def test_registered_team_maps_overlap_nothing_in_the_real_font(
    browser: WebDriver,
    embedder: object,
    installed: tuple[Path, Path],
    tmp_path: Path,
) -> None:
    maps = registered_maps(embedder, installed[0])
    assert len(maps) >= 2 and "baseline" in maps
    for name, drawn in maps.items():
        svgs = [svg for _, svg in drawn]
        real = show(browser, tmp_path, svgs)
        check(svgs, real, name)
        first_check = next(i for i, (attention, _) in enumerate(drawn) if attention)
        save_maps(browser, [0, 1, first_check], name.replace("/", "-"))


HOSTILE = [
    "<script>alert(1)</script>",
    "a \"quoted\" & 'odd' name",
    "WWWWWWWWWW",
    "猫 / 狗",
    "Ærøskøbing",
    "x" * 80,
    "\u200bzero-width",
]


def test_random_and_hostile_maps_overlap_nothing_in_the_real_font(
    browser: WebDriver, tmp_path: Path
) -> None:
    rng = random.Random(16)
    svgs = []
    for number in range(120):
        n = rng.randint(1, 10)
        cluster = rng.random() < 0.4  # many points near each other
        names = [
            rng.choice(HOSTILE) + f" {i}" if rng.random() < 0.3 else f"class{i}" for i in range(n)
        ]
        spread = 0.05 if cluster else 1.0
        labeled: dict[str, list[float]] = {}
        for name in names:  # a fifth of the points coincide with the one before
            last = list(labeled.values())[-1:]
            fresh = [rng.random() * spread, rng.random() * spread]
            labeled[name] = list(last[0]) if last and rng.random() < 0.2 else fresh
        if number % 3 == 0:  # an attention check: the "?" on a labeled point
            token = list(rng.choice(list(labeled.values())))
        else:
            token = [rng.random() * spread, rng.random() * spread]
        svgs.append(plot.communication_plot(labeled, token))
    real = show(browser, tmp_path, svgs)
    check(svgs, real, "random")
    assert "<script>" not in "".join(svgs)
    save_maps(browser, [0, 1, 2, 3], "random")


def wait_for(browser: WebDriver, css: str) -> None:
    WebDriverWait(browser, 20).until(lambda b: b.find_elements(By.CSS_SELECTOR, css))


def page_maps(browser: WebDriver) -> list[str]:
    return browser.execute_script(
        "return Array.from(document.querySelectorAll('svg.space')).map(s => s.outerHTML)"
    )


@pytest.mark.parametrize("width", [1280, 360])
def test_participant_pages_maps_overlap_nothing(
    live_server: Any,
    browser: WebDriver,
    shot: Callable[[str], Path],
    admin: dict[str, str],
    teams: dict[str, str],
    width: int,
) -> None:
    """The preview's and a trial's map as served, on a desktop and a phone."""
    with httpx.Client(base_url=live_server.url, headers=admin, timeout=30) as client:
        study = client.post(
            "/api/v1/studies",
            json={
                "name": "Maps",
                "kind": "token",
                "trials_per_participant": 2,
                "conditions": [{"name": "Proto", "team": teams["human"]}],
            },
        ).json()
    browser.set_window_size(width, 900)
    entry = f"{live_server.url}/s/{study['slug']}"
    browser.get(f"{entry}?assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE&hitId=H1")
    svgs = page_maps(browser)
    assert len(svgs) == 1
    check(svgs, real_boxes(browser), f"preview at {width} px")
    shot("preview")
    browser.get(f"{entry}?workerId=MAPS{width}&assignmentId=A1&hitId=H1")
    for button, next_page in (("#agree", "#start"), ("#start", "svg.space")):
        browser.find_element(By.CSS_SELECTOR, button).click()
        wait_for(browser, next_page)
    svgs = page_maps(browser)
    assert len(svgs) == 1
    check(svgs, real_boxes(browser), f"trial at {width} px")
    shot("trial")
