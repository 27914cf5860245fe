"""Cross-origin access (PROTOCOMM_CORS_ORIGINS) and browser keys, through the real app.

Only the agents' public endpoints answer other origins, preflights included; the
experimenters' API and pages and the participants' pages never do, whatever the setting.
A browser key works only from its pages' origins.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from service_fixtures import make_settings
from study_helpers import create_study

from app.config import Settings
from app.main import create_app

LAB = "http://lab.example.org"
OTHER = "https://elsewhere.example.com"
PAIR = ["test-00001", "test-00009"]


def _client(installed: tuple[Path, Path], tmp_path: Path, embedder: object, **overrides: object):
    app = create_app(make_settings(installed, f"sqlite:///{tmp_path / 'cors.db'}", **overrides))
    app.state.resources._embedder = embedder
    return TestClient(app)


@pytest.fixture
def lab(
    installed: tuple[Path, Path], tmp_path: Path, embedder: object, teams: dict[str, str]
) -> Iterator[TestClient]:
    """The service answering the lab's page origin, API open."""
    with _client(installed, tmp_path, embedder, cors_origins=[LAB]) as client:
        yield client


@pytest.fixture
def keyed(
    installed: tuple[Path, Path], tmp_path: Path, embedder: object, teams: dict[str, str]
) -> Iterator[TestClient]:
    """The service answering the lab's page origin, API behind keys."""
    with _client(installed, tmp_path, embedder, cors_origins=[LAB], api_access="keys") as client:
        yield client


def _preflight(client: TestClient, path: str, origin: str, method: str = "POST"):
    return client.options(
        path,
        headers={
            "Origin": origin,
            "Access-Control-Request-Method": method,
            "Access-Control-Request-Headers": "authorization, content-type",
        },
    )


PUBLIC = [
    ("POST", "/api/v1/listener/predict", {"caption": "a cat", "image_ids": PAIR}),
    (
        "POST",
        "/api/v1/listener/predict/batch",
        {"items": [{"caption": "a cat", "image_ids": PAIR}]},
    ),
    ("POST", "/api/v1/listener/choose", {"caption": "a cat", "image_ids": PAIR}),
    ("POST", "/api/v1/embed", {"texts": ["a cat"]}),
    ("GET", "/api/v1/images?class=cat", None),
    ("GET", "/images/test-00001.png", None),
    ("GET", "/api/v1/teams", None),
]


@pytest.mark.parametrize(("method", "path", "body"), PUBLIC)
def test_the_public_endpoints_answer_a_listed_origin_and_its_preflight(
    lab: TestClient, method: str, path: str, body: object
) -> None:
    pre = _preflight(lab, path, LAB, method)
    assert pre.status_code == 200, pre.text
    assert pre.headers["access-control-allow-origin"] == LAB
    assert method in pre.headers["access-control-allow-methods"]
    assert "authorization" in pre.headers["access-control-allow-headers"].lower()
    assert "access-control-allow-credentials" not in pre.headers  # keys, never cookies
    response = lab.request(method, path, json=body, headers={"Origin": LAB})
    assert response.status_code == 200, response.text
    assert response.headers["access-control-allow-origin"] == LAB
    assert "Origin" in response.headers["vary"]
    assert response.headers["access-control-expose-headers"] == "Retry-After"


@pytest.mark.parametrize(("method", "path", "body"), PUBLIC)
def test_another_origin_is_refused_at_the_preflight_and_gets_no_grant(
    lab: TestClient, method: str, path: str, body: object
) -> None:
    pre = _preflight(lab, path, OTHER, method)
    assert pre.status_code == 400
    assert pre.text == "Disallowed CORS origin"
    assert "access-control-allow-origin" not in pre.headers
    response = lab.request(method, path, json=body, headers={"Origin": OTHER})
    assert "access-control-allow-origin" not in response.headers  # the browser hides it


def test_errors_carry_the_grant_so_a_page_can_read_the_message(lab: TestClient) -> None:
    response = lab.post(
        "/api/v1/listener/predict",
        json={"caption": "  ", "image_ids": PAIR},
        headers={"Origin": LAB},
    )
    assert response.status_code == 422
    assert response.headers["access-control-allow-origin"] == LAB
    assert "caption is empty" in response.json()["detail"]


def test_admin_and_participant_routes_never_answer_other_origins(
    lab: TestClient, admin: dict[str, str]
) -> None:
    study = create_study(lab, admin)
    for path in (
        "/api/v1/studies",
        f"/api/v1/studies/{study['id']}/counts",
        f"/api/v1/studies/{study['id']}/export/responses.csv",
        "/api/v1/api-keys",
        "/admin",
        "/admin/login",
        f"/s/{study['slug']}",
        "/health",
        "/",
    ):
        pre = _preflight(lab, path, LAB, "GET")
        assert "access-control-allow-origin" not in pre.headers, path
        assert pre.status_code in (405, 404), (path, pre.status_code)
        got = lab.get(path, headers={"Origin": LAB, **admin}, follow_redirects=False)
        assert "access-control-allow-origin" not in got.headers, path
        assert "access-control-allow-methods" not in got.headers, path


def test_no_origin_is_answered_by_default(
    client: TestClient,
) -> None:
    pre = _preflight(client, "/api/v1/listener/predict", LAB)
    assert "access-control-allow-origin" not in pre.headers
    response = client.post(
        "/api/v1/listener/predict",
        json={"caption": "a cat", "image_ids": PAIR},
        headers={"Origin": LAB},
    )
    assert response.status_code == 200
    assert "access-control-allow-origin" not in response.headers


