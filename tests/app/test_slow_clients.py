"""Slow and broken clients against a real `protocomm serve` (loopback, short deadlines).

The issue's probes as written: 50 slowloris sockets, and 13 requests that declare a
900 kB body and send 9 bytes, used to stay open for good. Each must now be answered 408
and closed within its deadline while a normal client keeps getting answers; idle
connections are closed; one request past the connection cap gets 503; headers past the
caps (16 MiB of them, 10,000 of them) get 431.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from live_server import ESTABLISHED, LiveServer, server_env, tcp_sockets
from study_helpers import ADMIN_TOKEN

from bench.http1 import Connection

HEADER_TIMEOUT_S, BODY_TIMEOUT_S, KEEP_ALIVE_S, SEND_TIMEOUT_S = 1.5, 2.5, 1.0, 2.0
SLACK_S = 1.0
"""How late past its deadline a close may come on two shared cores."""
SLOWLORIS, PARTIAL_BODIES = 50, 13


def _env(installed: tuple[Path, Path], tmp_path: Path, **limits: object) -> dict[str, str]:
    env = server_env(*installed, f"sqlite:///{tmp_path / 'study.db'}", ADMIN_TOKEN)
    return env | {f"PROTOCOMM_{name.upper()}": str(value) for name, value in limits.items()}


@pytest.fixture
def server(installed: tuple[Path, Path], tmp_path: Path) -> Iterator[LiveServer]:
    env = _env(
        installed,
        tmp_path,
        header_timeout_s=HEADER_TIMEOUT_S,
        body_timeout_s=BODY_TIMEOUT_S,
        keep_alive_timeout_s=KEEP_ALIVE_S,
        send_timeout_s=SEND_TIMEOUT_S,
    )
    live = LiveServer(env, log_path=tmp_path / "server.log").start()
    yield live
    live.stop()


async def _until_closed(
    reader: asyncio.StreamReader, writer: asyncio.StreamWriter, drip: bytes, bound_s: float
) -> bytes:
    """Send ``drip`` every 0.25 s until the server closes; returns what it sent back.
    Gives up (returns ``b"still open"``) after ``bound_s``."""
    received = b""
    deadline = time.monotonic() + bound_s
    while time.monotonic() < deadline:
        try:
            chunk = await asyncio.wait_for(reader.read(65536), 0.25)
        except TimeoutError:
            chunk = None
        except ConnectionError:
            return received
        if chunk == b"":
            return received
        if chunk:
            received += chunk
            continue
        if drip:
            try:
                writer.write(drip)
                await writer.drain()
            except ConnectionError:
                return received
    return b"still open"


async def _slow_client(port: int, head: bytes, drip: bytes, bound_s: float) -> tuple[float, bytes]:
    """Open a connection, send ``head``, drip; (seconds until the server closed, its reply)."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    start = time.monotonic()
    writer.write(head)
    try:
        reply = await _until_closed(reader, writer, drip, bound_s)
    finally:
        writer.close()
    return time.monotonic() - start, reply


async def _normal_client(port: int, stop: asyncio.Event) -> list[tuple[int, float]]:
    """GET /health every 0.2 s on one keep-alive connection until ``stop``: (status, seconds)."""
    connection = Connection("127.0.0.1", port, timeout_s=5)
    answers = []
    while not stop.is_set():
        start = time.monotonic()
        reply = await connection.request("GET", "/health")
        answers.append((reply.status_code, time.monotonic() - start))
        await asyncio.sleep(0.2)
    connection.close()
    return answers


def _wait_for_open(port: int, n: int) -> None:
    """Wait (at most 10 s) until the server holds ``n`` established connections."""
    deadline = time.monotonic() + 10
    while len(tcp_sockets(port, ESTABLISHED)) != n:
        assert time.monotonic() < deadline, "the server did not settle"
        time.sleep(0.05)


def _status_and_detail(reply: bytes) -> tuple[int, str]:
    head, _, body = reply.partition(b"\r\n\r\n")
    return int(head.split(b" ", 2)[1]), json.loads(body)["detail"]


