"""What the service refuses, as domain errors: each transport maps a kind to its own status.

The acting core raises these and knows nothing of HTTP or gRPC; ``HTTP_STATUS`` is the one
place that maps them to HTTP status codes (``service.app`` installs the handlers).
"""

from __future__ import annotations

SHOWN_CHARS = 64


def shown(value: object) -> str:
    """A client-sent value as an error message quotes it: its repr, cut at ``SHOWN_CHARS``
    characters (a 20 KB model name echoed whole would overflow gRPC's metadata limit)."""
    text = value if isinstance(value, str) else str(value)
    return repr(text[:SHOWN_CHARS]) + ("..." if len(text) > SHOWN_CHARS else "")


class ServiceError(Exception):
    """A refused request; ``field`` names the part of the request at fault, if one is."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.message, self.field = message, field


class Unauthenticated(ServiceError):
    """No API key, or the wrong one."""


class UnknownModel(ServiceError):
    """The request names a model that is not loaded."""


class InvalidInput(ServiceError):
    """A malformed or out-of-range part of the request."""


class OverLimit(ServiceError):
    """A request larger than a configured limit allows."""


class UnsupportedMediaType(ServiceError):
    """A body in another encoding than the route reads."""


class DeadlineExceeded(ServiceError):
    """The request was still computing at its deadline (TRFP_REQUEST_TIMEOUT_S)."""


class Overloaded(ServiceError):
    """More heavy requests are waiting than TRFP_MAX_QUEUED allows: retry later (load shedding)."""


class ClientGone(ServiceError):
    """The client disconnected before its work started; nothing is computed for it."""


HTTP_STATUS: dict[type[ServiceError], int] = {
    Unauthenticated: 401,
    UnknownModel: 404,
    UnsupportedMediaType: 415,
    InvalidInput: 422,
    OverLimit: 422,
    ClientGone: 499,  # nginx's "client closed request": nobody reads it
    Overloaded: 503,  # with Retry-After: clients and balancers retry it elsewhere or later
    DeadlineExceeded: 504,
}
# Seconds an overloaded client is told to wait (Retry-After).
RETRY_AFTER_S = 1


def http_status(exc: ServiceError) -> int:
    """The HTTP status code of a domain error."""
    return next(code for kind, code in HTTP_STATUS.items() if isinstance(exc, kind))


def error_body(exc: ServiceError) -> dict:
    """The JSON body of every refusal: ``error`` says what is wrong; ``detail`` names the field."""
    if exc.field is None:
        return {"error": exc.message, "detail": []}
    detail = {"loc": ["body", exc.field], "field": exc.field, "msg": exc.message, "type": "value_error"}
    return {"error": f"{exc.field}: {exc.message}", "detail": [detail]}
