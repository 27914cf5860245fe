"""Security: every admin route refuses without auth, CSRF, cookie flags, and a scan of every
participant-facing response of full runs for leaked answers, classes, teams and dataset ids."""

from __future__ import annotations

import csv
import io
import re

import httpx
import pytest
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient
from itsdangerous import URLSafeTimedSerializer
from sqlalchemy import select
from study_helpers import ADMIN_TOKEN, CHOICE, TRIAL_FORM, create_study

from agents import data
from app.config import Settings
from app.main import create_app
from app.models import Trial
from app.services.auth import COOKIE, DEVICE_COOKIE
from app.services.throttle import LoginThrottle

PARAMS = {
    "study_id": "1",
    "what": "responses",
    "key_id": "0123456789ab",
    "user_id": "1",
    "change": "role",
    "token_id": "1",
}

STUDY_SPEC = {
    "name": "x",
    "kind": "token",
    "completion_code": "C",
    "conditions": [{"name": "A", "baseline": True}],
}


def _admin_routes(client: TestClient) -> list[tuple[str, str]]:
    """(method, path) of every experimenter route, read from the app's own route table."""
    found = []
    for route in _walk(client.app.routes):  # type: ignore[attr-defined]
        path = route.path
        experimenters = ("/admin", "/api/v1/studies", "/api/v1/api-keys", "/api/v1/tokens")
        if not path.startswith((*experimenters, "/api/v1/audit")):
            continue
        for method in sorted(route.methods - {"HEAD"}):
            if path == "/admin/login":
                continue  # the login page itself
            found.append((method, re.sub(r"{(\w+)}", lambda m: PARAMS[m.group(1)], path)))
    return found


def _walk(routes: list) -> list[APIRoute]:
    """Every APIRoute, looking inside included routers (FastAPI keeps them nested)."""
    out: list[APIRoute] = []
    for route in routes:
        if isinstance(route, APIRoute):
            out.append(route)
        elif hasattr(route, "original_router"):
            out += _walk(route.original_router.routes)
    return out


def _refused(response: httpx.Response) -> bool:
    if response.status_code in (401, 403):
        return True
    return response.status_code == 303 and response.headers["location"] == "/admin/login"


@pytest.mark.parametrize(
    "credentials",
    [
        {},
        {"headers": {"Authorization": "Bearer wrong-token"}},
        {"headers": {"Authorization": f"Basic {ADMIN_TOKEN}"}},
        {"cookies": {COOKIE: "forged"}},
        {"cookies": {COOKIE: URLSafeTimedSerializer("k", salt="admin-login").dumps({"admin": 1})}},
    ],
    ids=["none", "wrong-bearer", "basic", "forged-cookie", "other-key-cookie"],
)
def test_every_admin_route_refuses_without_auth(
    client: TestClient, admin: dict[str, str], credentials: dict
) -> None:
    create_study(client, admin)  # study 1 exists: a refusal is not a 404
    routes = _admin_routes(client)
    assert len(routes) >= 12, routes  # pages and the studies API
    for method, path in routes:
        client.cookies.clear()
        # Each route answers on its own: not the 429 that the failures before it earn.
        client.app.state.login_throttle = LoginThrottle()  # type: ignore[attr-defined]
        for name, value in credentials.get("cookies", {}).items():
            client.cookies.set(name, value)
        response = client.request(
            method, path, headers=credentials.get("headers"), follow_redirects=False
        )
        assert _refused(response), (method, path, response.status_code)
        assert "Token study" not in response.text, (method, path)
        if path.startswith("/api/"):
            assert response.status_code == 401 and response.headers["www-authenticate"]
    client.cookies.clear()


def test_admin_forms_refuse_cross_site_posts(client: TestClient, admin: dict[str, str]) -> None:
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
    form = {"name": "Evil", "kind": "token", "conditions": "A = baseline", "completion_code": "C"}
    hostile = [
        {"Origin": "https://evil.example"},
        {"Origin": "null"},
        {"Referer": "https://evil.example/page"},
        {"Sec-Fetch-Site": "cross-site"},
        {"Origin": "http://testserver.evil.example"},
    ]
    for headers in hostile:
        for path, body in (
            ("/admin/studies", form),
            ("/admin/studies/1/status", {"status": "closed"}),
            ("/admin/logout", {}),
        ):
            response = client.post(path, data=body, headers=headers, follow_redirects=False)
            assert response.status_code == 403, (path, headers)
            assert "cross-site" in response.json()["detail"]
        # The JSON API too, when the browser's cookie would authenticate.
        assert client.post("/api/v1/studies", json=STUDY_SPEC, headers=headers).status_code == 403
    assert client.get("/api/v1/studies", headers=admin).json() == []
    # Login CSRF: a foreign page cannot log a browser in either.
    evil_login = client.post(
        "/admin/login", data={"token": ADMIN_TOKEN}, headers={"Origin": "https://evil.example"}
    )
    assert evil_login.status_code == 403
    # Same-origin posts from our own pages work.
    same = {"Origin": "http://testserver", "Sec-Fetch-Site": "same-origin"}
    response = client.post("/admin/studies", data=form, headers=same, follow_redirects=False)
    assert response.status_code == 303
    # Bearer clients are not browsers: no Origin needed, and a foreign one does not matter.
    client.cookies.clear()
    with_bearer = {**admin, "Origin": "https://elsewhere.example"}
    assert client.post("/api/v1/studies", json=STUDY_SPEC, headers=with_bearer).status_code == 201


