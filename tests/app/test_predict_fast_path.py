"""The predict fast path: it answers valid requests itself and hands every other request,
body intact, to the app's route."""

from __future__ import annotations

import asyncio
import json

import httpx
import numpy as np
from fastapi import FastAPI
from fastapi.testclient import TestClient

from app.middleware import Message, Receive, Scope, Send
from app.routes.listener import PREDICT_PATH, PredictFastPath
from app.services.agent_api import listener
from app.services.agent_api.disclosure import EVERYTHING

PAIR = ["test-00001", "test-00008"]


class RouteStandIn:
    """Where the fast path sends what it does not answer: records each request's body."""

    def __init__(self) -> None:
        self.bodies: list[bytes] = []

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        body, more = b"", True
        while more:
            message: Message = await receive()
            body, more = body + message.get("body", b""), message.get("more_body", False)
        self.bodies.append(body)
        await send({"type": "http.response.start", "status": 418, "headers": []})
        await send({"type": "http.response.body", "body": b"route"})


def in_app(fast: PredictFastPath, app: object) -> PredictFastPath:
    """``fast`` as the app runs it: Starlette puts the app (its state: keys, quotas) in scope."""

    async def with_app(scope: Scope, receive: Receive, send: Send) -> None:
        await fast({**scope, "app": app}, receive, send)

    return with_app  # type: ignore[return-value]


def _post_all(app: PredictFastPath, requests: list[tuple[bytes, str]]) -> list[httpx.Response]:
    async def post_all() -> list[httpx.Response]:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as http:
            return [
                await http.post(PREDICT_PATH, content=body, headers={"content-type": kind})
                for body, kind in requests
            ]

    return asyncio.run(post_all())


def test_valid_requests_never_reach_the_route_and_others_arrive_intact(
    client: TestClient, teams: dict[str, str]
) -> None:
    resources = client.app.state.resources  # type: ignore[attr-defined]
    route = RouteStandIn()
    fast = PredictFastPath(route, resources=lambda: resources)
    fast = in_app(fast, client.app)
    valid = json.dumps({"caption": "a fluffy kitten", "image_ids": PAIR}).encode()
    refused = [
        (b'{"caption": "a cat", "image_ids": ', "application/json"),  # not JSON
        (json.dumps({"caption": "a cat", "image_ids": PAIR, "x": 1}).encode(), "application/json"),
        (
            json.dumps({"caption": "a cat", "image_ids": PAIR, "team": "nope"}).encode(),
            "application/json",
        ),
        (valid, "text/plain"),  # not read at all: the route decides
    ]
    answers = _post_all(fast, [(valid, "application/json; charset=utf-8"), *refused])
    assert answers[0].status_code == 200
    (expected,) = asyncio.run(
        listener.predict(resources, [("a fluffy kitten", PAIR, None)], EVERYTHING)
    )
    assert answers[0].json() == vars(expected)
    assert [a.status_code for a in answers[1:]] == [418] * len(refused)
    assert route.bodies == [body for body, _ in refused]


def test_the_whole_app_answers_the_same_either_way(
    client: TestClient, teams: dict[str, str]
) -> None:
    app = client.app
    assert isinstance(app, FastAPI)
    body = {"caption": "a big red truck", "image_ids": PAIR, "team": teams["zero-shot"]}
    installed = [m.cls for m in app.user_middleware]
    assert PredictFastPath in installed
    fast = client.post(PREDICT_PATH, json=body)
    assert fast.status_code == 200
    assert fast.headers["x-content-type-options"] == "nosniff"  # inside the protective layers
    # Not declared as JSON: the fast path steps aside and FastAPI's route refuses it.
    routed = client.post(
        PREDICT_PATH, content=json.dumps(body), headers={"content-type": "text/plain"}
    )
    assert routed.status_code == 422
    # The token and the choice are the listener's, whichever way the request went.
    item = (body["caption"], PAIR, body["team"])
    (expected,) = asyncio.run(listener.predict(app.state.resources, [item], EVERYTHING))
    assert fast.json()["choice"] == expected.choice
    np.testing.assert_allclose(fast.json()["token"], expected.token, atol=1e-6)
