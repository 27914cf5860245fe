"""First contact: the home page says what the service is, the API docs work offline, a
favicon, and HEAD answers wherever GET does."""

from __future__ import annotations

import re
from collections import defaultdict
from io import BytesIO
from pathlib import Path

import pytest
from fastapi.routing import iter_route_contexts
from fastapi.testclient import TestClient
from PIL import Image
from starlette.routing import Mount
from starlette.staticfiles import StaticFiles
from study_helpers import TRIAL_FORM, consent_and_start, create_study, enter

ASSET = re.compile(r"""(?:src|href|spec-url)=["']([^"']+)["']|\burl: ?["']([^"']+)["']""")
EXTERNAL = re.compile(r"""[a-z][a-z0-9+.-]*://|["'(]//""", re.IGNORECASE)
CONTENT_TYPES = {
    ".js": "text/javascript",
    ".css": "text/css",
    ".json": "application/json",
    ".ico": "image/x-icon",
}


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_api_docs_load_only_local_assets(client: TestClient, page: str) -> None:
    response = client.get(page)
    assert response.status_code == 200
    html = response.text
    assert not EXTERNAL.search(html), EXTERNAL.search(html)
    # The viewers' own scripts may name other sites: the page's policy keeps the browser
    # from loading anything from them (and ReDoc's bundle is served without its CDN logo).
    policy = re.search(r'<meta http-equiv="Content-Security-Policy" content="([^"]+)">', html)
    assert policy and policy.group(1).startswith("default-src 'self';"), html[:400]
    assets = {a or b for a, b in ASSET.findall(html)}
    assert "/openapi.json" in assets and "/favicon.ico" in assets
    assert len(assets) >= 3, assets  # the viewer's script (and Swagger UI's stylesheet)
    for url in sorted(assets):
        assert url.startswith("/"), url
        asset = client.get(url)
        assert asset.status_code == 200, url
        assert len(asset.content) > 1000, url
        expected = CONTENT_TYPES[Path(url).suffix]
        assert asset.headers["content-type"].startswith(expected), (url, asset.headers)
        assert "cdn.redoc.ly" not in asset.text, url


def test_swagger_ui_sends_nothing_to_swagger_io(client: TestClient) -> None:
    """Swagger UI's default validator badge would send the schema's address to swagger.io."""
    html = client.get("/docs").text
    assert '"validatorUrl": null' in html
    script = next(url for url, _ in ASSET.findall(html) if url.endswith(".js"))
    assert "SwaggerUIBundle" in client.get(script).text


def test_favicon(client: TestClient) -> None:
    response = client.get("/favicon.ico")
    assert response.status_code == 200
    assert response.headers["content-type"] == "image/x-icon"
    assert "max-age" in response.headers["cache-control"]
    icon = Image.open(BytesIO(response.content))
    assert icon.format == "ICO" and (32, 32) in icon.info["sizes"]


def test_home_page_says_what_the_service_is(client: TestClient) -> None:
    html = client.get("/").text
    for link in ('href="/admin"', 'href="/docs"', 'href="/redoc"'):
        assert link in html
    text = " ".join(html.split())
    participants = re.search(r'<p id="for-participants">(.*?)</p>', text)
    experimenters = re.search(r'<p id="for-experimenters">(.*?)</p>', text)
    assert participants and "study link" in participants.group(1)
    assert experimenters and "experimenter pages" in experimenters.group(1)


