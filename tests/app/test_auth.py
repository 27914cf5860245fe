"""Experimenter authentication against hostile clients (issue 17): every way in is throttled
by client without locking out a browser that logged in before, forwarded headers count
only from configured proxies, and logout or a changed admin token ends a session."""

from __future__ import annotations

import hashlib
from datetime import timedelta
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from live_server import LiveServer, server_env
from pydantic import ValidationError
from service_fixtures import make_settings
from sqlalchemy import select, update
from study_helpers import ADMIN_TOKEN

from app.config import Settings
from app.deps import address_key
from app.main import create_app
from app.models import AdminSession, utcnow
from app.services.auth import COOKIE, DEVICE_COOKIE

STUDIES = "/api/v1/studies"
LIMIT = 10
"""Failures a client may make in the throttle's window (LoginThrottle's default)."""


def _bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _login(client: TestClient, token: str = ADMIN_TOKEN) -> httpx.Response:
    return client.post("/admin/login", data={"token": token}, follow_redirects=False)


def _opens_admin(client: TestClient) -> bool:
    """Whether the client's cookies open the admin page and the studies API."""
    page = client.get("/admin", follow_redirects=False)
    api = client.get(STUDIES)
    assert (page.status_code == 200) == (api.status_code == 200), (page, api)
    return page.status_code == 200


# --- throttling every way in ----------------------------------------------------------------


def test_thirty_wrong_bearer_tokens_get_429_with_retry_after(client: TestClient) -> None:
    answers = [client.get(STUDIES, headers=_bearer(f"guess-{i}")) for i in range(30)]
    codes = [r.status_code for r in answers]
    assert codes == [401] * LIMIT + [429] * (30 - LIMIT), codes
    last = answers[-1]
    assert 0 < int(last.headers["retry-after"]) <= 300
    assert "too many failed admin logins" in last.json()["detail"]
    # The right token from the same address, without a device cookie, waits too: otherwise
    # the guesser would simply keep guessing through the 429s.
    assert client.get(STUDIES, headers=_bearer(ADMIN_TOKEN)).status_code == 429


def test_a_device_that_proved_the_token_is_not_locked_out(client: TestClient) -> None:
    """The issue's probe: after 10 failures from an address even the right token got 429."""
    experimenter = TestClient(client.app)
    assert _login(experimenter).status_code == 303
    assert experimenter.cookies.get(DEVICE_COOKIE)
    assert experimenter.post("/admin/logout", follow_redirects=False).status_code == 303
    attacker = TestClient(client.app)  # same address ("testclient"), no cookies
    for i in range(LIMIT):
        assert _login(attacker, f"wrong-{i}").status_code == 401
    assert _login(attacker).status_code == 429  # the address is locked, even for the token
    assert attacker.get(STUDIES, headers=_bearer(ADMIN_TOKEN)).status_code == 429
    # The experimenter's browser holds its device cookie: its own counter, still clean.
    assert _login(experimenter).status_code == 303
    assert _opens_admin(experimenter)
    # A device's own failures (a stolen device cookie) are throttled on its own counter.
    for i in range(LIMIT):
        assert _login(experimenter, f"wrong-{i}").status_code == 401
    assert _login(experimenter).status_code == 429
    # The session it opened before is a 32-byte secret, not a guess: it still works.
    assert _opens_admin(experimenter)


def test_a_script_with_a_cookie_jar_gets_a_device_cookie_from_the_api(client: TestClient) -> None:
    script = TestClient(client.app)
    assert script.get(STUDIES, headers=_bearer(ADMIN_TOKEN)).status_code == 200
    assert script.cookies.get(DEVICE_COOKIE)
    attacker = TestClient(client.app)
    for i in range(LIMIT):
        attacker.get(STUDIES, headers=_bearer(f"wrong-{i}"))
    assert attacker.get(STUDIES, headers=_bearer(ADMIN_TOKEN)).status_code == 429
    assert script.get(STUDIES, headers=_bearer(ADMIN_TOKEN)).status_code == 200


def test_forged_admin_cookies_count_as_failures(client: TestClient) -> None:
    for i in range(LIMIT):
        client.cookies.set(COOKIE, f"forged-{i}")
        assert client.get(STUDIES).status_code == 401
    client.cookies.set(COOKIE, "forged-last")
    answer = client.get(STUDIES)
    assert answer.status_code == 429 and int(answer.headers["retry-after"]) > 0
    page = client.get("/admin", follow_redirects=False)
    assert page.headers["location"] == "/admin/login"
    # The redirect also tells the browser to drop the cookie that opens nothing.
    assert f'{COOKIE}=""' in page.headers["set-cookie"]


def test_a_forged_device_cookie_is_only_an_address(client: TestClient) -> None:
    client.cookies.set(DEVICE_COOKIE, "eyJkZXZpY2UiOiJ4In0.forged.sig")
    for i in range(LIMIT):
        assert _login(client, f"wrong-{i}").status_code == 401
    client.cookies.set(DEVICE_COOKIE, "another-forgery")
    assert _login(client).status_code == 429


# --- sessions ------------------------------------------------------------------------------


def test_logout_revokes_the_session(client: TestClient) -> None:
    """The issue's probe: after logout the old cookie still opened /admin and the API."""
    assert _login(client).status_code == 303
    old = client.cookies[COOKIE]
    assert _opens_admin(client)
    assert client.post("/admin/logout", follow_redirects=False).status_code == 303
    client.cookies.set(COOKIE, old)  # the attacker (or a careless browser) kept a copy
    assert not _opens_admin(client)


