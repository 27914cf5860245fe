"""Strict inputs and schemas: the issue's hostile probes, as written, get the answers it names.

Non-finite numbers and lone surrogates in any JSON body are refused with 422 (they were
500s that broke the keep-alive connection); image ids have one ASCII spelling; datetimes
carry their offset; every error has the one declared body; experimenters' answers are
never cached.
"""

from __future__ import annotations

import socket
from datetime import datetime
from typing import Any, BinaryIO

import pytest
from fastapi.testclient import TestClient
from live_server import serve_in_thread
from study_helpers import ADMIN_TOKEN, create_study

from app.config import Settings
from app.main import create_app
from app.schemas import ErrorResponse

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
JSON = {"content-type": "application/json"}
PAIR = '["test-00001", "test-00008"]'
STUDY = '{"name": "x", "kind": "token", "conditions": [{"name": "B", "baseline": true}], '

NON_FINITE = ["NaN", "Infinity", "-Infinity", "1e400", "-1e400"]
HOSTILE_BODIES = [
    # (method, path, body): the hostile value replaces HOSTILE
    ("POST", "/api/v1/embed", '{"texts": [HOSTILE]}'),
    ("POST", "/api/v1/listener/predict", '{"caption": HOSTILE, "image_ids": ' + PAIR + "}"),
    ("POST", "/api/v1/listener/predict", '{"caption": "a cat", "image_ids": [HOSTILE, 1]}'),
    (
        "POST",
        "/api/v1/listener/predict/batch",
        '{"items": [{"caption": "a cat", "image_ids": ' + PAIR + ', "team": HOSTILE}]}',
    ),
    ("POST", "/api/v1/studies", STUDY + '"trials_per_participant": HOSTILE}'),
    ("PATCH", "/api/v1/studies/1", '{"trials_per_participant": HOSTILE}'),
    ("POST", "/api/v1/studies/1/status", '{"status": HOSTILE}'),
    ("POST", "/api/v1/studies/1/evaluate", '{"team": "t", "trials": HOSTILE}'),
]


def _assert_error_body(response: Any, status: int) -> ErrorResponse:
    """``response`` (a test client's or httpx's) has ``status`` and the ErrorResponse body."""
    assert response.status_code == status, response.text
    error = ErrorResponse.model_validate_json(response.content)
    assert error.detail, "a refusal says why"
    return error


@pytest.mark.parametrize("value", NON_FINITE)
@pytest.mark.parametrize(("method", "path", "body"), HOSTILE_BODIES)
def test_non_finite_numbers_anywhere_are_refused_with_422(
    client: TestClient, method: str, path: str, body: str, value: str
) -> None:
    create_study(client, ADMIN)
    response = client.request(
        method, path, content=body.replace("HOSTILE", value), headers=ADMIN | JSON
    )
    error = _assert_error_body(response, 422)
    assert "not valid JSON" in error.detail, error.detail
    if value in ("1e400", "-1e400"):
        assert "finite" in error.detail, error.detail


def test_a_lone_surrogate_in_any_string_is_refused_with_422(client: TestClient) -> None:
    create_study(client, ADMIN)
    for method, path, body in HOSTILE_BODIES:
        response = client.request(
            method, path, content=body.replace("HOSTILE", '"\\ud800"'), headers=ADMIN
        )
        _assert_error_body(response, 422)
    key = client.post("/api/v1/embed", content='{"\\udfff": 1}', headers=JSON)
    _assert_error_body(key, 422)
    # A correctly paired surrogate (an emoji) is ordinary text. (An experimenter embeds: the
    # open study shows the baseline, whose tokens the public API then withholds.)
    emoji = client.post(
        "/api/v1/embed", content='{"texts": ["a cat \\ud83d\\ude00"]}', headers={**JSON, **ADMIN}
    )
    assert emoji.status_code == 200, emoji.text


def test_json_without_a_content_type_and_oversized_integers_are_refused(
    client: TestClient,
) -> None:
    """A body without Content-Type is not read as JSON; Python's int() refuses more than
    4300 digits with a ValueError FastAPI did not catch (500)."""
    untyped = client.post("/api/v1/embed", content=b'{"texts": [NaN]}')
    _assert_error_body(untyped, 422)
    huge = client.post("/api/v1/embed", content=b'{"texts": [' + b"9" * 5000 + b"]}", headers=JSON)
    _assert_error_body(huge, 422)


def test_validation_errors_do_not_echo_the_input(client: TestClient) -> None:
    response = client.post("/api/v1/embed", json={"texts": [3.5]})
    error = _assert_error_body(response, 422)
    assert error.errors[0].loc == ["body", "texts", 0]
    assert "input" not in response.json()["errors"][0]
    assert error.detail == "texts.0: Input should be a valid string"


def _read_reply(stream: BinaryIO) -> tuple[int, bytes]:
    """One HTTP/1.1 reply from ``stream``: (status, body); bodies here have Content-Length."""
    status = int(stream.readline().split()[1])
    length = 0
    while (line := stream.readline()) not in (b"\r\n", b""):
        name, _, value = line.decode("latin-1").partition(":")
        if name.strip().lower() == "content-length":
            length = int(value)
    return status, stream.read(length)


def _post(path: str, body: bytes) -> bytes:
    head = f"POST {path} HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n"
    return head.encode() + b"content-length: %d\r\n\r\n" % len(body) + body


