"""The live side of games between people: each waiting or playing page's live link, a
server-sent event stream or, for pages with JavaScript, a WebSocket at the same address
(``live_socket``), over which the page also asks for its pages.

``GET /p/TOKEN/events`` is a server-sent event stream. Every event carries its sequence
number (``id:``); a page that reconnects (the browser's EventSource does by itself, with
``Last-Event-ID``) or opens with ``?after=N`` gets every event after it, so nothing is
missed and nothing repeats. An event tells only what happened (``kind``, ``round``); the
page then asks the server for what it should show. While the stream is open it counts as
the participant's heartbeat, and each of its ticks does what is due
(app.services.game.pairs.keep_going: pairing, the lobby's wait, a partner who left), and
it looks again when something falls due (pairs.next_due_s: a partner's lapse). A closed
study ends the stream with a ``closed`` note (no id: not in the game's log); a stream with
nothing more to send answers 204, which tells EventSource to stop reconnecting.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import AsyncGenerator, AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, replace
from typing import Any

import anyio
import anyio.to_thread
from fastapi import APIRouter, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import Response, StreamingResponse
from sqlalchemy.orm import Session, sessionmaker
from starlette.websockets import WebSocketState

from app import db
from app.deps import SessionDep
from app.middleware import ANSWERED_ERRORS, cross_site
from app.routes import participant
from app.routes.participant import INLINE
from app.services.assets.resources import Resources
from app.services.errors import Invalid, NotFound
from app.services.game import pairs
from app.services.game.live import NEWS, Announced, announcer, continuing
from app.services.participation import runs

log = logging.getLogger(__name__)

router = APIRouter(tags=["participant"], include_in_schema=False)  # a page's, as theirs are

HEARTBEAT_S = 10.0
"""How often an open stream renews the participant's sign of life (and sends a comment):
a third of pairs.LIVE_S, and a tick is each open page's largest share of the service's
work when nothing happens (100 pairs: 20 ticks a second)."""
LIVE_STATES = ("lobby", "task")
CLOSED = "study closed"
"""A tick's state when the study has closed: the stream says so and ends."""
FOLLOWS_NOTHING = "nothing to follow"
"""A tick's state when the participant neither waits nor plays a person (an agent game, a
token study, a finished run): the stream sends what it has and ends."""
DUE_MARGIN_S = 0.05
LAST_SEQ = 2**62
"""The largest resume point a page may give (``after``)."""


NEWS_ONLY = ("message", "read", "pick", "away", "back")
"""Events after which an announcement's wake-up only reads what is new: they change nothing
the stream must look at again (its participant's state, pair or deadlines). A pick of the
last round ends the game, but the page follows it and closes the stream itself."""


@dataclass
class _Tick:
    participant_id: int
    pair_id: int | None
    state: str
    events: list[Announced]
    due_s: float | None
    """When to look again at the latest, because something falls due (pairs.next_due_s)."""

    @property
    def nothing_more(self) -> bool:
        """Nothing more will come to this page (a finished run, a closed study)."""
        return self.state not in LIVE_STATES and not self.events


def _tick(
    sessions: sessionmaker[Session], token: str, after: int, res: Resources, beat: bool = True
) -> _Tick:
    """One pass in a worker thread: the heartbeat (``beat``), what is due, the new events."""
    with sessions() as session:
        run = runs.by_token(session, token)
        if run.study.status == "closed":  # nothing falls due in a closed study
            db.end_reads(session)
            return _Tick(run.id, run.pair_id, CLOSED, [], None)
        kept = pairs.keep_going(session, run, res, note_life=beat)
        db.only_reads_from_here(session)
        if kept.changed:
            run = runs.by_token(session, token)
        events = pairs.events_after(session, run.id, run.pair_id, after)
        state = run.state if pairs.follows_live(run) else FOLLOWS_NOTHING
        due_s = pairs.next_due_s(session, run, kept.seats)
        db.end_reads(session)  # SQLite's (PostgreSQL's read outside one: nothing to end)
        return _Tick(run.id, run.pair_id, state, events, due_s)


