"""Typed dependencies shared by the routes."""

from __future__ import annotations

import asyncio
import ipaddress
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Request, Response
from fastapi.responses import RedirectResponse
from sqlalchemy.orm import Session

from app.config import Settings
from app.services import auth
from app.services.assets.resources import Resources
from app.services.auth import COOKIE, DEVICE_COOKIE, DEVICE_MAX_AGE, Secrets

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


@dataclass(frozen=True)
class Verdict:
    """What a request's admin credentials are worth."""

    admin: bool
    retry_after: int = 0
    """Seconds the client must wait (too many failures); 0 when not throttled."""


def bearer_token(request: Request) -> str | None:
    header = request.headers.get("authorization", "")
    return header[7:].strip() if header.lower().startswith("bearer ") else None


def throttle_key(request: Request, secrets: Secrets) -> str:
    """The client whose failures count: its device cookie if genuine, else its address."""
    device = secrets.device_id(request.cookies.get(DEVICE_COOKIE, ""))
    if device:
        return f"device:{device}"
    return f"address:{address_key(request.client.host if request.client else 'unknown')}"


def address_key(host: str) -> str:
    """An IPv6 client as its /64: one subscriber usually holds a whole /64 to rotate through."""
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        return host  # not an IP (a test client, a unix socket)
    if isinstance(address, ipaddress.IPv6Address):
        if address.ipv4_mapped:
            return str(address.ipv4_mapped)
        return str(ipaddress.ip_network(f"{address}/64", strict=False))
    return str(address)


def authenticate(request: Request, secrets: Secrets) -> Verdict:
    """Check the session cookie, then a bearer token; every failure counts against the client.

    A live session passes even when the client is throttled: its id (32 random bytes) cannot
    be guessed, and an attacker's failures from the same address must not end it. Opens its
    own database session, so call it from a thread, not the event loop.
    """
    cookie, bearer = request.cookies.get(COOKIE), bearer_token(request)
    if cookie:
        with request.app.state.sessions() as session:
            if auth.session_valid(session, secrets, cookie):
                return Verdict(admin=True)
    if cookie is None and bearer is None:
        return Verdict(admin=False)  # no attempt at all, nothing to count
    throttle, client = request.app.state.login_throttle, throttle_key(request, secrets)
    if wait := throttle.retry_after(client):
        return Verdict(admin=False, retry_after=wait)
    if bearer is not None and secrets.check_token(bearer):
        throttle.succeed(client)
        return Verdict(admin=True)
    throttle.fail(client)
    return Verdict(admin=False)


def is_admin(request: Request, secrets: Secrets) -> bool:
    """A valid ``Authorization: Bearer TOKEN`` header or a live login session cookie."""
    return authenticate(request, secrets).admin


def set_private_cookie(
    request: Request, response: Response, name: str, value: str, max_age: int
) -> None:
    """A cookie scripts cannot read, sent to this site only, and only over https when on it."""
    response.set_cookie(
        name,
        value,
        max_age=max_age,
        httponly=True,
        samesite="strict",
        secure=request.url.scheme == "https",
    )


def set_framed_cookie(
    request: Request, response: Response, name: str, value: str, max_age: int, path: str
) -> None:
    """A cookie scripts cannot read that a page in a cross-site frame (MTurk's HIT) keeps.

    On https: ``SameSite=None; Secure; Partitioned``. None, or the frame's requests carry
    no cookie; Partitioned (CHIPS), so browsers that partition or block third-party cookies
    still keep it, in a jar of its own for the framing site, where no other site's page can
    send it. On plain http (local use) browsers refuse ``SameSite=None``: Lax.
    """
    secure = request.url.scheme == "https"
    response.set_cookie(
        name,
        value,
        max_age=max_age,
        path=path,
        httponly=True,
        samesite="none" if secure else "lax",
        secure=secure,
    )
    if secure:  # Starlette writes Partitioned only on Python 3.14 and later
        header, cookie = response.raw_headers[-1]
        response.raw_headers[-1] = (header, cookie + b"; Partitioned")


def remember_device(request: Request, response: Response, secrets: Secrets) -> None:
    """Give a client that just proved the token a device cookie, unless it holds one."""
    if not secrets.device_id(request.cookies.get(DEVICE_COOKIE, "")):
        set_private_cookie(
            request, response, DEVICE_COOKIE, secrets.device_cookie(), DEVICE_MAX_AGE
        )


def require_admin(request: Request, response: Response, secrets: SecretsDep) -> None:
    # A plain def: FastAPI runs it in a thread, where authenticate may query the database.
    verdict = authenticate(request, secrets)
    if verdict.retry_after:
        raise HTTPException(
            status_code=429,
            detail=f"too many failed admin logins from this client; retry in "
            f"{verdict.retry_after} s",
            headers={"Retry-After": str(verdict.retry_after)},
        )
    if not verdict.admin:
        raise HTTPException(
            status_code=401,
            detail="admin login required: send `Authorization: Bearer TOKEN` or log in at "
            "/admin/login",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if bearer_token(request) is not None:
        remember_device(request, response, secrets)


AdminDep = Annotated[None, Depends(require_admin)]


class LoginRequired(Exception):
    """An admin page was asked for without a valid login (app.main answers
    :func:`login_redirect`)."""


def login_redirect() -> Response:
    """To the login page, dropping a cookie that no longer opens a session."""
    response = RedirectResponse("/admin/login", status_code=303)
    response.delete_cookie(COOKIE)  # ended or unknown: the browser need not send it again
    return response


def require_admin_page(request: Request, secrets: SecretsDep) -> None:
    # A plain def, as require_admin: authenticate may query the database. Listed before a
    # page's form, so a missing login redirects rather than failing the form's validation.
    if not is_admin(request, secrets):
        raise LoginRequired


AdminPageDep = Annotated[None, Depends(require_admin_page)]
"""An experimenter's page: without a login, a redirect to the login page (not a 401)."""
