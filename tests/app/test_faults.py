"""Faults: simultaneous submissions, kill -9 of a loaded server, the database going away.

Every test runs on its own throwaway database (SQLite file or a fresh PostgreSQL database).
"""

from __future__ import annotations

import asyncio
import contextlib
import random
import re
import socket
import sqlite3
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from http.cookiejar import CookieJar
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from live_server import LiveServer, free_port, server_env
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session
from study_helpers import ADMIN_TOKEN, CHOICE, TRIAL_FORM, consent_and_start, create_study, enter

from app.models import Participant, Trial
from app.services.participation import runs


def _team_study(client: TestClient, admin: dict[str, str], teams: dict[str, str], n: int) -> dict:
    return create_study(
        client, admin, trials_per_participant=n, conditions=[{"name": "T", "team": teams["human"]}]
    )


def test_simultaneous_submissions_record_only_the_first(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    """Two requests that both saw the trial unanswered: the second must not overwrite."""
    study = _team_study(client, admin, teams, 2)
    page = enter(client, study["slug"], participant="racer")
    consent_and_start(client, page)
    html = client.get(page).text
    trial_id = TRIAL_FORM.search(html).group(1).rsplit("/", 1)[1]  # type: ignore[union-attr]
    keys = CHOICE.findall(html)
    token = page.rsplit("/", 1)[1]
    sessions = client.app.state.sessions  # type: ignore[attr-defined]
    with sessions() as first, sessions() as second:
        p1, p2 = runs.by_token(first, token), runs.by_token(second, token)
        assert len(p1.trials) == len(p2.trials) == 2  # both loaded while unanswered
        runs.submit_choice(first, p1, trial_id, keys[0])
        runs.submit_choice(second, p2, trial_id, keys[1])
    with sessions() as check:
        trial = check.scalar(select(Trial).where(Trial.public_id == trial_id))
        assert trial is not None
        assert trial.chosen_image == trial.image_ids[trial.image_keys.index(keys[0])]
        answered = check.scalars(select(Trial).where(Trial.submitted_at.is_not(None))).all()
        assert len(answered) == 1


def test_concurrent_entry_of_one_worker_makes_one_participant(
    client: TestClient, admin: dict[str, str], teams: dict[str, str]
) -> None:
    study = _team_study(client, admin, teams, 1)
    other = _team_study(client, admin, teams, 1)
    barrier = threading.Barrier(8)

    def join(slug: str) -> str:
        barrier.wait()
        return enter(client, slug, workerId="TWICE", assignmentId="A", hitId="H")

    with ThreadPoolExecutor(8) as pool:
        pages = list(pool.map(join, [study["slug"]] * 6 + [other["slug"]] * 2))
    assert len(set(pages[:6])) == 1 and len(set(pages[6:])) == 1  # one run per study
    for page in set(pages[:6]):  # starting twice at once draws one set of trials
        client.post(f"{page}/consent", data={"agree": "yes"})
        with ThreadPoolExecutor(4) as pool:
            list(pool.map(client.post, [f"{page}/start"] * 4))
    counts = client.get(f"/api/v1/studies/{study['id']}/counts", headers=admin).json()
    assert counts["participants"] == 1
    with client.app.state.sessions() as session:  # type: ignore[attr-defined]
        runs = session.scalars(select(Participant).where(Participant.study_id == study["id"]))
        (run,) = runs.all()
        assert len(run.trials) == 1 and run.condition_id is not None


# --- kill -9 in the middle of a load run ----------------------------------------------------


class Walker:
    """One simulated participant over real HTTP; remembers every acknowledged answer, and
    keeps its cookies as a browser does (a direct link resumes only in its run's browser)."""

    def __init__(self, base: str, slug: str, worker: str) -> None:
        self.slug, self.worker, self.base = slug, worker, base
        self.acked: dict[str, str] = {}  # trial public id -> chosen key
        self.rng = random.Random(worker)
        self.cookies = CookieJar()

    def run(self, stop_after: int | None = None) -> None:
        """Enter (or resume) and answer trials until done, or until ``stop_after`` answers."""
        with httpx.Client(base_url=self.base, timeout=20, cookies=self.cookies) as http:
            entry = http.get(f"/s/{self.slug}", params={"participant": self.worker})
            assert entry.status_code == 303, entry.text
            page = entry.headers["location"]
            http.post(f"{page}/consent", data={"agree": "yes"})
            http.post(f"{page}/start")
            while stop_after is None or len(self.acked) < stop_after:
                html = http.get(page).text
                form = TRIAL_FORM.search(html)
                if form is None:
                    assert "Thank you" in html or "CODE" in html, html[:500]
                    return
                trial_id = form.group(1).rsplit("/", 1)[1]
                assert trial_id not in self.acked, "an acknowledged trial was shown again"
                key = self.rng.choice(CHOICE.findall(html))
                response = http.post(form.group(1), data={"choice": key})
                if response.status_code == 303:
                    self.acked[trial_id] = key


def _run_all(walkers: list[Walker], stop_after: int | None = None) -> list[BaseException]:
    errors: list[BaseException] = []

    def one(walker: Walker) -> None:
        try:
            walker.run(stop_after)
        except (httpx.HTTPError, AssertionError) as exc:
            errors.append(exc)

    with ThreadPoolExecutor(len(walkers)) as pool:
        list(pool.map(one, walkers))
    return errors


def test_more_page_views_than_threads_and_pooled_connections_are_all_answered(
    client: TestClient,
    admin: dict[str, str],
    teams: dict[str, str],
    installed: tuple[Path, Path],
    database_url: str,
    tmp_path: Path,
) -> None:
    """A page view leaves its session in a read transaction; ending it must not need one of
    the route threads, which may all be waiting for a pooled connection those sessions hold
    (2 threads, 15 pooled connections, 48 views at once: before, a 30 s stall and 503s)."""
    study = _team_study(client, admin, teams, 2)
    page = enter(client, study["slug"], participant="crowd")
    consent_and_start(client, page)
    client.app.state.engine.dispose()  # type: ignore[attr-defined]
    env = {**server_env(*installed, database_url, ADMIN_TOKEN), "PROTOCOMM_THREADS": "2"}
    server = LiveServer(env, log_path=tmp_path / "server.log").start()

    async def crowd() -> list[httpx.Response]:
        async with httpx.AsyncClient(base_url=server.url, timeout=20) as http:
            return await asyncio.gather(*(http.get(page) for _ in range(48)))

    try:
        replies = asyncio.run(crowd())
    finally:
        server.stop()
    assert [r.status_code for r in replies] == [200] * 48
    assert all(TRIAL_FORM.search(r.text) for r in replies)


def _kill_after(server: LiveServer, walkers: list[Walker], acks: int) -> None:
    """SIGKILL the server once ``acks`` answers in all have been acknowledged."""
    while sum(len(w.acked) for w in walkers) < acks:
        threading.Event().wait(0.005)
    server.kill9()


@pytest.mark.slow
def test_kill_9_mid_run_loses_nothing_acknowledged(
    client: TestClient,
    admin: dict[str, str],
    teams: dict[str, str],
    installed: tuple[Path, Path],
    database_url: str,
    tmp_path: Path,
) -> None:
    trials = 12
    study = _team_study(client, admin, teams, trials)
    client.app.state.engine.dispose()  # type: ignore[attr-defined]
    env = server_env(*installed, database_url, ADMIN_TOKEN)
    server = LiveServer(env, workers=1, log_path=tmp_path / "server.log").start()
    walkers = [Walker(server.url, study["slug"], f"w{i}") for i in range(6)]
    killer = threading.Thread(target=_kill_after, args=(server, walkers, 20))
    try:
        killer.start()
        errors = _run_all(walkers)  # runs until the server dies under them
        killer.join()
        assert errors, "the server was killed mid-run, so some clients must have failed"
        assert any(w.acked for w in walkers), "nothing was acknowledged before the kill"
        before = {w.worker: dict(w.acked) for w in walkers}
        server = LiveServer(env, port=server.port, log_path=tmp_path / "server.log").start()
        assert not _run_all(walkers), "participants must resume and finish after the restart"
    finally:
        server.stop()
    engine = create_engine(database_url)
    try:
        with Session(engine) as session:
            for walker in walkers:
                run = session.scalar(
                    select(Participant).where(Participant.worker_key == f"direct:{walker.worker}")
                )
                assert run is not None and run.state == "done"
                answered = [t for t in run.trials if t.submitted_at is not None]
                assert len(answered) == len(run.trials) == trials  # each trial once
                by_id = {t.public_id: t for t in run.trials}
                for trial_id, key in before[walker.worker].items():  # acknowledged survive
                    trial = by_id[trial_id]
                    assert trial.chosen_image == trial.image_ids[trial.image_keys.index(key)]
    finally:
        engine.dispose()


# --- the database goes away and comes back ---------------------------------------------------


class TcpProxy:
    """A loopback TCP forwarder to PostgreSQL that can be cut (all connections) and restored."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target, self.port = target, free_port()
        self._conns: list[socket.socket] = []
        self._listener: socket.socket | None = None
        self._lock = threading.Lock()

    def start(self) -> None:
        listener = socket.create_server(("127.0.0.1", self.port))  # SO_REUSEADDR on POSIX
        self._listener = listener
        threading.Thread(target=self._accept, args=(listener,), daemon=True).start()

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return
            upstream = socket.create_connection(self.target)
            with self._lock:
                self._conns += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(src: socket.socket, dst: socket.socket) -> None:
        try:
            while chunk := src.recv(65536):
                dst.sendall(chunk)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)

    def cut(self) -> None:
        """Refuse new connections and break every open one (the server stopped)."""
        if self._listener is not None:
            self._listener.shutdown(socket.SHUT_RDWR)  # wakes the blocked accept() on Linux
            self._listener.close()
            self._listener = None
        with self._lock:
            for conn in self._conns:
                with contextlib.suppress(OSError):
                    conn.shutdown(socket.SHUT_RDWR)
                conn.close()
            self._conns.clear()


@pytest.fixture
def pg_through_proxy(database_url: str) -> Iterator[tuple[str, TcpProxy]]:
    if not database_url.startswith("postgresql"):
        pytest.skip("the outage test cuts a PostgreSQL connection")
    proxy = TcpProxy(("127.0.0.1", 5432))
    proxy.start()
    try:
        yield database_url.replace("127.0.0.1:5432", f"127.0.0.1:{proxy.port}"), proxy
    finally:
        proxy.cut()


OUTAGE_PAGE = "the study is briefly unavailable; your answers so far are saved. reload"
INLINE = {"X-Next-Page": "inline"}  # how study.js posts an answer
STUDY = {
    "name": "Made in an outage",
    "kind": "token",
    "conditions": [{"name": "A", "baseline": True}],
}


def _assert_outage_page(response: httpx.Response) -> None:
    """What a browser gets: a page saying to reload, never cached, with a retry hint."""
    assert response.status_code == 503, response.text
    assert response.headers["content-type"].startswith("text/html"), response.text
    assert response.headers["retry-after"].isdigit()
    assert response.headers["cache-control"] == "no-store"
    assert OUTAGE_PAGE in " ".join(response.text.split()).lower(), response.text


def _assert_outage_json(response: httpx.Response) -> None:
    """What an API client gets: JSON 503 with Retry-After."""
    assert response.status_code == 503, response.text
    assert response.headers["retry-after"].isdigit()
    assert response.headers["cache-control"] == "no-store"
    assert "retry" in response.json()["detail"]


def test_a_locked_sqlite_database_gives_the_outage_page_then_recovers(
    installed: tuple[Path, Path],
    embedder: object,
    teams: dict[str, str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Another program holds the SQLite file's write lock (a backup, the sqlite3 shell) past
    the busy timeout: answers get the outage page, API writes JSON 503; nothing half-done is
    stored, and the same answer goes through once the lock is gone."""
    from service_fixtures import make_settings

    from app import db
    from app.main import create_app

    monkeypatch.setattr(db, "SQLITE_BUSY_TIMEOUT_S", 0.5)  # give up after 0.5 s, not 30
    path = tmp_path / "study.db"
    app = create_app(make_settings(installed, f"sqlite:///{path}"))
    admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    with TestClient(app) as client:
        study = _team_study(client, admin, teams, 2)
        page = enter(client, study["slug"], participant="locked-out")
        consent_and_start(client, page)
        html = client.get(page).text
        action, key = TRIAL_FORM.search(html).group(1), CHOICE.findall(html)[0]  # type: ignore[union-attr]
        blocker = sqlite3.connect(path, isolation_level=None)
        try:
            blocker.execute("BEGIN EXCLUSIVE")
            _assert_outage_page(client.post(action, data={"choice": key}))
            _assert_outage_page(client.post(action, data={"choice": key}, headers=INLINE))
            _assert_outage_json(client.post("/api/v1/studies", json=STUDY, headers=admin))
        finally:
            blocker.rollback()
            blocker.close()
        assert re.search(r"Question 1 of 2", client.get(page).text)  # nothing was recorded
        assert client.post(action, data={"choice": key}, follow_redirects=False).status_code == 303
        assert re.search(r"Question 2 of 2", client.get(page).text)
        studies = client.get("/api/v1/studies", headers=admin).json()
        assert [s["name"] for s in studies] == [study["name"]]  # the refused study is not there
    app.state.engine.dispose()


def test_database_outage_gives_503_with_retry_after_then_recovers(
    installed: tuple[Path, Path],
    embedder: object,
    teams: dict[str, str],
    pg_through_proxy: tuple[str, TcpProxy],
) -> None:
    from service_fixtures import make_settings

    from app.main import create_app

    url, proxy = pg_through_proxy
    app = create_app(make_settings(installed, url))
    admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    with TestClient(app) as client:
        study = _team_study(client, admin, teams, 2)
        page = enter(client, study["slug"], participant="outage")
        consent_and_start(client, page)
        html = client.get(page).text
        action, key = TRIAL_FORM.search(html).group(1), CHOICE.findall(html)[0]  # type: ignore[union-attr]
        proxy.cut()
        for response in (
            client.post(action, data={"choice": key}),
            client.post(action, data={"choice": key}, headers=INLINE),
            client.get(page),
            client.get(f"/s/{study['slug']}", params={"participant": "newcomer"}),
            client.get(f"/admin/studies/{study['id']}", headers=admin),
        ):
            _assert_outage_page(response)
        _assert_outage_json(client.get(f"/api/v1/studies/{study['id']}/counts", headers=admin))
        _assert_outage_json(client.post("/api/v1/studies", json=STUDY, headers=admin))
        proxy.start()
        assert client.post(action, data={"choice": key}, follow_redirects=False).status_code == 303
        assert client.post(action, data={"choice": key}, follow_redirects=False).status_code == 303
        assert re.search(r"Question 2 of 2", client.get(page).text)
        url = f"/api/v1/studies/{study['id']}/export/responses.csv"
        export = client.get(url, params={"include_partial": "true"}, headers=admin)
        assert export.text.count("\n") == 2  # header + the one answer, recorded once
    app.state.engine.dispose()


def test_a_value_postgresql_refuses_gets_a_page_in_browsers_and_json_in_the_api(
    client: TestClient, admin: dict[str, str], database_url: str
) -> None:
    if not database_url.startswith("postgresql"):
        pytest.skip("SQLite stores NUL characters")
    study = create_study(client, admin)
    entry = client.get(f"/s/{study['slug']}", params={"participant": "nul\x00id"})
    assert entry.status_code == 422, entry.text
    assert entry.headers["content-type"].startswith("text/html")
    assert "cannot be stored" in entry.text
    refused = client.post("/api/v1/studies", json={**STUDY, "name": "nul\x00"}, headers=admin)
    assert refused.status_code == 422 and "cannot be stored" in refused.json()["detail"]