def _news(sessions: sessionmaker[Session], tick: _Tick, after: int) -> list[Announced]:
    """An announcement's wake-up: only the new events (one query, where a whole tick also
    checks presence, the partner and the deadlines)."""
    with sessions() as session:
        db.outside_a_transaction(session)
        return pairs.events_after(session, tick.participant_id, tick.pair_id, after)


def _sooner(due_s: float | None, waited_s: float) -> float | None:
    """A deadline ``waited_s`` nearer."""
    return None if due_s is None else max(0.0, due_s - waited_s)


def _closed(sessions: sessionmaker[Session], tick: _Tick) -> None:
    with sessions() as session:
        pairs.closed(session, tick.participant_id, tick.pair_id)


def _resume_from(request: Request, after: int | None) -> int:
    header = request.headers.get("last-event-id", "").strip()
    if header:
        if not header.isdigit():
            raise Invalid("Last-Event-ID is the number of the last event received")
        return int(header)
    return after or 0


@dataclass
class _Pass:
    """What one pass of a page's stream sends: the new events, and whether it is the last."""

    events: list[Announced]
    closed: bool
    """The study closed (a note of it goes with the events)."""
    last: bool


async def _passes(
    sessions: sessionmaker[Session], token: str, res: Resources, first: _Tick, start: int
) -> AsyncGenerator[_Pass, None]:
    """A live page's passes, from ``first`` on: each wakes at an announcement, a deadline or
    the heartbeat, and reads what it must (the transport sends them: server-sent events or
    the socket). An announcement whose events continue from the last one sent is sent
    without reading the database. Its end, or the page's going, is noted for the partner
    (pairs.closed)."""
    tick, last, beaten = first, start, time.monotonic()
    try:
        async with announcer.follow(first.participant_id) as follower:
            while True:
                if tick.events:
                    last = tick.events[-1].seq
                ends = tick.state not in LIVE_STATES  # finished: the page needs no more
                yield _Pass(tick.events, tick.state == CLOSED, ends)
                if ends:
                    return
                wait_s = min(announcer.wait_s, HEARTBEAT_S)
                if tick.due_s is not None:  # a little after it, so that it is due
                    wait_s = min(wait_s, tick.due_s + DUE_MARGIN_S)
                waited_from = time.monotonic()
                woken = await follower.wait(wait_s)
                beat = time.monotonic() - beaten >= HEARTBEAT_S
                # A look again (the partner's link closed): the whole look tells what is due.
                if woken is not None and woken.why == NEWS and not beat:
                    news = continuing(woken.events, last)
                    if news is None:
                        news = await anyio.to_thread.run_sync(_news, sessions, tick, last)
                    if all(event.kind in NEWS_ONLY for event in news):
                        waited = time.monotonic() - waited_from
                        tick = replace(tick, events=news, due_s=_sooner(tick.due_s, waited))
                        continue
                beaten = time.monotonic() if beat else beaten
                tick = await anyio.to_thread.run_sync(_tick, sessions, token, last, res, beat)
    finally:
        # A closed tab cancels the stream: the note of it must still be written.
        with anyio.CancelScope(shield=True):
            await anyio.to_thread.run_sync(_closed, sessions, tick)


def _event(event: Announced) -> dict[str, Any]:
    return {"seq": event.seq, "kind": event.kind, "round": event.round}


CLOSED_NOTE = {"seq": None, "kind": "closed", "round": None}
"""A closed study's note: no sequence number, not an event of the game's log."""


def _sse(one: _Pass) -> str:
    """A pass as server-sent events, in one write (each write is a send through the
    middleware and a system call), with the heartbeat's comment while the stream goes on."""
    chunk = [f"id: {e.seq}\nevent: game\ndata: {json.dumps(_event(e))}\n\n" for e in one.events]
    if one.closed:
        chunk.append(f"event: game\ndata: {json.dumps(CLOSED_NOTE)}\n\n")
    return "".join(chunk) + ("" if one.last else ": beat\n\n")


