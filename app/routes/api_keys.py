"""The experimenters' API keys for the listener, embed and image API (admin only)."""

from __future__ import annotations

from datetime import datetime

from fastapi import APIRouter, Request, Response
from pydantic import BaseModel, ConfigDict, Field

from app.deps import AdminDep, SessionDep
from app.services import api_keys

router = APIRouter(prefix="/api/v1/api-keys", tags=["api keys"])


class ApiKeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    label: str = Field(min_length=1, max_length=api_keys.MAX_LABEL_CHARS)
    """Who or what uses the key (a lab, a script)."""


class ApiKeyPublic(BaseModel):
    id: str
    label: str
    created_at: datetime


class ApiKeyCreated(ApiKeyPublic):
    key: str
    """Send as ``Authorization: Bearer KEY``; shown only in this answer."""


@router.post("", status_code=201)
def create(body: ApiKeyCreate, session: SessionDep, _: AdminDep) -> ApiKeyCreated:
    """A new API key; the answer is the only time the key itself is shown."""
    info, key = api_keys.create_key(session, body.label)
    return ApiKeyCreated(**vars(info), key=key)


@router.get("")
def list_all(session: SessionDep, _: AdminDep) -> list[ApiKeyPublic]:
    """The keys created so far (without the keys)."""
    return [ApiKeyPublic(**vars(info)) for info in api_keys.list_keys(session)]


@router.delete("/{key_id}", status_code=204, response_class=Response)
def revoke(key_id: str, request: Request, session: SessionDep, _: AdminDep) -> Response:
    """Revoke a key: this worker refuses it at once, the others within 5 s."""
    api_keys.revoke_key(session, key_id)
    request.app.state.api_keys.forget(key_id)
    return Response(status_code=204)
