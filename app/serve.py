"""Run the service: one uvicorn process, or several workers that each listen on a socket
of their own (``protocomm serve --workers N``).

uvicorn's own workers share one listening socket, and the kernel hands most keep-alive
connections to whichever worker waits longest: in the load benchmark 29 or all 32 of 32
connections went to one of two workers, which then did all the work. Here every worker
binds its own ``SO_REUSEPORT`` socket on the same port, and the kernel spreads new
connections over them. The parent only watches: a worker that dies is started again on
its socket (after 1, 2, 4 ... s when it keeps dying soon after its start); when every
worker's start-up fails (the database cannot be reached), the server ends with the reason;
SIGTERM or SIGINT stops them all.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import socket
import sys
import time
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from typing import Any

import uvicorn

from agents.errors import UsageError
from app.config import InvalidSettings, read_settings
from app.connection_limits import ConnectionLimits

log = logging.getLogger(__name__)

APP = "app.main:create_app"


@dataclass(frozen=True)
class ServeOptions:
    host: str = "127.0.0.1"
    port: int = 8000
    workers: int = 1
    log_level: str = "info"
    access_log: bool = True
    limits: ConnectionLimits | None = None
    """Read deadlines and the connection cap; None: from the ``PROTOCOMM_*`` settings."""

    def uvicorn_kwargs(self) -> dict[str, Any]:
        limits = self.limits or ConnectionLimits.from_settings(read_settings())
        return {
            "factory": True,
            "log_level": self.log_level,
            "access_log": self.access_log,
            # uvicorn would believe X-Forwarded-For from 127.0.0.1; the app applies forwarded
            # headers itself, from PROTOCOMM_TRUSTED_PROXIES only (app.main).
            "proxy_headers": False,
            **limits.uvicorn_kwargs(),
        }


class StartFailure(UsageError):
    """The service cannot start for a reason its operator can fix (a flag, a taken port,
    a setting, a database it cannot use)."""


def _limits() -> ConnectionLimits:
    try:
        return ConnectionLimits.from_settings(read_settings())
    except InvalidSettings as exc:
        raise StartFailure(str(exc)) from exc


def _loaded(config: uvicorn.Config) -> uvicorn.Config:
    """``config`` with its app built (database, secrets, models). The app factory's
    start-up checks raise ValueErrors with one sentence (app.config.InvalidSettings,
    app.db.UnusableDatabase); they become StartFailures, without a traceback."""
    try:
        config.load()
    except ValueError as exc:
        raise StartFailure(str(exc)) from exc
    return config


def serve(options: ServeOptions) -> None:
    """Serve until stopped; each worker sizes its torch threads by ``WEB_CONCURRENCY``."""
    if options.workers < 1:
        raise StartFailure(f"--workers must be at least 1, got {options.workers}")
    if not 1 <= options.port <= 65535:
        raise StartFailure(f"--port must be 1 to 65535, got {options.port}")
    os.environ["WEB_CONCURRENCY"] = str(options.workers)
    if options.limits is None:
        options = replace(options, limits=_limits())
    # Before the app loads (seconds): uvicorn finds a taken port or an unknown host only
    # after, and says so in a log line with exit status 3.
    _refuse_a_taken_port(options.host, options.port)
    if options.workers == 1:
        config = uvicorn.Config(
            APP, host=options.host, port=options.port, **options.uvicorn_kwargs()
        )
        uvicorn.Server(_loaded(config)).run()
        return
    sockets = [_listening_socket(options.host, options.port) for _ in range(options.workers)]
    supervisor = Supervisor(sockets, options)
    signal.signal(signal.SIGTERM, supervisor.stop)
    signal.signal(signal.SIGINT, supervisor.stop)
    log.info("serving on http://%s:%d with %d workers", options.host, options.port, len(sockets))
    supervisor.run()


def _refuse_a_taken_port(host: str, port: int) -> None:
    """Refuse a port another server listens on.

    ``SO_REUSEPORT`` binds succeed beside any other ``SO_REUSEPORT`` listener of the same
    user, so a second ``protocomm serve --workers N`` on a busy port would start and
    silently take part of the first one's connections; a plain bind fails there.
    """
    _bind(host, port, share=False).close()


def _listening_socket(host: str, port: int) -> socket.socket:
    sock = _bind(host, port, share=True)
    sock.set_inheritable(True)
    return sock


def _bind(host: str, port: int, share: bool) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    if share:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise StartFailure(f"cannot listen on {host}:{port}: {exc.strerror}") from exc
    return sock


RESTART_DELAY_S = 1.0
"""A worker that dies within ``HEALTHY_AFTER_S`` of its start is restarted after this long,
then after twice as long each further time, up to ``RESTART_MAX_DELAY_S``."""
RESTART_MAX_DELAY_S = 32.0
HEALTHY_AFTER_S = 60.0
"""A worker that lived this long is restarted at once, and its back-off starts afresh."""
START_FAILED = 2
"""A worker's exit status when the app's start-up checks failed (the reason goes to the
parent); when every worker's last start failed so, the server ends with that reason."""


