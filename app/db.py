"""Engine, sessions and migrations. SQLite by default; PostgreSQL by URL.

Every request gets its own session (``get_session``); services commit before the
route answers, so an acknowledged response is always on disk.
"""

from __future__ import annotations

import fcntl
import logging
import os
import re
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Self

from alembic import command
from alembic.config import Config
from sqlalchemy import URL, Engine, create_engine, event, make_url, text
from sqlalchemy.exc import ArgumentError, DBAPIError, DisconnectionError, NoSuchModuleError
from sqlalchemy.orm import Session, sessionmaker

log = logging.getLogger(__name__)

MIGRATIONS = Path(__file__).resolve().parent / "migrations"
_PG_MIGRATION_LOCK = 727_274_001  # any constant; serializes migrations across replicas


def make_engine(url: str) -> Engine:
    """An engine for ``url``; SQLite gets foreign keys and a busy timeout for several workers."""
    if make_url(url).get_backend_name() == "sqlite":
        path = make_url(url).database or ""  # sqlite:// and sqlite:///:memory: are in memory
        on_disk = bool(path) and path != ":memory:"
        if on_disk:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url,
            connect_args={
                "check_same_thread": False,
                "timeout": SQLITE_BUSY_TIMEOUT_S,
                "factory": WriterQueueConnection,
            },
        )

        group = group_commit(f"{path}-wal") if on_disk else None
        writers = writer_queue(path if on_disk else None)

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_connection, _record):
            dbapi_connection.writers = writers
            cursor = dbapi_connection.cursor()
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.execute("PRAGMA journal_mode=WAL")  # readers do not block the writer
            if group is not None:  # commits return unsynced; GroupCommit makes them durable
                cursor.execute("PRAGMA synchronous=NORMAL")
                dbapi_connection.group_commit = group
            cursor.close()

        return engine
    timeout = (
        {}
        if "connect_timeout" in make_url(url).query
        else {"connect_timeout": PG_CONNECT_TIMEOUT_S}
    )
    engine = create_engine(url, connect_args=timeout)
    _ping_connections_that_sat_idle(engine)
    return engine


PING_IDLE_S = 2.0
"""A pooled PostgreSQL connection back in the pool longer than this is pinged before use."""


def _ping_connections_that_sat_idle(engine: Engine) -> None:
    """SQLAlchemy's ``pool_pre_ping``, skipped for a connection that was in use within the
    last ``PING_IDLE_S``: under load every checkout is such a one, and its ping (a round trip,
    about one statement in five of a game's round) found nothing a query would not. A database
    restarted under load then costs the requests in flight their 503 (the pool is invalidated
    at the first disconnect); one restarted while the pool sat idle costs nothing."""

    @event.listens_for(engine, "checkin")
    def _returned(_dbapi_connection: Any, record: Any) -> None:
        record.info["returned_at"] = time.monotonic()

    @event.listens_for(engine, "checkout")
    def _ping_if_idle(dbapi_connection: Any, record: Any, _proxy: Any) -> None:
        returned = record.info.get("returned_at")  # none: a connection made just now
        if returned is None or time.monotonic() - returned < PING_IDLE_S:
            return
        try:
            engine.dialect.do_ping(dbapi_connection)
        except engine.dialect.loaded_dbapi.Error as exc:
            if engine.dialect.is_disconnect(exc, dbapi_connection, None):
                raise DisconnectionError("the pooled connection was closed") from exc
            raise


PG_CONNECT_TIMEOUT_S = 10
"""How long a new PostgreSQL connection may take (unless the URL sets ``connect_timeout``): an
unreachable host fails in this time (at start, and per request in an outage) instead of
hanging for the kernel's TCP timeout."""


SQLITE_BUSY_TIMEOUT_S = 30.0
"""How long a SQLite write waits for another writer before the request fails with 503."""
_WRITE_PREFIXES = ("INSERT", "UPDATE", "DELETE", "REPLACE")
_per_file = threading.Lock()  # guards the per-file registries below


class WriterQueue:
    """One SQLite file's writers, in line: threads of this process on a lock, processes (the
    other workers) on an ``flock`` of a file beside the database.

    SQLite admits one writer at a time; a writer that finds the file locked sleeps in
    SQLite's busy handler with growing back-off (up to 100 ms a try), which under load
    turns into second-long tail latencies. Waiting here instead hands the write over the
    moment the previous transaction ends. A writer holds the queue from its first write to
    its commit or rollback; a process that dies holding it lets go with its file.
    """

    def __init__(self, lock_path: str | None) -> None:
        self._threads = threading.Lock()
        self._fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o600) if lock_path else None

    def acquire(self) -> None:
        if not self._threads.acquire(timeout=SQLITE_BUSY_TIMEOUT_S):
            raise sqlite3.OperationalError("database is locked")
        if self._fd is not None:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_EX)
            except BaseException:
                self._threads.release()
                raise

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        self._threads.release()

    def locked(self) -> bool:
        return self._threads.locked()


