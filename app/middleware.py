"""Protective ASGI middleware: body size limit, cross-site request refusal, security headers,
and 503 + Retry-After when the database cannot be reached.

Pure ASGI (no BaseHTTPMiddleware) so the hot participant path pays one dict lookup or two.
"""

from __future__ import annotations

import contextlib
import json
import logging
from collections.abc import Awaitable, Callable, Mapping, MutableMapping
from typing import Any
from urllib.parse import urlsplit

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from sqlalchemy.exc import DataError, InterfaceError, OperationalError
from uvicorn.middleware.proxy_headers import ProxyHeadersMiddleware

from app.services.auth import COOKIE
from app.services.errors import ServiceError

log = logging.getLogger(__name__)

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

MAX_BODY_BYTES = 1 << 20
"""Largest request body accepted (1 MiB): a batch of 256 captions of 500 characters fits."""
DB_RETRY_AFTER_S = 5
"""The retry hint sent with a 503 when the database is unreachable."""
JSON_PREFIXES = ("/api/", "/health", "/images/")
"""Paths whose errors are JSON (API clients); every other page's errors are HTML pages."""
UNSAFE = frozenset({"POST", "PUT", "PATCH", "DELETE"})
SECURITY_HEADERS = [(b"x-content-type-options", b"nosniff"), (b"referrer-policy", b"no-referrer")]
NEVER_FRAMED = [
    (b"content-security-policy", b"frame-ancestors 'none'"),
    (b"x-frame-options", b"DENY"),  # for browsers without CSP level 2
]
PRESENCE_SUFFIX = "/presence"
FRAMABLE_PREFIXES = ("/s/", "/p/", "/static/")
"""The participant pages (entry, preview, the run) and what they load: MTurk shows an
ExternalQuestion HIT inside a frame on its worker site."""


async def send_json(
    send: Send, status: int, body: bytes, extra: list[tuple[bytes, bytes]] | None = None
) -> None:
    """Answer with ``body``, already JSON, straight on the ASGI ``send``."""
    headers = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(body))]
    await send(
        {"type": "http.response.start", "status": status, "headers": headers + (extra or [])}
    )
    await send({"type": "http.response.body", "body": body})


async def read_body(receive: Receive) -> tuple[list[Message], bytes]:
    """The request's messages and its whole body, for a middleware that looks before the app."""
    messages = []
    while True:
        message = await receive()
        messages.append(message)
        if message["type"] != "http.request" or not message.get("more_body", False):
            break
    return messages, b"".join(m.get("body", b"") for m in messages)


def replay(messages: list[Message], receive: Receive) -> Receive:
    """A ``receive`` that hands the app ``messages`` (from ``read_body``) again, then the rest."""
    pending = list(messages)

    async def replayed() -> Message:
        return pending.pop(0) if pending else await receive()

    return replayed


async def _send_detail(
    send: Send, status: int, detail: str, extra: list[tuple[bytes, bytes]]
) -> None:
    await send_json(send, status, json.dumps({"detail": detail}).encode(), extra)


class BodyLimit:
    """Refuse bodies over ``limit`` bytes with 413, by Content-Length or while streaming."""

    def __init__(self, app: ASGIApp, limit: int = MAX_BODY_BYTES) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = dict(scope["headers"]).get(b"content-length")
        too_big = f"request body is larger than {self.limit} bytes"
        if length is not None and (not length.isdigit() or int(length) > self.limit):
            await _send_detail(send, 413, too_big, [(b"connection", b"close")])
            return
        seen = 0
        started = refused = False

        async def limited_receive() -> Message:
            # A streamed (chunked) body is counted as it arrives; past the limit the 413 goes
            # out at once and whatever the app answers afterwards (it may catch the error
            # while parsing and answer 400) is dropped.
            nonlocal seen, refused
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit and not refused:
                    refused = True
                    if not started:
                        await _send_detail(send, 413, too_big, [(b"connection", b"close")])
                    raise _TooBig
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if refused:
                return
            started = started or message["type"] == "http.response.start"
            await send(message)

        with contextlib.suppress(_TooBig):
            await self.app(scope, limited_receive, tracking_send)


class _TooBig(Exception):
    pass


def _origin_of(value: str) -> str:
    parts = urlsplit(value)
    return f"{parts.scheme}://{parts.netloc}".lower() if parts.netloc else ""


def cross_site(headers: Mapping[str, str]) -> bool:
    """A browser's request from another site's page (by its standard headers; a request
    with none of them is not from a browser, and carries no victim's cookie)."""
    if headers.get("sec-fetch-site", "") in ("cross-site", "same-site"):
        return True
    host = headers.get("x-forwarded-host") or headers.get("host", "")
    claimed = headers.get("origin") or headers.get("referer") or ""
    if not claimed:
        return False
    if claimed == "null":  # sandboxed frames and privacy redirects: never our own pages
        return True
    origin = _origin_of(claimed)
    return not origin or origin.split("://", 1)[1] != host.lower()