@router.get("/p/{token}/events", response_class=StreamingResponse)
async def events(
    token: str,
    request: Request,
    after: int | None = Query(default=None, ge=0, le=LAST_SEQ),
) -> Response:
    """Server-sent events of this participant's lobby and game (see the module docstring)."""
    sessions = request.app.state.sessions
    res = request.app.state.resources
    start = _resume_from(request, after)
    first = await anyio.to_thread.run_sync(_tick, sessions, token, start, res)  # 404: a bad link
    if first.nothing_more:
        # Nothing more will come (a finished run, a closed study): 204 tells EventSource to
        # stop reconnecting, where an ended stream would be opened again every second.
        return Response(status_code=204)

    async def stream() -> AsyncIterator[str]:
        yield "retry: 1000\n\n"
        async with contextlib.aclosing(_passes(sessions, token, res, first, start)) as passes:
            async for one in passes:
                yield _sse(one)

    headers = {"Cache-Control": "no-store", "X-Accel-Buffering": "no"}
    return StreamingResponse(stream(), media_type="text/event-stream", headers=headers)


@router.websocket("/p/{token}/events")
async def live_socket(websocket: WebSocket, token: str) -> None:
    """The page's live link as a WebSocket (static/study.js prefers it): the same passes as
    the event stream, each one frame ``{"events": [...]}``, and the pages the page asks
    for: ``{"ask": N, "path": "/p/TOKEN/...", "form": {...} | null}`` (a page by its address,
    or an answer posted there) is answered ``{"answer": N, "status": S, "html": "..."}``,
    by the route's own function without the HTTP path around it, or ``{"answer": N,
    "status": null}``: ask over HTTP (another page, a redirect, an error: HTTP has the
    pages for them). A socket from another site's page is refused (code 1008)."""
    if cross_site(websocket.headers):  # a page of another site cannot follow (or play) a run
        await websocket.close(code=POLICY, reason="cross-site socket refused")
        return
    after = websocket.query_params.get("after", "0")
    if not after.isdigit() or int(after) > LAST_SEQ:
        await websocket.close(code=POLICY, reason="after is the number of the last event received")
        return
    sessions = websocket.app.state.sessions
    res = websocket.app.state.resources
    try:
        first = await anyio.to_thread.run_sync(_tick, sessions, token, int(after), res)
    except NotFound as exc:
        await websocket.close(code=POLICY, reason=str(exc))
        return
    await websocket.accept()
    if first.nothing_more:
        await websocket.close(code=FINISHED, reason=FOLLOWS_NOTHING)  # the page stops there
        return
    sending = anyio.Lock()  # the passes and the answers share the socket

    async def send(frame: dict[str, Any]) -> None:
        async with sending:
            if websocket.application_state == WebSocketState.CONNECTED:  # not after a close
                await websocket.send_text(json.dumps(frame))

    async def follow() -> None:
        passes = _passes(sessions, token, res, first, int(after))
        async with contextlib.aclosing(passes):
            async for one in passes:
                if one.events or one.closed:
                    shown = [_event(e) for e in one.events] + ([CLOSED_NOTE] if one.closed else [])
                    await send({"events": shown})
        async with sending:
            await websocket.close(code=FINISHED, reason="nothing more to follow")

    try:
        async with anyio.create_task_group() as group:
            group.start_soon(follow)
            await _answer_asks(websocket, token, send)  # until the page goes
            group.cancel_scope.cancel()
    except* (WebSocketDisconnect, OSError):
        pass  # the page went while a frame was on its way


POLICY = 1008
FINISHED = 1000
"""A socket's closing codes: refused (the page does not come back), and done (nothing more
to follow: the page stops there too)."""


