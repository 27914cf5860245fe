"""Typed dependencies shared by the routes."""

from __future__ import annotations

import asyncio
import ipaddress
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from typing import Annotated

from fastapi import Depends, HTTPException, Request, Response
from fastapi.responses import RedirectResponse
from sqlalchemy.orm import Session

from app import db
from app.config import Settings
from app.models import Study
from app.services import auth, export
from app.services.accounts import membership, tokens, users
from app.services.accounts.membership import Need
from app.services.accounts.principal import BREAK_GLASS, Principal
from app.services.assets.resources import Resources
from app.services.auth import COOKIE, DEVICE_COOKIE, DEVICE_MAX_AGE, Secrets
from app.services.errors import Forbidden

# The dependencies are ``async`` although they do no I/O of their own: FastAPI runs a
# plain ``def`` dependency in the thread pool, a hop per dependency per request. A session
# opens its connection lazily, in the route's thread, on its first query.

_closer = ThreadPoolExecutor(max_workers=4, thread_name_prefix="session-close")
"""Threads that end sessions left in a transaction. Not the routes' thread pool: when every
route thread waits for a pooled connection, the sessions holding them must still close."""


READS = frozenset({"GET", "HEAD"})


async def get_session(request: Request) -> AsyncIterator[Session]:
    """The request's session. A page or picture that has only read (GET, answered without an
    error) ends its transaction with a COMMIT, not the close's ROLLBACK (db.end_reads); a
    write commits where it is made, and an error rolls back what it left."""
    session = request.app.state.sessions()
    read_through = False
    try:
        yield session
        read_through = request.method in READS
    finally:
        if session.in_transaction():  # ending it talks to the database: not on the loop
            end = partial(_end_reads, session) if read_through else session.close
            await asyncio.get_running_loop().run_in_executor(_closer, end)
        else:
            session.close()


def _end_reads(session: Session) -> None:
    try:
        db.end_reads(session)
    finally:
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
    """What a request's credentials are worth."""

    who: Principal | None = None
    """The account (or the admin token) they open; None: none."""
    retry_after: int = 0
    """Seconds the client must wait (too many failures); 0 when not throttled."""

    @property
    def admin(self) -> bool:
        """Whether they open the experimenters' side at all (any role)."""
        return self.who is not None


def bearer_token(request: Request) -> str | None:
    header = request.headers.get("authorization", "")
    return header[7:].strip() if header.lower().startswith("bearer ") else None


def client_address(request: Request) -> str:
    return request.client.host if request.client else "unknown"


def throttle_key(request: Request, secrets: Secrets) -> str:
    """The client whose failures count: its device cookie if genuine, else its address."""
    device = secrets.device_id(request.cookies.get(DEVICE_COOKIE, ""))
    if device:
        return f"device:{device}"
    return f"address:{address_key(client_address(request))}"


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


def _session_principal(session: Session, secrets: Secrets, cookie: str) -> Principal | None:
    row = auth.live_session(session, secrets, cookie)
    if row is None:
        return None
    if row.user_id is None:
        return BREAK_GLASS
    user = users.active_user(session, row.user_id)
    return users.principal(user) if user is not None else None


def _token_principal(session: Session, secrets: Secrets, bearer: str) -> Principal | None:
    if secrets.check_token(bearer):
        return BREAK_GLASS
    user = tokens.user_of(session, bearer) if tokens.looks_personal(bearer) else None
    return users.principal(user) if user is not None else None


def authenticate(request: Request, secrets: Secrets) -> Verdict:
    """Check the session cookie, then a bearer token (the admin token or a personal one);
    every failure counts against the client.

    A live session passes even when the client is throttled: its id (32 random bytes) cannot
    be guessed, and an attacker's failures from the same address must not end it. Opens its
    own database session, so call it from a thread, not the event loop.
    """
    cookie, bearer = request.cookies.get(COOKIE), bearer_token(request)
    address = client_address(request)
    if cookie:
        with request.app.state.sessions() as session:
            if who := _session_principal(session, secrets, cookie):
                return Verdict(who.at(address))
    if cookie is None and bearer is None:
        return Verdict()  # no attempt at all, nothing to count
    throttle, client = request.app.state.login_throttle, throttle_key(request, secrets)
    if wait := throttle.retry_after(client):
        return Verdict(retry_after=wait)
    if bearer is not None:
        with request.app.state.sessions() as session:
            if who := _token_principal(session, secrets, bearer):
                throttle.succeed(client)
                return Verdict(who.at(address))
    throttle.fail(client)
    return Verdict()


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