class CrossSiteGuard:
    """Refuse (403) cross-site form posts to the experimenters' pages (CSRF).

    A state-changing request to ``/admin/...`` (login included), or one to the API that
    carries the admin cookie, must not come from another site: browsers mark it with
    ``Sec-Fetch-Site: cross-site`` or an ``Origin``/``Referer`` naming another host, and such
    requests are refused. Together with the SameSite=Strict cookie this is the OWASP "verify
    origin with standard headers" defence. Requests with none of these headers are not from
    a browser and cannot carry a victim's cookie. The host is the ``Host`` header, or
    ``X-Forwarded-Host`` where ``ForwardedHeaders`` left it (from a trusted proxy).
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] in UNSAFE and self._guarded(scope):
            headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope["headers"]}
            if cross_site(headers):
                await _send_detail(send, 403, "cross-site request refused (CSRF protection)", [])
                return
        await self.app(scope, receive, send)

    @staticmethod
    def _guarded(scope: Scope) -> bool:
        path: str = scope["path"]
        if path == "/admin" or path.startswith("/admin/"):
            return True
        # With the cookie, a bearer header does not exempt a request: the cookie is checked
        # first (app.deps.authenticate), and a page's script can add any bearer header.
        cookie = dict(scope["headers"]).get(b"cookie", b"").decode("latin-1")
        return path.startswith("/api/") and f"{COOKIE}=" in cookie


class ForwardedHeaders:
    """uvicorn's ProxyHeadersMiddleware (``X-Forwarded-For`` and ``-Proto`` from the trusted
    proxies only), which also drops ``X-Forwarded-Host`` from everyone else: the CSRF check
    compares a request's ``Origin`` with it, so a client naming its own would pass."""

    def __init__(self, app: ASGIApp, trusted_hosts: list[str]) -> None:
        # The ignores: uvicorn types the ASGI messages in full, this module as mappings.
        self.proxy = ProxyHeadersMiddleware(app, trusted_hosts)  # type: ignore[arg-type]

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        headers = scope.get("headers", ())
        if any(name == b"x-forwarded-host" for name, _ in headers):
            client = scope.get("client")
            if (client[0] if client else None) not in self.proxy.trusted_hosts:
                kept = [(name, value) for name, value in headers if name != b"x-forwarded-host"]
                scope = {**scope, "headers": kept}
        await self.proxy(scope, receive, send)  # type: ignore[arg-type]


def _framed_by(sources: list[str]) -> list[tuple[bytes, bytes]]:
    unique = list(dict.fromkeys(sources))
    return [(b"content-security-policy", b"frame-ancestors " + " ".join(unique).encode())]


class SecurityHeaders:
    """nosniff, no Referer (participant tokens sit in URLs) and framing rules (clickjacking):
    participant pages may be framed by ``frame_ancestors`` only, every other page by nobody;
    a game page's presence frame (``/p/TOKEN/presence``) by the page itself too."""

    def __init__(self, app: ASGIApp, frame_ancestors: list[str]) -> None:
        self.app = app
        self.framable = SECURITY_HEADERS + _framed_by(frame_ancestors)
        self.self_framed = SECURITY_HEADERS + _framed_by(
            [s for s in frame_ancestors if s != "'none'"] + ["'self'"]
        )
        self.never_framed = SECURITY_HEADERS + NEVER_FRAMED

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path: str = scope["path"]
        extra = self.framable if path.startswith(FRAMABLE_PREFIXES) else self.never_framed
        if path.startswith("/p/") and path.endswith(PRESENCE_SUFFIX):
            extra = self.self_framed

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = list(message.get("headers", [])) + extra
            await send(message)

        await self.app(scope, receive, with_headers)


def database_unavailable(request: Request, exc: Exception) -> Response:
    """503 with ``Retry-After`` when the database is down, restarting or locked: JSON for API
    clients, a page that says to reload for participants' and experimenters' browsers.

    The request's session is rolled back when it closes, so nothing half-done is stored."""
    log.warning("database unavailable on %s %s: %s", request.method, request.url.path, exc.args)
    return _error(
        request,
        503,
        "the study database is briefly unavailable; please retry in a few seconds",
        headers={"Retry-After": str(DB_RETRY_AFTER_S), "Cache-Control": "no-store"},
        page=("unavailable.html", {"retry_after": DB_RETRY_AFTER_S}),
    )


def unstorable_value(request: Request, exc: Exception) -> Response:
    """422 when the database refuses a value (a NUL character, text longer than its column)."""
    log.info("database refused a value on %s %s: %s", request.method, request.url.path, exc.args)
    detail = "a value in the request cannot be stored: it is too long or contains a NUL character"
    return _error(request, 422, detail)


def _error(
    request: Request,
    status: int,
    detail: str,
    headers: dict[str, str] | None = None,
    page: tuple[str, dict[str, Any]] | None = None,
) -> Response:
    """``{"detail": detail}`` for API clients; for browsers ``page`` (a template and its
    context), by default the error page with ``detail``."""
    if request.url.path.startswith(JSON_PREFIXES):
        return JSONResponse({"detail": detail}, status_code=status, headers=headers)
    name, context = page or ("error.html", {"message": detail})
    return request.app.state.templates.TemplateResponse(
        request=request, name=name, context=context, status_code=status, headers=headers
    )


ANSWERED_ERRORS = (ServiceError, OperationalError, InterfaceError, DataError)
"""The errors the app answers with a page of their own (a user's mistake, the database
away, a value it cannot store); any other is a bug (500)."""


def install(app: FastAPI) -> None:
    """Add the middleware and the database-outage handler to ``app``."""
    app.add_exception_handler(OperationalError, database_unavailable)
    app.add_exception_handler(InterfaceError, database_unavailable)
    app.add_exception_handler(DataError, unstorable_value)
    app.add_middleware(CrossSiteGuard)
    app.add_middleware(SecurityHeaders, frame_ancestors=app.state.settings.frame_ancestors)
    app.add_middleware(BodyLimit)
