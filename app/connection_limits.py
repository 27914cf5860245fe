"""Slow and broken clients: read deadlines and a cap on open connections, per worker.

uvicorn closes an idle keep-alive connection after ``timeout_keep_alive``, but only once a
response has been sent: a connection that never completes its first request's headers
(slowloris), or declares a Content-Length and sends part of the body, stays open for good.
:class:`LimitedHttpProtocol` (uvicorn's httptools protocol plus two timers per connection)
gives every request a deadline for its headers, counted from the connection's opening or
the request's first byte, and one for its body, counted from the end of the headers, and
answers a late request 408 before closing it; a response the client stops reading is
abandoned after a deadline too (nginx's ``send_timeout``). Its connection cap answers 503 with
``Retry-After`` in the service's JSON error shape (uvicorn's ``limit_concurrency`` answers
plain text).

Request headers are capped in size and number (431, then close). httptools, unlike h11, has
no limit of its own: it joins a header's pieces in memory as they come, so one client's
16 MiB of headers were read whole and answered, and eight 48 MiB ones at once took
hundreds of MiB of a worker's memory.
"""

from __future__ import annotations

import json
import logging
from asyncio import TimerHandle
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

from uvicorn.protocols.http.httptools_impl import (
    STATUS_LINE,
    HttpToolsProtocol,
    RequestResponseCycle,
)

from app.config import Settings
from app.middleware import MAX_BODY_BYTES, ASGIApp, Receive, Scope, Send, send_json

log = logging.getLogger(__name__)

BUSY_RETRY_AFTER_S = 1
"""The retry hint sent with a 503 beyond the connection cap: connections turn over in seconds."""


@dataclass(frozen=True)
class ConnectionLimits:
    """How long a worker waits for a client, and how many connections it serves at once
    (the ``Settings`` fields of the same names say how each is counted)."""

    header_timeout_s: float
    body_timeout_s: float
    keep_alive_timeout_s: float
    send_timeout_s: float
    max_connections: int
    max_header_bytes: int
    max_headers: int

    @classmethod
    def from_settings(cls, settings: Settings) -> ConnectionLimits:
        return cls(
            header_timeout_s=settings.header_timeout_s,
            body_timeout_s=settings.body_timeout_s,
            keep_alive_timeout_s=settings.keep_alive_timeout_s,
            send_timeout_s=settings.send_timeout_s,
            max_connections=settings.max_connections,
            max_header_bytes=settings.max_header_bytes,
            max_headers=settings.max_headers,
        )

    def uvicorn_kwargs(self) -> dict[str, Any]:
        """The ``uvicorn.Config`` arguments that apply these limits."""
        protocol = type("LimitedHttpProtocol", (LimitedHttpProtocol,), {"limits": self})
        return {
            "http": protocol,
            "timeout_keep_alive": self.keep_alive_timeout_s,
            # A live page's socket (app.routes.live): its frames as large as a request's
            # body may be, and not compressed, as no page over HTTP is.
            "ws_max_size": MAX_BODY_BYTES,
            "ws_per_message_deflate": False,
        }


def _json_error(status: int, detail: str, extra: list[tuple[bytes, bytes]]) -> bytes:
    """A complete ``connection: close`` response, ``{"detail": ...}``, as bytes."""
    body = json.dumps({"detail": detail}).encode()
    headers = [
        (b"content-type", b"application/json"),
        (b"content-length", b"%d" % len(body)),
        (b"connection", b"close"),
        *extra,
    ]
    return STATUS_LINE[status] + b"".join(b"%s: %s\r\n" % h for h in headers) + b"\r\n" + body


