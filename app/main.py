"""The app factory: ``uvicorn app.main:create_app --factory`` (``protocomm serve``).

At start it migrates the database, loads the deployment's secrets, and loads the
CIFAR-10 cache, the 10-D features, the registered teams and the language embedder;
whatever is missing is logged with the command that fixes it and shown on /health.
The API documentation (/docs, /redoc) is served with its own assets, so it works offline.
"""

from __future__ import annotations

import functools
import gc
import logging
import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import anyio.to_thread
import fastapi_offline
import pydantic_core
import torch
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from starlette.exceptions import HTTPException
from starlette.routing import BaseRoute, Match, Mount

from app import db, middleware
from app.config import Settings, read_settings
from app.cors import ApiCORS
from app.deps import LoginRequired, login_redirect
from app.middleware import ASGIApp, Message, Receive, Scope, Send
from app.routes import admin, api, api_keys, listener, live, participant, turns, users
from app.schemas import ErrorItem, ErrorResponse
from app.services.agent_api.api_keys import ApiKeys
from app.services.agent_api.disclosure import OpenStudies
from app.services.agent_api.quota import CaptionQuota
from app.services.assets.resources import Resources
from app.services.auth import load_secrets
from app.services.errors import ServiceError
from app.services.game.live import announcer
from app.services.throttle import LoginThrottle

log = logging.getLogger(__name__)

