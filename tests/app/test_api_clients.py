"""API clients: optional API keys on the listener, embed and image endpoints, caption quotas
per key and per address, and the predict fast path obeying both."""

from __future__ import annotations

import asyncio
import json
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from service_fixtures import make_settings
from study_helpers import ADMIN_TOKEN
from test_predict_fast_path import RouteStandIn, in_app

from app.main import create_app
from app.routes.listener import PREDICT_PATH, PredictFastPath

PAIR = ["test-00001", "test-00008"]
KEY = "lab-key-0123456789abcdef"
OTHER_KEY = "other-lab-key-0123456789"
ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
MakeClient = Callable[..., TestClient]


def bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


@pytest.fixture
def make_client(
    installed: tuple[Path, Path], database_url: str, embedder: object, teams: dict[str, str]
) -> Iterator[MakeClient]:
    """A client of an app with the given settings (one app per test)."""
    apps = []

    def make(**overrides: object) -> TestClient:
        app = create_app(make_settings(installed, database_url, **overrides))
        app.state.resources._embedder = embedder  # the session's loaded MiniLM
        apps.append(app)
        return TestClient(app).__enter__()

    yield make
    for app in apps:
        app.state.engine.dispose()


def calls(teams: dict[str, str]) -> list[tuple[str, str, Any]]:
    """One request to each endpoint behind the switch: (method, path, JSON body)."""
    item: dict[str, Any] = {"caption": "a red truck", "image_ids": PAIR, "team": teams["zero-shot"]}
    return [
        ("POST", PREDICT_PATH, item),
        ("POST", "/api/v1/listener/predict/batch", {"items": [item]}),
        ("POST", "/api/v1/embed", {"texts": ["a red truck"]}),
        ("GET", "/api/v1/images?class=cat&limit=2", None),
        ("GET", "/images/test-00001.png", None),
    ]


def statuses(http: TestClient, teams: dict[str, str], headers: dict[str, str]) -> list[int]:
    return [
        http.request(method, path, json=body, headers=headers).status_code
        for method, path, body in calls(teams)
    ]


def test_open_by_default(make_client: MakeClient, teams: dict[str, str]) -> None:
    http = make_client()
    assert statuses(http, teams, {}) == [200] * 5
    assert statuses(http, teams, bearer("anything at all")) == [200] * 5  # keys not read
    assert http.get("/images/test-00001.png").headers["cache-control"].startswith("public")


def test_keys_on_refuse_missing_and_wrong_keys_and_accept_good_ones_and_the_admin(
    make_client: MakeClient, teams: dict[str, str]
) -> None:
    http = make_client(api_access="keys", api_keys=[KEY])
    assert statuses(http, teams, {}) == [401] * 5
    missing = http.post("/api/v1/embed", json={"texts": ["a cat"]})
    assert missing.json()["detail"].startswith("this API needs a key: send `Authorization: Bearer")
    assert missing.headers["www-authenticate"] == "Bearer"
    assert statuses(http, teams, bearer(KEY[:-1] + "x")) == [401] * 5
    wrong = http.post(PREDICT_PATH, json=calls(teams)[0][2], headers=bearer("pc_abc_def"))
    assert (
        wrong.json()["detail"] == "that API key is not valid (revoked, mistyped, or never created)"
    )
    assert statuses(http, teams, bearer(KEY)) == [200] * 5
    assert statuses(http, teams, ADMIN) == [200] * 5
    png = http.get("/images/test-00001.png", headers=bearer(KEY))
    assert png.headers["cache-control"].startswith("private")  # no shared cache hands it on
    # The participant pages' own images never needed a key: they live under /p/<token>/.


def test_keys_created_by_the_experimenter_work_until_revoked(
    make_client: MakeClient, teams: dict[str, str]
) -> None:
    http = make_client(api_access="keys")
    assert http.post("/api/v1/api-keys", json={"label": "lab B"}).status_code == 401
    assert http.post("/api/v1/api-keys", json={"label": ""}, headers=ADMIN).status_code == 422
    created = http.post("/api/v1/api-keys", json={"label": "lab B"}, headers=ADMIN)
    assert created.status_code == 201, created.text
    info = created.json()
    assert info["key"].startswith(f"pc_{info['id']}_") and info["label"] == "lab B"
    listed = http.get("/api/v1/api-keys", headers=ADMIN).json()
    assert listed == [{k: v for k, v in info.items() if k != "key"}]  # never the key again
    secrets = http.app.state.sessions().execute(  # type: ignore[attr-defined]
        __import__("sqlalchemy").text("SELECT value FROM secrets WHERE name LIKE 'api_key:%'")
    )
    (stored,) = [json.loads(value) for (value,) in secrets]
    assert info["key"] not in json.dumps(stored) and len(stored["sha256"]) == 64  # a hash only
    assert statuses(http, teams, bearer(info["key"])) == [200] * 5
    forged = f"pc_{info['id']}_{'x' * 32}"  # a real id with a made-up secret
    assert statuses(http, teams, bearer(forged)) == [401] * 5
    assert http.delete(f"/api/v1/api-keys/{info['id']}", headers=ADMIN).status_code == 204
    assert statuses(http, teams, bearer(info["key"])) == [401] * 5  # at once, on this worker
    assert http.delete(f"/api/v1/api-keys/{info['id']}", headers=ADMIN).status_code == 404


