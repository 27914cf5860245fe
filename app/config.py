"""The service's settings: one pydantic-settings class read from ``PROTOCOMM_*`` variables."""

from __future__ import annotations

import ipaddress
import json
import os
import re
from pathlib import Path
from typing import Annotated, Any, Literal

import limits.storage
import limits.util
from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from agents import data, registry

REPO_ROOT = Path(__file__).resolve().parent.parent
MTURK_FRAME_ANCESTORS = ("'self'", "https://worker.mturk.com", "https://workersandbox.mturk.com")
"""The sites that frame an MTurk ExternalQuestion (live and sandbox), and the service itself."""
MTURK_SUBMIT_ORIGINS = ("https://www.mturk.com", "https://workersandbox.mturk.com")
"""MTurk's ``turkSubmitTo`` values: where a finished assignment is posted (live, sandbox)."""
CSP_SOURCE = re.compile(r"^('self'|'none'|https?://[A-Za-z0-9.\-*]+(:\d{1,5})?)$")
"""A host source or keyword of CSP frame-ancestors (no paths, separators or quotes)."""
ORIGIN = re.compile(r"^https?://[A-Za-z0-9.\-]+(:\d{1,5})?$", re.IGNORECASE)


ListSetting = Annotated[list[str], NoDecode]
"""A list setting: a JSON list or comma-separated items (``Settings._list``)."""
LIST_SETTINGS = (
    "api_keys",
    "frame_ancestors",
    "extra_turk_submit_origins",
    "cors_origins",
    "trusted_proxies",
)


