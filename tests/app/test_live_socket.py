"""A live page's WebSocket (app.routes.live.live_socket), as static/study.js uses it: the
stream's events, and the pages the page asks for (its own, a round's feedback, an answer
posted) made by the routes' own functions, the same as over HTTP; whatever it does not
serve there it answers "over HTTP". A socket of another site's page, a bad resume point, a
frame that is not an ask: refused with a code and a reason."""

from __future__ import annotations

import re
import time
from collections.abc import Iterable
from typing import Any

import pytest
from fastapi.testclient import TestClient
from game_fixtures import (  # noqa: F401 - game_client (client) and game_models are fixtures
    LISTENS_AND_SPEAKS,
    game_client,
    game_models,
)
from sqlalchemy import select
from starlette.testclient import WebSocketTestSession
from starlette.websockets import WebSocketDisconnect
from study_helpers import CHOICE, TRIAL_FORM
from test_game_study import create_game, describe, trial_of
from test_paired_games import ADMIN, arrive, other_browser, people_study

from app.models import GameEvent, Participant, Round
from app.routes import live
from app.routes.live import FINISHED, POLICY, UNSUPPORTED
from app.routes.participant import CHOICE_MAX_CHARS
from app.services.game.live import announcer

HEADING = re.compile(r'id="question"[^>]*>([^<]+)<')
GO = re.compile(r'data-go="([^"]+)"')
NEXT = re.compile(r'href="(/p/[^"]+)" autofocus>(Next round|Finish)<')


def socket(client: TestClient, page: str, after: int = 0, **headers: str) -> Any:
    return client.websocket_connect(f"{page}/events?after={after}", headers=headers)


def events_until(ws: WebSocketTestSession, kind: str) -> list[dict[str, Any]]:
    """Every event the socket sends up to and including the next ``kind``."""
    seen: list[dict[str, Any]] = []
    while not any(e["kind"] == kind for e in seen):
        frame = ws.receive_json()
        assert "events" in frame, frame
        seen += frame["events"]
    return seen


def ask(
    ws: WebSocketTestSession, number: int, path: str, form: dict[str, str] | None = None
) -> dict[str, Any]:
    """The answer to one ask (the events the socket sends meanwhile are set aside)."""
    ws.send_json({"ask": number, "path": path, "form": form})
    while True:
        frame = ws.receive_json()
        if "answer" in frame:
            assert frame["answer"] == number
            return frame


def test_a_pair_plays_a_round_over_their_sockets_as_over_http(client: TestClient) -> None:
    study = people_study(client)
    b = other_browser(client)
    page_a, page_b = arrive(client, study["slug"], "A"), arrive(b, study["slug"], "B")
    with socket(client, page_a) as ws_a, socket(b, page_b) as ws_b:
        events_until(ws_b, "paired")
        first_a, first_b = ask(ws_a, 1, page_a), ask(ws_b, 1, page_b)
        assert first_a["status"] == first_b["status"] == 200
        (s_ws, s_html, s_client), (l_ws, l_page) = (
            ((ws_a, first_a["html"], client), (ws_b, page_b))
            if "Tell your partner" in first_a["html"]
            else ((ws_b, first_b["html"], b), (ws_a, page_a))
        )
        action = TRIAL_FORM.search(s_html)
        assert action
        # A refused message shows the round again with the sentence (422), as over HTTP.
        refused = ask(s_ws, 2, action.group(1), {"message": "  "})
        assert refused["status"] == 422 and "Tell your partner" in refused["html"]
        text = describe(trial_of(s_client, s_html))
        waiting = ask(s_ws, 3, action.group(1), {"message": text})
        assert waiting["status"] == 200
        assert HEADING.findall(waiting["html"]) == ["Message sent"]
        go = GO.search(waiting["html"])
        assert go
        events_until(l_ws, "message")  # the listener is told at once ...
        shown = ask(l_ws, 2, l_page)  # ... and its page shows the message
        assert text in shown["html"]
        events_until(s_ws, "read")  # the speaker is told the partner reads
        keys, pick = CHOICE.findall(shown["html"]), TRIAL_FORM.search(shown["html"])
        assert keys and pick
        # A form field longer than the form route takes: that answer is for HTTP to refuse.
        too_long = "x" * (CHOICE_MAX_CHARS + 1)
        assert ask(l_ws, 3, pick.group(1), {"choice": too_long})["status"] is None
        feedback = ask(l_ws, 4, pick.group(1), {"choice": keys[0], "other": "ignored"})
        assert feedback["status"] == 200 and "Your score" in feedback["html"]
        events_until(s_ws, "pick")
        spoken = ask(s_ws, 4, go.group(1))
        assert "Your partner picked" in spoken["html"]
        # The answer again changes nothing: the same feedback.
        again = ask(l_ws, 5, pick.group(1), {"choice": keys[-1]})
        assert again["status"] == 200 and "Your score" in again["html"]
        following = NEXT.search(spoken["html"])
        assert following
        assert "Round 2 of 4" in ask(s_ws, 5, following.group(1))["html"]
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        rounds = session.scalars(select(Round)).all()
        kinds = session.scalars(select(GameEvent.kind).order_by(GameEvent.id)).all()
    assert len(rounds) == 2 and {r.partner_source for r in rounds} == {"human"}
    assert [k for k in kinds if k in ("message", "read", "pick")] == ["message", "read", "pick"]