def test_the_admin_cookie_is_guarded_even_beside_a_bearer_header(
    client: TestClient, admin: dict[str, str]
) -> None:
    """The cookie authenticates before a bearer header is looked at, and a page's script may
    add any bearer header to a request its browser sends with the cookie."""
    assert client.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
    for bearer in ("Bearer anything", f"Bearer {ADMIN_TOKEN}"):
        hostile = {"Authorization": bearer, "Origin": "https://evil.example"}
        response = client.post("/api/v1/studies", json=STUDY_SPEC, headers=hostile)
        assert response.status_code == 403, bearer
        assert "cross-site" in response.json()["detail"]
    same = {**admin, "Origin": "http://testserver"}
    assert client.post("/api/v1/studies", json=STUDY_SPEC, headers=same).status_code == 201


@pytest.mark.parametrize(
    ("peer", "trusted"), [("203.0.113.9", False), ("10.1.2.3", True)], ids=["client", "proxy"]
)
def test_a_forwarded_host_is_believed_only_from_a_trusted_proxy(
    settings: Settings, embedder: object, peer: str, trusted: bool
) -> None:
    """Origin is compared with X-Forwarded-Host (the host a proxy was asked for) only when the
    connection comes from PROTOCOMM_TRUSTED_PROXIES; anyone else naming its own site there
    is compared with Host, and refused."""
    app = create_app(settings.model_copy(update={"trusted_proxies": ["10.0.0.0/8"]}))
    app.state.resources._embedder = embedder
    with TestClient(app, client=(peer, 50000)) as http:
        assert http.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 200
        form = {"name": "F", "kind": "token", "conditions": "A = baseline", "completion_code": "C"}
        evil = {"Origin": "https://evil.example", "X-Forwarded-Host": "evil.example"}
        response = http.post("/admin/studies", data=form, headers=evil, follow_redirects=False)
        assert response.status_code == (303 if trusted else 403)
        # Behind the proxy, the page the form came from is the proxy's host.
        proxied = {"Origin": "https://study.example.org", "X-Forwarded-Host": "study.example.org"}
        response = http.post("/admin/studies", data=form, headers=proxied, follow_redirects=False)
        assert response.status_code == (303 if trusted else 403)
        # Direct, the Host header is the site.
        direct = {"Origin": "http://testserver"}
        response = http.post("/admin/studies", data=form, headers=direct, follow_redirects=False)
        assert response.status_code == 303
    app.state.engine.dispose()


def _set_cookies(response: httpx.Response) -> dict[str, str]:
    """The response's Set-Cookie headers by cookie name, lower-cased."""
    cookies = response.headers.get_list("set-cookie")
    return {c.split("=", 1)[0]: c.lower() for c in cookies}


def test_session_cookie_flags(client: TestClient) -> None:
    response = client.post("/admin/login", data={"token": ADMIN_TOKEN}, follow_redirects=False)
    cookies = _set_cookies(response)
    assert set(cookies) == {COOKIE, DEVICE_COOKIE}, cookies
    for cookie in cookies.values():
        assert "httponly" in cookie and "path=/" in cookie
        assert "samesite=strict" in cookie and "secure" not in cookie
    https = TestClient(client.app, base_url="https://testserver")
    login = https.post("/admin/login", data={"token": ADMIN_TOKEN}, follow_redirects=False)
    for cookie in _set_cookies(login).values():
        assert "secure" in cookie and "httponly" in cookie and "samesite=strict" in cookie


def test_security_headers(client: TestClient) -> None:
    response = client.get("/")
    assert response.headers["x-content-type-options"] == "nosniff"
    assert response.headers["x-frame-options"] == "DENY"
    assert response.headers["referrer-policy"] == "no-referrer"


# --- leak scan ----------------------------------------------------------------------------


