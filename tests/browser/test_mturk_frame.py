"""An MTurk HIT as a worker sees it: the study inside a frame of a page from another site.

A stand-in for MTurk (a small http.server on ``localhost``, while the study service runs on
``127.0.0.1``: another origin and another site) serves the HIT page that frames the entry
link, and records what the finished assignment posts to its ``/mturk/externalSubmit``.
The run cookie's test serves both over https (a self-signed certificate, as MTurk and a
deployment use https): only there may a cross-site frame keep a cookie.
Screenshots go to test-artifacts/browser/.
"""

from __future__ import annotations

import contextlib
import html
import ssl
import subprocess
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, quote, urlencode, urlsplit

import httpx
import pytest
from conftest import click
from live_server import free_port, serve_in_thread
from selenium.common.exceptions import WebDriverException
from selenium.webdriver.common.by import By
from selenium.webdriver.remote.webdriver import WebDriver
from selenium.webdriver.support.ui import WebDriverWait
from service_fixtures import make_settings

pytestmark = pytest.mark.browser


@dataclass
class StandIn:
    """MTurk's worker site, as far as an ExternalQuestion HIT needs it."""

    origin: str
    submissions: list[dict[str, list[str]]] = field(default_factory=list)

    def hit_page(self, entry: str) -> str:
        return f"{self.origin}/hit?entry={quote(entry, safe='')}"