def _example_paths(client: TestClient, admin: dict[str, str], teams: dict[str, str]) -> dict:
    """A real value for every path parameter of the app's GET routes."""
    token_study = create_study(client, admin, conditions=[{"name": "T", "team": teams["human"]}])
    caption = create_study(client, admin, kind="caption", conditions=[], classes=["cat", "ship"])
    page = enter(client, token_study["slug"], participant="head")
    consent_and_start(client, page)
    trial_html = client.get(page).text
    assert TRIAL_FORM.search(trial_html)
    preview = f"/s/{caption['slug']}?assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE"  # MTurk's
    preview_html = client.get(preview).text
    return {
        "/s/{slug}": preview,
        "slug": caption["slug"],
        "token": page.removeprefix("/p/"),
        "trial_id": TRIAL_FORM.search(trial_html).group(1).rsplit("/", 1)[1],
        "study_id": str(caption["id"]),
        "what": "captions",
        "image_id": "test-00001",
        "user_id": "1",
        "change": "role",
        "token_id": "1",
        "/p/{token}/img/{key}.png": re.search(r'src="(/p/[^"]+\.png)"', trial_html).group(1),
        "/s/{slug}/preview/{key}.png": re.search(r'src="(/s/[^"]+\.png)"', preview_html).group(1),
    }


def _get_paths(client: TestClient, examples: dict[str, str]) -> list[str]:
    """A concrete path for every GET route and every file of each static mount (app.routes)."""
    paths = []
    for route in iter_route_contexts(client.app.routes):  # type: ignore[attr-defined]
        if isinstance(route.original_route, Mount):
            files = route.original_route.app
            assert isinstance(files, StaticFiles) and files.directory is not None
            files_there = sorted(p for p in Path(files.directory).iterdir() if p.is_file())
            paths.extend(f"{route.path}/{file.name}" for file in files_there)
        elif "GET" in (route.methods or ()):
            paths.append(_concrete_path(route.path_format, examples))
    return paths


def _concrete_path(template: str, examples: dict[str, str]) -> str:
    if template in examples:
        return examples[template]
    names = re.findall(r"{(\w+)}", template)
    missing = [n for n in names if n not in examples]
    assert not missing, f"add an example value for {missing} of {template}"
    return template.format(**{n: examples[n] for n in names})


def test_head_answers_wherever_get_does(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    paths = _get_paths(client, _example_paths(client, admin, teams))
    assert len(paths) >= 20 and "/static/style.css" in paths, paths
    assert any(p.startswith("/docs/assets/") for p in paths)
    statuses = set()
    for path in paths:
        for headers in ({}, admin):
            got, head = client.get(path, headers=headers), client.head(path, headers=headers)
            assert head.status_code == got.status_code, (path, headers)
            assert head.headers == got.headers, path
            assert head.content == b"", path
            statuses.add(got.status_code)
    assert 200 in statuses


def test_head_on_a_post_only_route_is_refused_like_get(client: TestClient) -> None:
    got, head = client.get("/api/v1/embed"), client.head("/api/v1/embed")
    assert head.status_code == got.status_code == 405
    assert head.headers["allow"] == got.headers["allow"]


def test_a_405_allows_every_method_of_its_path(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    """Starlette's 405 named the methods of the path's first route only: a PATCH to
    /api/v1/studies (GET and POST, two routes) was told `Allow: POST`."""
    examples = {**_example_paths(client, admin, teams), "key_id": "0123456789ab"}
    declared: dict[str, set[str]] = defaultdict(set)
    for route in iter_route_contexts(client.app.routes):  # type: ignore[attr-defined]
        if not isinstance(route.original_route, Mount) and route.methods:
            declared[route.path_format] |= set(route.methods)
    assert declared["/api/v1/studies"] == {"GET", "POST"}
    for template, methods in declared.items():
        path = _concrete_path(template, examples)
        refused = next(m for m in ("PUT", "DELETE", "PATCH", "POST", "GET") if m not in methods)
        response = client.request(refused, path, headers=admin)
        allowed = methods | {"HEAD"} if "GET" in methods else methods
        assert response.status_code == 405, (refused, path)
        assert response.headers["allow"] == ", ".join(sorted(allowed)), (refused, path)
    studies = client.patch("/api/v1/studies", headers=admin).json()["detail"]
    assert studies == "PATCH is not allowed here; /api/v1/studies answers GET, HEAD, POST"
    static = client.post("/static/style.css")
    assert static.status_code == 405 and static.headers["allow"] == "GET, HEAD"
