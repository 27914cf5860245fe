"""A real uvicorn server in a child process, for tests (and bench/serve_load.py) that need
one: kill -9, several workers, proxy headers. Loopback only."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[2]


ESTABLISHED, LISTEN = "01", "0A"
"""TCP states as /proc/net/tcp writes them."""


def tcp_sockets(port: int, state: str) -> set[str]:
    """Inodes of this machine's TCP sockets on local ``port`` in ``state`` (from /proc)."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            if int(fields[1].rsplit(":", 1)[1], 16) == port and fields[3] == state:
                inodes.add(fields[9])
    return inodes


def connections_per_process(port: int, pids: set[int]) -> Counter[int]:
    """Established connections on local ``port`` held by each of ``pids``."""
    inodes = tcp_sockets(port, ESTABLISHED)
    counts: Counter[int] = Counter()
    for pid in pids:
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:[") and target[8:-1] in inodes:
                counts[pid] += 1
    return counts


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextlib.contextmanager
def serve_in_thread(app: Any, **uvicorn_kwargs: Any) -> Iterator[str]:
    """Run ``app`` under uvicorn on a free loopback port in a background thread; yields its URL.

    ``uvicorn_kwargs`` go to ``uvicorn.Config`` (e.g. ``ConnectionLimits.uvicorn_kwargs()``;
    with ``ssl_certfile`` and ``ssl_keyfile`` it serves https).
    """
    import uvicorn

    port = free_port()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", **uvicorn_kwargs)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        if time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start within 20 s")
        time.sleep(0.05)
    try:
        yield f"{'https' if 'ssl_certfile' in uvicorn_kwargs else 'http'}://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        app.state.engine.dispose()


@dataclass
class LiveServer:
    """``protocomm serve`` on 127.0.0.1 with ``PROTOCOMM_*`` from ``env``."""

    env: dict[str, str]
    workers: int = 1
    port: int = field(default_factory=free_port)
    log_path: Path | None = None
    process: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout_s: float = 180.0) -> LiveServer:
        """Start and wait until /health answers; raises with the server's log when it does not."""
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", **self.env}
        args = [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1"]
        args += ["--port", str(self.port), "--workers", str(self.workers)]
        args += ["--log-level", "warning", "--no-access-log"]
        log = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL  # noqa: SIM115
        self.process = subprocess.Popen(  # noqa: S603 - our own interpreter and arguments
            args, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(
                    f"the server exited with {self.process.returncode}: {self.log()}"
                )
            try:
                up = httpx.get(f"{self.url}/health", timeout=2).status_code == 200
            except httpx.HTTPError:
                up = False
            # Every worker listens on its own socket once it has loaded; wait for all of them.
            if up and len(tcp_sockets(self.port, LISTEN)) >= self.workers:
                return self
            time.sleep(0.2)
        self.stop()
        raise RuntimeError(f"the server did not answer /health in {timeout_s} s: {self.log()}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:] if self.log_path else ""

    def worker_pids(self) -> set[int]:
        """The processes serving requests: the server itself with one worker, else its
        children (not multiprocessing's resource tracker)."""
        assert self.process is not None
        if self.workers == 1:
            return {self.process.pid}
        found = set()
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
                cmdline = (stat.parent / "cmdline").read_bytes()
            except (OSError, ValueError):
                continue
            if ppid == self.process.pid and b"resource_tracker" not in cmdline:
                found.add(int(stat.parent.name))
        return found

    def kill9(self) -> None:
        """SIGKILL the whole process group (the uvicorn supervisor and its workers)."""
        assert self.process is not None
        os.killpg(self.process.pid, signal.SIGKILL)
        self.process.wait(timeout=30)

    def stop(self) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        os.killpg(self.process.pid, signal.SIGTERM)
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(timeout=30)


def server_env(data_dir: Path, models_dir: Path, database_url: str, admin_token: str) -> dict:
    """The ``PROTOCOMM_*`` variables of a test server (the embedder loads on first use)."""
    return {
        "PROTOCOMM_DATA_DIR": str(data_dir),
        "PROTOCOMM_MODELS_DIR": str(models_dir),
        "PROTOCOMM_DATABASE_URL": database_url,
        "PROTOCOMM_ADMIN_TOKEN": admin_token,
        "PROTOCOMM_PRELOAD_EMBEDDER": "false",
    }