def next_restart_delay(previous_s: float, lived_s: float) -> float:
    """Seconds to wait before restarting a worker that lived ``lived_s`` and had waited
    ``previous_s`` before its start: 0 after a healthy run, else 1, 2, 4 ... up to the cap."""
    if lived_s >= HEALTHY_AFTER_S:
        return 0.0
    return min(max(2 * previous_s, RESTART_DELAY_S), RESTART_MAX_DELAY_S)


@dataclass
class _Slot:
    """One listening socket and the worker process serving it."""

    sock: socket.socket
    worker: BaseProcess | None = None
    started_at: float = 0.0
    delay_s: float = 0.0  # before the next start
    restart_at: float = 0.0
    start_failure: str | None = None  # why the latest start failed; None: it did not
    reported: bool = False  # the latest worker said whether it started
    reports: Connection | None = None  # from the worker: None once started, or why it failed


class Supervisor:
    """Start a worker on each socket and restart those that die, with exponential back-off
    for workers that die soon after their start (a crash loop would otherwise spin)."""

    def __init__(self, sockets: list[socket.socket], options: ServeOptions) -> None:
        self.options = options
        self.slots = [_Slot(sock) for sock in sockets]
        self.context = multiprocessing.get_context("spawn")
        self.stopping = False

    def stop(self, _signum: int, _frame: object) -> None:
        self.stopping = True

    def run(self) -> None:
        """Supervise until stopped; raises ValueError when every worker failed to start."""
        try:
            for i in range(len(self.slots)):
                self._start(i, time.monotonic())
            while not self.stopping:
                sentinels = [s.worker.sentinel for s in self.slots if s.worker is not None]
                if sentinels:
                    wait(sentinels, timeout=0.5)
                else:  # all waiting out their back-off
                    time.sleep(0.5)
                self._read_reports()
                # Before any restart: when every worker's latest start failed, the server ends.
                if all(slot.reported and slot.start_failure for slot in self.slots):
                    raise StartFailure(self.slots[0].start_failure)
                self._restart_the_dead(time.monotonic())
        finally:
            self._stop_workers()

    def _start(self, i: int, now: float) -> None:
        slot = self.slots[i]
        if slot.reports is not None:
            slot.reports.close()
        # A pipe of its own: a worker killed while writing cannot block the others.
        slot.reports, writer = self.context.Pipe(duplex=False)
        slot.worker = self.context.Process(
            target=_worker, args=(slot.sock, self.options, writer), name="protocomm-worker"
        )
        slot.worker.start()
        writer.close()
        slot.started_at = now
        slot.reported = False

    def _read_reports(self) -> None:
        for slot in self.slots:
            try:
                while slot.reports is not None and slot.reports.poll():
                    slot.start_failure = slot.reports.recv()
                    slot.reported = True
            except EOFError:  # the worker is gone
                slot.reports.close()  # type: ignore[union-attr]
                slot.reports = None

    def _restart_the_dead(self, now: float) -> None:
        # A worker whose start failed waits for the others to say how theirs went: when every
        # start fails (a bad setting, the database), the server ends with the reason alone.
        starting = any(s.worker is not None and not s.reported for s in self.slots)
        for i, slot in enumerate(self.slots):
            if slot.worker is not None and not slot.worker.is_alive():
                if slot.worker.exitcode == START_FAILED and starting:
                    continue
                lived = now - slot.started_at
                slot.delay_s = next_restart_delay(slot.delay_s, lived)
                slot.restart_at = now + slot.delay_s
                code = slot.worker.exitcode
                why = f"could not start: {slot.start_failure}" if code == START_FAILED else None
                log.error(
                    "worker %s %s after %.1f s; starting another in %.0f s",
                    slot.worker.pid,
                    why or f"exited with {code}",
                    lived,
                    slot.delay_s,
                )
                slot.worker = None
            if slot.worker is None and now >= slot.restart_at and not self.stopping:
                self._start(i, now)

    def _stop_workers(self) -> None:
        running = [s.worker for s in self.slots if s.worker is not None and s.worker.is_alive()]
        for worker in running:
            os.kill(worker.pid, signal.SIGTERM)  # type: ignore[arg-type]
        for worker in running:
            worker.join(timeout=30)


def _worker(sock: socket.socket, options: ServeOptions, reports: Connection) -> None:
    config = uvicorn.Config(APP, **options.uvicorn_kwargs())
    config.configure_logging()
    try:
        _loaded(config)
    except StartFailure as exc:
        reports.send(str(exc))
        sys.exit(START_FAILED)
    reports.send(None)
    reports.close()
    uvicorn.Server(config).run(sockets=[sock])
