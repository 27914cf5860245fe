"""The experimenters' API keys for the listener, embed and image API (admins and
experimenters; not viewers)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Request, Response
from pydantic import BaseModel, ConfigDict, Field

from app.config import ORIGIN
from app.deps import SessionDep, SettingsDep, WriterDep
from app.services.agent_api import api_keys

Origin = Annotated[str, Field(pattern=ORIGIN.pattern, max_length=200)]

router = APIRouter(prefix="/api/v1/api-keys", tags=["api keys"])


class ApiKeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    label: str = Field(min_length=1, max_length=api_keys.MAX_LABEL_CHARS)
    """Who or what uses the key (a lab, a script)."""
    origins: list[Origin] | None = Field(default=None, max_length=20)
    """A browser key: the origins (``https://lab.example.org``) of the experiment pages that
    may use it, each also in ``PROTOCOMM_CORS_ORIGINS``; requests from other pages, or with
    no ``Origin``, are refused. None: a key for any client (a script, a server)."""


class ApiKeyPublic(BaseModel):
    id: str
    label: str
    created_at: datetime
    origins: list[str] | None = None
    """A browser key's page origins; None for a key any client may use."""


class ApiKeyCreated(ApiKeyPublic):
    key: str
    """Send as ``Authorization: Bearer KEY``; shown only in this answer."""


@router.post("", status_code=201)
def create(
    body: ApiKeyCreate, session: SessionDep, settings: SettingsDep, _: WriterDep
) -> ApiKeyCreated:
    """A new API key (a browser key with ``origins``); the answer is the only time the key
    itself is shown."""
    origins = body.origins
    if origins is not None:
        origins = api_keys.check_origins(origins, settings.cors_origins)
    info, key = api_keys.create_key(session, body.label, origins)
    return ApiKeyCreated(**vars(info), key=key)


@router.get("")
def list_all(session: SessionDep, _: WriterDep) -> list[ApiKeyPublic]:
    """The keys created so far (without the keys)."""
    return [ApiKeyPublic(**vars(info)) for info in api_keys.list_keys(session)]


@router.delete("/{key_id}", status_code=204, response_class=Response)
def revoke(key_id: str, request: Request, session: SessionDep, _: WriterDep) -> Response:
    """Revoke a key: this worker refuses it at once, the others within 5 s."""
    api_keys.revoke_key(session, key_id)
    request.app.state.api_keys.forget(key_id)
    return Response(status_code=204)
