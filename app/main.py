"""The app factory: ``uvicorn app.main:create_app --factory`` (``protocomm serve``).

At start it migrates the database, loads the deployment's secrets, and loads the
CIFAR-10 cache, the 10-D features, the registered teams and the language embedder;
whatever is missing is logged with the command that fixes it and shown on /health.
"""

from __future__ import annotations

import gc
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import anyio.to_thread
import torch
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates

from app import db, middleware
from app.config import Settings
from app.routes import admin, api, listener, participant
from app.services.auth import load_secrets
from app.services.errors import ServiceError
from app.services.resources import Resources
from app.services.throttle import LoginThrottle

log = logging.getLogger(__name__)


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
    _install_error_handlers(app)
    app.state.login_throttle = LoginThrottle()
    app.add_middleware(listener.PredictFastPath, resources=lambda: app.state.resources)
    middleware.install(app)
    # Everything loaded so far (models, teams, features: millions of objects) lives as long
    # as the process; left to the collector, each full collection walked all of it and
    # stalled every request for hundreds of milliseconds (the load benchmark's p99).
    gc.freeze()
    return app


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
