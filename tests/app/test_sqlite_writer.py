"""SQLite writes queue on one lock per process (app.db.WriterQueueConnection)."""

from __future__ import annotations

import fcntl
import os
import threading
import time
from pathlib import Path

import pytest
from sqlalchemy import text

from app import db


def _engine(tmp_path: Path):  # type: ignore[no-untyped-def]
    engine = db.make_engine(f"sqlite:///{tmp_path / 'w.db'}")
    with engine.begin() as conn:
        conn.execute(text("CREATE TABLE log (who TEXT)"))
    return engine


def test_a_second_writer_waits_for_the_first_commit_then_both_are_stored(tmp_path: Path) -> None:
    engine = _engine(tmp_path)
    first_wrote, order = threading.Event(), []

    def first() -> None:
        with engine.begin() as conn:
            conn.execute(text("INSERT INTO log VALUES ('first')"))
            assert db.writer_queue(
                str(tmp_path / "w.db")
            ).locked()  # the write holds the process's queue
            first_wrote.set()
            time.sleep(0.3)  # holds the write transaction
            order.append("first commits")

    def second() -> None:
        first_wrote.wait()
        with engine.begin() as conn:
            conn.execute(text("INSERT INTO log VALUES ('second')"))
            order.append("second wrote")

    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert order == ["first commits", "second wrote"]
    assert not db.writer_queue(str(tmp_path / "w.db")).locked()
    with engine.connect() as conn:
        assert sorted(conn.scalars(text("SELECT who FROM log"))) == ["first", "second"]
    engine.dispose()


def test_a_rolled_back_write_releases_the_queue(tmp_path: Path) -> None:
    engine = _engine(tmp_path)
    try:
        with engine.begin() as conn:
            conn.execute(text("INSERT INTO log VALUES ('undone')"))
            raise RuntimeError("the request failed")
    except RuntimeError:
        pass
    assert not db.writer_queue(str(tmp_path / "w.db")).locked()
    done = threading.Event()

    def write() -> None:
        with engine.begin() as conn:
            conn.execute(text("INSERT INTO log VALUES ('next')"))
        done.set()

    threading.Thread(target=write).start()
    assert done.wait(5), "the lock was not released by the rollback"
    with engine.connect() as conn:
        assert list(conn.scalars(text("SELECT who FROM log"))) == ["next"]
    engine.dispose()


def test_reads_do_not_wait_for_a_writer(tmp_path: Path) -> None:
    engine = _engine(tmp_path)
    with engine.begin() as writer:
        writer.execute(text("INSERT INTO log VALUES ('pending')"))
        result: list[int] = []
        reader = threading.Thread(
            target=lambda: result.append(
                engine.connect().execute(text("SELECT COUNT(*) FROM log")).scalar_one()
            )
        )
        reader.start()
        reader.join(5)
        assert result == [0]  # WAL: the reader sees the last commit, without waiting
    engine.dispose()


def test_a_commit_returns_after_an_fsync_of_the_wal(tmp_path: Path) -> None:
    engine = _engine(tmp_path)
    group = db.group_commit(f"{tmp_path / 'w.db'}-wal")
    with engine.connect() as conn:
        assert conn.scalar(text("PRAGMA synchronous")) == 1  # NORMAL: GroupCommit syncs
    before = group.fsyncs
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO log VALUES ('alone')"))
    assert group.fsyncs == before + 1
    with engine.connect() as conn:  # reads need no fsync
        assert list(conn.scalars(text("SELECT who FROM log"))) == ["alone"]
    assert group.fsyncs == before + 1
    engine.dispose()


def test_concurrent_commits_share_fsyncs_and_every_one_is_stored(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    engine = _engine(tmp_path)
    group = db.group_commit(f"{tmp_path / 'w.db'}-wal")
    real_fsync = os.fsync

    def slow_disk_fsync(fd: int) -> None:  # a real fsync, on a disk as slow as a cheap one
        time.sleep(0.01)
        real_fsync(fd)

    monkeypatch.setattr(db.os, "fsync", slow_disk_fsync)
    before = group.fsyncs

    def writer(n: int) -> None:
        for i in range(10):
            with engine.begin() as conn:
                conn.execute(text("INSERT INTO log VALUES (:who)"), {"who": f"{n}-{i}"})

    threads = [threading.Thread(target=writer, args=(n,)) for n in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    with engine.connect() as conn:
        assert conn.scalar(text("SELECT COUNT(DISTINCT who) FROM log")) == 160
    assert 0 < group.fsyncs - before < 160 / 4  # many commits per fsync
    engine.dispose()


def test_a_write_holds_the_lock_file_that_other_processes_queue_on(tmp_path: Path) -> None:
    """Workers are separate processes: between its first write and its commit a writer holds
    an flock on ``<db>-writer.lock``, so another worker waits there, not in SQLite's
    sleeping busy handler. (A second open file conflicts as another process would.)"""
    engine = _engine(tmp_path)
    lock_file = f"{tmp_path / 'w.db'}-writer.lock"
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO log VALUES ('holder')"))
        with open(lock_file) as other, pytest.raises(BlockingIOError):
            fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
    with open(lock_file) as other:
        fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)  # free once committed
        fcntl.flock(other, fcntl.LOCK_UN)
    engine.dispose()
