"""Run the service: one uvicorn process, or several workers that each listen on a socket
of their own (``protocomm serve --workers N``).

uvicorn's own workers share one listening socket, and the kernel hands most keep-alive
connections to whichever worker waits longest: in the load benchmark 29 or all 32 of 32
connections went to one of two workers, which then did all the work. Here every worker
binds its own ``SO_REUSEPORT`` socket on the same port, and the kernel spreads new
connections over them. The parent only watches: a worker that dies is started again on
its socket; SIGTERM or SIGINT stops them all.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import socket
from dataclasses import dataclass
from multiprocessing.connection import wait
from multiprocessing.process import BaseProcess
from typing import Any

import uvicorn

log = logging.getLogger(__name__)

APP = "app.main:create_app"


@dataclass(frozen=True)
class ServeOptions:
    host: str = "127.0.0.1"
    port: int = 8000
    workers: int = 1
    log_level: str = "info"
    access_log: bool = True

    def uvicorn_kwargs(self) -> dict[str, Any]:
        return {"factory": True, "log_level": self.log_level, "access_log": self.access_log}


def serve(options: ServeOptions) -> None:
    """Serve until stopped; each worker sizes its torch threads by ``WEB_CONCURRENCY``."""
    if options.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {options.workers}")
    os.environ["WEB_CONCURRENCY"] = str(options.workers)
    if options.workers == 1:
        uvicorn.run(APP, host=options.host, port=options.port, **options.uvicorn_kwargs())
        return
    _refuse_a_taken_port(options.host, options.port)
    sockets = [_listening_socket(options.host, options.port) for _ in range(options.workers)]
    stopping = False

    def stop(_signum: int, _frame: object) -> None:
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    workers = [_start(sock, options) for sock in sockets]
    log.info("serving on http://%s:%d with %d workers", options.host, options.port, len(workers))
    while not stopping:
        wait([w.sentinel for w in workers], timeout=0.5)
        for i, worker in enumerate(workers):
            if not worker.is_alive() and not stopping:
                log.error("worker %s exited with %s; starting another", worker.pid, worker.exitcode)
                workers[i] = _start(sockets[i], options)
    for worker in workers:
        if worker.is_alive():
            os.kill(worker.pid, signal.SIGTERM)  # type: ignore[arg-type]
    for worker in workers:
        worker.join(timeout=30)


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
        raise ValueError(f"cannot listen on {host}:{port}: {exc.strerror}") from exc
    return sock


def _start(sock: socket.socket, options: ServeOptions) -> BaseProcess:
    worker = multiprocessing.get_context("spawn").Process(
        target=_worker, args=(sock, options), name="protocomm-worker"
    )
    worker.start()
    return worker


def _worker(sock: socket.socket, options: ServeOptions) -> None:
    config = uvicorn.Config(APP, **options.uvicorn_kwargs())
    config.configure_logging()
    uvicorn.Server(config).run(sockets=[sock])