def test_any_origin_with_a_star(
    installed: tuple[Path, Path], tmp_path: Path, embedder: object, teams: dict[str, str]
) -> None:
    with _client(installed, tmp_path, embedder, cors_origins=["*"]) as client:
        got = client.get("/api/v1/teams", headers={"Origin": OTHER})
        assert got.headers["access-control-allow-origin"] == "*"
        pre = _preflight(client, "/api/v1/embed", OTHER)
        assert pre.headers["access-control-allow-origin"] == "*"
        assert (
            "access-control-allow-origin"
            not in client.get("/api/v1/studies", headers={"Origin": OTHER}).headers
        )


@pytest.mark.parametrize(
    "bad", [["https://lab.example.org/"], ["lab.example.org"], ["https://a.org/exp"], ["*", LAB]]
)
def test_an_origin_with_a_path_or_without_a_scheme_is_refused_at_start(bad: list[str]) -> None:
    with pytest.raises(ValidationError, match="PROTOCOMM_CORS_ORIGINS lists the origins"):
        Settings(cors_origins=bad)


def test_origins_are_compared_lowercased() -> None:
    assert Settings(cors_origins=["HTTPS://Lab.Example.org:8443"]).cors_origins == [
        "https://lab.example.org:8443"
    ]


# --- browser keys ----------------------------------------------------------------------------


def _browser_key(client: TestClient, admin: dict[str, str], origins: list[str]) -> str:
    made = client.post(
        "/api/v1/api-keys", json={"label": "jsPsych", "origins": origins}, headers=admin
    )
    assert made.status_code == 201, made.text
    assert made.json()["origins"] == [o.lower() for o in origins]
    return str(made.json()["key"])


def _predict(client: TestClient, key: str, origin: str | None):
    headers = {"Authorization": f"Bearer {key}", **({"Origin": origin} if origin else {})}
    return client.post(
        "/api/v1/listener/predict", json={"caption": "a cat", "image_ids": PAIR}, headers=headers
    )


def test_a_browser_key_works_only_from_its_pages(keyed: TestClient, admin: dict[str, str]) -> None:
    key = _browser_key(keyed, admin, [LAB])
    first = _predict(keyed, key, LAB)
    assert first.status_code == 200, first.text
    assert first.headers["access-control-allow-origin"] == LAB
    # Now known to the worker (the fast path's cache): the origin is still checked.
    again = _predict(keyed, key, LAB)
    assert again.status_code == 200
    elsewhere = _predict(keyed, key, OTHER)
    assert elsewhere.status_code == 403
    assert elsewhere.json()["detail"] == (
        f"this browser key works only from pages of {LAB}, and this request came from {OTHER}"
    )
    nowhere = _predict(keyed, key, None)
    assert nowhere.status_code == 403
    assert "no page (it sent no Origin header)" in nowhere.json()["detail"]
    image = keyed.get(
        "/images/test-00001.png", headers={"Authorization": f"Bearer {key}", "Origin": LAB}
    )
    assert image.status_code == 200
    assert image.headers["access-control-allow-origin"] == LAB


def test_a_browser_key_opens_no_experimenter_route(
    keyed: TestClient, admin: dict[str, str]
) -> None:
    key = _browser_key(keyed, admin, [LAB])
    refused = keyed.get(
        "/api/v1/studies", headers={"Authorization": f"Bearer {key}", "Origin": LAB}
    )
    assert refused.status_code == 401
    assert "access-control-allow-origin" not in refused.headers


def test_a_plain_key_works_from_anywhere_and_lists_no_origins(
    keyed: TestClient, admin: dict[str, str]
) -> None:
    made = keyed.post("/api/v1/api-keys", json={"label": "script"}, headers=admin).json()
    assert made["origins"] is None
    assert _predict(keyed, made["key"], None).status_code == 200
    assert _predict(keyed, made["key"], OTHER).status_code == 200
    listed = keyed.get("/api/v1/api-keys", headers=admin).json()
    assert [k["origins"] for k in listed] == [None]


def test_a_browser_key_for_an_origin_the_service_does_not_answer_is_refused(
    keyed: TestClient, admin: dict[str, str]
) -> None:
    refused = keyed.post("/api/v1/api-keys", json={"label": "x", "origins": [OTHER]}, headers=admin)
    assert refused.status_code == 422
    assert refused.json()["detail"] == (
        f"{OTHER} is not in PROTOCOMM_CORS_ORIGINS, so its pages cannot call the service at "
        "all: add it there (and restart) before creating its browser key"
    )
    bad = keyed.post(
        "/api/v1/api-keys", json={"label": "x", "origins": ["lab.example.org/x"]}, headers=admin
    )
    assert bad.status_code == 422
    empty = keyed.post("/api/v1/api-keys", json={"label": "x", "origins": []}, headers=admin)
    assert empty.status_code == 422


def test_a_revoked_browser_key_is_refused(keyed: TestClient, admin: dict[str, str]) -> None:
    key = _browser_key(keyed, admin, [LAB])
    assert _predict(keyed, key, LAB).status_code == 200
    key_id = key.split("_")[1]
    assert keyed.delete(f"/api/v1/api-keys/{key_id}", headers=admin).status_code == 204
    assert _predict(keyed, key, LAB).status_code == 401