def _stand_in_handler(stand_in: StandIn) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 - http.server's naming
            entry = parse_qs(urlsplit(self.path).query).get("entry", [""])[0]
            self._answer(
                '<!doctype html><html lang="en"><title>HIT</title><h1>Stand-in MTurk HIT</h1>'
                f'<iframe id="hit" title="The study" src="{html.escape(entry)}" '
                'style="width:100%;height:800px;border:2px solid #888"></iframe>'
            )

        def do_POST(self) -> None:  # noqa: N802
            body = self.rfile.read(int(self.headers.get("content-length") or 0)).decode()
            if urlsplit(self.path).path == "/mturk/externalSubmit":
                stand_in.submissions.append(parse_qs(body))
            self._answer(
                '<!doctype html><html lang="en"><title>Submitted</title><h1>HIT submitted</h1>'
            )

        def _answer(self, page: str) -> None:
            body = page.encode()
            self.send_response(200)
            self.send_header("content-type", "text/html; charset=utf-8")
            self.send_header("content-length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: object) -> None:
            pass

    return Handler


@contextlib.contextmanager
def _serve_stand_in(certificate: tuple[Path, Path] | None = None) -> Iterator[StandIn]:
    port = free_port()
    stand_in = StandIn(f"{'https' if certificate else 'http'}://localhost:{port}")
    server = ThreadingHTTPServer(("127.0.0.1", port), _stand_in_handler(stand_in))
    if certificate:
        context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        context.load_cert_chain(*certificate)
        server.socket = context.wrap_socket(server.socket, server_side=True)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield stand_in
    server.shutdown()
    thread.join(timeout=10)


@contextlib.contextmanager
def _serve_study(  # type: ignore[no-untyped-def]
    installed, embedder, database: Path, mturk: StandIn, **tls: Path
) -> Iterator[str]:
    """The app under uvicorn on 127.0.0.1, framable by the stand-in and submitting to it."""
    from app.main import create_app

    settings = make_settings(
        installed,
        f"sqlite:///{database}",
        frame_ancestors=["'self'", mturk.origin],
        extra_turk_submit_origins=[mturk.origin],
    )
    app = create_app(settings)
    app.state.resources._embedder = embedder
    with serve_in_thread(app, **tls) as url:
        yield url


@pytest.fixture
def mturk() -> Iterator[StandIn]:
    with _serve_stand_in() as stand_in:
        yield stand_in


@pytest.fixture
def service(installed, embedder, teams, tmp_path: Path, mturk: StandIn) -> Iterator[str]:  # type: ignore[no-untyped-def]
    with _serve_study(installed, embedder, tmp_path / "frame.db", mturk) as url:
        yield url


@pytest.fixture
def certificate(tmp_path: Path) -> tuple[Path, Path]:
    """A self-signed certificate for localhost and 127.0.0.1 (the browser accepts it)."""
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1"]
        + ["-keyout", str(key), "-out", str(cert), "-subj", "/CN=localhost"]
        + ["-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
        check=True,
        capture_output=True,
    )
    return cert, key


@pytest.fixture
def tls_mturk(certificate: tuple[Path, Path]) -> Iterator[StandIn]:
    with _serve_stand_in(certificate) as stand_in:
        yield stand_in


@pytest.fixture
def tls_service(  # type: ignore[no-untyped-def]
    installed, embedder, teams, tmp_path: Path, tls_mturk: StandIn, certificate
) -> Iterator[str]:
    cert, key = certificate
    database = tmp_path / "tls.db"
    with _serve_study(
        installed, embedder, database, tls_mturk, ssl_certfile=cert, ssl_keyfile=key
    ) as url:
        yield url


def _frame_shows_submitted(browser: WebDriver) -> bool:
    browser.switch_to.default_content()
    browser.switch_to.frame("hit")
    return "HIT submitted" in browser.page_source


def in_frame(browser: WebDriver, hit_page: str) -> None:
    """Open the stand-in's HIT page and work inside its frame from now on."""
    browser.get(hit_page)
    WebDriverWait(browser, 20).until(lambda b: b.find_elements(By.ID, "hit"))
    browser.switch_to.frame("hit")
    WebDriverWait(browser, 20, ignored_exceptions=(WebDriverException,)).until(
        lambda b: b.execute_script("return document.readyState") == "complete"
    )


def participants(service: str, admin: dict[str, str], study: dict) -> int:
    counts = httpx.get(f"{service}/api/v1/studies/{study['id']}/counts", headers=admin).json()
    return int(counts["participants"])


def test_mturk_hit_runs_in_a_cross_site_frame_and_submits_back(
    service: str, mturk: StandIn, browser: WebDriver, shot, admin: dict[str, str]
) -> None:  # type: ignore[no-untyped-def]
    study = httpx.post(
        f"{service}/api/v1/studies",
        headers=admin,
        json={
            "name": "Framed HIT",
            "kind": "token",
            "trials_per_participant": 2,
            "attention_checks": 1,
            "conditions": [{"name": "BERT", "baseline": True}],
        },
    ).json()
    entry = f"{service}/s/{study['slug']}"

    # The preview: a worker looking at the HIT before accepting it.
    preview = {"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE", "hitId": "HIT7"}
    in_frame(browser, mturk.hit_page(f"{entry}?{urlencode(preview)}"))
    assert "Preview" in browser.page_source
    assert browser.find_elements(By.CSS_SELECTOR, "img")
    browser.switch_to.default_content()
    shot("preview-in-frame")
    assert participants(service, admin, study) == 0

    # The accepted assignment, run from consent to the submit.
    ids = {"workerId": "FRAMEW1", "assignmentId": "FRAMEA1", "hitId": "HIT7"}
    in_frame(browser, mturk.hit_page(f"{entry}?{urlencode({**ids, 'turkSubmitTo': mturk.origin})}"))
    assert "Consent to take part" in browser.page_source
    browser.execute_script("window.sameDocument = true")
    browser.switch_to.default_content()
    shot("consent-in-frame")
    browser.switch_to.frame("hit")
    click(browser, "#agree")
    click(browser, "#start")
    questions = 0
    while not browser.find_elements(By.ID, "completion-code"):
        questions += 1
        assert questions <= 3, browser.page_source
        if questions == 1:
            browser.switch_to.default_content()
            shot("trial-in-frame")
            browser.switch_to.frame("hit")
        click(browser, "#pick-1")
    assert questions == 3
    code = browser.find_element(By.ID, "completion-code").text
    # study.js sent every answer from inside the cross-site frame (same-origin requests).
    assert browser.execute_script("return window.sameDocument === true")
    browser.switch_to.default_content()
    shot("done-in-frame")
    browser.switch_to.frame("hit")
    browser.find_element(By.ID, "submit-hit").click()
    WebDriverWait(browser, 20).until(lambda _: mturk.submissions)
    # The frame now shows another site's page (another renderer process under site
    # isolation): find the frame again rather than trust the old frame context.
    WebDriverWait(browser, 20, ignored_exceptions=(WebDriverException,)).until(
        _frame_shows_submitted
    )
    browser.switch_to.default_content()
    shot("submitted")

    assert mturk.submissions == [{"assignmentId": ["FRAMEA1"], "completion_code": [code]}]
    export = httpx.get(
        f"{service}/api/v1/studies/{study['id']}/export/responses.csv", headers=admin
    ).text
    header, *rows = export.splitlines()
    assert len(rows) == 3 and all(f",{code}," in row for row in rows)
    assert all("FRAMEA1" in row and "FRAMEW1" in row for row in rows)

    # A second worker meets a study closed under them: told so, nothing recorded.
    late = {"workerId": "FRAMEW2", "assignmentId": "FRAMEA2", "hitId": "HIT7"}
    in_frame(
        browser, mturk.hit_page(f"{entry}?{urlencode({**late, 'turkSubmitTo': mturk.origin})}")
    )
    status = f"{service}/api/v1/studies/{study['id']}/status"
    assert httpx.post(status, json={"status": "closed"}, headers=admin).status_code == 200
    click(browser, "#agree")
    assert "this study is closed" in browser.find_element(By.ID, "error").text
    browser.switch_to.default_content()
    shot("closed-answer-in-frame")
    browser.refresh()  # the HIT page again: the frame opens the entry link anew
    browser.switch_to.frame("hit")
    WebDriverWait(browser, 20).until(lambda b: b.find_elements(By.ID, "closed"))
    browser.switch_to.default_content()
    shot("closed-in-frame")
    every = httpx.get(
        f"{service}/api/v1/studies/{study['id']}/export/responses.csv",
        params={"include_partial": "true"},
        headers=admin,
    ).text
    assert every == export and "FRAMEW2" not in every


def test_admin_pages_refuse_to_be_framed(
    service: str, mturk: StandIn, browser: WebDriver, shot
) -> None:  # type: ignore[no-untyped-def]
    in_frame(browser, mturk.hit_page(f"{service}/admin/login"))
    assert not browser.find_elements(By.ID, "token")  # Chromium shows its refusal instead
    browser.switch_to.default_content()
    shot("admin-refused-in-frame")
    browser.get(f"{service}/admin/login")  # the same page on its own loads
    assert browser.find_elements(By.ID, "token")


def test_a_worker_back_in_the_frame_keeps_their_run_and_no_other_page_can_use_it(
    tls_service: str, tls_mturk: StandIn, browser: WebDriver, shot, admin: dict[str, str]
) -> None:  # type: ignore[no-untyped-def]
    """MTurk's return-and-accept: the run's cookie, kept in MTurk's frame (SameSite=None,
    Partitioned), brings the worker back to their run under the new assignment. The same
    cookie is not sent when the entry link is opened on its own (another top-level site's
    jar), so there a new assignment is refused."""
    with httpx.Client(base_url=tls_service, headers=admin, verify=False) as api:
        study = api.post(
            "/api/v1/studies",
            json={
                "name": "Framed HIT",
                "kind": "token",
                "trials_per_participant": 1,
                "conditions": [{"name": "BERT", "baseline": True}],
            },
        ).json()
    entry = f"{tls_service}/s/{study['slug']}"

    def link(assignment: str) -> str:
        ids = {"workerId": "BACKW1", "assignmentId": assignment, "hitId": "HIT8"}
        return f"{entry}?{urlencode({**ids, 'turkSubmitTo': tls_mturk.origin})}"

    def hit(assignment: str) -> str:
        return tls_mturk.hit_page(link(assignment))

    in_frame(browser, hit("BACKA1"))
    click(browser, "#agree")
    click(browser, "#start")
    click(browser, "#pick-1")
    code = browser.find_element(By.ID, "completion-code").text
    # The worker returns the HIT and accepts it again: a new assignment, the same run.
    in_frame(browser, hit("BACKA2"))
    assert browser.find_element(By.ID, "completion-code").text == code
    assigned = browser.find_element(By.CSS_SELECTOR, '#mturk-submit input[name="assignmentId"]')
    assert assigned.get_attribute("value") == "BACKA2"
    browser.switch_to.default_content()
    shot("returned-in-frame")
    # The entry link opened by itself (not in MTurk's frame): the frame's cookie stays in
    # the frame's jar, so this is another browser as far as the run is concerned.
    browser.get(link("BACKA3"))
    assert "Please continue where you started" in browser.page_source
    assert code not in browser.page_source
    shot("refused-outside-frame")
    with httpx.Client(base_url=tls_service, headers=admin, verify=False) as api:
        export = api.get(f"/api/v1/studies/{study['id']}/export/responses.csv").text
    assert "BACKA2" in export and "BACKA1" not in export and "BACKA3" not in export
