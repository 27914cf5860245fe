"""Browser-test fixtures: a live uvicorn server on a throwaway database, headless Chromium.

The service fixtures (data, features, teams, the embedder) are shared with tests/app.
Screenshots of every page go to test-artifacts/browser/; every page screenshotted is also
checked by axe-core (``accessibility_findings``): a serious or critical finding fails the test.
"""

from __future__ import annotations

import contextlib
import json
import re
import shutil
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest
from selenium.common.exceptions import WebDriverException
from selenium.webdriver.common.by import By
from selenium.webdriver.remote.webdriver import WebDriver
from selenium.webdriver.support.ui import WebDriverWait

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "app"))

from game_fixtures import game_models, game_server  # noqa: E402,F401 - fixtures, by name
from live_server import serve_in_thread  # noqa: E402
from service_fixtures import (  # noqa: E402,F401 - fixtures are found by name
    admin,
    embedder,
    installed,
    make_settings,
    teams,
)

ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts" / "browser"
CHROMIUM_FLAGS = (
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
)


@dataclass
class LiveServer:
    url: str
    app: object


@pytest.fixture
def live_server(
    installed: tuple[Path, Path],  # noqa: F811 - the imported fixtures, by name
    embedder: object,  # noqa: F811
    teams: dict[str, str],  # noqa: F811
    tmp_path: Path,
) -> Iterator[LiveServer]:
    """The real app under uvicorn in a background thread, on a fresh SQLite database."""
    from app.main import create_app

    app = create_app(make_settings(installed, f"sqlite:///{tmp_path / 'browser.db'}"))
    app.state.resources._embedder = embedder
    with serve_in_thread(app) as url:
        yield LiveServer(url, app)


def _chromium_paths() -> tuple[str, str]:
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if not browser or not driver:
        raise RuntimeError(
            "the browser tests need Debian's chromium and chromium-driver: "
            "apt-get install -y chromium chromium-driver (scripts/test.sh does this as root)"
        )
    return browser, driver


