"""Public API: zero-shot listener, embedding, image listing, teams, health and images."""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response
from pydantic import ValidationError

from agents import data
from app.deps import ResourcesDep, address_key, authenticate, bearer_token
from app.middleware import ASGIApp, Receive, Scope, Send, read_body, replay, send_json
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
from app.services.agent_api import listener
from app.services.agent_api.api_keys import Grant
from app.services.agent_api.disclosure import EVERYTHING, Access
from app.services.agent_api.quota import ADMIN, ApiClient, QuotaExceeded
from app.services.assets import images
from app.services.assets.resources import Resources
from app.services.auth import COOKIE
from app.services.errors import Invalid, NotFound, ServiceError
from app.services.game.live import announcer

router = APIRouter(tags=["listener"])


@router.get("/health")
def health(res: ResourcesDep) -> dict[str, object]:
    """``ok`` when everything is installed; otherwise ``degraded`` and what to run."""
    return {**res.health(), "live": announcer.state}


# --- who may call: API keys and caption quotas (PROTOCOMM_API_ACCESS, ..._QUOTA_...) ------

CHARGED = "captions_charged"
"""Set in a request's state once its captions are counted (by the fast path)."""


def _address(request: Request) -> str:
    return address_key(request.client.host if request.client else "unknown")


def _keyed(grant: Grant, address: str) -> ApiClient:
    """A client with a valid key: an experimenter's unless it is a browser key, which a
    page carries in its own source for anyone to read."""
    return ApiClient(grant.id, address, experimenter=grant.origins is None)


def known_client(request: Request) -> ApiClient | None:
    """The client, when that needs no lookup: a request without credentials to the open
    API, or one with a key this worker knows (configured, or found lately) and may use from
    its page (a browser key). None: ``checked_client`` decides."""
    token = bearer_token(request)
    if token is None and COOKIE not in request.cookies:
        if request.app.state.settings.api_access == "open":
            return ApiClient(None, _address(request))
        return None
    grant = request.app.state.api_keys.known(token) if token else None
    if grant is None or not grant.admits(request.headers.get("origin")):
        return None
    return _keyed(grant, _address(request))


def checked_client(request: Request) -> ApiClient:
    """The client with a valid API key or admin credentials; on the open API, anyone else as
    a public client. Otherwise 401 (429 when the client's failed admin logins are
    throttled). Queries the database: call it from a thread."""
    if (client := known_client(request)) is not None:
        return client
    address = _address(request)
    token = bearer_token(request)
    if token and (grant := request.app.state.api_keys.identify(token)):
        origin = request.headers.get("origin")
        if not grant.admits(origin):
            raise HTTPException(
                status_code=403,
                detail="this browser key works only from pages of "
                f"{', '.join(grant.origins or ())}, and this request came from "
                f"{origin or 'no page (it sent no Origin header)'}",
            )
        return _keyed(grant, address)
    verdict = authenticate(request, request.app.state.secrets)  # counts a failure
    if verdict.admin:
        return ApiClient(ADMIN, address, experimenter=True)
    if request.app.state.settings.api_access == "open":
        return ApiClient(None, address)  # credentials that open nothing: the open API's
    if verdict.retry_after:
        raise HTTPException(
            status_code=429,
            detail=f"too many failed logins from this client; retry in {verdict.retry_after} s",
            headers={"Retry-After": str(verdict.retry_after)},
        )
    raise HTTPException(
        status_code=401,
        detail="this API needs a key: send `Authorization: Bearer KEY` with a key from "
        "PROTOCOMM_API_KEYS or one an experimenter created at /api/v1/api-keys"
        if token is None
        else "that API key is not valid (revoked, mistyped, or never created)",
        headers={"WWW-Authenticate": "Bearer"},
    )


async def api_client(request: Request) -> ApiClient:
    client = known_client(request)
    return client if client is not None else await run_in_threadpool(checked_client, request)


ApiClientDep = Annotated[ApiClient, Depends(api_client)]