def test_caption_quota_per_address_counts_every_caption(
    make_client: MakeClient, teams: dict[str, str]
) -> None:
    http = make_client(caption_quota_per_address="10/minute")
    assert http.post("/api/v1/embed", json={"texts": ["a cat"] * 6}).status_code == 200
    item = calls(teams)[0][2]
    batch = http.post("/api/v1/listener/predict/batch", json={"items": [item] * 3})
    assert batch.status_code == 200
    assert http.post(PREDICT_PATH, json=item).status_code == 200  # the 10th caption
    refused = http.post(PREDICT_PATH, json=item)  # the 11th
    assert refused.status_code == 429
    assert 1 <= int(refused.headers["retry-after"]) <= 60
    assert refused.json()["detail"].startswith(
        "caption quota exceeded: at most 10 per 1 minute per address; retry in "
    )
    assert http.post("/api/v1/embed", json={"texts": ["a cat"]}).status_code == 429
    too_big = http.post("/api/v1/embed", json={"texts": ["a cat"] * 11})
    assert too_big.status_code == 422
    assert "more than the quota of 10 per 1 minute per address allows at once" in too_big.text
    assert http.get("/images/test-00001.png").status_code == 200  # images carry no captions


def test_a_choose_counts_each_pair_of_pictures_and_a_map_counts_one(
    make_client: MakeClient, teams: dict[str, str]
) -> None:
    """A choose's listener hears every pair of its k pictures: it counted one caption, so a
    flood of 10-picture chooses did 45 predicts' work per unit of quota (and pushed a lone
    predict to 1.1 s p99); a speaker map counted nothing."""
    ten = [f"test-{i:05d}" for i in range(0, 80, 8)]  # one picture of each class
    choose = {"caption": "a red truck", "image_ids": ten, "team": teams["zero-shot"]}
    drawn = {"team": teams["human"], "image_ids": ten[:2], "target": 0}
    http = make_client(caption_quota_per_address="50/minute")
    assert http.post("/api/v1/listener/choose", json=choose).status_code == 200  # 45
    three = {**choose, "image_ids": ten[:3]}
    assert http.post("/api/v1/listener/choose", json=three).status_code == 200  # 3 pairs: 48
    assert http.post("/api/v1/speaker/map", json=drawn).status_code == 200  # 49
    assert http.post("/api/v1/speaker/map", json=drawn).status_code == 200  # 50
    refused = http.post("/api/v1/speaker/map", json=drawn)
    assert refused.status_code == 429 and "per address" in refused.json()["detail"]
    pair = {**choose, "image_ids": ten[:2]}
    assert http.post("/api/v1/listener/choose", json=pair).status_code == 429
    # A 10-picture choose is more than a quota of 44 allows at once.
    small = make_client(caption_quota_per_address="44/minute")
    too_big = small.post("/api/v1/listener/choose", json=choose)
    assert too_big.status_code == 422
    assert too_big.json()["detail"].startswith("this request counts 45 captions")


def test_caption_quota_per_key_is_each_keys_own_and_the_admin_has_none(
    make_client: MakeClient, teams: dict[str, str]
) -> None:
    http = make_client(
        api_access="keys",
        api_keys=[KEY, OTHER_KEY],
        caption_quota_per_key="5/minute",
        caption_quota_per_address="10/minute",
    )

    def embed(n: int, headers: dict[str, str]) -> Any:
        return http.post("/api/v1/embed", json={"texts": ["a dog"] * n}, headers=headers)

    assert embed(5, bearer(KEY)).status_code == 200
    refused = embed(1, bearer(KEY))
    assert refused.status_code == 429
    assert refused.json()["detail"].startswith(
        "caption quota exceeded: at most 5 per 1 minute per key"
    )
    assert embed(5, bearer(OTHER_KEY)).status_code == 200  # its own 5 (the address's 10th)
    assert embed(1, bearer(OTHER_KEY)).status_code == 429
    assert embed(5, ADMIN).status_code == 200  # past both quotas: the admin is never counted