SLOWLORIS_HEAD = b"GET /health HTTP/1.1\r\nhost: 127.0.0.1\r\n"
PARTIAL_BODY_HEAD = (
    b"POST /api/v1/embed HTTP/1.1\r\nhost: 127.0.0.1\r\ncontent-type: application/json\r\n"
    b"content-length: 900000\r\n\r\n"
    b'{"texts":'  # 9 of the 900,000 bytes
)


def test_slowloris_and_partial_bodies_are_answered_408_and_closed_within_the_deadlines(
    server: LiveServer,
) -> None:
    """50 sockets dripping a header line every 0.25 s (a total deadline, not one between
    reads, so dripping does not help) and 13 bodies stuck at 9 of 900,000 bytes, all at
    once, while a normal client asks for /health every 0.2 s."""
    bound_s = BODY_TIMEOUT_S + 10

    async def attack() -> tuple[list, list, list]:
        stop = asyncio.Event()
        normal = asyncio.create_task(_normal_client(server.port, stop))
        await asyncio.sleep(0.3)
        slowloris = [
            _slow_client(server.port, SLOWLORIS_HEAD, b"x-a: b\r\n", bound_s)
            for _ in range(SLOWLORIS)
        ]
        bodies = [
            _slow_client(server.port, PARTIAL_BODY_HEAD, b"", bound_s)
            for _ in range(PARTIAL_BODIES)
        ]
        closed = await asyncio.gather(*slowloris, *bodies)
        stop.set()
        return closed[:SLOWLORIS], closed[SLOWLORIS:], await normal

    slowloris, bodies, normal = asyncio.run(attack())

    for seconds, reply in slowloris:
        assert HEADER_TIMEOUT_S - 0.1 <= seconds <= HEADER_TIMEOUT_S + SLACK_S, seconds
        status, detail = _status_and_detail(reply)
        assert (status, detail) == (408, "the request headers did not arrive within 1.5 s")
    for seconds, reply in bodies:
        assert BODY_TIMEOUT_S - 0.1 <= seconds <= BODY_TIMEOUT_S + SLACK_S, seconds
        status, detail = _status_and_detail(reply)
        assert (status, detail) == (408, "the request body did not arrive within 2.5 s")
    assert len(normal) >= 8  # the attack lasted about 2.5 s; every answer came, promptly
    assert {status for status, _ in normal} == {200}
    assert max(seconds for _, seconds in normal) < 1.0
    _wait_for_open(server.port, 0)


def test_silent_and_idle_connections_are_closed(server: LiveServer) -> None:
    """A connection that sends nothing is closed at the header deadline without a reply; one
    idle after a response at the keep-alive deadline."""

    async def probe() -> tuple[tuple[float, bytes], float]:
        silent = await _slow_client(server.port, b"", b"", 10)
        reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
        writer.write(b"GET /health HTTP/1.1\r\nhost: 127.0.0.1\r\n\r\n")
        await reader.readuntil(b"\r\n\r\n")
        answered = time.monotonic()
        await asyncio.wait_for(reader.read(), 10)  # the body, then the close
        writer.close()
        return silent, time.monotonic() - answered

    (silent_s, silent_reply), idle_s = asyncio.run(probe())
    assert silent_reply == b""
    assert HEADER_TIMEOUT_S - 0.1 <= silent_s <= HEADER_TIMEOUT_S + SLACK_S
    assert KEEP_ALIVE_S - 0.1 <= idle_s <= KEEP_ALIVE_S + SLACK_S


