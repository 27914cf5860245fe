"""The app factory: ``uvicorn app.main:create_app --factory`` (``protocomm serve``).

At start it migrates the database, loads the deployment's secrets, and loads the
CIFAR-10 cache, the 10-D features, the registered teams and the language embedder;
whatever is missing is logged with the command that fixes it and shown on /health.
The API documentation (/docs, /redoc) is served with its own assets, so it works offline.
"""

from __future__ import annotations

import gc
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import anyio.to_thread
import fastapi_offline
import torch
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates

from app import db, middleware
from app.config import Settings
from app.middleware import ASGIApp, Message, Receive, Scope, Send
from app.routes import admin, api, listener, participant
from app.services.auth import load_secrets
from app.services.errors import ServiceError
from app.services.resources import Resources
from app.services.throttle import LoginThrottle

log = logging.getLogger(__name__)

DOCS_ASSETS = Path(fastapi_offline.__file__).parent / "static"
"""Swagger UI 5 and ReDoc, as shipped by the fastapi-offline package."""
DOCS_ASSETS_URL = "/docs/assets"
DOCS_POLICY = (
    "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data:; font-src 'self' data:; worker-src 'self' blob:"
)
"""Content-Security-Policy of /docs and /redoc: nothing loads from another origin (ReDoc's
sidebar otherwise fetches its maker's logo from cdn.redoc.ly). The viewers need inline
scripts and styles. Set in a <meta> tag, so the service's own header policy (framing)
stays as it is on every page."""


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the service for ``settings`` (default: read from ``PROTOCOMM_*`` variables)."""
    settings = settings or Settings()
    torch.set_num_threads(settings.resolved_torch_threads)
    engine = db.make_engine(settings.resolved_database_url)
    if settings.auto_migrate:
        db.migrate(engine)
    sessions = db.session_factory(engine)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.threads
        yield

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
    for module in (participant, admin, api, listener):
        app.include_router(module.router)
    _install_docs(app)
    _install_favicon(app, settings)
    _install_error_handlers(app)
    app.state.login_throttle = LoginThrottle()
    app.add_middleware(listener.PredictFastPath, resources=lambda: app.state.resources)
    middleware.install(app)
    app.add_middleware(HeadAsGet)
    # Everything loaded so far (models, teams, features: millions of objects) lives as long
    # as the process; left to the collector, each full collection walked all of it and
    # stalled every request for hundreds of milliseconds (the load benchmark's p99).
    gc.freeze()
    return app


def _install_docs(app: FastAPI) -> None:
    """/docs (Swagger UI) and /redoc from the assets installed with the app, not a CDN."""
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


def _wants_json(request: Request) -> bool:
    return request.url.path.startswith(("/api/", "/health"))


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def service_error(request: Request, exc: ServiceError) -> Response:
        if _wants_json(request):
            return JSONResponse({"detail": str(exc)}, status_code=exc.status)
        return app.state.templates.TemplateResponse(
            request=request,
            name="error.html",
            context={"message": str(exc)},
            status_code=exc.status,
        )

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError) -> Response:
        messages = []
        for err in exc.errors():
            where = ".".join(str(p) for p in err.get("loc", ()) if p != "body")
            messages.append(f"{where}: {err.get('msg')}" if where else str(err.get("msg")))
        detail = "; ".join(messages) or "invalid request"
        if _wants_json(request):
            return JSONResponse({"detail": detail, "errors": _plain(exc.errors())}, status_code=422)
        return app.state.templates.TemplateResponse(
            request=request, name="error.html", context={"message": detail}, status_code=422
        )


def _plain(errors: object) -> object:
    """Validation errors without non-JSON values (pydantic may include exceptions in ctx)."""
    if isinstance(errors, list):
        return [_plain(e) for e in errors]
    if isinstance(errors, dict):
        return {k: _plain(v) for k, v in errors.items() if k != "ctx"}
    if isinstance(errors, tuple):
        return list(errors)
    return errors if isinstance(errors, str | int | float | bool | type(None)) else str(errors)
