"""Cross-origin access (CORS) to the agents' public API, for experiment pages on other sites.

A lab's jsPsych experiment runs on JATOS, Pavlovia, Cognition.run or its own server, so its
scripts call the service from another origin; browsers let them read an answer only when
it names their origin (``Access-Control-Allow-Origin``). Only the endpoints such a page
needs answer so: the listener, embed, speaker, image and teams endpoints, for the origins
in ``PROTOCOMM_CORS_ORIGINS``. The experimenters' pages and API and the participants' pages
never do, whatever the setting, so no other site's script can read them.
"""

from __future__ import annotations

from starlette.middleware.cors import CORSMiddleware

from app.middleware import ASGIApp, Receive, Scope, Send

CORS_PATHS = frozenset({"/api/v1/embed", "/api/v1/images", "/api/v1/teams"})
"""Endpoints other origins may call, by exact path."""
CORS_PREFIXES = ("/api/v1/listener/", "/api/v1/speaker/", "/images/")
"""Endpoints other origins may call, by prefix (predict, batch, choose; the map; PNGs)."""
CORS_HEADERS = ("authorization", "content-type")
"""Request headers a page may send: its API key and a JSON body."""
EXPOSED_HEADERS = ("Retry-After",)
"""Response headers a page's script may read: how long to wait after a 429 or 503."""
PREFLIGHT_MAX_AGE_S = 600
"""How long a browser may reuse a preflight's answer (Chromium caps it at 2 hours)."""


def cross_origin(path: str) -> bool:
    """Whether ``path`` is one of the endpoints other origins may call."""
    return path in CORS_PATHS or path.startswith(CORS_PREFIXES)


class ApiCORS:
    """CORS (preflights and answers) on the public agent endpoints only.

    Starlette's ``CORSMiddleware`` does the protocol: a preflight (``OPTIONS`` with
    ``Access-Control-Request-Method``) from a listed origin gets 200 with the allowed
    methods and headers, from any other origin 400 ``Disallowed CORS origin``; an answer to
    a listed origin carries ``Access-Control-Allow-Origin`` with that origin, and every
    answer ``Vary: Origin``, so a shared cache keeps the two apart. No credentials
    (cookies) are allowed: a page sends an API key as ``Authorization: Bearer``.
    """

    def __init__(self, app: ASGIApp, origins: list[str]) -> None:
        self.app = app
        self.cors = CORSMiddleware(
            app,
            allow_origins=origins,
            allow_methods=("GET", "HEAD", "POST"),
            allow_headers=CORS_HEADERS,
            expose_headers=EXPOSED_HEADERS,
            max_age=PREFLIGHT_MAX_AGE_S,
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and cross_origin(scope["path"]):
            await self.cors(scope, receive, send)
        else:
            await self.app(scope, receive, send)