def test_a_slow_second_request_on_a_kept_alive_connection_gets_408(server: LiveServer) -> None:
    """The header deadline of a later request runs from its first byte."""

    async def probe() -> tuple[float, bytes]:
        reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
        writer.write(b"GET /health HTTP/1.1\r\nhost: 127.0.0.1\r\n\r\n")
        head = await reader.readuntil(b"\r\n\r\n")
        await reader.readexactly(int(head.split(b"content-length: ")[1].split(b"\r\n")[0]))
        await asyncio.sleep(KEEP_ALIVE_S / 2)
        writer.write(b"GET /health HTTP/1.1\r\n")
        start = time.monotonic()
        try:
            reply = await _until_closed(reader, writer, b"x-a: b\r\n", 10)
        finally:
            writer.close()
        return time.monotonic() - start, reply

    seconds, reply = asyncio.run(probe())
    assert HEADER_TIMEOUT_S - 0.1 <= seconds <= HEADER_TIMEOUT_S + SLACK_S, seconds
    assert _status_and_detail(reply)[0] == 408


def test_a_client_that_stops_reading_is_dropped_at_the_send_deadline(server: LiveServer) -> None:
    """Eight pipelined requests for Swagger UI's 1.5 MB script, on a socket with a 4 kB
    receive buffer that reads nothing: the responses fill every buffer between the two, and
    the worker drops the connection (and its app stops cleanly) instead of waiting forever."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", server.port))
    try:
        sock.sendall(b"GET /docs/assets/swagger-ui-bundle.js HTTP/1.1\r\nhost: x\r\n\r\n" * 8)
        start = time.monotonic()
        time.sleep(SEND_TIMEOUT_S - 0.2)
        assert len(tcp_sockets(server.port, ESTABLISHED)) == 1
        _wait_for_open(server.port, 0)
        seconds = time.monotonic() - start
    finally:
        sock.close()
    assert seconds <= SEND_TIMEOUT_S + SLACK_S, seconds
    assert httpx.get(f"{server.url}/health", timeout=5).status_code == 200
    assert "Traceback" not in server.log()


def test_every_worker_applies_the_deadlines(installed: tuple[Path, Path], tmp_path: Path) -> None:
    """`--workers 2` starts its workers from the same settings (the kernel spreads the eight
    connections over both)."""
    env = _env(installed, tmp_path, header_timeout_s=HEADER_TIMEOUT_S)
    server = LiveServer(env, workers=2, log_path=tmp_path / "server.log").start()

    async def attack() -> list[tuple[float, bytes]]:
        slowloris = (_slow_client(server.port, SLOWLORIS_HEAD, b"x-a: b\r\n", 10) for _ in range(8))
        return await asyncio.gather(*slowloris)

    try:
        closed = asyncio.run(attack())
    finally:
        server.stop()
    for seconds, reply in closed:
        assert HEADER_TIMEOUT_S - 0.1 <= seconds <= HEADER_TIMEOUT_S + SLACK_S, seconds
        assert _status_and_detail(reply)[0] == 408


def test_a_request_past_the_connection_cap_gets_503_with_retry_after(
    installed: tuple[Path, Path], tmp_path: Path
) -> None:
    """With a cap of 5, four held connections leave room for a request; a fifth does not."""
    env = _env(installed, tmp_path, max_connections=5, header_timeout_s=30)
    server = LiveServer(env, log_path=tmp_path / "server.log").start()

    async def held(n: int) -> list[asyncio.StreamWriter]:
        writers = []
        for _ in range(n):
            _, writer = await asyncio.open_connection("127.0.0.1", server.port)
            writer.write(SLOWLORIS_HEAD)
            writers.append(writer)
        return writers

    async def scenario() -> tuple[httpx.Response, httpx.Response, httpx.Response]:
        four = await held(4)
        await asyncio.to_thread(_wait_for_open, server.port, 4)
        under = await asyncio.to_thread(httpx.get, f"{server.url}/health", timeout=5)
        await asyncio.to_thread(_wait_for_open, server.port, 4)
        fifth = await held(1)
        await asyncio.to_thread(_wait_for_open, server.port, 5)
        over = await asyncio.to_thread(httpx.get, f"{server.url}/health", timeout=5)
        for writer in four + fifth:
            writer.close()
        await asyncio.to_thread(_wait_for_open, server.port, 0)
        after = await asyncio.to_thread(httpx.get, f"{server.url}/health", timeout=5)
        return under, over, after

    try:
        under, over, after = asyncio.run(scenario())
    finally:
        server.stop()
    assert under.status_code == 200
    assert over.status_code == 503
    assert over.headers["retry-after"] == "1"
    assert over.headers["connection"] == "close"
    assert over.json() == {"detail": "the server has more than 5 open connections; retry in 1 s"}
    assert after.status_code == 200


# --- header caps: 431 and a closed connection ----------------------------------------------

MIB = 1 << 20


def _send_and_read(port: int, raw: bytes) -> tuple[bytes, bool]:
    """Send ``raw`` (as much as the server takes) and read until the server closes; returns
    (what it sent back, whether it closed within 10 s). A blocking socket: what arrived
    before a reset stays readable, which asyncio's streams do not promise."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        with contextlib.suppress(ConnectionError):  # the server closes mid-send
            for start in range(0, len(raw), MIB):
                sock.sendall(raw[start : start + MIB])
        reply = b""
        try:
            while chunk := sock.recv(65536):
                reply += chunk
        except ConnectionError:
            pass
        except TimeoutError:
            return reply, False
        return reply, True