class LimitedHttpProtocol(HttpToolsProtocol):
    """uvicorn's HTTP/1.1 protocol with read deadlines, header caps and a connection cap
    (``limits``)."""

    limits: ClassVar[ConnectionLimits]  # set on the subclass ConnectionLimits.uvicorn_kwargs makes

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.limit_concurrency = None  # the cap is ours: see on_headers_complete
        self.read_timer: TimerHandle | None = None
        self.write_timer: TimerHandle | None = None
        self.running: RequestResponseCycle | None = None  # self.cycle: the latest parsed
        self.reading_headers = False
        self.header_bytes: int | None = 0  # read since the last request ended; None: a body

    # The connection's life

    def connection_made(self, transport: Any) -> None:
        super().connection_made(transport)
        self._arm(self.limits.header_timeout_s, self._headers_late)

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        self._writable()
        super().connection_lost(exc)

    # The transport's send buffer: full while the client does not read

    def pause_writing(self) -> None:
        super().pause_writing()
        if self.write_timer is None:
            self.write_timer = self.loop.call_later(self.limits.send_timeout_s, self._send_stuck)

    def resume_writing(self) -> None:
        self._writable()
        super().resume_writing()

    def _writable(self) -> None:
        if self.write_timer is not None:
            self.write_timer.cancel()
            self.write_timer = None

    def data_received(self, data: bytes) -> None:
        # Counted before the parser sees them, checked after: headers that ended in ``data``
        # were measured exactly by on_headers_complete. Headers still unfinished are cut off
        # within one read (at most about 256 kB, asyncio's and uvloop's) past the cap.
        if self.header_bytes is not None:
            self.header_bytes += len(data)
        super().data_received(data)
        if self.header_bytes is not None and self.header_bytes > self.limits.max_header_bytes:
            self._refuse_unfinished(431, self._too_large_detail())

    # Parser callbacks: headers, then body

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self.reading_headers = True
        if self.read_timer is None:  # a keep-alive request; the first one's clock runs from connect
            self._arm(self.limits.header_timeout_s, self._headers_late)

    def on_headers_complete(self) -> None:
        self.reading_headers = False
        self.header_bytes = None
        self._arm(self.limits.body_timeout_s, self._body_late)
        # The connection itself is among self.connections.
        busy = len(self.connections) > self.limits.max_connections
        oversized = self._oversized_headers()
        if oversized is not None:
            self.app = _refusal(431, oversized)
        else:
            self.app = self._too_busy if busy else self.config.loaded_app
        super().on_headers_complete()

    def on_message_complete(self) -> None:
        self._disarm()
        self.header_bytes = 0
        super().on_message_complete()

    def _start_asgi_task(self, cycle: RequestResponseCycle, app: Any) -> None:
        self.running = cycle
        super()._start_asgi_task(cycle, app)

    def handle_websocket_upgrade(self) -> None:
        self._disarm()  # the websocket protocol takes the connection over
        super().handle_websocket_upgrade()

    # Deadlines

    def _arm(self, delay_s: float, callback: Callable[[], None]) -> None:
        self._disarm()
        self.read_timer = self.loop.call_later(delay_s, callback)

    def _disarm(self) -> None:
        if self.read_timer is not None:
            self.read_timer.cancel()
            self.read_timer = None

    def _headers_late(self) -> None:
        self.read_timer = None
        if self.transport.is_closing():
            return
        # A connection that sent nothing at all is simply closed.
        if self.reading_headers:
            detail = f"the request headers did not arrive within {self.limits.header_timeout_s:g} s"
            self._refuse_unfinished(408, detail)
        self.transport.close()

    def _refuse_unfinished(self, status: int, detail: str) -> None:
        """Answer a request whose headers have not all arrived, and close its connection
        (without the answer while a response to an earlier, pipelined request is on the
        wire: it would be cut into)."""
        if self.transport.is_closing():
            return
        log.info("closing %s: %s", self.client, detail)
        if self.cycle is None or self.cycle.response_complete:
            self.transport.write(_json_error(status, detail, self.server_state.default_headers))
        self.transport.close()

    # Header caps

    def _too_large_detail(self) -> str:
        return f"the request line and headers take more than {self.limits.max_header_bytes} bytes"

    def _oversized_headers(self) -> str | None:
        """Why the headers just parsed are refused (too many, too large), or None."""
        if len(self.headers) > self.limits.max_headers:
            return (
                f"the request carries {len(self.headers)} headers, more than the "
                f"{self.limits.max_headers} allowed"
            )
        # As sent: "name: value\r\n" per header; the request line is the URL and about 16 more.
        size = len(self.url) + 16 + sum(len(name) + len(value) + 4 for name, value in self.headers)
        return self._too_large_detail() if size > self.limits.max_header_bytes else None

    def _body_late(self) -> None:
        self.read_timer = None
        if self.transport.is_closing():
            return
        if self.flow.read_paused:
            # The worker stopped reading (the app has not taken the buffered body yet, or an
            # earlier pipelined request is running): not the client's delay; wait again.
            self._arm(self.limits.body_timeout_s, self._body_late)
            return
        cycle = self.cycle
        log.info(
            "closing %s: request body not received within %g s",
            self.client,
            self.limits.body_timeout_s,
        )
        if not cycle.response_started:
            detail = f"the request body did not arrive within {self.limits.body_timeout_s:g} s"
            self.transport.write(_json_error(408, detail, self.server_state.default_headers))
        # The app, waiting for the body, hears a disconnect and can write nothing more.
        cycle.disconnected = True
        cycle.message_event.set()
        self.transport.close()

    def _send_stuck(self) -> None:
        self.write_timer = None
        log.info(
            "closing %s: the response has not been read for %g s",
            self.client,
            self.limits.send_timeout_s,
        )
        if self.running is not None:
            self.running.disconnected = True  # its send() returns at once from now on
        self.transport.abort()  # close() would wait for the buffer to drain, which it won't

    async def _too_busy(self, scope: Any, receive: Any, send: Any) -> None:
        """The ASGI app that answers a request beyond the connection cap."""
        log.warning("refused a request: %d open connections", len(self.connections))
        detail = (
            f"the server has more than {self.limits.max_connections} open connections; "
            f"retry in {BUSY_RETRY_AFTER_S} s"
        )
        extra = [(b"connection", b"close"), (b"retry-after", b"%d" % BUSY_RETRY_AFTER_S)]
        await send_json(send, 503, json.dumps({"detail": detail}).encode(), extra)


def _refusal(status: int, detail: str) -> ASGIApp:
    """An ASGI app that answers ``status`` with ``detail`` and closes the connection."""
    log.info("refused a request: %s", detail)
    body = json.dumps({"detail": detail}).encode()

    async def refuse(_scope: Scope, _receive: Receive, send: Send) -> None:
        await send_json(send, status, body, [(b"connection", b"close")])

    return refuse
