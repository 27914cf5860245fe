"""Public API for experiment pages outside the service (the jsPsych plugin): an agent's
listener picks among k pictures, or its speaker's token is drawn on a map."""

from __future__ import annotations

import math

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field

from app.deps import ResourcesDep
from app.routes.listener import AccessDep, ApiClientDep, charge
from app.schemas import ImageId
from app.services.agent_api import turns

router = APIRouter(tags=["listener"])


class ChooseRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    caption: str
    image_ids: list[ImageId] = Field(min_length=2, max_length=turns.MAX_CANDIDATES)
    """The candidate pictures, in the order the page shows them."""
    team: str | None = None
    """A team whose listener reads language; None: the service's default listener."""


class ChooseResponse(BaseModel):
    choice: str
    probabilities: list[float]
    """Of each candidate, in the order sent."""
    token: list[float] | None
    """The caption's 3-D language token; null for clients that are not experimenters while
    an open study shows the Sentence-BERT-PCA baseline."""
    team: str


class MapRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    team: str
    """A team that speaks 2-D tokens, or ``baseline``."""
    image_ids: list[ImageId] = Field(min_length=2, max_length=turns.MAX_CANDIDATES)
    """The candidate pictures; their classes are left unlabeled on the map."""
    target: int = Field(ge=0, lt=turns.MAX_CANDIDATES)
    """The index in ``image_ids`` of the picture the team speaks about."""


class MapResponse(BaseModel):
    team: str
    token: list[float]
    """The speaker's 2-D token about the target: the map's unlabeled point."""
    labeled: dict[str, list[float]]
    """The labeled points: each shown class's 2-D token."""
    svg: str
    """The map, drawn as in token studies (CSS classes ``space``, ``known``, ``new``, ...)."""
    pca_version: str


@router.post("/api/v1/listener/choose")
async def choose(
    body: ChooseRequest,
    request: Request,
    res: ResourcesDep,
    client: ApiClientDep,
    access: AccessDep,
) -> ChooseResponse:
    """Which of k pictures (2 to 10) a caption describes, by a team's listener, which hears
    every pair of pictures in both orders (as in the live game); counts k(k-1)/2 captions
    against the quotas, one per pair heard, as that many predicts would."""
    charge(request, client, math.comb(len(body.image_ids), 2))
    answer = await turns.choose(
        res, body.caption, body.image_ids, body.team, access, client.fair_share
    )
    return ChooseResponse(**vars(answer))


@router.post("/api/v1/speaker/map")
async def speaker_map(
    body: MapRequest, request: Request, res: ResourcesDep, client: ApiClientDep, access: AccessDep
) -> MapResponse:
    """A team's token about the target picture, drawn on a map of its class tokens that
    leaves every candidate's class (and the team's held-out classes) unlabeled; counts one
    against the quotas."""
    charge(request, client, 1)
    drawn = await run_in_threadpool(
        turns.speaker_map, res, body.team, body.image_ids, body.target, access
    )
    return MapResponse(**vars(drawn))
