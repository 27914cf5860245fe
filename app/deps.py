"""Typed dependencies shared by the routes."""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from sqlalchemy.orm import Session

from app.config import Settings
from app.services.auth import COOKIE, Secrets
from app.services.resources import Resources

# The dependencies are ``async`` although they do no I/O of their own: FastAPI runs a
# plain ``def`` dependency in the thread pool, a hop per dependency per request. A session
# opens its connection lazily, in the route's thread, on its first query.


async def get_session(request: Request) -> AsyncIterator[Session]:
    session = request.app.state.sessions()
    try:
        yield session
    finally:
        if session.in_transaction():  # a rollback may talk to the database: not on the loop
            await run_in_threadpool(session.close)
        else:
            session.close()


async def get_resources(request: Request) -> Resources:
    return request.app.state.resources


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_secrets(request: Request) -> Secrets:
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


async def require_admin(request: Request, secrets: SecretsDep) -> None:
    if not is_admin(request, secrets):
        raise HTTPException(
            status_code=401,
            detail="admin login required: send `Authorization: Bearer TOKEN` or log in at "
            "/admin/login",
            headers={"WWW-Authenticate": "Bearer"},
        )


AdminDep = Annotated[None, Depends(require_admin)]