def _get_with(headers: list[tuple[bytes, bytes]], close: bool = True) -> bytes:
    lines = [b"GET /health HTTP/1.1", b"host: 127.0.0.1"]
    lines += [b"%s: %s" % header for header in headers]
    lines += [b"connection: close"] if close else []
    return b"\r\n".join(lines) + b"\r\n\r\n"


def _statuses(reply: bytes) -> list[int]:
    return [int(part.split(b" ", 1)[0]) for part in reply.split(b"HTTP/1.1 ")[1:]]


def test_oversized_request_headers_get_431_and_the_connection_closes(server: LiveServer) -> None:
    """httptools has no header limit: 16 MiB of headers were read whole and answered 200, and
    eight 48 MiB at once grew a worker by hundreds of MiB. Now each is cut off at 64 KiB."""
    too_large = "the request line and headers take more than 65536 bytes"
    reply, closed = _send_and_read(server.port, _get_with([(b"x-big", b"a" * 16 * MIB)]))
    assert closed and _status_and_detail(reply) == (431, too_large)
    # An unfinished header is cut off too, whether or not it would ever end.
    reply, closed = _send_and_read(server.port, SLOWLORIS_HEAD + b"x-big: " + b"a" * MIB)
    assert closed and _status_and_detail(reply) == (431, too_large)
    with ThreadPoolExecutor(8) as pool:
        flood = _get_with([(b"x-big", b"a" * 48 * MIB)])
        replies = list(pool.map(lambda _: _send_and_read(server.port, flood), range(8)))
    assert all(closed and _status_and_detail(r) == (431, too_large) for r, closed in replies)
    # Within the cap: a 60 kB header, and keep-alive requests pipelined before it.
    fits = _get_with([], close=False) * 3 + _get_with([(b"x-big", b"a" * 60_000)])
    reply, closed = _send_and_read(server.port, fits)
    assert closed and _statuses(reply) == [200] * 4
    assert httpx.get(f"{server.url}/health", timeout=5).status_code == 200


def test_more_than_100_request_headers_get_431_and_the_connection_closes(
    server: LiveServer,
) -> None:
    """10,000 one-byte headers were answered; 100 headers (host and connection among them) are
    the most a request may carry."""
    hundred = [(b"x-%d" % i, b"v") for i in range(98)]
    reply, closed = _send_and_read(server.port, _get_with(hundred))
    assert closed and _statuses(reply) == [200]
    detail = "the request carries 101 headers, more than the 100 allowed"
    reply, closed = _send_and_read(server.port, _get_with([*hundred, (b"x-one-more", b"v")]))
    assert closed and _status_and_detail(reply) == (431, detail)
    many = [(b"x-%d" % i, b"v") for i in range(10_000)]
    reply, closed = _send_and_read(server.port, _get_with(many, close=False))
    assert closed and _statuses(reply) == [431]  # closed although it asked to be kept alive
