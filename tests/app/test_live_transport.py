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

import os
import signal
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from game_fixtures import game_models  # noqa: F401 - a fixture
from live_players import (
    CHOICE,
    MESSAGE,
    TRIAL_FORM,
    Player,
    Socket,
    Stream,
    pick_first,
    send_message,
    speaker_first,
)
from live_server import LiveServer, connections_per_process, free_port, server_env
from service_fixtures import _postgres_database
from sqlalchemy import Engine, create_engine, select
from sqlalchemy.orm import Session
from study_helpers import ADMIN_TOKEN

from app.models import GameEvent, Pair, Participant, Round, utcnow
from app.routes.live import HEARTBEAT_S
from app.services.game import pairs
from app.services.game.live import IDLE_S
from app.services.game.pairs import CLOSED_LAPSE_S
from app.services.participation import runs

# Slow: the two hosts take about 36 s to start on two cores, before the first test.
pytestmark = [pytest.mark.postgres, pytest.mark.slow]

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
    resumed = again.until("pick", round=1)  # with the listener's "read" notes between
    assert all(e.seq > seen[2].seq for e in resumed)
    assert [e.seq for e in resumed if e.kind != "read"] == [e.seq for e in seen[3:]]
    assert again.pending() == []
    # The partner's stream is open on the other host; A's tab closes.
    partner = Stream(b.events_url(after=seen[-1].seq))
    closed_at = time.monotonic()
    again.close()
    away = partner.until("away", timeout=CLOSED_LAPSE_S + 20)[-1]
    noticed = away.at - closed_at
    # From the close note, long before the 30 s lapse of its last sign of life: the close
    # wakes the partner's stream, which looks again when the lapse falls due, not at its
    # next heartbeat (the figure itself, against the grace_s + 2 s, is
    # bench/paired_games.py's).
    assert noticed < CLOSED_LAPSE_S + HEARTBEAT_S / 4, noticed
    assert row(database, a.token).state == "task"  # away, not gone: grace_s is 30 s
    back_at = time.monotonic()
    back = Stream(a.events_url(after=away.seq))
    assert partner.until("back")[-1].at - back_at < HEARTBEAT_S  # at once, not at a tick
    assert back.until("back")[-1].kind == "back"
    for s in (partner, back):
        s.close()
    print(f"partner's stream across hosts: {[round(x * 1000) for x in latencies]} ms")
    # Redis carried the move across hosts: streams wake at once (not at their 10 s re-read,
    # live.IDLE_S). Not a speed check: bench/paired_games.py measures the latency targets.
    assert max(latencies) < IDLE_S / 2, latencies


