"""Experimenter authentication and the per-deployment secrets kept in the database.

The admin token comes from ``PROTOCOMM_ADMIN_TOKEN`` or, when that is empty, is
generated at first start, logged once, and only its hash is stored. The cookie
signing key, the completion-code key and the worker-id salt are generated once and
shared by every worker and replica through the database.

A login opens a server-side session: the browser's cookie holds a random id, the
``admin_sessions`` table only its SHA-256. Logout deletes the row; each row records a
fingerprint of the admin token it was opened with, so a changed token ends every session.
A browser that once logged in also keeps a signed *device cookie* (OWASP's "device
cookies" against brute force): app.services.throttle counts its failures on their own.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

from itsdangerous import BadData, URLSafeTimedSerializer
from sqlalchemy import delete
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.models import AdminSession, Secret, utcnow

log = logging.getLogger(__name__)

COOKIE = "protocomm_admin"
COOKIE_MAX_AGE = 12 * 3600
"""Seconds an admin session lasts from its login."""
DEVICE_COOKIE = "protocomm_device"
DEVICE_MAX_AGE = 90 * 24 * 3600
"""Seconds a device cookie is honored after the login that issued it."""
COMPLETION_KEY = "completion_key"
"""The secrets row behind participants' completion codes (app.services.participation.completion)."""


@dataclass(frozen=True)
class Secrets:
    admin_token_sha256: str
    signing_key: str
    worker_salt: str
    completion_key: str
    """The secret behind participants' completion codes (app.services.participation.completion)."""

    def check_token(self, token: str) -> bool:
        digest = hashlib.sha256(token.encode()).hexdigest()
        return hmac.compare_digest(digest, self.admin_token_sha256)

    @property
    def credential(self) -> str:
        """Fingerprint of the admin token, stored with each session it opens."""
        key = self.signing_key.encode()
        return hmac.new(key, self.admin_token_sha256.encode(), hashlib.sha256).hexdigest()

    def _devices(self) -> URLSafeTimedSerializer:
        return URLSafeTimedSerializer(self.signing_key, salt="admin-device")

    def device_cookie(self) -> str:
        """A new signed device cookie (a random device id)."""
        return self._devices().dumps({"device": secrets.token_urlsafe(16)})

    def device_id(self, value: str) -> str | None:
        """The device id in a genuine, unexpired device cookie, else None."""
        try:
            data = self._devices().loads(value, max_age=DEVICE_MAX_AGE)
        except BadData:
            return None
        device = data.get("device") if isinstance(data, dict) else None
        return device if isinstance(device, str) else None


def _id_hash(cookie: str) -> str:
    return hashlib.sha256(cookie.encode()).hexdigest()


def open_session(session: Session, keys: Secrets, user_id: int | None = None) -> str:
    """Store a new session of ``user_id`` (None: the admin token's), forgetting expired
    ones; returns the cookie's value."""
    now = utcnow()
    session.execute(delete(AdminSession).where(AdminSession.expires_at <= now))
    cookie = secrets.token_urlsafe(32)
    expires = now + timedelta(seconds=COOKIE_MAX_AGE)
    session.add(
        AdminSession(
            id_sha256=_id_hash(cookie),
            credential=keys.credential,
            user_id=user_id,
            created_at=now,
            expires_at=expires,
        )
    )
    session.commit()
    return cookie


def live_session(session: Session, keys: Secrets, cookie: str) -> AdminSession | None:
    """The unexpired session ``cookie`` names, opened under the current admin token."""
    row = session.get(AdminSession, _id_hash(cookie))
    if row is None or not hmac.compare_digest(row.credential, keys.credential):
        return None
    return row if aware(row.expires_at) > utcnow() else None


def aware(moment: datetime) -> datetime:
    """A stored time with its zone: SQLite keeps no offset, and every stored time is UTC."""
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=UTC)


def close_session(session: Session, cookie: str) -> None:
    """Logout: the session ``cookie`` names opens nothing any more."""
    session.execute(delete(AdminSession).where(AdminSession.id_sha256 == _id_hash(cookie)))
    session.commit()


def _get_or_create(session: Session, name: str, make: str) -> tuple[str, bool]:
    row = session.get(Secret, name)
    if row is not None:
        return row.value, False
    session.add(Secret(name=name, value=make))
    try:
        session.commit()
        return make, True
    except IntegrityError:  # another worker created it first
        session.rollback()
        row = session.get(Secret, name)
        assert row is not None
        return row.value, False


def load_secrets(factory: sessionmaker[Session], settings: Settings) -> Secrets:
    """Read (or create once) the deployment's secrets; logs a generated admin token once."""
    with factory() as session:
        if settings.admin_token:
            token_hash = hashlib.sha256(settings.admin_token.encode()).hexdigest()
        else:
            fresh = secrets.token_urlsafe(24)
            token_hash, created = _get_or_create(
                session, "admin_token_sha256", hashlib.sha256(fresh.encode()).hexdigest()
            )
            if created:
                log.warning(
                    "generated the admin token (shown only this once; set PROTOCOMM_ADMIN_TOKEN "
                    "to choose your own): %s",
                    fresh,
                )
        signing_key, _ = _get_or_create(session, "signing_key", secrets.token_urlsafe(32))
        # Its own key, so that rotating the cookie key never changes an issued code.
        completion_key, _ = _get_or_create(session, COMPLETION_KEY, secrets.token_urlsafe(32))
        salt = (
            settings.worker_id_salt
            or _get_or_create(session, "worker_salt", secrets.token_hex(16))[0]
        )
        keys = Secrets(token_hash, signing_key, salt, completion_key)
        # Sessions opened with another admin token would be refused anyway: forget them.
        session.execute(delete(AdminSession).where(AdminSession.credential != keys.credential))
        session.commit()
    return keys