async def _answer_asks(
    websocket: WebSocket, token: str, send: Callable[[dict[str, Any]], Awaitable[None]]
) -> None:
    """Answer the page's asks, one at a time, until it goes."""
    while True:
        frame = await websocket.receive()
        if frame["type"] == "websocket.disconnect":
            return
        ask = _ask_of(frame.get("text"))
        if ask is None:
            await websocket.close(code=UNSUPPORTED, reason=ASK_FORM)
            return
        number, path, form = ask
        shown = await anyio.to_thread.run_sync(_page_of, websocket, token, path, form)
        await send({"answer": number, **shown})


UNSUPPORTED = 1003
ASK_FORM = 'an ask is {"ask": N, "path": "/p/TOKEN/...", "form": {name: text} or null}'


def _ask_of(text: str | None) -> tuple[int, str, dict[str, str] | None] | None:
    """(number, path, form) of an ask; None for a frame that is not one."""
    try:
        ask = json.loads(text) if text is not None else None
    except ValueError:
        return None
    if not isinstance(ask, dict) or not isinstance(ask.get("path"), str):
        return None
    number, form = ask.get("ask"), ask.get("form")
    if not isinstance(number, int) or not (form is None or isinstance(form, dict)):
        return None
    if form is not None and not all(isinstance(v, str) for v in form.values()):
        return None
    return number, ask["path"], form


OVER_HTTP: dict[str, Any] = {"status": None}


def _page_of(
    websocket: WebSocket, token: str, path: str, form: dict[str, str] | None
) -> dict[str, Any]:
    """In a worker thread: the page a socket's ask names, as app.routes.participant makes
    it, in its own session (ended as app.deps.get_session ends a request's)."""
    request = _page_request(websocket, "GET" if form is None else "POST", path)
    try:
        with websocket.app.state.sessions() as session:
            page = participant.page_at(request, session, token, path, form)
            if form is None:
                db.end_reads(session)
    except ANSWERED_ERRORS:
        return OVER_HTTP  # a user's mistake, the database away: HTTP has the page for it
    except Exception:  # a bug: logged here, and answered 500 over HTTP too
        log.exception("a page asked for over a live socket failed; the page asks over HTTP")
        return OVER_HTTP
    if page is None or not (200 <= page.status_code < 300 or page.status_code in SHOWN):
        return OVER_HTTP
    return {"status": page.status_code, "html": bytes(page.body).decode()}


SHOWN = (409, 422)
"""Statuses of pages shown as answers: a refused answer's page, a closed study's."""


def _page_request(websocket: WebSocket, method: str, path: str) -> Request:
    """The request the page would have made (the socket's own, as HTTP): templates build
    their addresses from it."""
    scheme = "https" if websocket.url.scheme == "wss" else "http"
    headers = [*websocket.scope["headers"], (INLINE.encode(), b"inline")]
    scope = {
        **websocket.scope,
        "type": "http",
        "method": method,
        "scheme": scheme,
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "headers": headers,
    }
    return Request(scope)


PRESENCE_REFRESH_S = 5
"""How often the presence frame of a page without JavaScript looks again."""


@router.get("/p/{token}/presence")
def presence(token: str, request: Request, session: SessionDep) -> Response:
    """For a page without JavaScript that asks for an answer (it cannot refresh: typing
    would be lost): a small frame that refreshes itself, says whether the partner is here,
    counts as the participant's sign of life, and offers the way on once the game changed
    (the partner left and the policy applied)."""
    run = runs.by_token(session, token)
    kept = pairs.keep_going(session, run, request.app.state.resources, note_life=False)
    if kept.changed:
        run = runs.by_token(session, token)
    here = None  # None: the game changed, the page should move on
    seats = kept.seats
    playing = seats is not None and seats.pair_state == "playing" and run.state == "task"
    if seats is not None and playing and run.study.status != "closed":
        pairs.touch(session, run, seats=seats)
        here = not seats.partner_away
    context = {"p": run, "here": here, "refresh_s": PRESENCE_REFRESH_S}
    return request.app.state.templates.TemplateResponse(
        request=request,
        name="game_presence.html",
        context=context,
        headers={"Cache-Control": "no-store"},
    )