def test_the_fast_path_obeys_keys_and_quotas_and_counts_each_request_once(
    make_client: MakeClient, teams: dict[str, str]
) -> None:
    http = make_client(api_access="keys", api_keys=[KEY], caption_quota_per_key="3/minute")
    app = http.app
    item = calls(teams)[0][2]
    route = RouteStandIn()
    fast = PredictFastPath(route, resources=lambda: app.state.resources)  # type: ignore[attr-defined]

    async def post(headers: dict[str, str], body: object = item) -> Any:
        transport = httpx.ASGITransport(app=in_app(fast, app))
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
            return await client.post(PREDICT_PATH, json=body, headers=headers)

    # Without a key, or with the admin token (checked by the route): handed to the route.
    assert asyncio.run(post({})).status_code == 418
    assert asyncio.run(post(ADMIN)).status_code == 418
    # A known key within its quota: answered by the fast path, counted once each.
    assert [asyncio.run(post(bearer(KEY))).status_code for _ in range(3)] == [200] * 3
    assert asyncio.run(post(bearer(KEY))).status_code == 418  # over quota: the route says 429
    assert len(route.bodies) == 3
    # Through the whole app: the 4th caption of the minute is refused with the route's 429.
    refused = http.post(PREDICT_PATH, json=item, headers=bearer(KEY))
    assert refused.status_code == 429 and "per key" in refused.json()["detail"]


def test_a_failed_fast_path_request_is_counted_once(
    make_client: MakeClient, teams: dict[str, str]
) -> None:
    http = make_client(caption_quota_per_address="2/minute")
    item = calls(teams)[0][2]
    unknown = http.post(PREDICT_PATH, json={**item, "image_ids": ["test-00001", "test-99999"]})
    assert unknown.status_code == 404  # tried by the fast path, answered by the route
    assert http.post(PREDICT_PATH, json=item).status_code == 200  # the 2nd caption
    assert http.post(PREDICT_PATH, json=item).status_code == 429


def test_the_admin_page_creates_lists_and_revokes_keys(
    make_client: MakeClient, teams: dict[str, str]
) -> None:
    http = make_client(api_access="keys")
    anonymous = http.post("/admin/api-keys", data={"label": "lab C"}, follow_redirects=False)
    assert anonymous.status_code == 303 and anonymous.headers["location"] == "/admin/login"
    assert http.get("/api/v1/api-keys", headers=ADMIN).json() == []  # nobody logged in: none
    page = http.post("/admin/api-keys", data={"label": "lab C"}, headers=ADMIN)
    assert page.status_code == 200
    key = re.search(r"shown only this once: <code>(pc_[^<]+)</code>", page.text)
    assert key is not None
    assert "The API needs one now" in page.text
    (info,) = http.get("/api/v1/api-keys", headers=ADMIN).json()
    assert info["label"] == "lab C" and key.group(1).startswith(f"pc_{info['id']}_")
    listing = http.get("/admin", headers=ADMIN).text
    assert "lab C" in listing and key.group(1) not in listing  # the key is never shown again
    assert statuses(http, teams, bearer(key.group(1))) == [200] * 5
    empty = http.post("/admin/api-keys", data={"label": "  "}, headers=ADMIN)
    assert empty.status_code == 422 and "label must be 1 to 100 characters" in empty.text
    revoked = http.post(
        f"/admin/api-keys/{info['id']}/revoke", headers=ADMIN, follow_redirects=False
    )
    assert revoked.status_code == 303
    assert statuses(http, teams, bearer(key.group(1))) == [401] * 5


def test_redis_quota_counts_are_shared_by_every_worker() -> None:
    """Two workers' quotas on the Redis that runs beside the service (127.0.0.1:6379) share
    one count: what one worker allowed, the other refuses."""
    import uuid

    from app.services.agent_api.quota import ApiClient, CaptionQuota, QuotaExceeded

    storage = "redis://127.0.0.1:6379"
    first, second = (CaptionQuota("", "5/minute", storage) for _ in range(2))
    client = ApiClient(None, f"test-{uuid.uuid4().hex}")  # a fresh count for this run
    first.charge(client, 3)
    second.charge(client, 2)
    with pytest.raises(QuotaExceeded):
        first.charge(client, 1)
    with pytest.raises(QuotaExceeded):
        second.charge(client, 1)
    other = ApiClient(None, f"test-{uuid.uuid4().hex}")
    second.charge(other, 5)  # another address counts on its own


@pytest.mark.parametrize(
    "setting",
    [{"quota_storage": "nosuch"}, {"quota_storage": "carrier-pigeon://x"}],
)
def test_bad_quota_storage_is_refused_with_a_sentence(setting: dict[str, str]) -> None:
    from pydantic import ValidationError

    from app.config import Settings

    with pytest.raises(ValidationError, match="a limits storage URI such as memory://"):
        Settings(**setting)  # type: ignore[arg-type]