_writer_queues: dict[str | None, WriterQueue] = {}


def writer_queue(path: str | None) -> WriterQueue:
    """The process's WriterQueue for a database file (None: in-memory databases)."""
    key = os.path.realpath(path) if path else None
    with _per_file:
        if key not in _writer_queues:
            _writer_queues[key] = WriterQueue(f"{key}-writer.lock" if key else None)
        return _writer_queues[key]


class GroupCommit:
    """Durable SQLite commits at one fsync of the write-ahead log for many of them.

    With ``synchronous=FULL`` every commit fsyncs the WAL while holding the file's write
    lock, so a file takes at most one commit per fsync (about 340/s on this disk). Here
    connections run ``synchronous=NORMAL`` (a commit writes the WAL without syncing it) and
    each committing thread then waits, outside the write lock, until an fsync that began
    after its commit has finished. Whoever finds no fsync running starts one for every
    commit made so far; the others wait for it. An acknowledged answer is on disk either
    way; a power cut loses nothing that was acknowledged.
    """

    def __init__(self, wal: str) -> None:
        self.wal = wal
        self._changed = threading.Condition()
        self._committed = 0  # commits this process has made to the file
        self._synced = 0  # of which are known to be on disk
        self._syncing = False
        self.fsyncs = 0

    def committed(self) -> int:
        """Count a finished commit; returns its ticket for ``wait_durable``."""
        with self._changed:
            self._committed += 1
            return self._committed

    def wait_durable(self, ticket: int) -> None:
        with self._changed:
            while self._synced < ticket:
                if self._syncing:
                    self._changed.wait()
                    continue
                self._syncing, target = True, self._committed
                self._changed.release()
                try:
                    self._fsync()
                finally:
                    self._changed.acquire()
                    self._syncing = False
                    self._changed.notify_all()
                self._synced = max(self._synced, target)

    def _fsync(self) -> None:
        try:
            fd = os.open(self.wal, os.O_RDONLY)
        except FileNotFoundError:  # the last connection checkpointed (synced) and removed it
            return
        try:
            os.fsync(fd)
            self.fsyncs += 1
        finally:
            os.close(fd)


_group_commits: dict[str, GroupCommit] = {}


def group_commit(wal: str) -> GroupCommit:
    """The process's one GroupCommit for a WAL file (engines on the same file share it)."""
    key = os.path.realpath(wal)
    with _per_file:
        return _group_commits.setdefault(key, GroupCommit(key))


class WriterQueueConnection(sqlite3.Connection):
    """A SQLite connection whose write transactions wait in their file's WriterQueue."""

    _holds_writer = False
    writers: WriterQueue
    group_commit: GroupCommit | None = None

    def cursor(self, factory: Any = None) -> Any:
        return super().cursor(factory or _WriterQueueCursor)

    def commit(self) -> None:
        wrote = self._holds_writer
        try:
            super().commit()
            ticket = self.group_commit.committed() if wrote and self.group_commit else 0
        finally:
            self._release_writer()
        if ticket:
            self.group_commit.wait_durable(ticket)  # type: ignore[union-attr]

    def rollback(self) -> None:
        try:
            super().rollback()
        finally:
            self._release_writer()

    def close(self) -> None:
        try:
            super().close()
        finally:
            self._release_writer()

    def _take_writer(self) -> None:
        if not self._holds_writer:
            self.writers.acquire()
            self._holds_writer = True

    def _release_writer(self) -> None:
        if self._holds_writer:
            self._holds_writer = False
            self.writers.release()


class _WriterQueueCursor(sqlite3.Cursor):
    def execute(self, sql: str, parameters: Any = (), /) -> Self:
        self._queue_if_write(sql)
        return super().execute(sql, parameters)

    def executemany(self, sql: str, parameters: Any, /) -> Self:
        self._queue_if_write(sql)
        return super().executemany(sql, parameters)

    def _queue_if_write(self, sql: str) -> None:
        if sql.lstrip()[:7].upper().startswith(_WRITE_PREFIXES):
            connection = self.connection
            assert isinstance(connection, WriterQueueConnection)
            connection._take_writer()


