"""Public API: zero-shot listener, embedding, image listing, teams, health and images."""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.responses import Response
from pydantic import ValidationError

from agents import data
from app.deps import ResourcesDep
from app.middleware import ASGIApp, Message, Receive, Scope, Send, send_json
from app.schemas import (
    EmbedRequest,
    EmbedResponse,
    ImageInfo,
    ImageList,
    ListenerBatchRequest,
    ListenerBatchResponse,
    ListenerRequest,
    ListenerResponse,
    TeamInfo,
)
from app.services import images, listener
from app.services.errors import Invalid, NotFound, ServiceError
from app.services.resources import Resources

router = APIRouter(tags=["listener"])


@router.get("/health")
def health(res: ResourcesDep) -> dict[str, object]:
    """``ok`` when everything is installed; otherwise ``degraded`` and what to run."""
    return res.health()


PREDICT_PATH = "/api/v1/listener/predict"


@router.post(PREDICT_PATH)
async def predict(body: ListenerRequest, res: ResourcesDep) -> ListenerResponse:
    """Which of two images a caption refers to, according to a team's listener.

    ``PredictFastPath`` answers the requests that succeed; this route, the others.
    """
    return await predict_one(res, body)


async def predict_one(res: Resources, body: ListenerRequest) -> ListenerResponse:
    (result,) = await listener.predict(res, [(body.caption, body.image_ids, body.team)])
    return ListenerResponse(**vars(result))


@router.post("/api/v1/listener/predict/batch")
async def predict_batch(body: ListenerBatchRequest, res: ResourcesDep) -> ListenerBatchResponse:
    """Many predictions at once (one embedding batch, one listener call per team)."""
    if len(body.items) > res.settings.max_batch:
        raise Invalid(
            f"a batch holds at most {res.settings.max_batch} items, got {len(body.items)}"
        )
    items = [(i.caption, i.image_ids, i.team) for i in body.items]
    results = await listener.predict(res, items)
    return ListenerBatchResponse(results=[ListenerResponse(**vars(r)) for r in results])


@router.post("/api/v1/embed")
async def embed(body: EmbedRequest, res: ResourcesDep) -> EmbedResponse:
    """Texts -> 3-D tokens (Sentence-BERT + the fixed PCA)."""
    texts = [listener.check_caption(t, res.settings.max_caption_chars) for t in body.texts]
    tokens, version = await listener.embed(res, texts)  # (n, 3), batched with others
    return EmbedResponse(
        tokens=[[round(float(v), 6) for v in row] for row in tokens], pca_version=version
    )


@router.get("/api/v1/images", response_model_by_alias=True)
def list_images(
    request: Request,
    res: ResourcesDep,
    class_name: Annotated[str, Query(alias="class")],
    split: str = "test",
    limit: Annotated[int, Query(ge=1, le=1000)] = 20,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> ImageList:
    """Stable image ids of one class, so clients can pick target/distractor pairs."""
    if class_name not in data.CLASSES:
        raise NotFound(f"unknown class {class_name!r}; classes: {', '.join(data.CLASSES)}")
    labels = res.split(split).labels
    (indices,) = np.nonzero(labels == data.CLASSES.index(class_name))
    chosen = indices[offset : offset + limit]
    return ImageList(
        images=[
            ImageInfo(
                id=f"{split}-{int(i):05d}",
                class_name=class_name,
                url=str(request.url_for("image_png", image_id=f"{split}-{int(i):05d}")),
            )
            for i in chosen
        ]
    )


@router.get("/images/{image_id}.png", name="image_png", response_class=Response)
def image_png(image_id: str, res: ResourcesDep) -> Response:
    """A CIFAR-10 image by its stable id, as PNG."""
    return Response(
        images.png_bytes(res.image(image_id)),
        media_type="image/png",
        headers={"Cache-Control": "public, max-age=86400"},
    )


@router.get("/api/v1/teams")
def teams(res: ResourcesDep) -> list[TeamInfo]:
    """Registered teams with their method, checkpoint hash and held-out classes."""
    return [
        TeamInfo(
            id=t.id,
            method=t.method,
            sha256=t.sha256,
            holdout=list(t.holdout) if t.holdout else None,
            comm_dim=t.comm_dim,
        )
        for t in res.teams.values()
    ]


class PredictFastPath:
    """Answers ``POST /api/v1/listener/predict`` without FastAPI's per-request machinery.

    FastAPI's routing through every route, dependency solving, validation and response
    serialization cost 0.3 ms of CPU per request here (a cached caption's whole request
    went from 0.65 to 0.3-0.45 ms; an encoded one costs about 3), paid on every request
    of the busiest API route. This takes only the requests it can answer: a JSON body that
    validates and predicts. Anything else (another content type, an invalid body, an
    unknown team or image) is replayed to the app, whose ``predict`` route answers it as
    usual, so errors and the OpenAPI schema keep one source.
    """

    def __init__(self, app: ASGIApp, resources: Callable[[], Resources]) -> None:
        self.app, self.resources = app, resources

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if not (
            scope["type"] == "http"
            and scope["path"] == PREDICT_PATH
            and scope["method"] == "POST"
            and _is_json(scope["headers"])
        ):
            await self.app(scope, receive, send)
            return
        messages, body = await _read_body(receive)
        try:
            answer = await predict_one(self.resources(), ListenerRequest.model_validate_json(body))
        except (ValidationError, ServiceError):
            await self.app(scope, _replay(messages, receive), send)
            return
        await send_json(send, 200, answer.model_dump_json().encode())


def _is_json(headers: list[tuple[bytes, bytes]]) -> bool:
    for name, value in headers:
        if name == b"content-type":
            return value.split(b";", 1)[0].strip().lower() == b"application/json"
    return False


async def _read_body(receive: Receive) -> tuple[list[Message], bytes]:
    messages = []
    while True:
        message = await receive()
        messages.append(message)
        if message["type"] != "http.request" or not message.get("more_body", False):
            break
    return messages, b"".join(m.get("body", b"") for m in messages)


def _replay(messages: list[Message], receive: Receive) -> Receive:
    pending = list(messages)

    async def replayed() -> Message:
        return pending.pop(0) if pending else await receive()

    return replayed
