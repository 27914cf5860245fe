"""Games between people under load: issue 31's three targets against real servers.

It starts ``protocomm serve --workers W`` and a second ``protocomm serve`` on another port
(loopback), both on one fresh PostgreSQL database and one Redis (``PROTOCOMM_REDIS_URL``),
and plays ``partner: human`` game studies with simulated people (asyncio; httpx for
entering, one cookie jar per person). ``--transport socket`` (the default, as pages with
JavaScript do): each person's live link is the page's WebSocket, over which it also asks
for the play phase's pages and posts its moves. ``--transport sse`` (as where no socket
opens): the event stream, read as a browser's EventSource does, and the pages and moves
over HTTP on the lean client of bench/http1.py, whose CPU per request is a fraction of
httpx's. People are spread over the two servers by ``--spread``, so most pairs span them.

1. **Lone pair**: one pair plays ``--rounds`` rounds alone: the round duration to compare.
2. **Arrival burst, then play**: ``--participants`` people (plus ``--odd`` more, who find
   nobody) arrive within ``--arrive-s`` seconds; each enters, consents, starts and opens
   its live link in the lobby. From the database: people paired twice, pairs without
   two players, the longest time two or more live people of the group waited at once
   (target <= 1 s), and the longest wait (everyone paired or released by ``max_wait_s`` +
   5 s). Then the pairs play their ``--rounds`` rounds at once, with the requests the
   pages' script makes (``play_pair``), each player pausing 0.5-1.5 s (uniform) before
   each action: from the moment a message or pick is posted to the moment the partner's
   live link delivers it (targets p95 < 150 ms, p99 < 500 ms);
   round duration against the lone pair's, with the pauses (the same distribution, not the
   same draws) taken out: ``(mean pause + overhead under load) / (mean pause + lone
   overhead)``; the event log and the rounds against what was acknowledged.
3. **Dropouts** (``grace_s`` = ``--grace``): in ``--dropouts`` pairs a player closes its
   live link and stops; the time until the partner's link says ``away`` (target <= grace_s
   + 2 s) and then ``gone``. In as many pairs a player closes its link, stays away past
   the lapse (the partner sees ``away``) and comes back within the grace period: the time
   from reopening until its page and stream show the current state (target <= 2 s).

    .venv/bin/python bench/paired_games.py [--participants 200] [--odd 1] [--rounds 20] \\
        [--workers 2] [--arrive-s 10] [--max-wait 15] [--grace 10] [--dropouts 5] \\
        [--spread workers|hosts] [--transport socket|sse]

Pictures are not what this measures: unless ``PROTOCOMM_DATA_DIR`` holds CIFAR-10, a tiny
synthetic image set (10 pictures per class) and its features are written to a temporary
folder. The client shares the machine's cores with the servers; the load average is
printed with every phase.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import re
import shutil
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import WebSocketException

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "app"))
sys.path.insert(0, str(REPO))

from live_server import LiveServer, server_env  # noqa: E402

from agents import data, registry  # noqa: E402
from app.models import GameEvent, Pair, Participant, Round  # noqa: E402
from bench.http1 import Connection, Reply  # noqa: E402
from bench.serve_load import (  # noqa: E402
    CHOICE,
    TOKEN,
    TRIAL_FORM,
    drop_database,
    make_database,
    percentiles,
)

REDIS_URL = "redis://127.0.0.1:6379/0"
PAUSE = (0.5, 1.5)
"""Seconds a player pauses before each action (uniform)."""


# --- one simulated person ------------------------------------------------------------------------


@dataclass
class Person:
    """A simulated person: one cookie jar, one page, one live link (``transport``: the
    page's WebSocket, over which it also asks for its pages, or its event stream)."""

    name: str
    client: httpx.AsyncClient
    transport: str = "socket"
    page: str = ""
    seen: dict[tuple[str, int | None], float] = field(default_factory=dict)
    """(kind, round) -> when the stream delivered it (perf_counter)."""
    last_seq: int = 0
    changed: asyncio.Event = field(default_factory=asyncio.Event)
    stream: asyncio.Task[None] | None = None
    stream_opened: float = 0.0
    failures: int = 0
    lean: Connection | None = None
    cookie: str = ""
    socket: ClientConnection | None = None
    asks: int = 0
    over_http: int = 0
    """Asks the socket answered "over HTTP" (or not at all), made over HTTP then."""
    answers: dict[int, asyncio.Future[dict[str, Any]]] = field(default_factory=dict)

    async def fetch(
        self, method: str, path: str, data: dict[str, str] | None = None, inline: bool = False
    ) -> Reply:
        """A page of the play phase, as static/study.js asks for it: over the live socket
        where one is open (an answer that says "over HTTP" goes there), else over HTTP."""
        if self.socket is not None and path.startswith(self.page):
            answer = await self._ask(path, data if method == "POST" else None)
            if answer.get("status") is not None:
                return Reply(answer["status"], {}, answer["html"].encode())
            self.over_http += 1
        return await self._http(method, path, data, inline)

    async def _ask(self, path: str, form: dict[str, str] | None) -> dict[str, Any]:
        assert self.socket is not None
        self.asks += 1
        answer = self.answers[self.asks] = asyncio.get_running_loop().create_future()
        try:
            await self.socket.send(json.dumps({"ask": self.asks, "path": path, "form": form}))
            return await asyncio.wait_for(answer, 30)
        except (TimeoutError, WebSocketException):
            return {"status": None}
        finally:
            self.answers.pop(self.asks, None)

    async def _http(
        self, method: str, path: str, data: dict[str, str] | None, inline: bool
    ) -> Reply:
        """A request of the play phase on the lean client (bench/http1.py), with the cookies
        the person got on entering: httpx's own CPU per request would be taken from the
        servers this measures. A connection the server closed while idle is opened again
        (a repeated move changes nothing on the server)."""
        if self.lean is None:
            url = self.client.base_url
            assert url.host and url.port
            self.lean = Connection(url.host, url.port)
            self.cookie = "; ".join(f"{c.name}={c.value}" for c in self.client.cookies.jar)
        headers = {"cookie": self.cookie} | (INLINE if inline else {})
        try:
            return await self.lean.request(method, path, data=data, headers=headers)
        except (OSError, asyncio.IncompleteReadError):  # the request forgot the connection
            return await self.lean.request(method, path, data=data, headers=headers)

    async def arrive(self, slug: str) -> str:
        """Entry, consent, start: the lobby page's HTML."""
        entry = await self.client.get(f"/s/{slug}", params={"workerId": self.name})
        assert entry.status_code == 303, entry.text
        self.page = entry.headers["location"]
        await self.client.post(f"{self.page}/consent", data={"agree": "yes"})
        started = await self.client.post(f"{self.page}/start")
        return started.text

    def open_stream(self) -> None:
        follow = self._follow_socket if self.transport == "socket" else self._follow
        self.stream = asyncio.create_task(follow())

    async def close_stream(self) -> None:
        if self.stream is not None:
            self.stream.cancel()
            with contextlib.suppress(asyncio.CancelledError, httpx.HTTPError):  # a closed tab
                await self.stream
            self.stream = None

    async def _follow(self) -> None:
        """Read the event stream, reconnecting from the last id as EventSource does,
        until the stream ends on its own (the run is over)."""
        while True:
            try:
                url = f"{self.page}/events"
                async with self.client.stream("GET", url, params={"after": self.last_seq}) as r:
                    self.stream_opened = time.perf_counter()
                    seq, kind, rnd = 0, "", None
                    async for line in r.aiter_lines():
                        if line.startswith("id: "):
                            seq = int(line[4:])
                        elif line.startswith("data: "):
                            body = json.loads(line[6:])
                            kind, rnd = body["kind"], body["round"]
                        elif line == "" and kind:
                            self.seen.setdefault((kind, rnd), time.perf_counter())
                            self.last_seq, kind = seq, ""
                            self.changed.set()
                    return  # the server ended it: finished
            except (httpx.HTTPError, OSError):
                self.failures += 1
                await asyncio.sleep(1.0)

    async def _follow_socket(self) -> None:
        """The page's socket: its events, and the answers to its asks; opened again after
        the last event received when it drops, until the server closes it (finished)."""
        cookie = "; ".join(f"{c.name}={c.value}" for c in self.client.cookies.jar)
        base = str(self.client.base_url).replace("http", "ws", 1).rstrip("/")
        while True:
            try:
                url = f"{base}{self.page}/events?after={self.last_seq}"
                headers = {"cookie": cookie}
                async with connect(url, additional_headers=headers, compression=None) as ws:
                    self.socket, self.stream_opened = ws, time.perf_counter()
                    async for text in ws:
                        self._frame(json.loads(text))
                    if ws.close_code == 1000:
                        return  # the server ended it: finished
            except (OSError, WebSocketException):
                self.failures += 1
            finally:
                self.socket = None
                for waiting in self.answers.values():  # asked over HTTP instead
                    if not waiting.done():
                        waiting.set_result({"status": None})
            await asyncio.sleep(1.0)

    def _frame(self, frame: dict[str, Any]) -> None:
        if "answer" in frame:
            waiting = self.answers.get(frame["answer"])
            if waiting is not None and not waiting.done():
                waiting.set_result(frame)
            return
        for event in frame["events"]:
            self.seen.setdefault((event["kind"], event["round"]), time.perf_counter())
            if event["seq"] is not None:
                self.last_seq = max(self.last_seq, event["seq"])
        self.changed.set()

    async def wait_for(self, kind: str, rnd: int | None, timeout: float) -> float | None:
        """When the stream delivered (kind, round), waiting at most ``timeout`` s."""
        deadline = time.perf_counter() + timeout
        while (kind, rnd) not in self.seen:
            left = deadline - time.perf_counter()
            if left <= 0:
                return None
            self.changed.clear()
            try:
                await asyncio.wait_for(self.changed.wait(), left)
            except TimeoutError:
                return None
        return self.seen[kind, rnd]


@dataclass
class PlayStats:
    latency: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    """"message" / "pick": post -> the partner's stream (s)."""
    rounds: list[float] = field(default_factory=list)
    """Pair round durations (s): the listener's pick to its next pick."""
    overheads: list[float] = field(default_factory=list)
    """The same minus the round's two pauses."""
    pauses: list[float] = field(default_factory=list)
    acked: dict[tuple[str, int], str] = field(default_factory=dict)
    """(speaker page, round) -> the message the server took."""
    stalls: int = 0
    """Rounds abandoned because an event never came (30 s)."""


INLINE = {"X-Next-Page": "inline"}
"""How static/study.js posts an answer: the response is the next page, not a redirect."""
GO = re.compile(r'data-go="([^"]+)"')


async def play_pair(
    a: Person, b: Person, rounds: int, rng: np.random.Generator, st: PlayStats, stop: int = -1
) -> None:
    """Both players' rounds, with the asks static/study.js makes (one live link per person
    for the whole game; answers posted inline; Next shown in place): the speaker posts the
    message (the answer is its waiting page, on which the listener's reading shows in place)
    and asks for the feedback when the pick comes; the listener asks for its page when the
    message comes and posts the pick (the answer is the feedback); both then ask for the
    next round. ``stop``: return at that round."""
    last_pick: float | None = None
    last_pause = 0.0
    for r in range(rounds):
        if r == stop:
            return
        html_a, html_b = (await a.fetch("GET", a.page)).text, (await b.fetch("GET", b.page)).text
        if "Tell your partner" in html_a:
            (s, s_html), (listener, _) = (a, html_a), (b, html_b)
        elif "Tell your partner" in html_b:
            (s, s_html), (listener, _) = (b, html_b), (a, html_a)
        else:
            st.stalls += 1
            return
        form = TRIAL_FORM.search(s_html)
        assert form, s_html[-500:]
        p1 = float(rng.uniform(*PAUSE))
        await asyncio.sleep(p1)
        text = f"round {r} of {s.name}: the {['red', 'big', 'small'][r % 3]} one"
        sent = time.perf_counter()
        posted = await s.fetch("POST", form.group(1), data={"message": text}, inline=True)
        go = GO.search(posted.text)
        st.acked[s.page, r] = text
        heard = await listener.wait_for("message", r, 30)
        if heard is None or go is None:
            st.stalls += 1
            return
        st.latency["message"].append(heard - sent)
        shown = (await listener.fetch("GET", listener.page)).text
        keys, action = CHOICE.findall(shown), TRIAL_FORM.search(shown)
        if not keys or action is None:
            st.stalls += 1
            return
        p2 = float(rng.uniform(*PAUSE))
        await asyncio.sleep(p2)
        picked = time.perf_counter()
        choice = {"choice": str(rng.choice(keys))}
        await listener.fetch("POST", action.group(1), data=choice, inline=True)
        seen = await s.wait_for("pick", r, 30)
        if seen is None:
            st.stalls += 1
            return
        st.latency["pick"].append(seen - picked)
        await s.fetch("GET", go.group(1))
        if last_pick is not None:
            duration = picked - last_pick
            st.rounds.append(duration)
            st.overheads.append(duration - last_pause - p1)  # pauses: last pick's, message's
        st.pauses.append(p1 + p2)
        last_pick, last_pause = picked, p2


# --- the servers and the study ---------------------------------------------------------------


def synthetic_install(root: Path) -> tuple[Path, Path]:
    """(data_dir, models_dir): 10 pictures per class, their features, the language PCA."""
    from PIL import Image

    tree, data_dir, models = root / "tree", root / "data", root / "models"
    rng = np.random.default_rng(0)
    for split, n in (("train", 4), ("test", 10)):
        for c, cls in enumerate(data.CLASSES):
            folder = tree / split / cls
            folder.mkdir(parents=True)
            for i in range(n):
                pixels = np.full((32, 32, 3), 20 * c, dtype=np.uint8)
                pixels[:4] = rng.integers(0, 255, size=(4, 32, 3), dtype=np.uint8)
                Image.fromarray(pixels).save(folder / f"{i}.png")
    data.import_path(tree, data_dir)
    import torch

    tensors = {}
    for split, n in (("train", 4), ("test", 10)):
        labels = np.repeat(np.arange(10), n)
        tensors[split] = torch.from_numpy(rng.normal(size=(len(labels), 10)).astype(np.float32))
        tensors[f"{split}_labels"] = torch.from_numpy(labels.astype(np.uint8))
    registry.save(
        "features", "cifar10", tensors, {"synthetic": True}, {}, models, pca_sha256="f" * 64
    )
    shutil.copytree(REPO / "models" / "language", models / "language")
    return data_dir, models


def create_study(base: str, name: str, rounds: int, max_wait: int, grace: int) -> str:
    body = {
        "name": name,
        "kind": "game",
        "roles": "alternate",
        "block_rounds": 5,
        "trials_per_participant": rounds,
        "candidates": 2,
        "completion_code": "BENCH",
        "conditions": [{"name": "people", "partner": "human"}],
        "max_wait_s": max_wait,
        "wait_policy": "release",
        "grace_s": grace,
        "dropout_policy": "end",
    }
    headers = {"Authorization": f"Bearer {TOKEN}"}
    created = httpx.post(f"{base}/api/v1/studies", json=body, headers=headers, timeout=30)
    if created.status_code != 201:
        raise SystemExit(f"the server refused the study: {created.text}")
    return str(created.json()["slug"])


class People:
    """Simulated people on the servers in turn, each server as often as its weight (as a
    weighted load balancer spreads them); one cookie jar each."""

    def __init__(
        self, urls: list[str], weights: list[int] | None = None, transport: str = "socket"
    ) -> None:
        # Idle connections are dropped before the server's keep-alive timeout (5 s), else a
        # request can go out on a connection the server is closing (httpx.ReadError).
        limits = httpx.Limits(
            max_connections=None, max_keepalive_connections=None, keepalive_expiry=2.0
        )
        self.transports = [httpx.AsyncHTTPTransport(limits=limits) for _ in urls]
        self.urls = urls
        self.turns = [i for i, w in enumerate(weights or [1] * len(urls)) for _ in range(w)]
        self.count = 0
        self.transport = transport

    def new(self, name: str) -> Person:
        i = self.turns[self.count % len(self.turns)]
        self.count += 1
        client = httpx.AsyncClient(base_url=self.urls[i], transport=self.transports[i], timeout=60)
        return Person(name, client, self.transport)

    async def close(self) -> None:
        for t in self.transports:
            await t.aclose()


def load() -> str:
    return f"load {os.getloadavg()[0]:.1f}"


def cpu_seconds(servers: list[LiveServer]) -> dict[str, float]:
    """CPU seconds used so far: the servers' process trees, PostgreSQL's and Redis's
    processes (every database's, as /proc shows them), and this client."""
    tick = os.sysconf("SC_CLK_TCK")
    parent, used, name = {}, {}, {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, ValueError, IndexError):
            text = stat.read_text()
            pid, rest = int(text.split(" ", 1)[0]), text[text.rindex(")") + 2 :].split()
            name[pid] = text[text.index("(") + 1 : text.rindex(")")]
            parent[pid], used[pid] = int(rest[1]), (int(rest[11]) + int(rest[12])) / tick
    roots = {s.process.pid for s in servers if s.process is not None}

    def in_servers(pid: int) -> bool:
        while pid > 1:
            if pid in roots:
                return True
            pid = parent.get(pid, 0)
        return False

    return {
        "servers": sum(t for pid, t in used.items() if in_servers(pid)),
        "postgres": sum(t for pid, t in used.items() if name[pid].startswith("postgres")),
        "redis": sum(t for pid, t in used.items() if name[pid].startswith("redis")),
        "client": time.process_time(),
    }


def cpu_per_round(before: dict[str, float], after: dict[str, float], rounds: int) -> str:
    """CPU milliseconds per played round, by part, between two ``cpu_seconds``."""
    parts = [f"{k} {(after[k] - before[k]) / max(rounds, 1) * 1000:.1f}" for k in before]
    return "CPU ms per round: " + ", ".join(parts)


# --- the phases ------------------------------------------------------------------------------


async def lone_pair(people: People, slug: str, rounds: int) -> PlayStats:
    st = PlayStats()
    a, b = people.new("lone-a"), people.new("lone-b")
    for p in (a, b):
        await p.arrive(slug)
        p.open_stream()
    assert await a.wait_for("paired", None, 30) and await b.wait_for("paired", None, 30)
    await play_pair(a, b, rounds, np.random.default_rng(0), st)
    for p in (a, b):
        await p.close_stream()
    return st


async def burst(people: People, slug: str, args: argparse.Namespace) -> list[Person]:
    n = args.participants + args.odd
    rng = np.random.default_rng(1)
    arrivals = np.sort(rng.uniform(0, args.arrive_s, size=n))
    arrivals[-args.odd :] = args.arrive_s if args.odd else arrivals[-args.odd :]
    crowd = [people.new(f"burst-{i:03d}") for i in range(n)]
    t0 = time.perf_counter()

    async def one(p: Person, at: float) -> None:
        await asyncio.sleep(max(0.0, t0 + at - time.perf_counter()))
        await p.arrive(slug)
        p.open_stream()

    await asyncio.gather(*(one(p, float(at)) for p, at in zip(crowd, arrivals, strict=True)))
    return crowd


def lobby_figures(url: str, slug_names: str, max_wait: int) -> dict[str, float]:
    """From the database: paired twice, pairs without two players, the longest time two or
    more people waited at once, the longest wait, still waiting."""
    engine = create_engine(url)
    try:
        with Session(engine) as session:
            crowd = [
                p
                for p in session.scalars(select(Participant))
                if slug_names in (p.worker_key or "")
            ]
            paired_events: defaultdict[int, int] = defaultdict(int)
            for e in session.scalars(select(GameEvent).where(GameEvent.kind == "paired")):
                paired_events[e.participant_id or 0] += 1
            seats: defaultdict[int, int] = defaultdict(int)
            for p in crowd:
                if p.pair_id is not None:
                    seats[p.pair_id] += 1
            pair_ids = {p.pair_id for p in crowd if p.pair_id is not None}
            short = sum(1 for pid in pair_ids if seats[pid] != 2)
            twice = sum(1 for p in crowd if paired_events[p.id] > 1)
            moments = []
            for p in crowd:
                if p.lobby_at is None:
                    continue
                start = p.lobby_at.timestamp()
                moments.append((start, 1))
                if p.wait_s is not None:
                    moments.append((start + p.wait_s, -1))
            moments.sort()
            waiting, since, longest = 0, 0.0, 0.0
            for at, step in moments:
                if waiting >= 2:
                    longest = max(longest, at - since)
                waiting += step
                since = at
            waits = [p.wait_s for p in crowd if p.wait_s is not None]
            return {
                "people": len(crowd),
                "pairs": len(pair_ids),
                "paired_twice": twice,
                "pairs_missing_a_player": short,
                "longest_two_waiting_s": longest,
                "longest_wait_s": max(waits) if waits else float("nan"),
                "still_waiting": sum(1 for p in crowd if p.state == "lobby"),
                "released": sum(1 for p in crowd if p.outcome == "released"),
            }
    finally:
        engine.dispose()


def check_log(url: str, st: PlayStats, rounds: int) -> dict[str, int]:
    """The event log and the rounds against what was acknowledged."""
    engine = create_engine(url)
    out = {"lost": 0, "duplicated": 0, "log_vs_rounds": 0}
    try:
        with Session(engine) as session:
            by_token = {p.token: p for p in session.scalars(select(Participant))}
            rows: defaultdict[tuple[int, int], list[Round]] = defaultdict(list)
            for row in session.scalars(select(Round)):
                rows[row.participant_id, row.index].append(row)
            out["duplicated"] = sum(len(v) - 1 for v in rows.values())
            for (page, r), text in st.acked.items():
                p = by_token[page.rsplit("/", 1)[1]]
                got = rows.get((p.id, r), [])
                out["lost"] += not got or got[0].message != text
            for pair in session.scalars(select(Pair)):
                events = session.scalars(select(GameEvent).where(GameEvent.pair_id == pair.id))
                kinds = [(e.kind, e.round) for e in events if e.kind in ("message", "pick")]
                picks = {r for k, r in kinds if k == "pick"}
                paired_rows = [v for (pid, _), v in rows.items() if v[0].pair_id == pair.id]
                out["log_vs_rounds"] += len(picks) * 2 != sum(len(v) for v in paired_rows)
                out["log_vs_rounds"] += len(kinds) != len(set(kinds))  # an event twice
    finally:
        engine.dispose()
    return out


async def dropouts(people: People, slug: str, args: argparse.Namespace) -> dict[str, list[float]]:
    """Pairs where one player leaves for good, and pairs where one comes back in time."""
    out: dict[str, list[float]] = defaultdict(list)
    st = PlayStats()

    lobby = asyncio.Lock()  # one pair at a time through the lobby: a and b pair each other

    async def pair(i: int, back: bool) -> None:
        a, b = people.new(f"drop-{i}-a"), people.new(f"drop-{i}-b")
        async with lobby:
            for p in (a, b):
                await p.arrive(slug)
                p.open_stream()
            both = await a.wait_for("paired", None, 30) and await b.wait_for("paired", None, 30)
        if not both:
            out["not paired"].append(1)
            return
        await play_pair(a, b, args.rounds, np.random.default_rng(i), st, stop=1)
        await asyncio.sleep(0.5)
        closed = time.perf_counter()
        await b.close_stream()  # b's tab closes
        away = await a.wait_for("away", None, args.grace + 30)
        if away is None:
            out["away never seen"].append(1)
            return
        out["closed -> partner told away"].append(away - closed)
        if not back:
            gone = await a.wait_for("gone", None, args.grace + 30)
            if gone is not None:
                out["closed -> gone (policy applied)"].append(gone - closed)
            return
        await asyncio.sleep(max(0.0, args.grace / 2 - (time.perf_counter() - closed)))
        reopened = time.perf_counter()
        page = await b.client.get(b.page)
        b.open_stream()
        state_ok = TRIAL_FORM.search(page.text) is not None or "Your partner" in page.text
        while b.stream_opened < reopened:
            await asyncio.sleep(0.01)
        out["reconnect -> page and stream"].append(time.perf_counter() - reopened)
        out["reconnect page shows the round"].append(float(state_ok))
        back_at = await a.wait_for("back", None, 15)
        if back_at is not None:
            out["reconnect -> partner told back"].append(back_at - reopened)
        await play_pair(a, b, 2, np.random.default_rng(100 + i), st)  # the game goes on
        out["rounds after coming back"].append(float(st.stalls == 0))

    jobs = [pair(i, back=False) for i in range(args.dropouts)]
    jobs += [pair(args.dropouts + i, back=True) for i in range(args.dropouts)]
    await asyncio.gather(*jobs)
    return out


def report_play(name: str, st: PlayStats) -> None:
    for kind in ("message", "pick"):
        values = st.latency[kind]
        print(f"  {kind} -> partner's stream  n={len(values):5d}  {percentiles(values)}")
    both = st.latency["message"] + st.latency["pick"]
    slowest = f"max {1000 * max(both, default=0.0):.0f} ms"
    print(f"  both                      n={len(both):5d}  {percentiles(both)}  {slowest}")
    if st.rounds:
        print(
            f"  round duration mean {np.mean(st.rounds):.3f} s (pauses {np.mean(st.pauses):.3f} s,"
            f" overhead {np.mean(st.overheads):.3f} s) over {len(st.rounds)} rounds; "
            f"stalled rounds {st.stalls}"
        )


async def run(args: argparse.Namespace, url: str, folder: Path, dirs: tuple[Path, Path]) -> int:
    env = server_env(dirs[0], dirs[1], url, TOKEN)
    env["PROTOCOMM_REDIS_URL"] = REDIS_URL
    a = LiveServer(env, workers=args.workers, log_path=folder / "server-a.log")
    b = LiveServer(env, workers=1, log_path=folder / "server-b.log")
    failed = 0
    try:
        a.start(timeout_s=300)
        b.start(timeout_s=300)
        for s in (a, b):
            live = httpx.get(f"{s.url}/health").json().get("live")
            print(f"server {s.url}: {s.workers} worker(s), live {live}")
        # "workers": each worker process as many people (a balancer weighted by workers);
        # "hosts": each server as many, so the one-worker server serves half of everyone.
        weights = [a.workers, b.workers] if args.spread == "workers" else [1, 1]
        print(f"people spread by {args.spread}: {weights[0]} to {weights[1]}")
        print(f"pages follow and ask over: {args.transport}")
        people = People([a.url, b.url], weights, args.transport)
        lone = create_study(a.url, "bench lone pair", args.rounds, args.max_wait, args.grace)
        crowd = create_study(a.url, "bench burst", args.rounds, args.max_wait, args.grace)
        drop = create_study(a.url, "bench dropouts", args.rounds, args.max_wait, args.grace)

        print(f"\n== lone pair: {args.rounds} rounds; {load()} ==")
        cpu = cpu_seconds([a, b])
        alone = await lone_pair(people, lone, args.rounds)
        report_play("lone", alone)
        print("  " + cpu_per_round(cpu, cpu_seconds([a, b]), args.rounds))

        n = args.participants + args.odd
        print(f"\n== arrival burst: {n} people within {args.arrive_s:g} s; {load()} ==")
        t0 = time.perf_counter()
        arrived = await burst(people, crowd, args)
        print(f"  all arrived in {time.perf_counter() - t0:.1f} s")
        settled = time.perf_counter() + args.max_wait + 5

        async def paired(p: Person) -> Person | None:
            got = await p.wait_for("paired", None, settled - time.perf_counter())
            return p if got is not None else None

        found = [p for p in await asyncio.gather(*(paired(p) for p in arrived)) if p]
        await asyncio.sleep(max(0.0, settled - time.perf_counter()) if args.odd else 0)
        # pairs by the database (the order of the paired events is not the pairing)
        engine = create_engine(url)
        with Session(engine) as session:
            pair_of = {p.token: p.pair_id for p in session.scalars(select(Participant))}
        engine.dispose()
        games: defaultdict[int, list[Person]] = defaultdict(list)
        for p in found:
            pid = pair_of.get(p.page.rsplit("/", 1)[1])
            if pid is not None:
                games[pid].append(p)

        print(f"\n== play: {len(games)} pairs x {args.rounds} rounds at once; {load()} ==")
        st = PlayStats()
        t0 = time.perf_counter()
        cpu = cpu_seconds([a, b])
        await asyncio.gather(
            *(
                play_pair(x, y, args.rounds, np.random.default_rng(i), st)
                for i, (x, y) in enumerate(g for g in games.values() if len(g) == 2)
            )
        )
        print(f"  played in {time.perf_counter() - t0:.1f} s; {load()}")
        report_play("crowd", st)
        print("  " + cpu_per_round(cpu, cpu_seconds([a, b]), args.rounds * len(games)))
        playing = [p for g in games.values() for p in g]
        print(
            f"  links: {sum(p.failures for p in playing)} dropped and opened again; "
            f"{sum(p.asks for p in playing)} asks over sockets, "
            f"{sum(p.over_http for p in playing)} of them then over HTTP"
        )
        lobby = lobby_figures(url, "burst-", args.max_wait)
        print("  lobby: " + ", ".join(f"{k} {v:.3g}" for k, v in lobby.items()))
        ratio = (np.mean(alone.pauses) / 2 + np.mean(st.overheads) / 2) / (
            np.mean(alone.pauses) / 2 + np.mean(alone.overheads) / 2
        )
        print(
            f"  round duration under load / lone pair's (pauses taken out, "
            f"see the docstring): {ratio:.3f}"
        )
        log = check_log(url, st, args.rounds)
        print("  log: " + ", ".join(f"{k} {v}" for k, v in log.items()))
        for p in arrived:
            await p.close_stream()

        k = args.dropouts
        print(f"\n== dropouts: grace_s {args.grace}, {k} + {k} pairs; {load()} ==")
        drops = await dropouts(people, drop, args)
        for name, values in drops.items():
            top, mean = max(values), np.mean(values)
            print(f"  {name:34s} n={len(values):3d}  max {top:.3f}  mean {mean:.3f}")
        await people.close()
        both = st.latency["message"] + st.latency["pick"]
        failed += lobby["paired_twice"] + lobby["pairs_missing_a_player"] + log["lost"]
        failed += log["duplicated"] + st.stalls
        if both:
            p95, p99 = np.percentile(both, 95), np.percentile(both, 99)
            print(
                f"\ntargets: paired twice {lobby['paired_twice']}, missing players "
                f"{lobby['pairs_missing_a_player']}, two waiting at once "
                f"{lobby['longest_two_waiting_s']:.2f} s (<= 1), longest wait "
                f"{lobby['longest_wait_s']:.1f} s (<= {args.max_wait + 5}), "
                f"p95 {p95 * 1000:.0f} ms (< 150), p99 {p99 * 1000:.0f} ms (< 500), round "
                f"ratio {ratio:.3f} (<= 1.05), lost {log['lost']}, duplicated {log['duplicated']}, "
                f"log vs rounds {log['log_vs_rounds']}; {load()}"
            )
    finally:
        a.stop()
        b.stop()
    return failed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--participants", type=int, default=200, help="arrivals in the burst")
    parser.add_argument("--odd", type=int, default=1, help="more arrivals, last: nobody for them")
    parser.add_argument("--arrive-s", type=float, default=10.0)
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2, help="the first server's workers")
    parser.add_argument("--max-wait", type=int, default=15, help="the studies' max_wait_s")
    parser.add_argument("--grace", type=int, default=10, help="the studies' grace_s")
    parser.add_argument("--dropouts", type=int, default=5, help="pairs of each dropout kind")
    parser.add_argument(
        "--spread",
        choices=("workers", "hosts"),
        default="workers",
        help="people per server: in proportion to its workers, or the same on each",
    )
    parser.add_argument(
        "--transport",
        choices=("socket", "sse"),
        default="socket",
        help="as pages with JavaScript: the WebSocket (pages asked over it), or, as without "
        "WebSocket, the event stream (pages over HTTP)",
    )
    args = parser.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    print(f"{load()} on {os.cpu_count()} cores at start")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        given = Path(os.environ.get("PROTOCOMM_DATA_DIR", data.data_dir()))
        if data.cache_dir(given).is_dir():
            dirs = (given, REPO / "models")
        else:
            print("no CIFAR-10 images installed: a synthetic set (pictures are not measured)")
            dirs = synthetic_install(folder / "install")
        url, pg_name = make_database("postgres", folder)
        try:
            failed = asyncio.run(run(args, url, folder, dirs))
        finally:
            for log in folder.glob("server-*.log"):
                shutil.copy(log, Path(tempfile.gettempdir()) / f"paired_games-{log.name}")
            drop_database(pg_name)
    return 0 if failed == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
