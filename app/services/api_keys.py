"""API keys of the listener, embed and image endpoints (``PROTOCOMM_API_ACCESS=keys``).

Two kinds, both sent as ``Authorization: Bearer KEY``: the keys listed in
``PROTOCOMM_API_KEYS``, and keys an experimenter creates through ``/api/v1/api-keys``.
A created key reads ``pc_<id>_<secret>``; only its SHA-256 is kept, in the ``secrets``
table under ``api_key:<id>``, so a key is shown once, when it is created.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.models import Secret
from app.services.errors import Invalid, NotFound

ROW_PREFIX = "api_key:"
KEY_PREFIX = "pc_"
MAX_LABEL_CHARS = 100


@dataclass(frozen=True)
class ApiKeyInfo:
    """A created key, without the key: its id, what it is for, when it was created."""

    id: str
    label: str
    created_at: datetime


def _sha256(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def _info(row: Secret) -> ApiKeyInfo:
    stored = json.loads(row.value)
    return ApiKeyInfo(
        row.name.removeprefix(ROW_PREFIX),
        stored["label"],
        datetime.fromisoformat(stored["created_at"]),
    )


def create_key(session: Session, label: str) -> tuple[ApiKeyInfo, str]:
    """A new key for ``label`` (who or what uses it): (its description, the key itself)."""
    label = label.strip()
    if not label or len(label) > MAX_LABEL_CHARS:
        raise Invalid(f"label must be 1 to {MAX_LABEL_CHARS} characters (who uses the key)")
    key_id = secrets.token_hex(6)
    key = f"{KEY_PREFIX}{key_id}_{secrets.token_urlsafe(24)}"
    created = datetime.now(UTC).replace(microsecond=0)
    value = {"sha256": _sha256(key), "label": label, "created_at": created.isoformat()}
    row = Secret(name=ROW_PREFIX + key_id, value=json.dumps(value))
    session.add(row)
    session.commit()
    return _info(row), key


def list_keys(session: Session) -> list[ApiKeyInfo]:
    """The created keys, oldest first."""
    rows = session.scalars(select(Secret).where(Secret.name.startswith(ROW_PREFIX)))
    return sorted((_info(row) for row in rows), key=lambda k: (k.created_at, k.id))


def revoke_key(session: Session, key_id: str) -> None:
    """Delete a created key; requests with it are refused from then on."""
    row = session.get(Secret, ROW_PREFIX + key_id)
    if row is None:
        raise NotFound(f"no API key {key_id!r}; GET /api/v1/api-keys lists them")
    session.delete(row)
    session.commit()


class ApiKeys:
    """Which bearer tokens are API keys, and each one's id (the quota and fair-share unit).

    Keys from ``PROTOCOMM_API_KEYS`` are known at once (id ``env-`` and 8 hex digits of
    their hash). A created key is looked up in the database by its id; a key found is
    remembered ``remember_s`` seconds, so a key revoked through another worker is refused
    there within that time (at once by the worker that revoked it).
    """

    def __init__(
        self,
        configured: list[str],
        sessions: sessionmaker[Session],
        remember_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._configured = {_sha256(k): f"env-{_sha256(k)[:8]}" for k in configured}
        self._sessions, self.remember_s, self._clock = sessions, remember_s, clock
        self._found: dict[str, tuple[str, float]] = {}  # key hash -> (id, until)
        self._lock = threading.Lock()

    def known(self, key: str) -> str | None:
        """The key's id if it is configured or was found lately; None if a lookup is needed
        (``identify``) or the key is not one."""
        digest = _sha256(key)
        if digest in self._configured:
            return self._configured[digest]
        with self._lock:
            found = self._found.get(digest)
        return found[0] if found and found[1] > self._clock() else None

    def identify(self, key: str) -> str | None:
        """The key's id, or None when it is no valid key; may query the database (call it
        from a thread, not the event loop)."""
        if (key_id := self.known(key)) is not None:
            return key_id
        parts = key.removeprefix(KEY_PREFIX).split("_", 1)
        if not key.startswith(KEY_PREFIX) or len(parts) != 2:
            return None
        with self._sessions() as session:
            row = session.get(Secret, ROW_PREFIX + parts[0])
            stored = json.loads(row.value)["sha256"] if row is not None else ""
        digest = _sha256(key)
        if not hmac.compare_digest(stored, digest):
            return None
        with self._lock:
            self._found[digest] = (parts[0], self._clock() + self.remember_s)
        return parts[0]

    def forget(self, key_id: str) -> None:
        """Stop remembering a revoked key."""
        with self._lock:
            self._found = {d: f for d, f in self._found.items() if f[0] != key_id}