def require_user(request: Request, response: Response, secrets: SecretsDep) -> Principal:
    # A plain def: FastAPI runs it in a thread, where authenticate may query the database.
    verdict = authenticate(request, secrets)
    if verdict.retry_after:
        raise HTTPException(
            status_code=429,
            detail=f"too many failed admin logins from this client; retry in "
            f"{verdict.retry_after} s",
            headers={"Retry-After": str(verdict.retry_after)},
        )
    if verdict.who is None:
        raise HTTPException(
            status_code=401,
            detail="admin login required: send `Authorization: Bearer TOKEN` or log in at "
            "/admin/login",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if bearer_token(request) is not None:
        remember_device(request, response, secrets)
    return verdict.who


UserDep = Annotated[Principal, Depends(require_user)]
"""Anyone signed in: a user of any role, or the admin token."""


def _admin_only(who: Principal) -> Principal:
    if not who.is_admin:
        raise Forbidden("this needs an admin account")
    return who


def require_admin(who: UserDep) -> Principal:
    return _admin_only(who)


AdminDep = Annotated[Principal, Depends(require_admin)]
"""An admin: a user with the admin role, or the admin token."""


def require_writer(who: UserDep) -> Principal:
    if not who.writes:
        raise Forbidden("a viewer reads studies; this needs an experimenter or an admin")
    return who


WriterDep = Annotated[Principal, Depends(require_writer)]
"""Anyone signed in but a viewer (the agent API's keys, new studies)."""


class LoginRequired(Exception):
    """An admin page was asked for without a valid login (app.main answers
    :func:`login_redirect`)."""


def login_redirect() -> Response:
    """To the login page, dropping a cookie that no longer opens a session."""
    response = RedirectResponse("/admin/login", status_code=303)
    response.delete_cookie(COOKIE)  # ended or unknown: the browser need not send it again
    return response


def require_user_page(request: Request, secrets: SecretsDep) -> Principal:
    # A plain def, as require_user: authenticate may query the database. Listed before a
    # page's form, so a missing login redirects rather than failing the form's validation.
    who = authenticate(request, secrets).who
    if who is None:
        raise LoginRequired
    return who


UserPageDep = Annotated[Principal, Depends(require_user_page)]
"""An experimenter's page: without a login, a redirect to the login page (not a 401)."""


def require_admin_page(who: UserPageDep) -> Principal:
    return _admin_only(who)


AdminPageDep = Annotated[Principal, Depends(require_admin_page)]
"""An admin's page (users, the whole audit trail)."""


def require_writer_page(who: UserPageDep) -> Principal:
    return require_writer(who)


WriterPageDep = Annotated[Principal, Depends(require_writer_page)]


# --- studies: every route reaches a study through these, which check role and membership ---


def _study_access(need: Need, page: bool) -> Callable[..., Study]:
    if page:

        def on_page(study_id: int, session: SessionDep, who: UserPageDep) -> Study:
            return membership.study_for(session, who, study_id, need)

        return on_page

    def on_api(study_id: int, session: SessionDep, who: UserDep) -> Study:
        return membership.study_for(session, who, study_id, need)

    return on_api


def export_access(study_id: int, what: str, session: SessionDep, who: UserDep) -> Study:
    """An export's study: one naming workers needs more than reading (not for viewers)."""
    need = Need.EDIT if export.identifies_workers(what) else Need.READ
    return membership.study_for(session, who, study_id, need)


ReadStudy = Annotated[Study, Depends(_study_access(Need.READ, page=False))]
EditStudy = Annotated[Study, Depends(_study_access(Need.EDIT, page=False))]
ManageStudy = Annotated[Study, Depends(_study_access(Need.MANAGE, page=False))]
ExportStudy = Annotated[Study, Depends(export_access)]
ReadStudyPage = Annotated[Study, Depends(_study_access(Need.READ, page=True))]
EditStudyPage = Annotated[Study, Depends(_study_access(Need.EDIT, page=True))]
ManageStudyPage = Annotated[Study, Depends(_study_access(Need.MANAGE, page=True))]
