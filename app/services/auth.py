"""Experimenter authentication and the per-deployment secrets kept in the database.

The admin token comes from ``PROTOCOMM_ADMIN_TOKEN`` or, when that is empty, is
generated at first start, logged once, and only its hash is stored. The cookie
signing key, the completion-code key and the worker-id salt are generated once and
shared by every worker and replica through the database.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
from dataclasses import dataclass

from itsdangerous import BadSignature, URLSafeTimedSerializer
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.models import Secret

log = logging.getLogger(__name__)

COOKIE = "protocomm_admin"
COOKIE_MAX_AGE = 12 * 3600
COMPLETION_KEY = "completion_key"
"""The secrets row behind participants' completion codes (app.services.completion)."""


@dataclass(frozen=True)
class Secrets:
    admin_token_sha256: str
    signing_key: str
    worker_salt: str

    def check_token(self, token: str) -> bool:
        digest = hashlib.sha256(token.encode()).hexdigest()
        return hmac.compare_digest(digest, self.admin_token_sha256)

    def serializer(self) -> URLSafeTimedSerializer:
        return URLSafeTimedSerializer(self.signing_key, salt="admin-login")

    def admin_cookie(self) -> str:
        return self.serializer().dumps({"admin": True})

    def valid_cookie(self, value: str) -> bool:
        try:
            data = self.serializer().loads(value, max_age=COOKIE_MAX_AGE)
        except BadSignature:
            return False
        return isinstance(data, dict) and data.get("admin") is True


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
        _get_or_create(session, COMPLETION_KEY, secrets.token_urlsafe(32))
        salt = (
            settings.worker_id_salt
            or _get_or_create(session, "worker_salt", secrets.token_hex(16))[0]
        )
    return Secrets(token_hash, signing_key, salt)
