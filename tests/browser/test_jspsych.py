"""The jsPsych plugin (clients/jspsych) in headless Chromium, cross-origin, against a live
service: README's 10-trial experiment page, served from a second local origin with jsPsych
from clients/jspsych/node_modules and the built plugin, plays all ten trials (five
captions the agent reads, five tokens the participant reads) with a browser key, and the
trial data is checked; the same page from an origin the service does not list is refused.

Needs `npm ci && npm run build` in clients/jspsych (scripts/test.sh runs `npm ci` and
`npm test`, which builds).
"""

from __future__ import annotations

import contextlib
import functools
import http.server
import re
import shutil
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from live_server import free_port, serve_in_thread
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys
from selenium.webdriver.remote.webdriver import WebDriver
from selenium.webdriver.support.ui import WebDriverWait
from service_fixtures import make_settings
from study_helpers import ADMIN_TOKEN

from agents import data

pytestmark = pytest.mark.browser

REPO = Path(__file__).resolve().parents[2]
PACKAGE = REPO / "clients" / "jspsych"
PER_CLASS_TEST = 8
"""Pictures per class in the fixtures' test split, class-major (so an id tells its class)."""


def _class_of(image_id: str) -> str:
    return data.CLASSES[int(image_id.split("-")[1]) // PER_CLASS_TEST]


def readme_page() -> str:
    """The experiment page of README's "The jsPsych plugin", as printed there."""
    section = (REPO / "README.md").read_text().split("### The jsPsych plugin", 1)[1]
    match = re.search(r"```html\n(.*?)```", section, re.S)
    assert match, "README's jsPsych section has no html block"
    return match.group(1)


@contextlib.contextmanager
def _static_site(folder: Path) -> Iterator[int]:
    """A plain http.server for ``folder`` on a free port (the lab's own web server)."""

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args: Any) -> None:
            pass

    port = free_port()
    handler = functools.partial(Quiet, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", port), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield port
    finally:
        server.shutdown()
        server.server_close()


@dataclass
class Experiment:
    page: str
    """The page on an origin the service answers (http://127.0.0.1:PORT/...)."""
    foreign_page: str
    """The same page on an origin it does not (http://localhost:PORT/...)."""
    service: str
    teams: dict[str, str]


@pytest.fixture
def experiment(
    installed: tuple[Path, Path],
    embedder: object,
    teams: dict[str, str],
    tmp_path: Path,
) -> Iterator[Experiment]:
    """The service (keys required, CORS for the page's origin) and README's page on a site
    of its own, with a browser key for that site."""
    from app.main import create_app

    built = PACKAGE / "dist" / "index.browser.js"
    jspsych = PACKAGE / "node_modules" / "jspsych"
    if not built.exists() or not jspsych.exists():
        raise RuntimeError(
            "the jsPsych plugin is not built: run `npm ci && npm run build` in clients/jspsych "
            "(scripts/test.sh does)"
        )
    site = tmp_path / "site"
    (site / "jspsych").mkdir(parents=True)
    shutil.copy(jspsych / "dist" / "index.browser.js", site / "jspsych" / "jspsych.js")
    shutil.copy(jspsych / "css" / "jspsych.css", site / "jspsych" / "jspsych.css")
    shutil.copy(built, site / "jspsych-plugin-protocomm.js")
    with _static_site(site) as port:
        origin = f"http://127.0.0.1:{port}"
        settings = make_settings(
            installed,
            f"sqlite:///{tmp_path / 'jspsych.db'}",
            api_access="keys",
            cors_origins=[origin],
        )
        app = create_app(settings)
        app.state.resources._embedder = embedder
        with serve_in_thread(app) as service:
            made = httpx.post(
                f"{service}/api/v1/api-keys",
                json={"label": "jsPsych page", "origins": [origin]},
                headers={"Authorization": f"Bearer {ADMIN_TOKEN}"},
            )
            assert made.status_code == 201, made.text
            page = (
                readme_page()
                .replace("https://unpkg.com/jspsych@8.3.0/css/jspsych.css", "jspsych/jspsych.css")
                .replace("https://unpkg.com/jspsych@8.3.0", "jspsych/jspsych.js")
                .replace("https://study.example.org", service)
                .replace("pc_3f9a0c1b2d4e_REPLACE-WITH-YOUR-BROWSER-KEY", made.json()["key"])
                .replace("teams/proto-bert-direct-all-s0", teams["zero-shot"])
                .replace("teams/proto-free-direct-all-s0", teams["human"])
            )
            assert teams["human"] in page  # the token trials' 2-D team, as README names it
            (site / "experiment.html").write_text(page)
            yield Experiment(
                f"{origin}/experiment.html",
                f"http://localhost:{port}/experiment.html",
                service,
                teams,
            )


def _wait(browser: WebDriver, css: str, seconds: float = 30) -> Any:
    return WebDriverWait(browser, seconds).until(
        lambda b: next((e for e in b.find_elements(By.CSS_SELECTOR, css) if e.is_enabled()), None)
    )


def _gone(browser: WebDriver, element: Any, seconds: float = 30) -> None:
    """Until ``element`` has left the page (its trial ended)."""

    def left(_: WebDriver) -> bool:
        try:
            element.is_enabled()
        except Exception:  # StaleElementReferenceException: replaced by the next trial
            return True
        return False

    WebDriverWait(browser, seconds).until(left)


def test_readmes_experiment_plays_ten_trials_cross_origin(
    browser: WebDriver, shot: Any, experiment: Experiment
) -> None:
    browser.get(experiment.page)
    for i in range(5):
        box = _wait(browser, "input.protocomm-caption")
        if i == 0:
            shot("caption-trial")
        box.send_keys("a small furry animal", Keys.ENTER)
        if i == 0:
            _wait(browser, ".protocomm-feedback")
            shot("caption-feedback")
        _gone(browser, box)
    for i in range(5):
        _wait(browser, ".protocomm-map svg")
        picture = _wait(browser, "button.protocomm-picture")
        if i == 0:
            shot("token-trial")
        picture.click()
        _gone(browser, picture)
    _wait(browser, "#jspsych-data-display")
    shot("data")
    trials = browser.execute_script("return jsPsych.data.get().values()")
    assert len(trials) == 10
    for trial in trials[:5]:
        assert trial["trial_type"] == "protocomm-caption"
        assert trial["error"] is None, trial["error"]
        assert trial["caption"] == "a small furry animal"
        assert len(trial["candidates"]) == 3
        assert len({_class_of(c) for c in trial["candidates"]}) == 3  # three classes drawn
        assert trial["target"] == trial["candidates"][trial["target_index"]]
        assert trial["choice"] == trial["candidates"][trial["choice_index"]]
        assert len(trial["probabilities"]) == 3
        assert sum(trial["probabilities"]) == pytest.approx(1, abs=1e-4)
        assert max(trial["probabilities"]) == trial["probabilities"][trial["choice_index"]]
        assert len(trial["token"]) == 3
        assert trial["team"] == experiment.teams["zero-shot"]
        assert trial["correct"] is (trial["choice"] == trial["target"])
        assert trial["rt"] >= 0 and trial["agent_ms"] >= 0
        assert trial["refused"] == []
    for trial in trials[5:]:
        assert trial["trial_type"] == "protocomm-token"
        assert trial["error"] is None, trial["error"]
        assert trial["team"] == experiment.teams["human"]
        assert len(trial["candidates"]) == 2
        assert trial["target"] == trial["candidates"][trial["target_index"]]
        assert trial["response"] == trial["candidates"][trial["response_index"]]
        assert trial["correct"] is (trial["response"] == trial["target"])
        assert len(trial["token"]) == 2
        shown = {_class_of(c) for c in trial["candidates"]}
        assert trial["labeled"] and not shown & set(trial["labeled"])  # no candidate named
    # The same answers as the service gives this origin directly: the page read them.
    first = trials[0]
    again = httpx.post(
        f"{experiment.service}/api/v1/listener/choose",
        json={"caption": first["caption"], "image_ids": first["candidates"], "team": first["team"]},
        headers={"Authorization": f"Bearer {ADMIN_TOKEN}"},
    ).json()
    assert again["choice"] == first["choice"]
    assert again["probabilities"] == pytest.approx(first["probabilities"], abs=1e-6)


PROBE = """
const done = arguments[arguments.length - 1];
fetch(arguments[0] + "/api/v1/teams", {headers: {Authorization: "Bearer x"}})
  .then((r) => done("status " + r.status), (e) => done(e.name + ": " + e.message));
"""


def test_a_page_from_an_origin_the_service_does_not_list_is_refused(
    browser: WebDriver, shot: Any, experiment: Experiment
) -> None:
    browser.get(experiment.foreign_page)
    problem = _wait(browser, ".protocomm-problem")
    shot("refused")
    assert "could not be reached" in problem.text
    assert "PROTOCOMM_CORS_ORIGINS" in problem.text
    assert browser.execute_async_script(PROBE, experiment.service).startswith("TypeError")
    _wait(browser, ".protocomm-problem + button").click()  # the trial ends with the error
    trials = browser.execute_script("return jsPsych.data.get().values()")
    assert "could not be reached" in trials[0]["error"]
    # From the listed origin the same request is answered (teams need no key).
    browser.get(experiment.page)
    assert browser.execute_async_script(PROBE, experiment.service) == "status 200"
