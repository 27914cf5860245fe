"""The live transport across processes and hosts, against real servers: ``protocomm serve
--workers 2`` and a second ``protocomm serve`` on another port, one PostgreSQL database,
one Redis. Players are browsers over HTTP (tests/app/live_players.py); what happened is
read from the database.

- the event stream: events in order with their sequence numbers, a reconnect resumes after
  the last one, a closed stream makes its participant away (the partner is told) and a
  new one brings them back;
- an announcement on one host wakes the partner's stream on the other (through Redis);
- 24 people arriving at once over three worker processes are each paired once;
- a host killed with ``kill -9`` mid-game: its players go on on the other host, no round
  lost or doubled;
- Redis unreachable: /health says so and the streams poll.
"""

from __future__ import annotations

import statistics
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from game_fixtures import game_models  # noqa: F401 - a fixture
from live_players import Player, Stream, pick_first, send_message, speaker_first
from live_server import LiveServer, free_port, server_env
from service_fixtures import _postgres_database
from sqlalchemy import Engine, create_engine, select
from study_helpers import ADMIN_TOKEN

from app.models import GameEvent, Pair, Participant, Round
from app.services.game.pairs import CLOSED_LAPSE_S

pytestmark = pytest.mark.postgres

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
REDIS_URL = "redis://127.0.0.1:6379/0"


@pytest.fixture(scope="module")
def pg_url() -> Iterator[str]:
    yield from _postgres_database()


def start_all(servers: list[LiveServer]) -> list[LiveServer]:
    """Start servers side by side (each loads the app for seconds)."""
    failures: list[BaseException] = []

    def start(server: LiveServer) -> None:
        try:
            server.start()
        except BaseException as exc:  # noqa: BLE001 - re-raised below
            failures.append(exc)

    threads = [threading.Thread(target=start, args=(s,)) for s in servers]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    if failures:
        for server in servers:
            server.stop()
        raise failures[0]
    return servers


@pytest.fixture(scope="module")
def hosts(
    installed: tuple[Path, Path],
    game_models: Path,  # noqa: F811 - the fixture imported above
    pg_url: str,
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[list[LiveServer]]:
    """Two hosts on one database and one Redis: two workers, and one."""
    logs = tmp_path_factory.mktemp("hosts")
    env = {**server_env(installed[0], game_models, pg_url, ADMIN_TOKEN)}
    env["PROTOCOMM_REDIS_URL"] = REDIS_URL
    servers = [
        LiveServer(env, workers=2, log_path=logs / "a.log"),
        LiveServer(env, workers=1, log_path=logs / "b.log"),
    ]
    start_all(servers)
    try:
        yield servers
    finally:
        for server in servers:
            server.stop()


@pytest.fixture(scope="module")
def database(pg_url: str) -> Iterator[Engine]:
    engine = create_engine(pg_url)
    yield engine
    engine.dispose()


def people_study(base: str, **spec: object) -> dict:
    body: dict[str, object] = {
        "name": "People",
        "kind": "game",
        "roles": "alternate",
        "block_rounds": 2,
        "trials_per_participant": 4,
        "conditions": [{"name": "people", "partner": "human"}],
    }
    body.update(spec)
    made = httpx.post(f"{base}/api/v1/studies", json=body, headers=ADMIN, timeout=30)
    assert made.status_code == 201, made.text
    return made.json()


def pair_of(base_a: str, base_b: str, slug: str) -> tuple[Player, Player]:
    a, b = Player(base_a, slug, "A"), Player(base_b, slug, "B")
    a.start()
    b.start()
    a.html()  # a page is a sign of life: whoever looks next pairs them
    assert "Waiting for a partner" not in b.html()
    return a, b


def row(database: Engine, token: str) -> Participant:
    with database.connect() as conn:
        return conn.execute(select(Participant).where(Participant.token == token)).one()


def kinds_of(database: Engine, pair_id: int) -> list[tuple[str, int | None]]:
    with database.connect() as conn:
        found = conn.execute(
            select(GameEvent.kind, GameEvent.round)
            .where(GameEvent.pair_id == pair_id)
            .order_by(GameEvent.id)
        )
        return [(r.kind, r.round) for r in found]


def test_health_says_redis_on_every_host(hosts: list[LiveServer]) -> None:
    for server in hosts:
        for _ in range(4):  # fresh connections: both workers of the first host answer
            assert httpx.get(f"{server.url}/health", timeout=10).json()["live"] == "redis"


def test_the_stream_orders_resumes_and_tells_away_and_back(
    hosts: list[LiveServer], database: Engine
) -> None:
    one, two = hosts
    study = people_study(one.url)
    a, b = pair_of(one.url, two.url, study["slug"])
    a.base = two.url  # A's stream and pages on the other host than B's
    stream = Stream(a.events_url(after=0))
    paired = stream.next()
    assert paired.kind == "paired" and paired.seq > 0
    latencies, seen = [], [paired]
    for _ in range(2):  # two rounds; each message and pick timed from the partner's post
        speaker, listener = speaker_first(a, b)
        sent_at = time.monotonic()
        assert send_message(speaker).status_code == 303
        message = stream.until("message")[-1]
        if speaker is b:
            latencies.append(message.at - sent_at)
        picked_at = time.monotonic()
        assert pick_first(listener).status_code == 303
        pick = stream.until("pick")[-1]
        if listener is b:
            latencies.append(pick.at - picked_at)
        seen += [message, pick]
    assert [e.seq for e in seen] == sorted({e.seq for e in seen})  # in order, none twice
    assert [e.round for e in seen] == [None, 0, 0, 1, 1]
    # Reconnect from the middle: everything after it, nothing before it.
    stream.close()
    again = Stream(a.events_url(), headers={"Last-Event-ID": str(seen[2].seq)})
    assert [again.next().seq for _ in seen[3:]] == [e.seq for e in seen[3:]]
    assert again.pending() == []
    # The partner's stream is open on the other host; A's tab closes.
    partner = Stream(b.events_url(after=seen[-1].seq))
    closed_at = time.monotonic()
    again.close()
    away = partner.until("away", timeout=CLOSED_LAPSE_S + 10)[-1]
    noticed = away.at - closed_at
    assert noticed <= CLOSED_LAPSE_S + 2, noticed
    assert row(database, a.token).state == "task"  # away, not gone: grace_s is 30 s
    back_at = time.monotonic()
    back = Stream(a.events_url(after=away.seq))
    assert partner.until("back")[-1].at - back_at < 2
    assert back.until("back")[-1].kind == "back"
    for s in (partner, back):
        s.close()
    print(f"partner's stream across hosts: {[round(x * 1000) for x in latencies]} ms")
    assert max(latencies) < 0.15, latencies
    assert statistics.median(latencies) < 0.1
