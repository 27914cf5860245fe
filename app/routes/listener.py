"""Public API: zero-shot listener, embedding, image listing, teams, health and images."""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.responses import Response

from agents import data
from app.deps import ResourcesDep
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
from app.services.errors import Invalid, NotFound

router = APIRouter(tags=["listener"])


@router.get("/health")
def health(res: ResourcesDep) -> dict[str, object]:
    """``ok`` when everything is installed; otherwise ``degraded`` and what to run."""
    return res.health()


@router.post("/api/v1/listener/predict")
async def predict(body: ListenerRequest, res: ResourcesDep) -> ListenerResponse:
    """Which of two images a caption refers to, according to a team's listener."""
    (result,) = await listener.predict_async(res, [(body.caption, body.image_ids, body.team)])
    return ListenerResponse(**vars(result))


@router.post("/api/v1/listener/predict/batch")
def predict_batch(body: ListenerBatchRequest, res: ResourcesDep) -> ListenerBatchResponse:
    """Many predictions at once (one embedding batch, one listener call per team)."""
    if len(body.items) > res.settings.max_batch:
        raise Invalid(
            f"a batch holds at most {res.settings.max_batch} items, got {len(body.items)}"
        )
    results = listener.predict(res, [(i.caption, i.image_ids, i.team) for i in body.items])
    return ListenerBatchResponse(results=[ListenerResponse(**vars(r)) for r in results])


@router.post("/api/v1/embed")
def embed(body: EmbedRequest, res: ResourcesDep) -> EmbedResponse:
    """Texts -> 3-D tokens (Sentence-BERT + the fixed PCA)."""
    from agents import language

    texts = [listener.check_caption(t, res.settings.max_caption_chars) for t in body.texts]
    embedder = res.embedder()
    try:
        tokens = res.caption_batcher().embed(texts)  # (n, 3), batched with other requests
    except language.LanguageError as exc:
        raise Invalid(str(exc)) from exc
    return EmbedResponse(
        tokens=[[round(float(v), 6) for v in row] for row in tokens], pca_version=embedder.version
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
