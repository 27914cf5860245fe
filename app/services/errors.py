"""Domain errors raised by services; routes map them to HTTP status codes."""

from __future__ import annotations


class ServiceError(Exception):
    """Base class; ``status`` is the HTTP status a route should answer with."""

    status = 400


class NotFound(ServiceError):
    status = 404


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
