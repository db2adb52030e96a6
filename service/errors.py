"""What the service refuses, as domain errors: each transport maps a kind to its own status.

The acting core raises these and knows nothing of HTTP or gRPC; ``HTTP_STATUS`` is the one
place that maps them to HTTP status codes (``service.app`` installs the handlers).
"""

from __future__ import annotations

SHOWN_CHARS = 64


def clipped(text: str) -> str:
    """``text`` cut at ``SHOWN_CHARS`` characters, with ``...`` when it was longer."""
    return text if len(text) <= SHOWN_CHARS else text[:SHOWN_CHARS] + "..."


def shown(value: object) -> str:
    """A client-sent value as an error message quotes it, cut at ``SHOWN_CHARS`` characters
    (a 20 KB model name or shape echoed whole would overflow gRPC's 16 KB metadata limit): a
    string as its repr, anything else (a number, a shape) as its ``str``. Every message that
    quotes client input goes through this."""
    if isinstance(value, str):
        return repr(value[:SHOWN_CHARS]) + ("..." if len(value) > SHOWN_CHARS else "")
    try:
        text = str(value)
    except ValueError:  # an integer past Python's 4300-digit str() limit
        return "a number of over 4300 digits"
    return clipped(text)


class ServiceError(Exception):
    """A refused request; ``field`` names the part of the request at fault, if one is (a
    tuple: the parts that together are at fault, such as the fields a work limit counts).
    A field ``query.NAME`` is a query parameter, any other a part of the body."""

    def __init__(self, message: str, field: str | tuple[str, ...] | None = None):
        super().__init__(message)
        self.message, self.field = message, field

    @property
    def fields(self) -> tuple[str, ...]:
        """The fields at fault, in order (none, one or several)."""
        if self.field is None:
            return ()
        return (self.field,) if isinstance(self.field, str) else self.field

    def located(self) -> str:
        """The refusal as transports' details read: the fields at fault, then what is wrong."""
        fields = self.fields
        return f"{', '.join(fields)}: {self.message}" if fields else self.message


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


def location(field: str) -> list[str]:
    """A field's ``loc`` as FastAPI writes it: ``["query", NAME]`` for a query parameter,
    ``["body", FIELD]`` otherwise."""
    where, _, name = field.partition(".")
    return ["query", name] if where == "query" and name else ["body", field]


def error_body(exc: ServiceError) -> dict:
    """The JSON body of every refusal: ``error`` says what is wrong; ``detail`` names each field."""
    detail = [
        {"loc": location(field), "field": field, "msg": exc.message, "type": "value_error"} for field in exc.fields
    ]
    return {"error": exc.located(), "detail": detail}