def chromium(
    profile: Path, size: tuple[int, int] = (1280, 1000), javascript: bool = True
) -> WebDriver:
    """A headless Chromium through Selenium on its own ``profile`` folder (its own cookies),
    downloading into ``profile``/downloads; ``javascript=False`` switches scripts off as a
    participant's browser may. The caller quits it."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    binary, driver_path = _chromium_paths()
    options = webdriver.ChromeOptions()
    options.binary_location = binary
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={profile}")
    options.add_argument(f"--window-size={size[0]},{size[1]}")
    # Every server here is on the loopback; the https ones use a self-signed certificate.
    options.accept_insecure_certs = True
    downloads = profile / "downloads"
    downloads.mkdir(parents=True)
    prefs: dict[str, object] = {
        "download.default_directory": str(downloads),
        "download.prompt_for_download": False,
    }
    if not javascript:
        prefs["profile.managed_default_content_settings.javascript"] = 2
    options.add_experimental_option("prefs", prefs)
    driver = webdriver.Chrome(options=options, service=Service(driver_path))
    driver.downloads = downloads  # type: ignore[attr-defined]
    driver.javascript = javascript  # type: ignore[attr-defined]
    driver.set_page_load_timeout(30)
    if size[0] < HEADLESS_MIN_WIDTH:
        emulate_screen(driver, size)
    return driver


HEADLESS_MIN_WIDTH = 500
"""Headless Chromium's windows are at least this wide: a phone's width is emulated."""


def emulate_screen(driver: WebDriver, size: tuple[int, int]) -> None:
    """Lay pages out on a (mobile) screen of ``size`` CSS pixels, narrower than any window
    headless Chromium opens (``set_window_size(390, ...)`` gives a 500 px wide page)."""
    metrics = {"width": size[0], "height": size[1], "deviceScaleFactor": 1, "mobile": True}
    driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", metrics)
    driver.screen = size  # type: ignore[attr-defined]


@pytest.fixture
def browser(tmp_path: Path) -> Iterator[WebDriver]:
    """Headless Chromium through Selenium, with a fresh profile and a download folder."""
    driver = chromium(tmp_path / "profile")
    try:
        yield driver
    finally:
        driver.quit()


@pytest.fixture
def more_browsers(tmp_path: Path) -> Iterator[Callable[..., WebDriver]]:
    """``more_browsers(size=..., javascript=...)`` starts one more Chromium, each with its
    own profile (a participant of their own); all are quit at the end of the test."""
    started: list[WebDriver] = []

    def start(size: tuple[int, int] = (1280, 1000), javascript: bool = True) -> WebDriver:
        started.append(chromium(tmp_path / f"profile-{len(started) + 1}", size, javascript))
        return started[-1]

    try:
        yield start
    finally:
        for driver in started:
            # A test may have quit one already (a participant who closes their tab).
            with contextlib.suppress(WebDriverException):
                driver.quit()


def click(browser: WebDriver, css: str, timeout: float = 30) -> None:
    """Click something that loads the next page and wait until it shows (every click
    given here submits or navigates).

    The next page is a new document (links, plain forms, pages without JavaScript) or a
    new ``<main>`` that static/study.js swapped in; either way the marked old ``<main>``
    is gone. A page that refreshes itself may be replaced between the marking and the
    click: then both are tried again on the new document.
    """
    for attempt in range(3):
        try:
            browser.execute_script("document.querySelector('main').dataset.old = 'yes'")
            browser.find_element(By.CSS_SELECTOR, css).click()
            break
        except WebDriverException:
            if attempt == 2:
                raise
    # Calls made while a document is being replaced may fail (chromedriver may even say
    # the node "does not belong to the document"); the wait retries them.
    WebDriverWait(browser, timeout, ignored_exceptions=(WebDriverException,)).until(
        lambda b: b.execute_script(
            "const main = document.querySelector('main');"
            "return document.readyState === 'complete' && main !== null && !main.dataset.old"
        )
    )


TRIAL_FORM = re.compile(r'action="(/p/[^"]+/trial/[^"]+)"')


def walk_over_http(url: str, slug: str, worker: str, answer: Callable[[str], dict]) -> None:
    """One participant over plain HTTP (so the experimenter has data): enters, consents,
    starts and answers every trial page with the form ``answer(page's HTML)`` gives."""
    with httpx.Client(base_url=url, follow_redirects=True, timeout=30) as client:
        path = client.get(f"/s/{slug}", params={"participant": worker}).url.path
        client.post(f"{path}/consent", data={"agree": "yes"})
        html = client.post(f"{path}/start").text
        while (action := TRIAL_FORM.search(html)) is not None:
            html = client.post(action.group(1), data=answer(html)).text


def picks(index: int) -> Callable[[str], dict]:
    """An ``answer`` for :func:`walk_over_http` that picks the ``index``-th picture."""
    return lambda html: {"choice": re.findall(r'name="choice" value="([^"]+)"', html)[index]}


def save_screenshot(driver: WebDriver, path: Path) -> Path:
    """A PNG of the whole page (the window or emulated screen grown to its height, at most
    4,000 px)."""
    height = int(driver.execute_script("return document.documentElement.scrollHeight"))
    screen = getattr(driver, "screen", None)
    if screen is not None:
        emulate_screen(driver, (screen[0], max(screen[1], min(height, 4000))))
        driver.save_screenshot(str(path))
        emulate_screen(driver, screen)
        return path
    size = driver.get_window_size()
    driver.set_window_size(size["width"], max(size["height"], min(height + 120, 4000)))
    driver.save_screenshot(str(path))
    driver.set_window_size(size["width"], size["height"])
    return path


AXE = Path(__file__).resolve().parent / "axe" / "node_modules" / "axe-core" / "axe.min.js"
"""axe-core from the npm registry (tests/browser/axe/package.json; scripts/test.sh installs it)."""
SERIOUS = ("serious", "critical")
_RUN_AXE = """
const done = arguments[arguments.length - 1];
axe.run(document, {resultTypes: ["violations"], iframes: false})
  .then((result) => done(result.violations.map((v) => ({
    id: v.id, impact: v.impact, help: v.help,
    nodes: v.nodes.map((n) => n.target.join(" ") + ": " + n.failureSummary)}))))
  .catch((error) => done([{id: "axe-error", impact: "critical", help: String(error), nodes: []}]));
"""


def accessibility_findings(driver: WebDriver, impacts: tuple[str, ...] = SERIOUS) -> list[dict]:
    """axe-core's findings of ``impacts`` on the driver's page as it is now, and on the pages
    of its frames (a HIT's study page, cross-site): each with the rule's id, its help and the
    offending elements."""
    if not AXE.is_file():
        raise RuntimeError(
            f"axe-core is missing ({AXE}): `npm ci` in tests/browser/axe (scripts/test.sh does it)"
        )
    driver.set_script_timeout(60)
    # One script: axe-core and its run in the same document, which a live page may replace.
    found = driver.execute_async_script(AXE.read_text(encoding="utf-8") + _RUN_AXE)
    for frame in driver.find_elements(By.TAG_NAME, "iframe"):
        driver.switch_to.frame(frame)
        try:
            found += accessibility_findings(driver, impacts)
        finally:
            driver.switch_to.parent_frame()
    return [v for v in found if v["impact"] in impacts]


DRAWN_BY_LIBRARIES = ("/docs", "/redoc")
"""Pages axe-core does not judge: Swagger UI's and ReDoc's API references, drawn entirely by
those libraries for developers (their own contrast and markup), not pages of a study."""


def assert_accessible(driver: WebDriver, name: str) -> None:
    """Fail with axe-core's serious and critical findings on the page, one a line."""
    if urlsplit(driver.current_url).path in DRAWN_BY_LIBRARIES:
        return
    if not getattr(driver, "javascript", True):
        return  # axe-core is a script; the same pages are checked in browsers that run them
    findings = accessibility_findings(driver)
    assert not findings, f"axe-core on {name} ({driver.current_url}):\n" + "\n".join(
        f"{f['impact']} {f['id']}: {f['help']}; {json.dumps(f['nodes'][:3])}" for f in findings
    )


@pytest.fixture
def shot_of(request: pytest.FixtureRequest) -> Callable[[WebDriver, str], Path]:
    """``shot_of(driver, name)`` saves a PNG of the driver's page as
    test-artifacts/browser/TEST-NN-name.png, and checks the page with axe-core
    (``assert_accessible``)."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    counter = {"n": 0}
    test = request.node.name.replace("[", "-").replace("]", "")

    def take(driver: WebDriver, name: str) -> Path:
        counter["n"] += 1
        path = save_screenshot(driver, ARTIFACTS / f"{test}-{counter['n']:02d}-{name}.png")
        assert_accessible(driver, name)
        return path

    return take


@pytest.fixture
def shot(browser: WebDriver, shot_of: Callable[[WebDriver, str], Path]) -> Callable[[str], Path]:
    """``shot(name)`` saves a PNG of the current page as test-artifacts/browser/TEST-NN-name.png."""
    return lambda name: shot_of(browser, name)