def test_only_a_hash_of_the_session_id_is_stored(client: TestClient) -> None:
    _login(client)
    cookie = client.cookies[COOKIE]
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        stored = session.scalars(select(AdminSession.id_sha256)).all()
    assert stored == [hashlib.sha256(cookie.encode()).hexdigest()]


def test_an_expired_session_opens_nothing(client: TestClient) -> None:
    _login(client)
    assert _opens_admin(client)
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        session.execute(update(AdminSession).values(expires_at=utcnow() - timedelta(seconds=1)))
        session.commit()
    assert not _opens_admin(client)
    _login(client)  # a new login forgets the expired session
    assert _opens_admin(client)
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        assert len(session.scalars(select(AdminSession)).all()) == 1


def test_a_changed_admin_token_ends_old_sessions(
    installed: tuple[Path, Path], database_url: str, embedder: object, teams: dict[str, str]
) -> None:
    """The issue's probe: after a restart with a new PROTOCOMM_ADMIN_TOKEN the old cookie
    still opened /admin and the API. A restart with the same token keeps sessions."""
    before = create_app(make_settings(installed, database_url))
    with TestClient(before) as browser:
        assert _login(browser).status_code == 303
        cookie = browser.cookies[COOKIE]
    before.state.engine.dispose()
    for token, opens in ((ADMIN_TOKEN, True), ("a-new-admin-token-9876543210", False)):
        restarted = create_app(make_settings(installed, database_url, admin_token=token))
        with TestClient(restarted) as browser:
            browser.cookies.set(COOKIE, cookie)
            assert _opens_admin(browser) is opens, token
            if not opens:
                assert _login(browser, token).status_code == 303  # the new token works
        restarted.state.engine.dispose()


# --- forwarded headers ---------------------------------------------------------------------


def test_trusted_proxies_setting_is_checked() -> None:
    assert Settings(trusted_proxies=["10.0.0.1/8", "::1"]).trusted_proxies == ["10.0.0.0/8", "::1"]
    assert Settings().trusted_proxies == []
    with pytest.raises(ValidationError, match="PROTOCOMM_TRUSTED_PROXIES lists IP addresses"):
        Settings(trusted_proxies=["proxy.example"])


def _fail_logins(url: str, headers: dict[str, str]) -> list[int]:
    return [
        httpx.post(f"{url}/admin/login", data={"token": f"wrong-{i}"}, headers=headers).status_code
        for i in range(LIMIT)
    ]


@pytest.mark.slow
def test_forwarded_headers_count_only_from_configured_proxies(
    installed: tuple[Path, Path], teams: dict[str, str], database_url: str, tmp_path: Path
) -> None:
    """A real uvicorn (`protocomm serve`) on loopback: the issue's X-Forwarded-For bypass."""
    if not database_url.startswith("sqlite"):
        pytest.skip("one database is enough for a header test")
    env = server_env(*installed, database_url, ADMIN_TOKEN)
    login = {"token": ADMIN_TOKEN}
    server = LiveServer(env, log_path=tmp_path / "server.log").start()
    try:  # no proxy configured: forwarded headers are a client's claim, not believed
        assert _fail_logins(server.url, {}) == [401] * LIMIT
        for moved in (
            {"X-Forwarded-For": "203.0.113.9"},
            {"Forwarded": "for=203.0.113.9"},
            {"X-Forwarded-For": "203.0.113.10", "X-Forwarded-Proto": "https"},
        ):
            answer = httpx.post(f"{server.url}/admin/login", data=login, headers=moved)
            assert answer.status_code == 429, moved
        bearer = httpx.get(
            f"{server.url}{STUDIES}",
            headers={**_bearer("guess"), "X-Forwarded-For": "203.0.113.11"},
        )
        assert bearer.status_code == 429 and bearer.headers["retry-after"]
    finally:
        server.stop()
    env["PROTOCOMM_TRUSTED_PROXIES"] = '["127.0.0.1"]'
    server = LiveServer(env, log_path=tmp_path / "server.log").start()
    try:  # behind a configured proxy each forwarded client has its own counter
        assert _fail_logins(server.url, {"X-Forwarded-For": "203.0.113.9"}) == [401] * LIMIT
        locked = httpx.post(
            f"{server.url}/admin/login", data=login, headers={"X-Forwarded-For": "203.0.113.9"}
        )
        assert locked.status_code == 429
        proxied = {"X-Forwarded-For": "203.0.113.10", "X-Forwarded-Proto": "https"}
        other = httpx.post(f"{server.url}/admin/login", data=login, headers=proxied)
        assert other.status_code == 303
        cookies = {c.split("=", 1)[0]: c.lower() for c in other.headers.get_list("set-cookie")}
        assert "secure" in cookies[COOKIE] and "httponly" in cookies[COOKIE]
        plain = httpx.post(f"{server.url}/admin/login", data=login)
        assert plain.status_code == 303 and "secure" not in plain.headers["set-cookie"].lower()
    finally:
        server.stop()


def test_ipv6_clients_count_by_their_64_prefix() -> None:
    """One IPv6 subscriber holds a whole /64: rotating through it must not reset the count."""
    assert address_key("2001:db8:1:2::1") == address_key("2001:db8:1:2:ffff::9")
    assert address_key("2001:db8:1:2::1") != address_key("2001:db8:1:3::1")
    assert address_key("::ffff:203.0.113.9") == address_key("203.0.113.9") == "203.0.113.9"