class Settings(BaseSettings):
    """Everything the service reads from its environment (prefix ``PROTOCOMM_``)."""

    model_config = SettingsConfigDict(env_prefix="PROTOCOMM_", extra="ignore")

    environment: Literal["development", "production"] = "development"
    """``production`` refuses weak admin tokens and requires an explicit database URL."""
    data_dir: Path = Field(default_factory=data.data_dir)
    """Where the CIFAR-10 cache lives (the same folder `protocomm data import` writes)."""
    models_dir: Path = Field(default_factory=registry.models_dir)
    """The registry's models directory (teams, features, language PCA)."""
    database_url: str = ""
    """SQLAlchemy URL; empty means the SQLite file ``<data_dir>/protocomm.db``."""
    admin_token: str = ""
    """The experimenters' login token; empty: generated at first start and logged once."""
    hash_worker_ids: bool = False
    """Store platform ids (worker, Prolific session) only as salted SHA-256 hashes.

    MTurk's assignment and HIT ids stay as given: the submit back to MTurk and approving
    the work need them, and they name a task, not a person."""
    worker_id_salt: str = ""
    """Salt for hashed worker ids; empty: a random salt generated once and kept in the database."""
    auto_migrate: bool = True
    """Run the Alembic migrations to head at start."""
    preload_embedder: bool = True
    """Load Sentence-BERT at start (about 7 s) instead of on the first request that needs it."""
    default_team: str = ""
    """The listener team used by the listener API when a request names none."""
    max_caption_chars: int = 500
    """Longest caption the listener API accepts."""
    max_label_chars: int = 60
    """Longest single label a participant may type in caption collection."""
    max_batch: int = 256
    """Most items in one batch listener request."""
    api_access: Literal["open", "keys"] = "open"
    """Who may use the listener, embed and image API (``/api/v1/listener/*``,
    ``/api/v1/embed``, ``/api/v1/images``, ``/images/*.png``): ``open``, anyone (local use);
    ``keys``, only requests with an API key or the admin token (``Authorization: Bearer``)."""
    api_keys: ListSetting = Field(default_factory=list)
    """API keys accepted besides those created at ``/api/v1/api-keys``, as JSON:
    ``'["a-key-of-16-or-more-characters"]'``."""
    caption_quota_per_key: str = ""
    """Captions one API key may send, as ``limits`` rates (``"600/minute"``, several joined
    by ``;``). The unit is a caption heard over one pair of pictures: a predict counts 1, a
    batch of 256 counts 256, an embed of n texts n, a choose among k pictures k(k-1)/2 (its
    listener hears every pair: 45 for 10), a speaker map 1. Empty: no quota. The admin token
    has none."""
    caption_quota_per_address: str = ""
    """Captions one client address may send (an IPv6 client: its /64), as for
    ``caption_quota_per_key``; with or without a key. Empty: no quota."""
    quota_storage: str = "memory://"
    """Where the quotas count (a ``limits`` storage URI): ``memory://`` counts in each worker
    on its own; ``redis://host:6379`` shares the counts among workers and replicas."""
    redis_url: str | None = None
    """Games between people: a Redis server (``redis://host:6379``) that carries the live
    announcements between workers and hosts; empty: the pages' streams poll the database."""
    threads: int = Field(default=4, ge=1)
    """Threads per worker running the routes' database work (requests beyond wait in order).

    Few: every thread contends for the one GIL of its worker, and in the load benchmark
    (2 workers, 32 clients) 4 threads saved 427-501 answers/s on SQLite and 296-324 on
    PostgreSQL where anyio's default 40 saved 312-356 and 218-235 (interleaved runs)."""
    torch_threads: int = Field(default=0, ge=0)
    """Threads per worker for Sentence-BERT (torch's, or ONNX Runtime's with the ``onnx``
    encoders); 0: the cores shared among the ``WEB_CONCURRENCY`` workers (uvicorn's variable
    for ``--workers``; `protocomm serve` sets it)."""
    encoder: Literal["onnx", "onnx-int8", "torch"] = "onnx"
    """What runs Sentence-BERT (MiniLM): ``onnx``, ONNX Runtime on an export of the packaged
    weights, made on first use and cached in ``<data_dir>/onnx`` (checked by sha256; the
    embeddings of ``torch`` within 1e-5); ``onnx-int8``, that export quantized to int8
    (faster, but tokens drift: docs/benchmarks.md); ``torch``, a TorchScript trace of the
    torch model. Where ONNX Runtime cannot run, one warning says why and ``torch`` runs."""
    header_timeout_s: float = Field(default=10.0, gt=0)
    """Seconds a client has to send a request's headers, from the connection's opening (or
    a later request's first byte); then 408 and the connection is closed (slowloris)."""
    body_timeout_s: float = Field(default=30.0, gt=0)
    """Seconds a client has to send a request's body once its headers are in (1 MiB in 30 s
    is 35 kB/s); then 408 and the connection is closed."""
    keep_alive_timeout_s: float = Field(default=5.0, gt=0)
    """Seconds an idle keep-alive connection stays open after a response."""
    send_timeout_s: float = Field(default=30.0, gt=0)
    """Seconds a response may wait for a client that has stopped reading it (the worker's
    send buffer full); then the connection is dropped."""
    max_connections: int = Field(default=500, ge=1)
    """Open connections each worker serves; a request on one more gets 503 and Retry-After."""
    max_header_bytes: int = Field(default=64 * 1024, ge=1024)
    """Bytes a request's line and headers may take (64 KiB; nginx reads 32 KiB by default);
    a request with more gets 431 and the connection is closed, and headers that never end
    are cut off there (a worker would otherwise keep all of them in memory)."""
    max_headers: int = Field(default=100, ge=1)
    """Headers one request may carry (as gunicorn and Apache allow); one more: 431, close."""
    frame_ancestors: ListSetting = Field(default_factory=lambda: list(MTURK_FRAME_ANCESTORS))
    """Who may show the participant pages in a frame (CSP ``frame-ancestors`` sources):
    MTurk's worker and sandbox sites, which frame an ExternalQuestion HIT. Admin pages are
    never framed. Set as JSON, ``PROTOCOMM_FRAME_ANCESTORS='["'self'", "https://..."]'``,
    or comma-separated, ``'self', https://...``."""
    extra_turk_submit_origins: ListSetting = Field(default_factory=list)
    """Origins accepted as MTurk's ``turkSubmitTo`` besides MTurk's own (live and sandbox),
    e.g. a local stand-in for tests: ``http://localhost:8100`` (a list: comma-separated or
    JSON, ``'["http://localhost:8100"]'``)."""
    cors_origins: ListSetting = Field(default_factory=list)
    """Origins of the experiment pages (jsPsych on JATOS, Pavlovia, a lab's own site) whose
    scripts may call the listener, embed, image, speaker and teams endpoints (CORS), as
    JSON: ``'["https://lab.example.org"]'``, or ``'["*"]'`` for any page. Empty: no
    cross-origin access. Admin and participant routes never answer other origins."""
    trusted_proxies: ListSetting = Field(default_factory=list)
    """Addresses (or networks, or ``*``) of the reverse proxies whose ``X-Forwarded-For``,
    ``X-Forwarded-Proto`` and ``X-Forwarded-Host`` are believed, as JSON:
    ``'["127.0.0.1"]'``. Empty: no forwarded header is believed, the client is the
    connection's own address and the host is the ``Host`` header."""
    templates_dir: Path = REPO_ROOT / "templates"
    """The Jinja2 pages (the checkout's templates/; the Docker image sets its own)."""
    static_dir: Path = REPO_ROOT / "static"
    """The stylesheet folder served at /static."""

    @field_validator(*LIST_SETTINGS, mode="before")
    @classmethod
    def _list(cls, value: Any) -> Any:
        """A list from the environment: ``'["a", "b"]'`` (JSON) or ``a, b``."""
        if not isinstance(value, str):
            return value
        if not value.lstrip().startswith("["):
            return [item.strip() for item in value.split(",") if item.strip()]
        try:
            return json.loads(value)
        except json.JSONDecodeError as exc:
            raise ValueError(
                f"starts with “[” but is not a JSON list ({exc}); write it as a JSON list, "
                """'["a", "b"]', or as comma-separated items, a, b"""
            ) from exc

    @field_validator("api_keys")
    @classmethod
    def _long_keys(cls, value: list[str]) -> list[str]:
        if any(len(key) < 16 for key in value):
            raise ValueError("every key in PROTOCOMM_API_KEYS must be at least 16 characters")
        return value

    @field_validator("caption_quota_per_key", "caption_quota_per_address")
    @classmethod
    def _rates(cls, value: str) -> str:
        try:
            if value:
                limits.util.parse_many(value)
        except ValueError:
            raise ValueError(
                f"a caption quota reads like 600/minute or 20/second;600/minute, got {value!r}"
            ) from None
        return value

    @field_validator("redis_url")
    @classmethod
    def _redis_url(cls, value: str | None) -> str | None:
        if value and not value.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError(
                f"PROTOCOMM_REDIS_URL is a Redis URL such as redis://127.0.0.1:6379, got {value!r}"
            )
        return value or None

    @field_validator("quota_storage")
    @classmethod
    def _storage_uri(cls, value: str) -> str:
        scheme = value.partition("://")[0]
        if "://" not in value or scheme not in limits.storage.SCHEMES:
            raise ValueError(
                f"PROTOCOMM_QUOTA_STORAGE is a limits storage URI such as memory:// or "
                f"redis://127.0.0.1:6379, got {value!r}"
            )
        return value

    @field_validator("frame_ancestors")
    @classmethod
    def _csp_sources(cls, value: list[str]) -> list[str]:
        bad = [source for source in value if not CSP_SOURCE.match(source)]
        if bad or not value:
            raise ValueError(
                "PROTOCOMM_FRAME_ANCESTORS lists origins such as https://worker.mturk.com or "
                f"'self' (or just 'none'), got {bad or value}"
            )
        return value

    @field_validator("trusted_proxies")
    @classmethod
    def _proxy_addresses(cls, value: list[str]) -> list[str]:
        """Written as uvicorn's ProxyHeadersMiddleware parses them (it ignores what it cannot)."""
        parsed = []
        for entry in value:
            try:
                if entry == "*":
                    parsed.append(entry)
                elif "/" in entry:
                    parsed.append(str(ipaddress.ip_network(entry, strict=False)))
                else:
                    parsed.append(str(ipaddress.ip_address(entry)))
            except ValueError:
                raise ValueError(
                    "PROTOCOMM_TRUSTED_PROXIES lists IP addresses or networks such as "
                    f"127.0.0.1 or 10.0.0.0/8 (or *), got {entry!r}"
                ) from None
        return parsed

    @field_validator("extra_turk_submit_origins")
    @classmethod
    def _origins(cls, value: list[str]) -> list[str]:
        bad = [origin for origin in value if not ORIGIN.match(origin)]
        if bad:
            raise ValueError(
                "PROTOCOMM_EXTRA_TURK_SUBMIT_ORIGINS lists origins (scheme://host[:port], no "
                f"path), got {bad}"
            )
        return [origin.lower() for origin in value]

    @field_validator("cors_origins")
    @classmethod
    def _cors_origins(cls, value: list[str]) -> list[str]:
        if value == ["*"]:
            return value
        bad = [origin for origin in value if not ORIGIN.match(origin)]
        if bad:
            raise ValueError(
                "PROTOCOMM_CORS_ORIGINS lists the origins of experiment pages (scheme://host"
                f'[:port], no path or trailing slash), or is ["*"] for any page, got {bad}'
            )
        return [origin.lower() for origin in value]

    @property
    def turk_submit_origins(self) -> tuple[str, ...]:
        """Every origin accepted as ``turkSubmitTo``: MTurk's two and the extra ones."""
        return MTURK_SUBMIT_ORIGINS + tuple(self.extra_turk_submit_origins)

    @model_validator(mode="after")
    def _refuse_weak_secrets(self) -> Settings:
        if self.environment == "production":
            if self.admin_token and len(self.admin_token) < 16:
                raise ValueError(
                    "PROTOCOMM_ADMIN_TOKEN must be at least 16 characters in production"
                )
            if not self.database_url:
                raise ValueError(
                    "set PROTOCOMM_DATABASE_URL in production (SQLite is for development)"
                )
        return self

    @property
    def resolved_torch_threads(self) -> int:
        """Threads for torch: more than the cores across all workers only fight for them."""
        if self.torch_threads:
            return self.torch_threads
        workers = int(os.environ.get("WEB_CONCURRENCY") or 1)
        return max(1, (os.cpu_count() or 1) // max(1, workers))

    @property
    def resolved_database_url(self) -> str:
        """The database URL, defaulting to a SQLite file in the data directory."""
        return self.database_url or f"sqlite:///{self.data_dir / 'protocomm.db'}"


class InvalidSettings(ValueError):
    """A ``PROTOCOMM_*`` variable the service cannot use; the message says which and why, in
    one sentence (pydantic's own takes a paragraph per variable)."""


def read_settings(**overrides: Any) -> Settings:
    """``Settings`` from the environment, and ``overrides``.

    Raises:
        InvalidSettings: every variable that was refused, and why.
    """
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        raise InvalidSettings("; ".join(_problem(error) for error in exc.errors())) from exc


def _problem(error: Any) -> str:
    """One validation error as a clause that names its variable (never its value: it may be a
    secret)."""
    message = str(error["msg"]).removeprefix("Value error, ")
    if not error["loc"]:  # a check across fields, which names them itself
        return message
    name = f"PROTOCOMM_{str(error['loc'][0]).upper()}"
    return message if name in message else f"{name}: {message[:1].lower()}{message[1:]}"
