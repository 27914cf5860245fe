"""Browser-test fixtures: a live uvicorn server on a throwaway database, headless Chromium.

The service fixtures (data, features, teams, the embedder) are shared with tests/app.
Screenshots of every page go to test-artifacts/browser/.
"""

from __future__ import annotations

import shutil
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "app"))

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


@pytest.fixture
def browser(tmp_path: Path) -> Iterator[object]:
    """Headless Chromium through Selenium, with a fresh profile and a download folder."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    binary, driver_path = _chromium_paths()
    options = webdriver.ChromeOptions()
    options.binary_location = binary
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={tmp_path / 'profile'}")
    options.add_argument("--window-size=1280,1000")
    # Every server here is on the loopback; the https ones use a self-signed certificate.
    options.accept_insecure_certs = True
    downloads = tmp_path / "downloads"
    downloads.mkdir()
    options.add_experimental_option(
        "prefs",
        {"download.default_directory": str(downloads), "download.prompt_for_download": False},
    )
    driver = webdriver.Chrome(options=options, service=Service(driver_path))
    driver.downloads = downloads  # type: ignore[attr-defined]
    driver.set_page_load_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()


@pytest.fixture
def shot(browser: object, request: pytest.FixtureRequest):  # type: ignore[no-untyped-def]
    """``shot(name)`` saves a PNG of the current page as test-artifacts/browser/TEST-NN-name.png."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    counter = {"n": 0}
    test = request.node.name.replace("[", "-").replace("]", "")

    def take(name: str) -> Path:
        counter["n"] += 1
        path = ARTIFACTS / f"{test}-{counter['n']:02d}-{name}.png"
        size = browser.get_window_size()  # type: ignore[attr-defined]
        height = browser.execute_script("return document.documentElement.scrollHeight")  # type: ignore[attr-defined]
        browser.set_window_size(size["width"], max(size["height"], min(int(height) + 120, 4000)))  # type: ignore[attr-defined]
        browser.save_screenshot(str(path))  # type: ignore[attr-defined]
        browser.set_window_size(size["width"], size["height"])  # type: ignore[attr-defined]
        return path

    return take