def alembic_config(url: str) -> Config:
    """An Alembic config pointing at the packaged migrations (works from any directory)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def migrate(engine: Engine) -> None:
    """Upgrade the database to the newest migration (idempotent, safe for replicas).

    Several workers may start at once: PostgreSQL serializes them with an advisory lock,
    a SQLite file with an exclusive lock on a file beside it.
    """
    with _sqlite_file_lock(engine):
        _upgrade(engine)


@contextmanager
def _sqlite_file_lock(engine: Engine) -> Iterator[None]:
    database = engine.url.database if engine.dialect.name == "sqlite" else None
    if not database or database == ":memory:":
        yield
        return
    with open(f"{database}.migrate.lock", "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _upgrade(engine: Engine) -> None:
    cfg = alembic_config(engine.url.render_as_string(hide_password=False))
    with engine.begin() as connection:
        if engine.dialect.name == "postgresql":
            connection.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_MIGRATION_LOCK})
        cfg.attributes["connection"] = connection
        command.upgrade(cfg, "head")
    log.info("database at %s is migrated", engine.url.render_as_string(hide_password=True))


class UnusableDatabase(ValueError):
    """The database cannot be reached or written at start; the message names the cause and
    what to check, in one sentence."""


def open_database(url: str, upgrade: bool = True) -> Engine:
    """An engine for ``url`` whose database answers (and, with ``upgrade``, is migrated).

    Raises:
        UnusableDatabase: a URL that is malformed, names another kind of database or a
            driver that is not installed (see ``database_url``); PostgreSQL unreachable, a
            wrong password, an unknown role or database; a SQLite file or directory the
            server may not write, a file that is not a SQLite database.

    Example::

        open_database("postgresql+psycopg://app@127.0.0.1:5439/study")
        # UnusableDatabase: the database at 127.0.0.1:5439 cannot be reached: connection
        # refused; is PostgreSQL running and listening there? (PROTOCOMM_DATABASE_URL)
    """
    parsed = database_url(url)
    try:
        engine = make_engine(url)
        if upgrade:
            migrate(engine)
        else:
            with engine.connect():
                pass
    except (OSError, DBAPIError) as exc:
        raise UnusableDatabase(start_failure(parsed, exc)) from exc
    return engine


_SETTING = "PROTOCOMM_DATABASE_URL"
_URL_FORMS = "sqlite:///PATH or postgresql+psycopg://USER:PASSWORD@HOST:5432/DB"
_BACKENDS = ("sqlite", "postgresql")


def database_url(url: str) -> URL:
    """``url`` parsed, when it names a database the service can use: SQLite or PostgreSQL
    through a synchronous driver that is installed.

    Raises:
        UnusableDatabase: what is wrong with ``url``, which is shown with its password
            hidden.

    Example::

        database_url("mysql://app@db.internal/study")
        # UnusableDatabase: PROTOCOMM_DATABASE_URL ('mysql://app@db.internal/study') names a
        # mysql database; the service uses sqlite:///PATH or postgresql+psycopg://...
    """
    shown = f"{_SETTING} ({_without_password(url)!r})"
    try:
        parsed = make_url(url)
    except (ArgumentError, ValueError) as exc:
        # make_url's only ValueError is int() of the port.
        why = "its port is not a number" if isinstance(exc, ValueError) else "no scheme://"
        raise UnusableDatabase(
            f"{shown} is not a database URL ({why}); write it as {_URL_FORMS}"
        ) from exc
    backend = parsed.get_backend_name()
    if backend not in _BACKENDS:
        raise UnusableDatabase(f"{shown} names a {backend} database; the service uses {_URL_FORMS}")
    driver = parsed.drivername.partition("+")[2]  # empty: the dialect's default
    try:
        dialect = parsed.get_dialect()
        driver = driver or dialect.driver
        dialect.import_dbapi()
    except (NoSuchModuleError, ImportError) as exc:
        raise UnusableDatabase(
            f"{shown} asks for the {backend} driver {driver!r}, which is not installed; "
            f"write it as {_URL_FORMS} (psycopg comes with the service)"
        ) from exc
    if dialect.is_async:
        raise UnusableDatabase(
            f"{shown} asks for {driver}, an asyncio driver the service cannot use; "
            f"write it as {_URL_FORMS}"
        )
    return parsed


def _without_password(url: str) -> str:
    """``url`` with what stands between ``user:`` and ``@`` starred out."""
    return re.sub(r"(://[^:/@]*):[^@]*@", r"\1:***@", url, count=1)


_PG_CAUSES: list[tuple[str, str]] = [
    # (pattern in libpq's message, the sentence after "the database at HOST:PORT ")
    (
        r"Connection refused",
        "cannot be reached: connection refused; is PostgreSQL running and listening there?",
    ),
    (
        r"timeout expired|timed out",
        "does not answer (no reply within {timeout} s); check the "
        "host, the port and any firewall between",
    ),
    (
        r'role "(?P<role>[^"]*)" does not exist',
        'has no role "{role}"; create it (createuser {role}) or fix the user name',
    ),
    (
        r'database "(?P<db>[^"]*)" does not exist',
        'has no database "{db}"; create it (createdb {db}) or fix the database name',
    ),
    (
        r"password authentication failed",
        'refused the password of user "{user}"; check the password',
    ),
    (
        r"no password supplied",
        'wants a password for user "{user}" and none was given; add it '
        "as postgresql+psycopg://USER:PASSWORD@HOST/DB",
    ),
    (
        r"no pg_hba.conf entry",
        'does not let user "{user}" in from this host (pg_hba.conf); '
        "ask its administrator or fix the user name",
    ),
]


_NOT_SQLITE = ("file is not a database", "database disk image is malformed")
"""sqlite3's messages for a file that is not (or no longer) a SQLite database."""