def access_now(request: Request, client: ApiClient) -> Access | None:
    """What ``client`` may be told, when that needs no lookup; None when what open studies
    use must be read again (``disclosure.OpenStudies.current``, from a thread)."""
    if client.experimenter:
        return EVERYTHING
    in_use = request.app.state.open_studies.cached()
    return Access(everything=False, in_use=in_use) if in_use is not None else None


async def _access(request: Request, client: ApiClient) -> Access:
    if (access := access_now(request, client)) is not None:
        return access
    in_use = await run_in_threadpool(request.app.state.open_studies.current)
    return Access(everything=False, in_use=in_use)


async def api_access(request: Request, client: ApiClientDep) -> Access:
    return await _access(request, client)


AccessDep = Annotated[Access, Depends(api_access)]
"""What the request may be told of the teams, tokens and images open studies hide."""


async def listing_access(request: Request) -> Access:
    """As ``api_access`` for an answer open to everyone (the list of teams): credentials
    that open nothing get the public view, not a refusal."""
    client = known_client(request)
    if client is None:
        try:
            client = await run_in_threadpool(checked_client, request)
        except HTTPException:
            client = ApiClient(None, _address(request))
    return await _access(request, client)


TeamsAccessDep = Annotated[Access, Depends(listing_access)]


def charge(request: Request, client: ApiClient, captions: int) -> None:
    """Count a request's captions against its client's quotas, or refuse it (429)."""
    if getattr(request.state, CHARGED, False):
        return
    try:
        request.app.state.caption_quota.charge(client, captions)
    except QuotaExceeded as exc:
        raise HTTPException(
            status_code=429, detail=str(exc), headers={"Retry-After": str(exc.retry_after)}
        ) from exc


PREDICT_PATH = "/api/v1/listener/predict"


@router.post(PREDICT_PATH)
async def predict(
    body: ListenerRequest,
    request: Request,
    res: ResourcesDep,
    client: ApiClientDep,
    access: AccessDep,
) -> ListenerResponse:
    """Which of two images a caption refers to, according to a team's listener.

    ``PredictFastPath`` answers the requests that succeed; this route, the others.
    """
    charge(request, client, 1)
    return await predict_one(res, body, client, access)


async def predict_one(
    res: Resources, body: ListenerRequest, client: ApiClient, access: Access
) -> ListenerResponse:
    item = (body.caption, body.image_ids, body.team)
    (result,) = await listener.predict(res, [item], access, client.fair_share)
    return ListenerResponse(**vars(result))


@router.post("/api/v1/listener/predict/batch")
async def predict_batch(
    body: ListenerBatchRequest,
    request: Request,
    res: ResourcesDep,
    client: ApiClientDep,
    access: AccessDep,
) -> ListenerBatchResponse:
    """Many predictions at once (one embedding batch, one listener call per team)."""
    if len(body.items) > res.settings.max_batch:
        raise Invalid(
            f"a batch holds at most {res.settings.max_batch} items, got {len(body.items)}"
        )
    charge(request, client, len(body.items))
    items = [(i.caption, i.image_ids, i.team) for i in body.items]
    results = await listener.predict(res, items, access, client.fair_share)
    return ListenerBatchResponse(results=[ListenerResponse(**vars(r)) for r in results])


@router.post("/api/v1/embed")
async def embed(
    body: EmbedRequest,
    request: Request,
    res: ResourcesDep,
    client: ApiClientDep,
    access: AccessDep,
) -> EmbedResponse:
    """Texts -> 3-D tokens (Sentence-BERT + the fixed PCA); refused (403) to clients that are
    not experimenters while an open study shows the Sentence-BERT-PCA baseline."""
    access.check_language()
    texts = [listener.check_caption(t, res.settings.max_caption_chars) for t in body.texts]
    charge(request, client, len(texts))
    tokens, version = await listener.embed(res, texts, client.fair_share)  # (n, 3), batched
    return EmbedResponse(
        tokens=[[round(float(v), 6) for v in row] for row in tokens], pca_version=version
    )


