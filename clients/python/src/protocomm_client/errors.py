"""What a call to the service can raise: one class per kind of refusal, each carrying the
service's own sentence (its ``{"detail": ...}``), so ``str(exc)`` says what to fix."""

from __future__ import annotations

from datetime import UTC, datetime
from email.utils import parsedate_to_datetime
from typing import Any

import httpx


class ProtocommError(Exception):
    """Anything this client raises."""


class Unreachable(ProtocommError):
    """No answer at all: the service could not be connected to (after the retries)."""


class ApiError(ProtocommError):
    """The service answered with an error status.

    Attributes:
        status: the HTTP status (422, 503, ...).
        detail: the service's sentence, e.g. ``caption is empty: send a short description``.
        errors: for an invalid request, each problem (``loc``, ``msg``, ``type``); else empty.
        method, path: the request that was refused.
        retry_after: seconds the service asked to wait (429, 503), else None.
    """

    def __init__(
        self,
        status: int,
        detail: str,
        errors: list[dict[str, Any]],
        method: str,
        path: str,
        retry_after: float | None = None,
    ) -> None:
        super().__init__(f"{detail} (HTTP {status} from {method} {path})")
        self.status, self.detail, self.errors = status, detail, errors
        self.method, self.path, self.retry_after = method, path, retry_after


class ClientError(ApiError):
    """A 4xx: the request was wrong (or not allowed); sending it again will not help."""


class BadRequest(ClientError):
    """400 or 413 (a body over 1 MiB)."""


class Unauthorized(ClientError):
    """401: no key or admin token, or one the service does not know."""


class Forbidden(ClientError):
    """403: e.g. a browser key used from another page's origin."""


class NotFound(ClientError):
    """404: no such study, team, image or export."""


class Conflict(ClientError):
    """409: e.g. editing a study that participants have started."""


class InvalidRequest(ClientError):
    """422: the request does not validate; ``errors`` lists where."""


class RateLimited(ClientError):
    """429: a caption quota or the login throttle; ``retry_after`` says how long to wait."""


class ServerError(ApiError):
    """A 5xx."""


class ServiceUnavailable(ServerError):
    """503 still, after the retries (the database is down, or the server is full)."""


BY_STATUS: dict[int, type[ApiError]] = {
    400: BadRequest,
    401: Unauthorized,
    403: Forbidden,
    404: NotFound,
    409: Conflict,
    413: BadRequest,
    422: InvalidRequest,
    429: RateLimited,
    503: ServiceUnavailable,
}


def retry_after(response: httpx.Response) -> float | None:
    """The ``Retry-After`` of ``response`` in seconds (a number or an HTTP date), or None."""
    value = response.headers.get("retry-after")
    if value is None:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, (when - datetime.now(UTC)).total_seconds())


def error_for(response: httpx.Response) -> ApiError:
    """The exception for an error ``response``, with the service's ``detail`` and ``errors``."""
    detail, errors = response.reason_phrase or "error", []
    try:
        body = response.json()
    except ValueError:
        body = None
    if isinstance(body, dict) and isinstance(body.get("detail"), str):
        detail = body["detail"]
        errors = [e for e in body.get("errors") or [] if isinstance(e, dict)]
    elif response.text.strip():
        detail = response.text.strip()[:500]
    status = response.status_code
    kind = BY_STATUS.get(status) or (ClientError if status < 500 else ServerError)
    request = response.request
    return kind(status, detail, errors, request.method, request.url.path, retry_after(response))
