"""The service's database and resources outside a web server, for CLI commands."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from sqlalchemy.orm import Session

from app import db
from app.config import Settings, read_settings
from app.services.assets.resources import Resources


@contextmanager
def database_session(settings: Settings | None = None) -> Iterator[Session]:
    """A session on the configured (migrated) database."""
    # Raises InvalidSettings or db.UnusableDatabase (one sentence, exit 2 in the CLI) for
    # a setting or a database it cannot use.
    settings = settings or read_settings(preload_embedder=False)
    engine = db.open_database(settings.resolved_database_url, upgrade=settings.auto_migrate)
    try:
        with db.session_factory(engine)() as session:
            yield session
    finally:
        engine.dispose()


@contextmanager
def service_session(settings: Settings | None = None) -> Iterator[tuple[Session, Resources]]:
    """A session on the configured (migrated) database and the installed resources."""
    settings = settings or read_settings(preload_embedder=False)
    with database_session(settings) as session:
        yield session, Resources.load(settings)