def test_simultaneous_arrivals_over_three_workers_are_each_paired_once(
    hosts: list[LiveServer], database: Engine
) -> None:
    """24 people arrive at once, alternately on each host (the first one's two workers share
    theirs by SO_REUSEPORT); each is paired exactly once, every pair has two seats."""
    study = people_study(hosts[0].url)
    count = 24
    ready = threading.Barrier(count)
    failures: list[BaseException] = []

    def arrive(i: int) -> None:
        try:
            player = Player(hosts[i % 2].url, study["slug"], f"W{i}")
            ready.wait(timeout=60)
            player.start()
            deadline = time.monotonic() + 60
            while "Waiting for a partner" in player.html():  # the lobby's page pairs
                assert time.monotonic() < deadline, f"W{i} was never paired"
                time.sleep(0.2)
            player.close()
        except BaseException as exc:  # noqa: BLE001 - reported below
            failures.append(exc)

    threads = [threading.Thread(target=arrive, args=(i,)) for i in range(count)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not failures, failures
    with database.connect() as conn:
        people = conn.execute(
            select(Participant.id, Participant.pair_id, Participant.seat, Participant.state).where(
                Participant.study_id == study["id"]
            )
        ).all()
        paired = Counter(
            conn.execute(
                select(GameEvent.participant_id).where(
                    GameEvent.study_id == study["id"], GameEvent.kind == "paired"
                )
            ).scalars()
        )
        numbers = conn.execute(select(Pair.number).where(Pair.study_id == study["id"])).scalars()
        numbers = sorted(numbers)
    assert len(people) == count and {p.state for p in people} == {"task"}
    seats: dict[int, list[int]] = {}
    for p in people:
        seats.setdefault(p.pair_id, []).append(p.seat)
    assert len(seats) == count // 2 and all(sorted(s) == [0, 1] for s in seats.values())
    assert set(paired) == {p.id for p in people} and set(paired.values()) == {1}
    assert numbers == list(range(count // 2))  # one design row per pair, none twice


def play_out(a: Player, b: Player, rounds: int) -> None:
    for _ in range(rounds):
        speaker, listener = speaker_first(a, b)
        assert send_message(speaker).status_code == 303
        assert pick_first(listener).status_code == 303


def assert_played_once(database: Engine, pair_id: int, rounds: int) -> None:
    """The rounds table and the event log agree: each round played once, by both seats."""
    with database.connect() as conn:
        played = Counter(
            conn.execute(select(Round.index).where(Round.pair_id == pair_id)).scalars()
        )
    log = kinds_of(database, pair_id)
    assert played == dict.fromkeys(range(rounds), 2), played
    assert [r for k, r in log if k == "message"] == list(range(rounds)), log
    assert [r for k, r in log if k == "pick"] == list(range(rounds)), log


def test_a_host_killed_mid_game_its_players_go_on_elsewhere(
    installed: tuple[Path, Path],
    game_models: Path,  # noqa: F811 - the fixture imported above
    pg_url: str,
    hosts: list[LiveServer],
    database: Engine,
    tmp_path: Path,
) -> None:
    env = server_env(installed[0], game_models, pg_url, ADMIN_TOKEN)
    env["PROTOCOMM_REDIS_URL"] = REDIS_URL
    victim = LiveServer(env, workers=1, log_path=tmp_path / "victim.log").start()
    try:
        study = people_study(victim.url)
        a, b = pair_of(victim.url, victim.url, study["slug"])
        pair_id = row(database, a.token).pair_id
        stream = Stream(a.events_url(after=0))
        play_out(a, b, 1)
        speaker, listener = speaker_first(a, b)
        assert send_message(speaker).status_code == 303  # round 1's message, then kill -9
        last = stream.until("message", round=1)[-1].seq
        victim.kill9()
        assert stream.ended.wait(10)  # the page's stream broke with its host
    finally:
        victim.stop()
    for player in (a, b):
        player.base = hosts[0].url  # the browsers reconnect to another host
    resumed = Stream(a.events_url(), headers={"Last-Event-ID": str(last)})
    assert "Tell your partner" not in listener.html()  # the message survived the host
    assert pick_first(listener).status_code == 303
    assert resumed.until("pick")[-1].round == 1
    play_out(a, b, 2)
    assert_played_once(database, pair_id, 4)
    assert row(database, a.token).state == row(database, b.token).state == "done"
    ended = resumed.until("pick", round=3)  # the last pick; then the stream of a finished run ends
    assert ended[-1].round == 3 and resumed.ended.wait(10)
    finished = Stream(a.events_url(after=ended[-1].seq))
    assert finished.status == 204  # nothing more will come: EventSource stops asking
    resumed.close()


def test_without_redis_health_says_so_and_streams_poll(
    installed: tuple[Path, Path],
    game_models: Path,  # noqa: F811 - the fixture imported above
    pg_url: str,
    hosts: list[LiveServer],
    database: Engine,
    tmp_path: Path,
) -> None:
    """A host whose Redis is unreachable (a closed port): /health says "redis unavailable",
    and its streams still hear of a move made on another host, by reading the database."""
    env = server_env(installed[0], game_models, pg_url, ADMIN_TOKEN)
    env["PROTOCOMM_REDIS_URL"] = f"redis://127.0.0.1:{free_port()}/0"
    lonely = LiveServer(env, workers=1, log_path=tmp_path / "lonely.log").start()
    try:
        assert httpx.get(f"{lonely.url}/health", timeout=10).json()["live"] == "redis unavailable"
        study = people_study(lonely.url)
        a, b = pair_of(lonely.url, hosts[1].url, study["slug"])
        stream = Stream(a.events_url(after=0))
        assert stream.next().kind == "paired"
        delays = []
        for _ in range(2):
            speaker, listener = speaker_first(a, b)
            moving = b if speaker is b else None
            sent_at = time.monotonic()
            assert send_message(speaker).status_code == 303
            if moving:
                delays.append(stream.until("message")[-1].at - sent_at)
            picked_at = time.monotonic()
            assert pick_first(listener).status_code == 303
            if listener is b:
                delays.append(stream.until("pick")[-1].at - picked_at)
        stream.close()
        print(f"polled across hosts: {[round(x * 1000) for x in delays]} ms")
        assert delays and max(delays) < IDLE_S, delays  # polled each POLL_S (1 s)
        assert_played_once(database, int(row(database, a.token).pair_id), 2)
    finally:
        lonely.stop()


def test_bad_resume_points_get_a_sentence(hosts: list[LiveServer]) -> None:
    study = people_study(hosts[0].url)
    a = Player(hosts[0].url, study["slug"], "A")
    a.start()
    for headers, url in (
        ({"Last-Event-ID": "seven"}, a.events_url()),
        ({}, a.events_url(after=-1)),
        ({}, f"{a.events_url()}?after=x"),
    ):
        refused = httpx.get(url, headers=headers, timeout=10)
        assert refused.status_code == 422, refused.text
    said = httpx.get(a.events_url(), headers={"Last-Event-ID": "seven"}, timeout=10).text
    assert "Last-Event-ID is the number of the last event received" in said
    assert httpx.get(f"{hosts[0].url}/p/no-such-token/events", timeout=10).status_code == 404


def test_a_study_closed_mid_game_ends_the_streams_and_records_nothing(
    hosts: list[LiveServer], database: Engine
) -> None:
    study = people_study(hosts[0].url)
    a, b = pair_of(hosts[0].url, hosts[1].url, study["slug"])
    stream = Stream(a.events_url(after=0))
    stream.until("paired")
    speaker, _ = speaker_first(a, b)
    action = TRIAL_FORM.search(speaker.html())
    assert action
    closing = httpx.post(
        f"{hosts[0].url}/api/v1/studies/{study['id']}/status",
        json={"status": "closed"},
        headers=ADMIN,
        timeout=10,
    )
    assert closing.status_code == 200, closing.text
    note = stream.until("closed", timeout=HEARTBEAT_S + 5)[-1]  # at the stream's next tick
    assert note.kind == "closed" and note.seq is None and stream.ended.wait(5)
    refused = speaker.post(action.group(1), data={"message": MESSAGE})
    assert refused.status_code == 409 and "closed" in refused.text
    assert kinds_of(database, int(row(database, a.token).pair_id)) == [("paired", None)] * 2
    assert Stream(a.events_url()).status == 204


def test_a_worker_killed_mid_game_its_stream_resumes_on_another(
    hosts: list[LiveServer], database: Engine
) -> None:
    """``--workers 2``: the worker holding a player's stream dies by ``kill -9`` between a
    message and its pick; the page reconnects (to the other worker, or the replacement
    once it is up) and the game goes on, no round lost or doubled."""
    host = hosts[0]
    study = people_study(host.url)
    a, b = pair_of(host.url, host.url, study["slug"])
    pair_id = int(row(database, a.token).pair_id)
    play_out(a, b, 1)
    speaker, listener = speaker_first(a, b)
    assert send_message(speaker).status_code == 303
    before = connections_per_process(host.port, host.worker_pids())  # earlier tests' too
    stream = Stream(a.events_url(after=0))
    last = stream.until("message", round=1)[-1].seq
    grew = connections_per_process(host.port, host.worker_pids()) - before
    assert len(grew) == 1, grew  # the worker that holds the stream
    (victim,) = grew
    os.kill(victim, signal.SIGKILL)
    assert stream.ended.wait(10)
    resumed = Stream(a.events_url(), headers={"Last-Event-ID": str(last)})
    assert pick_first(listener).status_code == 303
    assert resumed.until("pick", round=1)
    play_out(a, b, 2)
    assert_played_once(database, pair_id, 4)
    assert victim not in host.worker_pids()
    resumed.close()


def test_a_pair_on_two_hosts_plays_a_whole_game_over_their_sockets(
    hosts: list[LiveServer], database: Engine
) -> None:
    """Pages with JavaScript follow the game, and ask for their pages, over one WebSocket
    each: with the two players' sockets on two hosts, each move's event crosses over Redis
    at once, and every page and answer asked over a socket is the one HTTP gives."""
    study = people_study(hosts[0].url)
    a, b = pair_of(hosts[0].url, hosts[1].url, study["slug"])
    pair_id = int(row(database, a.token).pair_id)
    sockets = {a.token: Socket(a), b.token: Socket(b)}
    try:
        for number in range(4):
            speaker, listener = speaker_first(a, b)
            said, heard = sockets[speaker.token], sockets[listener.token]
            action = TRIAL_FORM.search(said.ask(speaker.page)["html"])
            assert action
            started = time.monotonic()
            waiting = said.ask(action.group(1), {"message": MESSAGE})
            assert waiting["status"] == 200 and "Message sent" in waiting["html"]
            heard.until("message", round=number)
            assert time.monotonic() - started < 1.0  # announced, not found at the next look
            shown = heard.ask(listener.page)["html"]
            assert MESSAGE in shown
            said.until("read", round=number)
            pick, keys = TRIAL_FORM.search(shown), CHOICE.findall(shown)
            assert pick and keys
            feedback = heard.ask(pick.group(1), {"choice": keys[0]})
            assert feedback["status"] == 200 and "Your score" in feedback["html"]
            said.until("pick", round=number)
        assert_played_once(database, pair_id, 4)
        assert row(database, a.token).state == row(database, b.token).state == "done"
    finally:
        for one in sockets.values():
            one.close()


def test_a_pairs_events_commit_in_the_order_of_their_ids(
    hosts: list[LiveServer], database: Engine
) -> None:
    """The streams send a pair's events after the last id they sent, so an event whose id
    came first must commit first: a second move of the pair waits on the first's lock."""
    study = people_study(hosts[0].url)
    a, b = pair_of(hosts[0].url, hosts[1].url, study["slug"])
    pair_id = row(database, a.token).pair_id
    with Session(database) as first, Session(database) as second:
        run_a = runs.by_token(first, a.token)
        pairs.lock_pair(first.connection(), pair_id)  # a move under way, not committed yet
        pairs.log_event(first.connection(), run_a.study.id, "away", utcnow(), pair_id=pair_id)
        run_b = runs.by_token(second, b.token)
        moved = threading.Thread(target=pairs.mark_read, args=(second, run_b, 0))
        moved.start()
        moved.join(timeout=1.0)
        assert moved.is_alive()  # the second move waits; it has no id yet
        assert ("read", 0) not in kinds_of(database, pair_id)
        first.commit()
        moved.join(timeout=30)
        assert not moved.is_alive()
    assert kinds_of(database, pair_id)[-2:] == [("away", None), ("read", 0)]
    for player in (a, b):
        player.close()