def start_failure(url: URL, exc: BaseException) -> str:
    """One sentence saying why ``url``'s database cannot be used and what to check."""
    cause = getattr(exc, "orig", None) or exc
    if url.get_backend_name() == "sqlite":
        return _sqlite_failure(url.database or "", cause)
    cause_text = str(cause)
    where = f"{url.host or 'localhost'}:{url.port or 5432}"
    if re.search(r"failed to resolve host|could not translate host name", cause_text):
        return (
            f"cannot find the database host {url.host!r}: no such name; check the host ({_SETTING})"
        )
    for pattern, sentence in _PG_CAUSES:
        found = re.search(pattern, cause_text)
        if found:
            timeout = url.query.get("connect_timeout", PG_CONNECT_TIMEOUT_S)
            fields = {"user": url.username or "", "timeout": timeout}
            detail = sentence.format(**fields, **found.groupdict())
            return f"the database at {where} {detail} ({_SETTING})"
    first_line = cause_text.strip().splitlines()[0] if cause_text.strip() else type(cause).__name__
    return f"cannot use the database at {where}: {first_line} ({_SETTING})"


def _sqlite_failure(path: str, cause: BaseException) -> str:
    if isinstance(cause, sqlite3.DatabaseError) and str(cause) in _NOT_SQLITE:
        return (
            f"the file {path} is not a SQLite database ({cause}): it holds something else, "
            f"or is encrypted or damaged; set {_SETTING} to the service's database file, or "
            "to a path where none exists yet"
        )
    folder = os.path.dirname(os.path.abspath(path))
    if isinstance(cause, OSError):
        what = f"{(cause.strerror or str(cause)).lower()} on {cause.filename or path}"
    else:
        what = str(cause)
    return (
        f"cannot write the SQLite database {path}: {what}; the server needs write access to "
        f"the file and to its directory {folder} (SQLite keeps its journal and lock files "
        f"there): check their owner and permissions, or set {_SETTING}"
    )


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


def end_reads(session: Session) -> None:
    """End a transaction that has only read with a COMMIT, not the close's ROLLBACK: at every
    ROLLBACK psycopg forgets the statements it has prepared on that connection (and sends
    DEALLOCATE ALL), so a frequent read that ends in one leaves the pool's other requests
    to be parsed and planned again. The same round trip either way."""
    if session.in_transaction():
        session.commit()


def only_reads_from_here(session: Session) -> None:
    """The request's writes are done: end its transaction (end_reads) and read on outside
    one (outside_a_transaction), which spares a BEGIN and a COMMIT. Only where nothing after
    needs a transaction: a lone write (a sign of life) commits by itself, but a pair's lock
    (pairs.lock_pair) holds only within one."""
    end_reads(session)
    outside_a_transaction(session)


def outside_a_transaction(session: Session) -> None:
    """Let ``session``'s reads run without a transaction on PostgreSQL (autocommit): a read
    of one statement then costs one round trip, not three (BEGIN, the statement, and the
    ROLLBACK at the close), and sees what it would see in one (READ COMMITTED gives each
    statement its own snapshot). SQLite's stays as it is. Call it before the first query."""
    if session.get_bind().dialect.name == "postgresql":
        session.connection(execution_options={"isolation_level": "AUTOCOMMIT"})
