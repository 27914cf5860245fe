"""Participants of games between people, played over HTTP against real servers
(``live_server.LiveServer``): a player is one browser without JavaScript (its own httpx
client, so its own cookies and connection), an event stream is read as EventSource reads
it, in a thread, each event stamped with its arrival time."""

from __future__ import annotations

import contextlib
import json
import queue
import re
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import httpx
from websockets.sync.client import connect as ws_connect

TRIAL_FORM = re.compile(r'action="(/p/[^"]+/trial/[^"]+)"')
CHOICE = re.compile(r'name="choice" value="([^"]+)"')
MESSAGE = "a photo of a small thing"


class Player:
    """One participant's browser; ``base`` is the server it talks to (changeable: a player
    whose worker or host died goes on on another)."""

    def __init__(self, base: str, slug: str, worker: str) -> None:
        self.base = base
        # Idle connections go before the server's keep-alive timeout (5 s, httpx's own
        # default expiry too), else a request can leave on one the server is closing.
        self.http = httpx.Client(timeout=30, limits=httpx.Limits(keepalive_expiry=2.0))
        entered = self.http.get(f"{base}/s/{slug}", params={"participant": worker})
        assert entered.status_code == 303, entered.text
        self.page = entered.headers["location"]
        self.token = self.page.rsplit("/", 1)[1]

    def start(self) -> None:
        self.post(f"{self.page}/consent", data={"agree": "yes"})
        self.post(f"{self.page}/start")

    def get(self, path: str) -> httpx.Response:
        return self.http.get(f"{self.base}{path}")

    def post(self, path: str, **kwargs: Any) -> httpx.Response:
        return self.http.post(f"{self.base}{path}", follow_redirects=False, **kwargs)

    def html(self) -> str:
        return self.get(self.page).text

    def events_url(self, after: int | None = None) -> str:
        query = "" if after is None else f"?after={after}"
        return f"{self.base}{self.page}/events{query}"

    def close(self) -> None:
        self.http.close()


def speaker_first(a: Player, b: Player) -> tuple[Player, Player]:
    """(the speaker of the current round, the listener)."""
    return (a, b) if "Tell your partner" in a.html() else (b, a)


def send_message(speaker: Player) -> httpx.Response:
    action = TRIAL_FORM.search(speaker.html())
    assert action, "the speaker's page has no form"
    return speaker.post(action.group(1), data={"message": MESSAGE})


def pick_first(listener: Player) -> httpx.Response:
    html = listener.html()
    action, keys = TRIAL_FORM.search(html), CHOICE.findall(html)
    assert action and keys, "the listener's page has no pictures to pick"
    return listener.post(action.group(1), data={"choice": keys[0]})


@dataclass
class Event:
    seq: int | None  # None: a note outside the game's log (the study closed)
    kind: str
    round: int | None
    at: float  # time.monotonic() of its arrival


@dataclass
class Stream:
    """``GET /p/TOKEN/events`` read in a thread; ``next()`` returns its events in order."""

    url: str
    headers: dict[str, str] = field(default_factory=dict)
    status: int = 0
    ended: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self) -> None:
        self._events: queue.Queue[Event] = queue.Queue()
        self._client = httpx.Client(timeout=httpx.Timeout(10, read=60))
        opened = threading.Event()
        self._thread = threading.Thread(target=self._read, args=(opened,), daemon=True)
        self._thread.start()
        assert opened.wait(30), f"{self.url} did not answer"

    def _read(self, opened: threading.Event) -> None:
        try:
            with self._client.stream("GET", self.url, headers=self.headers) as response:
                self.status = response.status_code
                self._socket = response.extensions["network_stream"].get_extra_info("socket")
                self.body = "" if response.status_code == 200 else response.read().decode()
                opened.set()
                block: dict[str, str] = {}
                for line in response.iter_lines():
                    if line:
                        name, _, value = line.partition(":")
                        block[name] = value.strip()
                    elif "data" in block:
                        data = json.loads(block["data"])
                        assert block.get("id") == (
                            None if data["seq"] is None else str(data["seq"])
                        )
                        event = Event(data["seq"], data["kind"], data["round"], time.monotonic())
                        self._events.put(event)
                        block = {}
                    else:
                        block = {}
        except (httpx.HTTPError, RuntimeError):  # closed by close(), or the server died
            pass
        finally:
            opened.set()
            self.ended.set()

    def next(self, timeout: float = 15.0) -> Event:
        try:
            return self._events.get(timeout=timeout)
        except queue.Empty:
            raise AssertionError(f"no event on {self.url} within {timeout} s") from None

    def until(self, kind: str, timeout: float = 15.0, round: int | None = None) -> list[Event]:
        """Every event up to and including the next ``kind`` (of ``round``, if given)."""
        deadline = time.monotonic() + timeout
        seen: list[Event] = []
        while not seen or seen[-1].kind != kind or round not in (None, seen[-1].round):
            seen.append(self.next(max(0.01, deadline - time.monotonic())))
        return seen

    def pending(self) -> list[Event]:
        found = []
        while not self._events.empty():
            found.append(self._events.get())
        return found

    def close(self) -> None:
        """Close the connection, as a closed tab does (a shutdown: it also wakes the reader)."""
        with contextlib.suppress(OSError, AttributeError):
            self._socket.shutdown(socket.SHUT_RDWR)
        self._client.close()
        self._thread.join(timeout=10)


class Socket:
    """A page's live socket (``ws://…/p/TOKEN/events``), as static/study.js uses it: its
    events, and the pages asked for over it."""

    def __init__(self, player: Player, after: int = 0) -> None:
        url = f"{player.base.replace('http', 'ws', 1)}{player.page}/events?after={after}"
        self._open = contextlib.ExitStack()
        self.ws = self._open.enter_context(ws_connect(url, compression=None, open_timeout=30))
        self.events: list[dict[str, Any]] = []
        self.asks = 0

    def _frame(self, timeout: float) -> dict[str, Any]:
        frame: dict[str, Any] = json.loads(self.ws.recv(timeout=timeout))
        self.events += frame.get("events", [])
        return frame

    def until(self, kind: str, round: int | None = None, timeout: float = 15.0) -> dict:
        """The next event ``kind`` (of ``round``, if given), from those received or to come."""
        deadline = time.monotonic() + timeout
        while True:
            for i, event in enumerate(self.events):
                if event["kind"] == kind and round in (None, event["round"]):
                    del self.events[: i + 1]
                    return event
            self._frame(max(0.01, deadline - time.monotonic()))

    def ask(self, path: str, form: dict[str, str] | None = None) -> dict[str, Any]:
        """The answer to an ask for the page at ``path`` (``form``: an answer posted)."""
        self.asks += 1
        self.ws.send(json.dumps({"ask": self.asks, "path": path, "form": form}))
        while "answer" not in (frame := self._frame(30)):
            pass
        assert frame["answer"] == self.asks, frame
        return frame

    def close(self) -> None:
        self._open.close()
