"""Typed dependencies shared by the routes."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from sqlalchemy.orm import Session

from app.config import Settings
from app.services.auth import COOKIE, Secrets
from app.services.resources import Resources

# The dependencies are ``async`` although they do no I/O of their own: FastAPI runs a
# plain ``def`` dependency in the thread pool, a hop per dependency per request. A session
# opens its connection lazily, in the route's thread, on its first query.

_closer = ThreadPoolExecutor(max_workers=4, thread_name_prefix="session-close")
"""Threads that end sessions left in a transaction. Not the routes' thread pool: when every
route thread waits for a pooled connection, the sessions holding them must still close."""


async def get_session(request: Request) -> AsyncIterator[Session]:
    session = request.app.state.sessions()
    try:
        yield session
    finally:
        if session.in_transaction():  # a rollback may talk to the database: not on the loop
            await asyncio.get_running_loop().run_in_executor(_closer, session.close)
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