def test_a_pipelined_request_after_a_nan_body_still_gets_its_answer(settings: Settings) -> None:
    """Over a real socket to a real uvicorn: NaN to embed, 1e400 to predict (its fast path)
    and a /health, written in one go on one keep-alive connection."""
    wire = _post("/api/v1/embed", b'{"texts":[NaN]}')
    wire += _post("/api/v1/listener/predict", b'{"caption": "a cat", "image_ids": [1e400, 1]}')
    wire += b"GET /health HTTP/1.1\r\nhost: x\r\n\r\n"
    with serve_in_thread(create_app(settings)) as url:
        port = int(url.rsplit(":", 1)[1])
        with socket.create_connection(("127.0.0.1", port), timeout=30) as sock:
            sock.sendall(wire)
            stream = sock.makefile("rb")
            replies = [_read_reply(stream) for _ in range(3)]
    assert [status for status, _ in replies] == [422, 422, 200], replies
    for _, body in replies[:2]:
        assert "not valid JSON" in ErrorResponse.model_validate_json(body).detail


# --- ids ---------------------------------------------------------------------------------

FULLWIDTH = "test-\uff10\uff10\uff10\uff10\uff11"  # test-００００１
ARABIC_INDIC = "test-\u0660\u0660\u0660\u0660\u0661"  # test-٠٠٠٠١


@pytest.mark.parametrize("alias", [FULLWIDTH, ARABIC_INDIC, "test-\u00b9\u00b2\u00b3\u2074\u2075"])
def test_non_ascii_digits_are_not_aliases_of_an_image(
    client: TestClient, teams: dict[str, str], alias: str
) -> None:
    body = {"caption": "a cat", "image_ids": [alias, "test-00001"]}
    for path, payload in (
        ("/api/v1/listener/predict", body),
        ("/api/v1/listener/predict/batch", {"items": [body]}),
    ):
        error = _assert_error_body(client.post(path, json=payload), 422)
        assert "five ASCII digits" in error.detail, error.detail
    image = client.get(f"/images/{alias}.png")
    assert "five ASCII digits" in _assert_error_body(image, 404).detail
    assert client.get("/images/test-00001.png").status_code == 200


def test_the_same_image_twice_is_still_refused(client: TestClient, teams: dict[str, str]) -> None:
    same = {"caption": "a cat", "image_ids": ["test-00001", "test-00001"]}
    error = _assert_error_body(client.post("/api/v1/listener/predict", json=same), 422)
    assert "two different images" in error.detail


# --- schemas -----------------------------------------------------------------------------


def test_every_datetime_carries_its_offset(client: TestClient) -> None:
    created = create_study(client, ADMIN)
    fetched = client.get(f"/api/v1/studies/{created['id']}", headers=ADMIN).json()
    listed = client.get("/api/v1/studies", headers=ADMIN).json()
    for moment in (created["created_at"], fetched["created_at"], listed[0]["created_at"]):
        assert datetime.fromisoformat(moment).utcoffset() is not None, moment
    assert datetime.fromisoformat(fetched["created_at"]) == datetime.fromisoformat(
        created["created_at"]
    )


def test_every_operation_declares_the_one_error_model(client: TestClient) -> None:
    schema = client.get("/openapi.json").json()
    assert "HTTPValidationError" not in schema["components"]["schemas"]
    error_ref = {"$ref": "#/components/schemas/ErrorResponse"}
    for path, operations in schema["paths"].items():
        for method, operation in operations.items():
            for status in ("4XX", "5XX"):
                declared = operation["responses"].get(status, {})
                assert (
                    declared.get("content", {}).get("application/json", {}).get("schema")
                    == error_ref
                ), (method, path, status)


def test_every_kind_of_error_has_the_declared_body(client: TestClient) -> None:
    cases = [
        (client.get("/api/v1/studies/999", headers=ADMIN), 404),  # domain error
        (client.get("/api/v1/studies"), 401),  # no credentials
        (client.post("/api/v1/embed", json={"texts": []}), 422),  # validation
        (client.post("/api/v1/embed", content=b"x" * (2 << 20), headers=JSON), 413),  # middleware
        (
            client.post(
                "/api/v1/studies",
                json={},
                headers={"cookie": "protocomm_admin=x", "sec-fetch-site": "cross-site"},
            ),
            403,
        ),
    ]
    for response, status in cases:
        _assert_error_body(response, status)


# --- caching -----------------------------------------------------------------------------


def test_exports_and_every_admin_answer_are_not_stored(client: TestClient) -> None:
    study = create_study(client, ADMIN)
    base = f"/api/v1/studies/{study['id']}"
    answers = [
        client.get(f"{base}/export/responses.csv", headers=ADMIN),
        client.get(f"{base}/export/caption-texts.csv", headers=ADMIN),
        client.get(f"{base}/export/nothing.csv", headers=ADMIN),
        client.get(base, headers=ADMIN),
        client.get(f"{base}/counts", headers=ADMIN),
        client.get("/api/v1/studies"),  # 401
        client.get("/api/v1/api-keys", headers=ADMIN),
        client.get("/admin", follow_redirects=False),  # to the login page
        client.get("/admin/login"),
        client.get("/admin", headers=ADMIN),
        client.get(f"/admin/studies/{study['id']}", headers=ADMIN),
        client.get("/admin/studies/999", headers=ADMIN),
    ]
    for answer in answers:
        assert answer.headers.get("cache-control") == "no-store", (
            answer.request.url,
            answer.status_code,
            answer.headers,
        )
