"""First contact in headless Chromium under uvicorn: the home page, and API docs that render
from the app's own assets (no request leaves the server's origin); HEAD on the wire."""

from __future__ import annotations

import socket
from urllib.parse import urlsplit

import httpx
import pytest
from selenium.webdriver.common.by import By
from selenium.webdriver.remote.webdriver import WebDriver
from selenium.webdriver.support.ui import WebDriverWait

pytestmark = pytest.mark.browser

RESOURCES = "return performance.getEntriesByType('resource').map(e => e.name)"
RECORD_BLOCKED = """window.blockedUrls = [];
document.addEventListener('securitypolicyviolation', e => window.blockedUrls.push(e.blockedURI));"""


def _record_blocked_requests(browser: WebDriver) -> None:
    """From the next page on, keep what the page's Content-Security-Policy refused to load."""
    browser.execute_cdp_cmd(  # type: ignore[attr-defined]
        "Page.addScriptToEvaluateOnNewDocument", {"source": RECORD_BLOCKED}
    )


def _only_local_requests(browser: WebDriver, origin: str) -> list[str]:
    """What the page loaded; anything from another origin must have been refused by the
    browser (Content-Security-Policy) before a request left."""
    loaded = browser.execute_script(RESOURCES)
    blocked = browser.execute_script("return window.blockedUrls")
    elsewhere = [url for url in loaded if not url.startswith(origin + "/")]
    assert set(elsewhere) <= set(blocked), (elsewhere, blocked)
    return [url for url in loaded if url not in elsewhere]


def test_home_page_links_the_experimenter_pages_and_docs(live_server, browser, shot) -> None:  # type: ignore[no-untyped-def]
    browser.get(live_server.url + "/")
    assert browser.find_element(By.TAG_NAME, "h1").text == "protocomm study service"
    links = {a.get_attribute("href") for a in browser.find_elements(By.CSS_SELECTOR, "a")}
    for path in ("/admin", "/docs", "/redoc"):
        assert live_server.url + path in links
    shot("home")


def test_swagger_ui_renders_every_operation_offline(live_server, browser, shot) -> None:  # type: ignore[no-untyped-def]
    _record_blocked_requests(browser)
    browser.get(live_server.url + "/docs")
    wait = WebDriverWait(browser, 20)
    wait.until(lambda b: len(b.find_elements(By.CSS_SELECTOR, ".opblock")) >= 10)
    paths = {e.text for e in browser.find_elements(By.CSS_SELECTOR, ".opblock-summary-path")}
    assert "/api/v1/studies" in paths and "/api/v1/listener/predict" in paths
    loaded = _only_local_requests(browser, live_server.url)
    assert any(url.endswith("/docs/assets/swagger-ui-bundle.js") for url in loaded)
    assert any(url.endswith("/openapi.json") for url in loaded)
    assert not browser.find_elements(By.CSS_SELECTOR, ".errors-wrapper")
    shot("swagger-ui")


def test_redoc_renders_offline(live_server, browser, shot) -> None:  # type: ignore[no-untyped-def]
    _record_blocked_requests(browser)
    browser.get(live_server.url + "/redoc")
    WebDriverWait(browser, 20).until(
        lambda b: (
            "protocomm study service" in b.find_element(By.TAG_NAME, "body").text
            and b.find_elements(By.CSS_SELECTOR, "[data-section-id^='operation/']")
        )
    )
    loaded = _only_local_requests(browser, live_server.url)
    assert any(url.endswith("/docs/assets/redoc.standalone.js") for url in loaded)
    assert browser.execute_script("return window.blockedUrls") == []  # no CDN logo refused
    shot("redoc")


@pytest.mark.parametrize("path", ["/", "/docs/assets/swagger-ui.css", "/favicon.ico", "/health"])
def test_head_on_the_wire_sends_headers_only(live_server, path: str) -> None:  # type: ignore[no-untyped-def]
    """uvicorn sends HEAD's headers, GET's Content-Length, and not one byte of body."""
    expected = httpx.get(live_server.url + path)
    address = urlsplit(live_server.url)
    with socket.create_connection((address.hostname, address.port), timeout=10) as conn:
        conn.sendall(f"HEAD {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n".encode())
        raw = b""
        while chunk := conn.recv(65536):
            raw += chunk
    head, _, body = raw.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 200 "), head
    assert body == b""
    lengths = [line for line in head.split(b"\r\n") if line.lower().startswith(b"content-length")]
    assert lengths == [f"content-length: {len(expected.content)}".encode()], head