DOCS_ASSETS = Path(fastapi_offline.__file__).parent / "static"
"""Swagger UI 5 and ReDoc, as shipped by the fastapi-offline package."""
DOCS_ASSETS_URL = "/docs/assets"
DOCS_POLICY = (
    "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data:; font-src 'self' data:; worker-src 'self' blob:"
)
"""Content-Security-Policy of /docs and /redoc: nothing loads from another origin. The
viewers need inline scripts and styles. Set in a <meta> tag, so the service's own header
policy (framing) stays as it is on every page."""
REDOC_LOGO = "https://cdn.redoc.ly/redoc/logo-mini.svg"
"""The logo ReDoc's sidebar loads from its maker's CDN (which the policy would refuse, a
console error): the bundle is served with ``NO_LOGO`` in its place."""
NO_LOGO = "data:image/svg+xml,%3Csvg xmlns='http://www.w3.org/2000/svg' width='0' height='0'/%3E"
ERROR_RESPONSES: dict[int | str, dict[str, object]] = {
    "4XX": {"model": ErrorResponse, "description": "The request was refused; `detail` says why"},
    "5XX": {"model": ErrorResponse, "description": "The service cannot answer now (503)"},
}
"""Declared on every operation: each error the service sends has the ErrorResponse body."""
PRIVATE_PREFIXES = ("/admin/", "/api/v1/studies", "/api/v1/api-keys")
"""The experimenters' pages and API (worker ids, completion codes, exports, API keys): never
cached."""


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the service for ``settings`` (default: read from ``PROTOCOMM_*`` variables).

    Raises:
        app.config.InvalidSettings, app.db.UnusableDatabase: one sentence each.
    """
    settings = settings or read_settings()
    torch.set_num_threads(settings.resolved_torch_threads)
    engine = db.open_database(settings.resolved_database_url, upgrade=settings.auto_migrate)
    sessions = db.session_factory(engine)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.threads
        await announcer.start(settings.redis_url)
        try:
            yield
        finally:
            await announcer.stop()

    app = FastAPI(
        lifespan=lifespan,
        title="protocomm study service",
        description="Human-agent reference-game studies (caption collection, token "
        "interpretation) and a zero-shot listener API.",
        version="0.1.0",
        docs_url=None,  # served by _install_docs with local assets instead of a CDN
        redoc_url=None,
        # Swagger UI's default validator badge would send the schema's URL to swagger.io.
        swagger_ui_parameters={"validatorUrl": None},
    )
    app.state.settings = settings
    app.state.engine = engine
    app.state.sessions = sessions
    app.state.secrets = load_secrets(sessions, settings)
    app.state.resources = Resources.load(settings)
    app.state.templates = Jinja2Templates(directory=str(settings.templates_dir))
    app.mount("/static", StaticFiles(directory=str(settings.static_dir)), name="static")
    for module in (participant, live, admin, api, api_keys, users, listener, turns):
        app.include_router(module.router, responses=ERROR_RESPONSES)
    _install_docs(app)
    _install_favicon(app, settings)
    _install_error_handlers(app)
    app.state.login_throttle = LoginThrottle()
    app.state.api_keys = ApiKeys(settings.api_keys, sessions)
    app.state.open_studies = OpenStudies(sessions)
    app.state.caption_quota = CaptionQuota(
        settings.caption_quota_per_key, settings.caption_quota_per_address, settings.quota_storage
    )
    # Inside the fast path: the requests it answers validated as JSON already.
    app.add_middleware(StrictJSON)
    app.add_middleware(listener.PredictFastPath, resources=lambda: app.state.resources)
    middleware.install(app)
    app.add_middleware(NoStore)
    app.add_middleware(HeadAsGet)
    if settings.cors_origins:  # around every layer that answers, so refusals carry it too
        app.add_middleware(ApiCORS, origins=settings.cors_origins)
    # Outermost: every layer sees the real client and scheme, and no forwarded host but a
    # trusted proxy's (with none trusted, it only drops X-Forwarded-Host).
    app.add_middleware(middleware.ForwardedHeaders, trusted_hosts=settings.trusted_proxies)
    # Everything loaded so far (models, teams, features: millions of objects) lives as long
    # as the process; left to the collector, each full collection walked all of it and
    # stalled every request for hundreds of milliseconds (the load benchmark's p99).
    gc.freeze()
    return app


def _install_docs(app: FastAPI) -> None:
    """/docs (Swagger UI) and /redoc from the assets installed with the app, not a CDN."""

    @app.get(f"{DOCS_ASSETS_URL}/redoc.standalone.js", include_in_schema=False)
    def redoc_bundle() -> Response:
        """ReDoc's bundle without its CDN logo (routes come before the mount below)."""
        return Response(_redoc_bundle(), media_type="text/javascript; charset=utf-8")

    app.mount(DOCS_ASSETS_URL, StaticFiles(directory=DOCS_ASSETS), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        page = get_swagger_ui_html(
            openapi_url=f"{root}{app.openapi_url}",
            title=f"{app.title}: API",
            swagger_js_url=f"{root}{DOCS_ASSETS_URL}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{DOCS_ASSETS_URL}/swagger-ui.css",
            swagger_favicon_url=f"{root}/favicon.ico",
            swagger_ui_parameters=app.swagger_ui_parameters,
        )
        return _local_only(page)

    @app.get("/redoc", include_in_schema=False)
    def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        page = get_redoc_html(
            openapi_url=f"{root}{app.openapi_url}",
            title=f"{app.title}: API reference",
            redoc_js_url=f"{root}{DOCS_ASSETS_URL}/redoc.standalone.js",
            redoc_favicon_url=f"{root}/favicon.ico",
            with_google_fonts=False,
        )
        return _local_only(page)


@functools.cache
def _redoc_bundle() -> str:
    """ReDoc's script as installed, its sidebar logo an empty picture instead of the CDN's."""
    return (
        (DOCS_ASSETS / "redoc.standalone.js")
        .read_text(encoding="utf-8")
        .replace(REDOC_LOGO, NO_LOGO)
    )


def _local_only(page: HTMLResponse) -> HTMLResponse:
    """``page`` with ``DOCS_POLICY`` at the top of its head."""
    meta = f'<meta http-equiv="Content-Security-Policy" content="{DOCS_POLICY}">'
    return HTMLResponse(bytes(page.body).decode().replace("<head>", f"<head>\n{meta}", 1))


def _install_favicon(app: FastAPI, settings: Settings) -> None:
    """/favicon.ico, where browsers look for it whether or not a page links it."""
    icon = settings.static_dir / "favicon.ico"

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon() -> FileResponse:
        return FileResponse(
            icon, media_type="image/x-icon", headers={"Cache-Control": "public, max-age=86400"}
        )


class HeadAsGet:
    """Answer HEAD wherever GET answers, with GET's status and headers and no body.

    FastAPI routes accept only the methods they declare, so a HEAD request (link checkers,
    uptime monitors, ``curl -I``) is run as GET and the body is dropped on the way out.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "HEAD":
            await self.app(scope, receive, send)
            return

        async def headers_only(message: Message) -> None:
            if message["type"] == "http.response.body":
                if message.get("more_body", False):
                    return
                message = {"type": "http.response.body", "body": b"", "more_body": False}
            await send(message)

        # A copy: the server keeps its own scope, so it still knows this was a HEAD.
        await self.app({**scope, "method": "GET"}, receive, headers_only)


class NoStore:
    """``Cache-Control: no-store`` on every answer under ``PRIVATE_PREFIXES`` (pages, JSON,
    CSV exports, errors and redirects alike) that does not set its own."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        if scope["type"] != "http" or not (path == "/admin" or path.startswith(PRIVATE_PREFIXES)):
            await self.app(scope, receive, send)
            return

        async def no_store(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                if all(name.lower() != b"cache-control" for name, _ in headers):
                    message["headers"] = [*headers, (b"cache-control", b"no-store")]
            await send(message)

        await self.app(scope, receive, no_store)


class StrictJSON:
    """Refuse (422) a JSON request body that is not strict JSON: ``NaN``, ``Infinity``,
    numbers beyond a float (``1e400``) or of more than 4300 digits, lone UTF-16 surrogates
    (``"\\ud800"``), invalid UTF-8.

    Python's json module (which FastAPI parses with) reads all of these, so they reached
    validation as ``nan``, ``inf`` or strings that cannot be encoded, and the answer echoing
    them could not be written (500). JSON bodies are those FastAPI parses as JSON: those
    with a JSON media type.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if not (
            scope["type"] == "http"
            and scope["method"] in middleware.UNSAFE
            and _json_media_type(scope["headers"])
        ):
            await self.app(scope, receive, send)
            return
        messages, body = await middleware.read_body(receive)
        problem = _json_problem(body) if body else None
        if problem is not None:
            refusal = _error_response(422, f"the request body is not valid JSON: {problem}")
            await middleware.send_json(send, 422, bytes(refusal.body))
            return
        await self.app(scope, middleware.replay(messages, receive), send)


def _json_media_type(headers: list[tuple[bytes, bytes]]) -> bool:
    for name, value in headers:
        if name == b"content-type":
            kind = value.split(b";", 1)[0].strip().lower()
            return kind == b"application/json" or kind.endswith(b"+json")
    return False  # FastAPI (strict_content_type) does not read an untyped body as JSON


def _json_problem(body: bytes) -> str | None:
    """What makes ``body`` something other than strict JSON with finite numbers, or None."""
    try:
        value = pydantic_core.from_json(body, allow_inf_nan=False)  # refuses NaN, surrogates
    except ValueError as exc:
        return str(exc)
    return "numbers must be finite (1e400 is beyond a float)" if _has_infinity(value) else None


def _has_infinity(value: object) -> bool:
    # from_json reads an overflowing literal (1e400) as inf; NaN it refuses itself.
    if isinstance(value, float):
        return math.isinf(value)
    if isinstance(value, dict):
        return any(_has_infinity(v) for v in value.values())
    if isinstance(value, list):
        return any(_has_infinity(v) for v in value)
    return False


def _wants_json(request: Request) -> bool:
    return request.url.path.startswith(middleware.JSON_PREFIXES)


def _printable(text: str) -> str:
    """``text`` that can be encoded as UTF-8: a lone surrogate becomes ``\\ud800``."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def _error_response(
    status: int, detail: str, errors: list[ErrorItem] | None = None
) -> JSONResponse:
    """The ErrorResponse body every error has (see ``ERROR_RESPONSES``)."""
    body = ErrorResponse(detail=_printable(detail), errors=errors or [])
    return JSONResponse(body.model_dump(mode="json"), status_code=status)


def _error_items(exc: RequestValidationError) -> list[ErrorItem]:
    """Where and what, without the offending input: echoing it is what failed on ``NaN``."""
    items = []
    for err in exc.errors():
        msg = str(err.get("msg", "invalid value"))
        if err.get("type") == "json_invalid" and "error" in err.get("ctx", {}):
            msg = f"{msg}: {err['ctx']['error']}"
        loc = [p if isinstance(p, int) else _printable(str(p)) for p in err.get("loc", ())]
        items.append(ErrorItem(loc=loc, msg=_printable(msg), type=str(err.get("type", ""))))
    return items


PROBED_METHODS = ("DELETE", "GET", "PATCH", "POST", "PUT")
"""The methods the service's routes use, tried one by one for a 405's ``Allow``."""


def path_methods(routes: list[BaseRoute], scope: Scope) -> set[str]:
    """Every method that ``scope``'s path answers, HEAD wherever GET (HeadAsGet).

    Starlette's 405 lists only the methods of the first route of the path, so ``GET
    /api/v1/studies`` and ``POST /api/v1/studies``, two routes, each named only its own.
    The routes are asked whether they take each method, so included routers and path
    parameters match as they do for a request.
    """
    # A mount's app sees its own root_path; the app's is kept in app_root_path.
    root_path = scope.get("app_root_path", scope.get("root_path", ""))
    methods = set()
    for method in PROBED_METHODS:
        probe = {"type": "http", "path": scope["path"], "root_path": root_path, "method": method}
        for route in routes:
            match, _ = route.matches(probe)
            if isinstance(route, Mount) and match != Match.NONE:
                return {"GET", "HEAD"}  # the mounts are StaticFiles: they read, nothing else
            if match == Match.FULL:
                methods.add(method)
                break
    return methods | {"HEAD"} if "GET" in methods else methods


def _install_error_handlers(app: FastAPI) -> None:
    def answer(
        request: Request, status: int, detail: str, errors: list[ErrorItem], title: str = ""
    ) -> Response:
        if _wants_json(request):
            return _error_response(status, detail, errors)
        return app.state.templates.TemplateResponse(
            request=request,
            name="error.html",
            context={"message": _printable(detail), "title": title},
            status_code=status,
        )

    @app.exception_handler(LoginRequired)
    async def login_required(request: Request, exc: LoginRequired) -> Response:
        return login_redirect()

    @app.exception_handler(ServiceError)
    async def service_error(request: Request, exc: ServiceError) -> Response:
        return answer(request, exc.status, str(exc), [], exc.title)

    @app.exception_handler(405)
    async def method_not_allowed(request: Request, exc: HTTPException) -> Response:
        allowed = ", ".join(sorted(path_methods(app.router.routes, request.scope)))
        detail = f"{request.method} is not allowed here; {request.url.path} answers {allowed}"
        response = answer(request, 405, detail, [])
        response.headers["Allow"] = allowed
        return response

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError) -> Response:
        items = _error_items(exc)
        messages = []
        for item in items:
            where = ".".join(str(p) for p in item.loc if p != "body")
            messages.append(f"{where}: {item.msg}" if where else item.msg)
        return answer(request, 422, "; ".join(messages) or "invalid request", items)