def test_what_the_socket_does_not_serve_it_answers_over_http(client: TestClient) -> None:
    study = people_study(client)
    page = arrive(client, study["slug"], "A")
    other = arrive(other_browser(client), study["slug"], "B")
    with socket(client, page) as ws:
        assert ask(ws, 1, page)["status"] == 200
        for number, path in enumerate(
            [other, f"{page}/img/nothing.png", f"{page}/start", "/admin", f"{page}/"], start=2
        ):
            form = {} if path.endswith("/start") else None
            assert ask(ws, number, path, form) == {"answer": number, "status": None}, path
        # A round's feedback not played yet: a redirect over HTTP, so HTTP answers it.
        assert ask(ws, 9, f"{page}/feedback/no-such-round")["status"] is None


def test_refusals_close_with_a_code_and_a_reason(client: TestClient) -> None:
    study = people_study(client)
    page = arrive(client, study["slug"], "A")
    for url, headers in [
        (f"{page}/events", {"origin": "https://elsewhere.example"}),
        (f"{page}/events", {"sec-fetch-site": "cross-site"}),
        (f"{page}/events?after=-1", {}),
        ("/p/no-such-token/events", {}),
    ]:
        with (
            pytest.raises(WebSocketDisconnect) as refused,
            client.websocket_connect(url, headers=headers),
        ):
            pass
        assert refused.value.code == POLICY and refused.value.reason, url
    with socket(client, page, origin="http://testserver") as ws:  # its own site's page
        ws.send_text("not an ask")
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
        assert closed.value.code == UNSUPPORTED and "ask" in closed.value.reason


def test_a_page_with_nothing_to_follow_is_told_so_at_once(client: TestClient) -> None:
    study = create_game(client, ADMIN, conditions=[{"name": "agent", "team": LISTENS_AND_SPEAKS}])
    page = arrive(client, study["slug"], "A")
    with socket(client, page) as ws, pytest.raises(WebSocketDisconnect) as closed:
        ws.receive_json()
    assert closed.value.code == FINISHED


def test_a_round_s_moves_reach_the_partner_without_a_read_of_the_log(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each move's announcement carries its event and the pair's event before it: a stream
    that sent that one sends the move as it comes, with no read of the event log (each
    stream's one read when it begins aside), and the events arrive in order, once each."""
    study = people_study(client)
    b = other_browser(client)
    page_a, page_b = arrive(client, study["slug"], "A"), arrive(b, study["slug"], "B")
    reads: list[int] = []
    real = live._news

    def counted(sessions: Any, tick: Any, after: int) -> Any:
        reads.append(after)
        return real(sessions, tick, after)

    monkeypatch.setattr(live, "_news", counted)
    with socket(client, page_a) as ws_a, socket(b, page_b) as ws_b:
        events_until(ws_a, "paired")
        events_until(ws_b, "paired")
        deadline = time.monotonic() + 10
        while len(reads) < 2 and time.monotonic() < deadline:  # each stream's first read
            time.sleep(0.01)
        assert len(reads) == 2
        reads.clear()
        first_a, first_b = ask(ws_a, 1, page_a), ask(ws_b, 1, page_b)
        a_speaks = "Tell your partner" in first_a["html"]
        (s_ws, s_html, s_client), (l_ws, l_page) = (
            ((ws_a, first_a["html"], client), (ws_b, page_b))
            if a_speaks
            else ((ws_b, first_b["html"], b), (ws_a, page_a))
        )
        action = TRIAL_FORM.search(s_html)
        assert action
        waiting = ask(s_ws, 2, action.group(1), {"message": describe(trial_of(s_client, s_html))})
        go = GO.search(waiting["html"])
        assert go
        heard = events_until(l_ws, "message")
        shown = ask(l_ws, 2, l_page)
        read = events_until(s_ws, "read")
        pick, keys = TRIAL_FORM.search(shown["html"]), CHOICE.findall(shown["html"])
        assert pick and keys
        ask(l_ws, 3, pick.group(1), {"choice": keys[0]})
        picked = events_until(s_ws, "pick")
        assert "Your partner picked" in ask(s_ws, 3, go.group(1))["html"]
    assert reads == []
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        logged = session.scalars(select(GameEvent).order_by(GameEvent.id)).all()
    seqs = {e.kind: e.id for e in logged if e.kind in ("message", "read", "pick")}
    assert [e["seq"] for e in heard] == [seqs["message"]]
    # The speaker's stream sends its own message (kept quietly) before the read it follows.
    assert [(e["kind"], e["seq"]) for e in read + picked] == [
        ("message", seqs["message"]),
        ("read", seqs["read"]),
        ("pick", seqs["pick"]),
    ]


def test_a_closed_link_wakes_the_partners(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A page's link that closes (a closed tab) wakes the partner's to look at everything
    again: it then looks when the lapse falls due (pairs.next_due_s), not at its next
    heartbeat."""
    study = people_study(client)
    b = other_browser(client)
    page_a, page_b = arrive(client, study["slug"], "A"), arrive(b, study["slug"], "B")
    with socket(b, page_b) as ws:
        events_until(ws, "paired")
    woken: list[tuple[list[int], bool]] = []
    real = announcer.announce

    def record(ids: Iterable[int], look: bool = False) -> None:
        woken.append((list(ids), look))
        real(*woken[-1])

    monkeypatch.setattr(announcer, "announce", record)  # the real one, recorded
    with socket(client, page_a):
        pass  # the tab closes
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        ids = {p.token: p.id for p in session.scalars(select(Participant))}
    # To look at everything again (what changed is not an event of the log).
    assert woken == [([ids[page_b.rsplit("/", 1)[1]]], True)]
