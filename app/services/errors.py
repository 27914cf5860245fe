"""Domain errors raised by services; routes map them to HTTP status codes."""

from __future__ import annotations


class ServiceError(Exception):
    """Base class; ``status`` is the HTTP status a route should answer with, ``title`` the
    error page's title (a browser's tab shows it)."""

    status = 400
    title = "Something went wrong"

    def __init__(self, message: str = "", *, title: str | None = None) -> None:
        super().__init__(message)
        if title is not None:
            self.title = title


class NotFound(ServiceError):
    status = 404
    title = "Link not found"


class Forbidden(ServiceError):
    """The request is understood but not for this client (its key does not open it)."""

    status = 403


class Invalid(ServiceError):
    status = 422


class Conflict(ServiceError):
    status = 409


class Unavailable(ServiceError):
    """A model or the data the request needs is not installed; the message names the fix."""

    status = 503
