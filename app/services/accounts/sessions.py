"""A user's server-side login sessions (the ``admin_sessions`` rows with their user id):
opened by app.services.auth, ended here on logout of every browser, a password change or
when the user is disabled."""

from __future__ import annotations

from sqlalchemy import delete
from sqlalchemy.orm import Session

from app.models import AdminSession


def end_user_sessions(session: Session, user_id: int) -> None:
    """Every login of ``user_id`` opens nothing any more (the caller commits)."""
    session.execute(delete(AdminSession).where(AdminSession.user_id == user_id))