class Recorder:
    """Walks participants through a study and keeps every response they were sent."""

    def __init__(self, client: TestClient) -> None:
        self.client, self.seen = client, []

    def get(self, path: str, **kw: object) -> httpx.Response:
        response = self.client.get(path, follow_redirects=False, **kw)  # type: ignore[arg-type]
        self.seen.append(response)
        return response

    def post(self, path: str, data: dict) -> httpx.Response:
        response = self.client.post(path, data=data, follow_redirects=False)
        self.seen.append(response)
        return response

    def run(self, slug: str, worker: str, kind: str) -> str:
        preview = self.get(f"/s/{slug}", params={"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE"})
        for src in re.findall(r'src="(/s/[^"]+\.png)"', preview.text):
            self.get(src)
        page = self.get(f"/s/{slug}", params={"workerId": worker, "assignmentId": "A"})
        page_path = page.headers["location"]
        self.get(page_path)
        self.post(f"{page_path}/consent", {"agree": "yes"})
        self.get(page_path)
        self.post(f"{page_path}/start", {})
        while True:
            html = self.get(page_path).text
            form = TRIAL_FORM.search(html)
            if form is None:
                return page_path
            for src in re.findall(r'src="(/p/[^"]+\.png)"', html):
                self.get(src)
            if kind == "token":
                answer = {"choice": CHOICE.findall(html)[0]}
            else:
                check = re.search(r"type the word <strong>(\w+)</strong>", html)
                first = check.group(1) if check else "thing"
                answer = {"label_1": first, "label_2": "blob", "label_3": "pixels"}
            self.post(form.group(1), answer)
            self.post(form.group(1), answer)  # a replay, also scanned


def _texts(responses: list[httpx.Response]) -> list[str]:
    out = []
    for r in responses:
        headers = "\n".join(f"{k}: {v}" for k, v in r.headers.items())
        body = "" if r.headers.get("content-type", "").startswith("image/") else r.text
        out.append(f"{headers}\n{body}")
    return out


def test_no_participant_facing_response_leaks(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    token_study = create_study(
        client,
        admin,
        trials_per_participant=4,
        attention_checks=1,
        conditions=[{"name": "TeamA", "team": teams["human"]}, {"name": "BERT", "baseline": True}],
    )
    caption_study = create_study(
        client, admin, kind="caption", trials_per_participant=3, attention_checks=1, conditions=[]
    )
    recorder = Recorder(client)
    runs = {
        ("token", w): recorder.run(token_study["slug"], w, "token") for w in ("wa1", "wb2", "wc3")
    }
    runs[("caption", "wd4")] = recorder.run(caption_study["slug"], "wd4", "caption")
    responses = _texts(recorder.seen)
    assert len(responses) > 60
    export = client.get(
        f"/api/v1/studies/{token_study['id']}/export/responses.csv", headers=admin
    ).text
    rows = list(csv.DictReader(io.StringIO(export)))
    assert len(rows) == 3 * 5
    team_info = client.get("/api/v1/teams").json()
    forbidden = [
        re.compile(r"\b(test|train)-\d{5}\b"),  # dataset ids
        re.compile(r"\b(correct|incorrect|target|distractor)\b", re.IGNORECASE),
        re.compile(re.escape(ADMIN_TOKEN)),
        re.compile(r"\bteams/"),
        *(re.compile(re.escape(t["sha256"])) for t in team_info),
        re.compile(r"\b(TeamA|BERT)\b"),  # group names: participants do not know their group
    ]
    for text in responses:
        for pattern in forbidden:
            assert not pattern.search(text), (pattern.pattern, text[:3000])
    # A trial page never names the classes of its two images (the held-out pair).
    checked = 0
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        for text in responses:
            if not (form := TRIAL_FORM.search(text)):
                continue
            trial_id = form.group(1).rsplit("/", 1)[1]
            trial = session.scalar(select(Trial).where(Trial.public_id == trial_id))
            assert trial is not None
            for cls in (trial.target_class, trial.distractor_class):
                if cls and not trial.attention:
                    assert cls in data.CLASSES
                    assert not re.search(rf"\b{cls}\b", text, re.IGNORECASE), cls
                    checked += 1
    assert checked >= 3 * 4 * 2
    # No participant ever sees another's token or worker id.
    for (_kind, worker), page in runs.items():
        mine = [t for t in responses if page in t]
        others = [p for p in runs.values() if p != page]
        for text in mine:
            for other in others:
                assert other not in text
            for other_worker in (w for (_, w) in runs if w != worker):
                # As a name of its own: a random picture key may hold its three letters.
                alone = rf"(?<![\w-]){re.escape(other_worker)}(?![\w-])"
                assert not re.search(alone, text), other_worker
