"""API keys of the listener, embed and image endpoints (``PROTOCOMM_API_ACCESS=keys``).

Two kinds, both sent as ``Authorization: Bearer KEY``: the keys listed in
``PROTOCOMM_API_KEYS``, and keys an experimenter creates through ``/api/v1/api-keys``.
A created key reads ``pc_<id>_<secret>``; only its SHA-256 is kept, in the ``secrets``
table under ``api_key:<id>``, so a key is shown once, when it is created.

A created key may be a *browser key*: one with ``origins``, for an experiment page that
must carry its key in its own source. It opens the same endpoints as any key (never the
experimenters' API), but only for requests whose ``Origin`` header is one of its origins.
Browsers always send the page's true origin, so a key copied out of a page's source is
refused on every other site's pages; a script outside a browser can claim any origin, so
a browser key is a published key, and a caption quota per key is what bounds its use.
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
    """A created key, without the key: its id, what it is for, when it was created, and for
    a browser key the origins of the pages that may use it."""

    id: str
    label: str
    created_at: datetime
    origins: list[str] | None = None


@dataclass(frozen=True)
class Grant:
    """What a valid key opens: its id (the quota and fair-share unit) and, for a browser
    key, the page origins it works from (None: any client)."""

    id: str
    origins: tuple[str, ...] | None = None

    def admits(self, origin: str | None) -> bool:
        """Whether a request with this ``Origin`` header (None: none sent) may use the key."""
        return self.origins is None or (origin is not None and origin.lower() in self.origins)


def _sha256(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def _info(row: Secret) -> ApiKeyInfo:
    stored = json.loads(row.value)
    return ApiKeyInfo(
        row.name.removeprefix(ROW_PREFIX),
        stored["label"],
        datetime.fromisoformat(stored["created_at"]),
        stored.get("origins"),
    )


def check_origins(origins: list[str], allowed: list[str]) -> list[str]:
    """A browser key's origins, lowercased; each must be one the service answers across
    origins (``allowed``, ``PROTOCOMM_CORS_ORIGINS``), or the key could never be used.

    Raises: Invalid for an empty list, or an origin that is not allowed.
    """
    if not origins:
        raise Invalid("origins lists the pages' origins, e.g. ['https://lab.example.org']")
    lowered = [origin.lower() for origin in origins]
    missing = [o for o in lowered if o not in allowed and allowed != ["*"]]
    if missing:
        raise Invalid(
            f"{', '.join(missing)} is not in PROTOCOMM_CORS_ORIGINS, so its pages cannot call "
            "the service at all: add it there (and restart) before creating its browser key"
        )
    return lowered


def create_key(
    session: Session, label: str, origins: list[str] | None = None
) -> tuple[ApiKeyInfo, str]:
    """A new key for ``label`` (who or what uses it), a browser key if ``origins`` are
    given (already checked by ``check_origins``): (its description, the key itself)."""
    label = label.strip()
    if not label or len(label) > MAX_LABEL_CHARS:
        raise Invalid(f"label must be 1 to {MAX_LABEL_CHARS} characters (who uses the key)")
    key_id = secrets.token_hex(6)
    key = f"{KEY_PREFIX}{key_id}_{secrets.token_urlsafe(24)}"
    created = datetime.now(UTC).replace(microsecond=0)
    value: dict[str, object] = {
        "sha256": _sha256(key),
        "label": label,
        "created_at": created.isoformat(),
    }
    if origins is not None:
        value["origins"] = origins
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
    """Which bearer tokens are API keys, and what each opens (``Grant``).

    Keys from ``PROTOCOMM_API_KEYS`` are known at once (id ``env-`` and 8 hex digits of
    their hash; never browser keys). A created key is looked up in the database by its
    id; a key found is remembered ``remember_s`` seconds, so a key revoked through another
    worker is refused there within that time (at once by the worker that revoked it).
    """

    def __init__(
        self,
        configured: list[str],
        sessions: sessionmaker[Session],
        remember_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._configured = {_sha256(k): Grant(f"env-{_sha256(k)[:8]}") for k in configured}
        self._sessions, self.remember_s, self._clock = sessions, remember_s, clock
        self._found: dict[str, tuple[Grant, float]] = {}  # key hash -> (grant, until)
        self._lock = threading.Lock()

    def known(self, key: str) -> Grant | None:
        """The key's grant if it is configured or was found lately; None if a lookup is
        needed (``identify``) or the key is not one."""
        digest = _sha256(key)
        if digest in self._configured:
            return self._configured[digest]
        with self._lock:
            found = self._found.get(digest)
        return found[0] if found and found[1] > self._clock() else None

    def identify(self, key: str) -> Grant | None:
        """The key's grant, or None when it is no valid key; may query the database (call
        it from a thread, not the event loop)."""
        if (grant := self.known(key)) is not None:
            return grant
        parts = key.removeprefix(KEY_PREFIX).split("_", 1)
        if not key.startswith(KEY_PREFIX) or len(parts) != 2:
            return None
        with self._sessions() as session:
            row = session.get(Secret, ROW_PREFIX + parts[0])
            stored = json.loads(row.value) if row is not None else {}
        digest = _sha256(key)
        if not hmac.compare_digest(stored.get("sha256", ""), digest):
            return None
        origins = stored.get("origins")
        grant = Grant(parts[0], tuple(origins) if origins is not None else None)
        with self._lock:
            self._found[digest] = (grant, self._clock() + self.remember_s)
        return grant

    def forget(self, key_id: str) -> None:
        """Stop remembering a revoked key."""
        with self._lock:
            self._found = {d: f for d, f in self._found.items() if f[0].id != key_id}
