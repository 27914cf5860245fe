"""The live side of games between people: each waiting or playing page's event stream.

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

import json
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, replace

import anyio
import anyio.to_thread
from fastapi import APIRouter, Query, Request
from fastapi.responses import Response, StreamingResponse
from sqlalchemy.orm import Session, sessionmaker

from app import db
from app.deps import SessionDep
from app.services.assets.resources import Resources
from app.services.errors import Invalid
from app.services.game import pairs
from app.services.game.live import announcer
from app.services.participation import runs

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


NEWS_ONLY = ("message", "read", "pick", "away", "back")
"""Events after which an announcement's wake-up only reads what is new: they change nothing
the stream must look at again (its participant's state, pair or deadlines). A pick of the
last round ends the game, but the page follows it and closes the stream itself."""


@dataclass
class _Tick:
    participant_id: int
    pair_id: int | None
    state: str
    events: list[pairs.Announced]
    due_s: float | None
    """When to look again at the latest, because something falls due (pairs.next_due_s)."""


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


def _news(sessions: sessionmaker[Session], tick: _Tick, after: int) -> list[pairs.Announced]:
    """An announcement's wake-up: only the new events (one query, where a whole tick also
    checks presence, the partner and the deadlines)."""
    with sessions() as session:
        db.outside_a_transaction(session)
        return pairs.events_after(session, tick.participant_id, tick.pair_id, after)


def _sooner(due_s: float | None, waited_s: float) -> float | None:
    """A deadline ``waited_s`` nearer."""
    return None if due_s is None else max(0.0, due_s - waited_s)


def _closed(sessions: sessionmaker[Session], participant_id: int) -> None:
    with sessions() as session:
        pairs.closed(session, participant_id)


def _resume_from(request: Request, after: int | None) -> int:
    header = request.headers.get("last-event-id", "").strip()
    if header:
        if not header.isdigit():
            raise Invalid("Last-Event-ID is the number of the last event received")
        return int(header)
    return after or 0


@router.get("/p/{token}/events", response_class=StreamingResponse)
async def events(
    token: str,
    request: Request,
    after: int | None = Query(default=None, ge=0, le=2**62),
) -> Response:
    """Server-sent events of this participant's lobby and game (see the module docstring)."""
    sessions = request.app.state.sessions
    res = request.app.state.resources
    start = _resume_from(request, after)
    first = await anyio.to_thread.run_sync(_tick, sessions, token, start, res)  # 404: a bad link
    if first.state not in LIVE_STATES and not first.events:
        # Nothing more will come (a finished run, a closed study): 204 tells EventSource to
        # stop reconnecting, where an ended stream would be opened again every second.
        return Response(status_code=204)

    async def stream() -> AsyncIterator[str]:
        tick, last, beaten = first, start, time.monotonic()
        try:
            yield "retry: 1000\n\n"
            while True:
                # What a pass has to send goes out in one write: each is a send through
                # the middleware and a system call.
                chunk = []
                for event in tick.events:
                    last = event.seq
                    data = json.dumps({"seq": event.seq, "kind": event.kind, "round": event.round})
                    chunk.append(f"id: {event.seq}\nevent: game\ndata: {data}\n\n")
                if tick.state == CLOSED:  # no id: not an event of the game's log
                    data = json.dumps({"seq": None, "kind": "closed", "round": None})
                    chunk.append(f"event: game\ndata: {data}\n\n")
                if tick.state not in LIVE_STATES:
                    if chunk:
                        yield "".join(chunk)
                    return  # finished: the page follows its last event and needs no more
                yield "".join(chunk) + ": beat\n\n"
                wait_s = min(announcer.wait_s, HEARTBEAT_S)
                if tick.due_s is not None:  # a little after it, so that it is due
                    wait_s = min(wait_s, tick.due_s + DUE_MARGIN_S)
                waited_from = time.monotonic()
                woken = await announcer.wait(tick.participant_id, wait_s)
                beat = time.monotonic() - beaten >= HEARTBEAT_S
                if woken and not beat:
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
                await anyio.to_thread.run_sync(_closed, sessions, first.participant_id)

    headers = {"Cache-Control": "no-store", "X-Accel-Buffering": "no"}
    return StreamingResponse(stream(), media_type="text/event-stream", headers=headers)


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
