"""Personal API tokens: named, with an expiry, shown once, stored as their SHA-256 (they are
32 random bytes: a fast hash is enough), revocable. A token acts as its user: their role and
memberships, and only while the user is active."""

from __future__ import annotations

import hashlib
import secrets
from datetime import timedelta

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import User, UserToken, utcnow
from app.services.auth import aware
from app.services.errors import Invalid, NotFound

PREFIX = "pcu_"
"""Starts every personal token, so that a leaked one is recognised (secret scanners)."""
MAX_DAYS = 366
DEFAULT_DAYS = 90
MAX_NAME = 100


def _digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def looks_personal(token: str) -> bool:
    return token.startswith(PREFIX)


def create_token(session: Session, user: User, name: str, days: int) -> tuple[UserToken, str]:
    """A new token of ``user`` valid ``days`` days; returns its row and the token (the only
    time it is seen)."""
    name = name.strip()
    if not 1 <= len(name) <= MAX_NAME:
        raise Invalid(f"a token needs a name of 1 to {MAX_NAME} characters (what uses it)")
    if not 1 <= days <= MAX_DAYS:
        raise Invalid(f"a token's expiry is 1 to {MAX_DAYS} days, got {days}")
    token = PREFIX + secrets.token_urlsafe(32)
    now = utcnow()
    row = UserToken(
        user_id=user.id,
        name=name,
        token_sha256=_digest(token),
        created_at=now,
        expires_at=now + timedelta(days=days),
    )
    session.add(row)
    session.commit()
    return row, token


def list_tokens(session: Session, user_id: int) -> list[UserToken]:
    query = select(UserToken).where(UserToken.user_id == user_id).order_by(UserToken.id.desc())
    return list(session.scalars(query))


def revoke_token(session: Session, user_id: int, token_id: int) -> UserToken:
    """Revoke one of ``user_id``'s tokens: it opens nothing from the next request on."""
    row = session.get(UserToken, token_id) if 1 <= token_id <= 2**31 - 1 else None
    if row is None or row.user_id != user_id:
        raise NotFound(f"you have no token with id {token_id}")
    row.revoked_at = row.revoked_at or utcnow()
    session.commit()
    return row


def user_of(session: Session, token: str) -> User | None:
    """The active user an unexpired, unrevoked token belongs to, else None."""
    row = session.scalar(select(UserToken).where(UserToken.token_sha256 == _digest(token)))
    if row is None or row.revoked_at is not None or aware(row.expires_at) <= utcnow():
        return None
    user = session.get(User, row.user_id)
    return user if user is not None and user.disabled_at is None else None


def is_live(row: UserToken) -> bool:
    return row.revoked_at is None and aware(row.expires_at) > utcnow()
