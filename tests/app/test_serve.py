"""``protocomm serve --workers N``: workers on sockets of their own, restarted when they die."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import time
from pathlib import Path

import httpx
import pytest
from live_server import LiveServer, connections_per_process, server_env
from study_helpers import ADMIN_TOKEN


@pytest.mark.slow
def test_two_workers_share_connections_and_a_dead_one_is_replaced(
    installed: tuple[Path, Path], database_url: str, tmp_path: Path
) -> None:
    if not database_url.startswith("sqlite"):
        pytest.skip("the process handling does not depend on the database")
    env = server_env(*installed, database_url, ADMIN_TOKEN)
    server = LiveServer(env, workers=2, log_path=tmp_path / "server.log").start()
    assert server.process is not None
    try:
        workers = server.worker_pids()
        assert len(workers) == 2, workers
        held = [socket.create_connection(("127.0.0.1", server.port)) for _ in range(40)]
        time.sleep(0.5)
        spread = connections_per_process(server.port, workers)
        for sock in held:
            sock.close()
        # Each worker listens on its own SO_REUSEPORT socket: both get connections (with
        # one shared socket, all 40 often land on one worker).
        assert len(spread) == 2 and sum(spread.values()) == 40, spread
        victim = min(workers)
        os.kill(victim, signal.SIGKILL)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            now = server.worker_pids()
            if len(now) == 2 and victim not in now:
                break
            time.sleep(0.2)
        else:
            pytest.fail(f"the killed worker was not replaced: {server.log()}")
        deadline = time.monotonic() + 120
        answers = []
        while time.monotonic() < deadline and len(answers) < 20:
            try:  # fresh connections, so both sockets are tried
                answers.append(httpx.get(f"{server.url}/health", timeout=5).status_code)
            except httpx.HTTPError:
                time.sleep(0.2)
        assert answers == [200] * 20
        workers = server.worker_pids()
    finally:
        server.stop()
    deadline = time.monotonic() + 30
    while any(Path(f"/proc/{pid}").exists() for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(Path(f"/proc/{pid}").exists() for pid in workers)  # stopped with the server


def test_serve_refuses_no_workers_and_a_taken_port(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from app import cli

    monkeypatch.setenv("WEB_CONCURRENCY", "1")  # restored afterwards: serve sets it
    assert cli.main(["serve", "--workers", "0"]) == 2
    assert "--workers must be at least 1" in capsys.readouterr().err
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = str(taken.getsockname()[1])
        assert cli.main(["serve", "--port", port, "--workers", "2"]) == 2
    assert "cannot listen on 127.0.0.1" in capsys.readouterr().err
    with socket.socket() as shared:  # what each worker of another `protocomm serve` holds
        shared.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        shared.bind(("127.0.0.1", 0))
        shared.listen()
        port = str(shared.getsockname()[1])
        assert cli.main(["serve", "--port", port, "--workers", "2"]) == 2
    assert "cannot listen on 127.0.0.1" in capsys.readouterr().err


@pytest.mark.slow
def test_workers_that_keep_dying_are_restarted_ever_later(
    installed: tuple[Path, Path], tmp_path: Path
) -> None:
    """A worker that dies soon after its start waits 1, 2, 4 ... s before the next one (a
    crash loop used to restart 8 times in 40 s): for 10 s every worker is killed the moment it
    appears, and each new worker's wait since the death it replaces is measured."""
    env = server_env(*installed, f"sqlite:///{tmp_path / 'study.db'}", ADMIN_TOKEN)
    server = LiveServer(env, workers=2, log_path=tmp_path / "server.log").start()
    try:
        deaths: list[float] = []  # kills not yet followed by a new worker, oldest first
        waits: list[float] = []
        killed: set[int] = set()

        def kill(pid: int) -> None:
            os.kill(pid, signal.SIGKILL)
            killed.add(pid)
            deaths.append(time.monotonic())

        for pid in server.worker_pids():
            kill(pid)
        window_ends = time.monotonic() + 10
        while time.monotonic() < window_ends:
            for pid in server.worker_pids() - killed:
                waits.append(time.monotonic() - deaths.pop(0))
                kill(pid)
            time.sleep(0.02)
        # Both workers die together, so they come back in pairs: after 1, 2 and 4 s (plus up
        # to the supervisor's 0.5 s poll). Without back-off there would be dozens.
        nominal = [1, 1, 2, 2, 4, 4]
        assert len(waits) == len(nominal), (waits, server.log())
        for waited, expected in zip(sorted(waits), nominal, strict=True):
            assert expected - 0.05 <= waited <= expected + 1.5, (waits, server.log())
        assert server.process is not None and server.process.poll() is None  # still supervising
        deadline = time.monotonic() + 180  # the next start comes after 8 s; then they serve
        while time.monotonic() < deadline and len(server.worker_pids() - killed) < 2:
            time.sleep(0.2)
        assert len(server.worker_pids() - killed) == 2, server.log()
        while time.monotonic() < deadline:
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{server.url}/health", timeout=5).status_code == 200:
                    break
            time.sleep(0.2)
        else:
            pytest.fail(f"the server did not serve again: {server.log()}")
        assert "starting another in 4 s" in server.log()
    finally:
        server.stop()
