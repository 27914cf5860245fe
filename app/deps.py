"""Typed dependencies shared by the routes."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from sqlalchemy.orm import Session

from app.config import Settings
from app.services.auth import COOKIE, Secrets
from app.services.resources import Resources


def get_session(request: Request) -> Iterator[Session]:
    with request.app.state.sessions() as session:
        yield session


def get_resources(request: Request) -> Resources:
    return request.app.state.resources


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_secrets(request: Request) -> Secrets:
    return request.app.state.secrets


SessionDep = Annotated[Session, Depends(get_session)]
ResourcesDep = Annotated[Resources, Depends(get_resources)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
SecretsDep = Annotated[Secrets, Depends(get_secrets)]


def is_admin(request: Request, secrets: Secrets) -> bool:
    """A valid ``Authorization: Bearer TOKEN`` header or a signed login cookie."""
    header = request.headers.get("authorization", "")
    if header.lower().startswith("bearer ") and secrets.check_token(header[7:].strip()):
        return True
    cookie = request.cookies.get(COOKIE)
    return bool(cookie and secrets.valid_cookie(cookie))


def require_admin(request: Request, secrets: SecretsDep) -> None:
    if not is_admin(request, secrets):
        raise HTTPException(
            status_code=401,
            detail="admin login required: send `Authorization: Bearer TOKEN` or log in at "
            "/admin/login",
            headers={"WWW-Authenticate": "Bearer"},
        )


AdminDep = Annotated[None, Depends(require_admin)]
