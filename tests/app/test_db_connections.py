"""The database connections: PostgreSQL's pool pings only what sat idle, and one-statement
reads run outside a transaction or end in a commit."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from psycopg.pq import TransactionStatus
from service_fixtures import _postgres_database
from sqlalchemy import create_engine, text
from sqlalchemy.orm import Session

from app import db


@pytest.fixture
def pg_url() -> Iterator[str]:
    yield from _postgres_database()


@pytest.mark.postgres
def test_a_pooled_connection_is_pinged_only_after_it_sat_idle(
    pg_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A connection back from use just now goes out again unpinged (under load each is such a
    one); one that sat idle is pinged, and if the database closed it meanwhile (a restart)
    the pool hands out a new one instead of an error."""
    engine = db.make_engine(pg_url)
    pings: list[object] = []
    ping = engine.dialect.do_ping
    monkeypatch.setattr(engine.dialect, "do_ping", lambda c: pings.append(c) or ping(c))
    backend = text("SELECT pg_backend_pid()")
    try:
        with engine.connect() as conn:
            first = conn.execute(backend).scalar()
        with engine.connect() as conn:
            assert conn.execute(backend).scalar() == first
        assert pings == [], "a connection made or used just now needs no ping"
        admin = create_engine(pg_url)  # the database ends the pooled one, as a restart does
        with admin.connect() as other:
            other.execute(text("SELECT pg_terminate_backend(:pid)"), {"pid": first})
        admin.dispose()
        monkeypatch.setattr(db, "PING_IDLE_S", 0.0)  # ... and it has sat idle since
        with engine.connect() as conn:
            assert conn.execute(backend).scalar() not in (None, first)
        assert len(pings) >= 1
    finally:
        engine.dispose()


@pytest.mark.postgres
def test_a_read_outside_a_transaction_sends_no_begin_and_leaves_the_pool_as_it_was(
    pg_url: str,
) -> None:
    engine = db.make_engine(pg_url)
    try:
        with Session(engine) as session:
            db.outside_a_transaction(session)
            assert session.execute(text("SELECT 1")).scalar() == 1
            raw = session.connection().connection.dbapi_connection
            assert raw is not None and raw.info.transaction_status == TransactionStatus.IDLE
        with Session(engine) as session:  # the same pooled connection, in a transaction again
            session.execute(text("SELECT 1"))
            raw = session.connection().connection.dbapi_connection
            assert raw is not None and raw.info.transaction_status == TransactionStatus.INTRANS
    finally:
        engine.dispose()


def test_a_read_outside_a_transaction_on_sqlite_reads_and_ends_in_a_commit(tmp_path: Path) -> None:
    """SQLite's connections stay as they are (the writer queue and WAL keep their ways)."""
    engine = db.make_engine(f"sqlite:///{tmp_path / 'x.db'}")
    try:
        with Session(engine) as session:
            db.outside_a_transaction(session)
            assert session.execute(text("SELECT 1")).scalar() == 1
            db.end_reads(session)
            assert not session.in_transaction()
            db.end_reads(session)  # nothing to end: nothing happens
    finally:
        engine.dispose()


@pytest.mark.postgres
def test_reads_ended_by_end_reads_leave_the_connections_prepared_statements(pg_url: str) -> None:
    """psycopg prepares a statement run often on a connection; a ROLLBACK makes it forget them
    all (DEALLOCATE ALL), a COMMIT does not: end_reads ends a read with one."""
    engine = db.make_engine(pg_url)
    prepared = text("SELECT count(*) FROM pg_prepared_statements")
    often = text("SELECT 1 + 1")

    def read_often(session: Session) -> int:
        for _ in range(6):  # past psycopg's prepare_threshold (5)
            session.execute(often)
        return int(session.execute(prepared).scalar_one())

    try:
        with Session(engine) as session:
            assert read_often(session) >= 1
            db.end_reads(session)
            assert not session.in_transaction()
        with Session(engine) as session:  # the same pooled connection
            assert int(session.execute(prepared).scalar_one()) >= 1
        with Session(engine) as session:
            read_often(session)
        with Session(engine) as session:  # closed in a transaction: rolled back
            assert int(session.execute(prepared).scalar_one()) == 0
    finally:
        engine.dispose()


@pytest.mark.postgres
def test_only_reads_from_here_commits_what_was_written_and_reads_on_outside_a_transaction(
    pg_url: str,
) -> None:
    engine = db.make_engine(pg_url)
    try:
        with engine.begin() as conn:
            conn.execute(text("CREATE TABLE written (x integer)"))
        with Session(engine) as session:
            session.execute(text("INSERT INTO written VALUES (1)"))
            db.only_reads_from_here(session)
            with engine.connect() as other:  # committed: another connection sees it
                assert other.execute(text("SELECT count(*) FROM written")).scalar() == 1
            assert session.execute(text("SELECT count(*) FROM written")).scalar() == 1
            raw = session.connection().connection.dbapi_connection
            assert raw is not None and raw.info.transaction_status == TransactionStatus.IDLE
    finally:
        engine.dispose()
