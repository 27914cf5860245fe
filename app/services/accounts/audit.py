"""The append-only audit trail: who did what, when, from which address.

The service only ever adds lines (there is no code that changes or deletes one); a line
names its user and study by id and keeps the user's name as it was, so it outlives both.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import AuditEntry
from app.services.accounts.principal import Principal
from app.services.export import to_csv

ACTIONS = (
    "login",
    "login_failed",
    "logout",
    "study_created",
    "study_edited",
    "study_opened",
    "study_paused",
    "study_closed",
    "study_archived",
    "study_restored",
    "study_duplicated",
    "study_deleted",
    "export",
    "pilot_run",
    "pilots_cleared",
    "user_created",
    "user_disabled",
    "user_enabled",
    "user_role_changed",
    "password_changed",
    "member_added",
    "member_removed",
    "token_created",
    "token_revoked",
)
COLUMNS = ("id", "at", "actor", "user_id", "action", "study_id", "detail", "address")
SHOWN = 500
"""Newest lines an audit page shows; audit.csv has them all."""


def record(
    session: Session,
    who: Principal,
    action: str,
    study_id: int | None = None,
    **detail: Any,
) -> None:
    """Add a line (and commit it). ``who`` with ``user_id`` None and a name other than the
    admin token's is a failed login's claimed name."""
    assert action in ACTIONS, action
    session.add(
        AuditEntry(
            user_id=who.user_id,
            actor=who.name[:64],
            action=action,
            study_id=study_id,
            detail=detail or None,
            address=who.address[:64] or None,
        )
    )
    session.commit()


def entries(
    session: Session, study_id: int | None = None, limit: int | None = SHOWN
) -> list[AuditEntry]:
    """The trail, newest first: all of it, or the lines about one study."""
    query = select(AuditEntry).order_by(AuditEntry.id.desc())
    if study_id is not None:
        query = query.where(AuditEntry.study_id == study_id)
    return list(session.scalars(query.limit(limit)))


def describe(entry: AuditEntry) -> str:
    """A line's details as ``key=value`` words (the pages and the CSV)."""
    return " ".join(f"{k}={v}" for k, v in sorted((entry.detail or {}).items()))


def _rows(lines: list[AuditEntry]) -> Iterator[dict[str, object]]:
    for e in reversed(lines):  # oldest first, as a log reads
        yield {
            "id": e.id,
            "at": e.at.isoformat(),
            "actor": e.actor,
            "user_id": e.user_id,
            "action": e.action,
            "study_id": e.study_id,
            "detail": describe(e),
            "address": e.address,
        }


def audit_csv(session: Session, study_id: int | None = None) -> str:
    """audit.csv: every line, or one study's, oldest first."""
    return to_csv(_rows(entries(session, study_id, limit=None)), COLUMNS)
