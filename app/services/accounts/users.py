"""User accounts: names, Argon2id password hashes (argon2-cffi), roles, disabling.

A password is refused when shorter than 12 characters or in the 30,000 most common
passwords that zxcvbn ships. The last active admin can be neither disabled nor demoted.
"""

from __future__ import annotations

import functools
import re

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.models import User, utcnow
from app.services.accounts import sessions
from app.services.accounts.principal import ADMIN, ROLES, Principal
from app.services.errors import Conflict, Invalid, NotFound

MIN_PASSWORD = 12
MAX_PASSWORD = 1024
"""Longer passwords are refused: hashing megabytes on every login is a denial of service."""
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._@-]{0,63}")

_hasher = PasswordHasher()  # Argon2id with RFC 9106's second recommended parameters
_UNKNOWN_USER_HASH = _hasher.hash("no user has this password")
"""Verified against when the name is unknown, so that a wrong name takes as long as a wrong
password and the two cannot be told apart by timing."""


@functools.cache
def _common_passwords() -> frozenset[str]:
    from zxcvbn.frequency_lists import FREQUENCY_LISTS

    return frozenset(FREQUENCY_LISTS["passwords"])


def check_password(password: str, name: str = "") -> None:
    """Raises Invalid, with a sentence, for a password too weak to accept."""
    if len(password) < MIN_PASSWORD:
        raise Invalid(f"a password needs at least {MIN_PASSWORD} characters")
    if len(password) > MAX_PASSWORD:
        raise Invalid(f"a password may have at most {MAX_PASSWORD} characters")
    named = len(name) >= 3 and name.lower() in password.lower()
    if password.lower() in _common_passwords() or named:
        raise Invalid(
            "that password is one of the most common ones (or holds the user name); choose another"
        )


def check_name(name: str) -> str:
    if not NAME.fullmatch(name):
        raise Invalid(
            "a user name has 1 to 64 letters, digits or . _ @ - and starts with a letter or digit"
        )
    return name


def check_role(role: str) -> str:
    if role not in ROLES:
        raise Invalid(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    return role


def principal(user: User) -> Principal:
    return Principal(user.id, user.name, user.role)


def create_user(session: Session, name: str, password: str, role: str) -> User:
    check_name(name)
    check_role(role)
    check_password(password, name)
    if session.scalar(select(User).where(func.lower(User.name) == name.lower())) is not None:
        raise Conflict(f"a user named {name!r} exists already")
    user = User(name=name, password_hash=_hasher.hash(password), role=role)
    session.add(user)
    try:
        session.commit()
    except IntegrityError:  # the same name (in any case) made at the same moment
        session.rollback()
        raise Conflict(f"a user named {name!r} exists already") from None
    return user


def list_users(session: Session) -> list[User]:
    return list(session.scalars(select(User).order_by(User.name)))


def get_user(session: Session, user_id: int) -> User:
    user = session.get(User, user_id) if 1 <= user_id <= 2**31 - 1 else None
    if user is None:
        raise NotFound(f"no user with id {user_id}")
    return user


def find_user(session: Session, name: str) -> User:
    user = session.scalar(select(User).where(func.lower(User.name) == name.lower()))
    if user is None:
        raise NotFound(f"no user named {name!r}")
    return user


def active_user(session: Session, user_id: int) -> User | None:
    user = session.get(User, user_id)
    return user if user is not None and user.disabled_at is None else None


def check_login(session: Session, name: str, password: str) -> User | None:
    """The active user with this name and password, else None (the same for every reason)."""
    user = session.scalar(select(User).where(func.lower(User.name) == name.strip().lower()))
    stored = user.password_hash if user is not None else _UNKNOWN_USER_HASH
    try:
        _hasher.verify(stored, password[:MAX_PASSWORD])
    except (VerificationError, InvalidHashError):
        return None
    if user is None or user.disabled_at is not None:
        return None
    if _hasher.check_needs_rehash(user.password_hash):  # the library's parameters grew
        user.password_hash = _hasher.hash(password)
        session.commit()
    return user


def _other_admins(session: Session, user: User) -> int:
    query = select(func.count()).where(
        User.role == ADMIN, User.disabled_at.is_(None), User.id != user.id
    )
    return session.scalar(query) or 0


def _keep_an_admin(session: Session, user: User, what: str) -> None:
    if user.role == ADMIN and user.disabled_at is None and not _other_admins(session, user):
        raise Conflict(f"{user.name} is the last admin: make another admin before {what}")


def set_role(session: Session, user: User, role: str) -> User:
    check_role(role)
    if role != ADMIN:
        _keep_an_admin(session, user, "changing their role")
    user.role = role
    session.commit()
    return user


def disable_user(session: Session, user: User) -> User:
    """The user logs in no more; their sessions end and their tokens stop at once."""
    _keep_an_admin(session, user, "disabling them")
    user.disabled_at = user.disabled_at or utcnow()
    sessions.end_user_sessions(session, user.id)
    session.commit()
    return user


def enable_user(session: Session, user: User) -> User:
    user.disabled_at = None
    session.commit()
    return user


def reset_password(session: Session, user: User, password: str) -> User:
    """A new password; every session the user had ends."""
    check_password(password, user.name)
    user.password_hash = _hasher.hash(password)
    sessions.end_user_sessions(session, user.id)
    session.commit()
    return user


def describe_user(user: User) -> str:
    """One line of ``protocomm users list``."""
    state = f"disabled {user.disabled_at:%Y-%m-%d}" if user.disabled_at else "active"
    return f"{user.name}\t{user.role}\t{state}\tcreated {user.created_at:%Y-%m-%d}"