@router.get("/api/v1/images", response_model_by_alias=True)
def list_images(
    request: Request,
    res: ResourcesDep,
    access: AccessDep,
    class_name: Annotated[str, Query(alias="class")],
    split: str = "test",
    limit: Annotated[int, Query(ge=1, le=1000)] = 20,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> ImageList:
    """Stable image ids of one class, so clients can pick target/distractor pairs: its
    public pictures (experimenters: every picture; the others are kept for studies)."""
    if class_name not in data.CLASSES:
        raise NotFound(f"unknown class {class_name!r}; classes: {', '.join(data.CLASSES)}")
    shown = res.split(split).labels == data.CLASSES.index(class_name)
    if not access.everything:
        shown &= res.public_pictures(split)
    (indices,) = np.nonzero(shown)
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


@router.get(
    "/images/{image_id}.png",
    name="image_png",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}, "description": "The image"}},
)
def image_png(image_id: str, res: ResourcesDep, access: AccessDep) -> Response:
    """A CIFAR-10 image by its stable id, as PNG: a public picture (experimenters: any)."""
    listener.check_images(res, [image_id], access)
    # A keyed answer, or one only an experimenter gets, must not be kept by a shared cache.
    open_to_all = res.settings.api_access == "open" and res.is_public(image_id)
    shared = "public" if open_to_all else "private"
    return Response(
        images.png_bytes(res.image(image_id)),
        media_type="image/png",
        headers={"Cache-Control": f"{shared}, max-age=86400"},
    )


@router.get("/api/v1/teams")
def teams(res: ResourcesDep, access: TeamsAccessDep) -> list[TeamInfo]:
    """Registered teams with their method, checkpoint hash and held-out classes: those this
    client may use (a team that an open study uses is listed only to experimenters)."""
    return [
        TeamInfo(
            id=t.id,
            method=t.method,
            sha256=t.sha256,
            holdout=list(t.holdout) if t.holdout else None,
            comm_dim=t.comm_dim,
        )
        for t in res.teams.values()
        if access.allows_team(t.id)
    ]


class PredictFastPath:
    """Answers ``POST /api/v1/listener/predict`` without FastAPI's per-request machinery.

    FastAPI's routing through every route, dependency solving, validation and response
    serialization cost 0.3 ms of CPU per request here (a cached caption's whole request
    went from 0.65 to 0.3-0.45 ms; an encoded one costs about 3), paid on every request
    of the busiest API route. This takes only the requests it can answer: a JSON body that
    validates and predicts, from a client known without a lookup (the API is open, or a key
    this worker knows) and within its caption quota. Anything else (another content type, an
    invalid body, a key to look up, admin credentials, a refusal, an unknown team or image)
    is replayed to the app, whose ``predict`` route answers it as usual, so errors and the
    OpenAPI schema keep one source.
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
        messages, body = await read_body(receive)
        request = Request(scope)
        try:
            parsed = ListenerRequest.model_validate_json(body)
            client = known_client(request)  # None: a key to look up, or admin credentials
            access = await _access(request, client) if client is not None else None
            if client is not None:
                request.app.state.caption_quota.charge(client, 1)  # a refusal counts nothing
        except (ValidationError, ServiceError):
            client = None
        if client is None or access is None:
            await self.app(scope, replay(messages, receive), send)
            return
        try:
            answer = await predict_one(self.resources(), parsed, client, access)
        except ServiceError:
            setattr(request.state, CHARGED, True)  # the route answers it, counting it once
            await self.app(scope, replay(messages, receive), send)
            return
        await send_json(send, 200, answer.model_dump_json().encode())


def _is_json(headers: list[tuple[bytes, bytes]]) -> bool:
    for name, value in headers:
        if name == b"content-type":
            return value.split(b";", 1)[0].strip().lower() == b"application/json"
    return False
