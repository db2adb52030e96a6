"""The API key check, shared by the ASGI gate (before any body is read) and the acting core."""

from __future__ import annotations

import hmac
from collections.abc import Iterable
from typing import NamedTuple

# Open without the key, whatever TRFP_PUBLIC_PATHS says: liveness and readiness probes.
HEALTH_PATHS = frozenset({"/healthz", "/readyz", "/v2/health/live", "/v2/health/ready"})


# The one message of a refused key, on every layer and transport.
KEY_REFUSED = "missing or wrong API key (send X-API-Key or Authorization: Bearer)"
KEY_REPEATED = "send the API key once: the request has more than one X-API-Key or Authorization header"


class Credentials(NamedTuple):
    """What a request carries as its key: ``X-API-Key`` and ``Authorization``, and whether
    either came more than once (such a request is refused: no layer picks one of them)."""

    api_key: str | None = None
    authorization: str | None = None
    repeated: bool = False


def credentials(pairs: Iterable[tuple[bytes | str, bytes | str]]) -> Credentials:
    """The key headers of a request: its ASGI header pairs (bytes, lower-case names) or a
    gRPC call's metadata pairs (str). The ASGI gate, every HTTP route that checks the key
    again and the gRPC interceptor and servicer all read it here, so they agree."""
    api_key = authorization = None
    repeated = False
    for name, value in pairs:
        if name in (b"x-api-key", "x-api-key"):
            repeated = repeated or api_key is not None
            api_key = value.decode("latin-1") if isinstance(value, bytes) else value
        elif name in (b"authorization", "authorization"):
            repeated = repeated or authorization is not None
            authorization = value.decode("latin-1") if isinstance(value, bytes) else value
    return Credentials(api_key, authorization, repeated)


def key_matches(expected: str, api_key: str | None, authorization: str | None) -> bool:
    """Whether ``X-API-Key`` (or ``Authorization: Bearer``) carries ``expected``; constant-time."""
    given = api_key or ""
    if not given and authorization and authorization.lower().startswith("bearer "):
        given = authorization[7:].strip()
    return hmac.compare_digest(given.encode(), expected.encode())


def key_refusal(expected: str, given: Credentials) -> str | None:
    """Why ``given`` does not carry the key ``expected`` (None: it does)."""
    if given.repeated:
        return KEY_REPEATED
    return None if key_matches(expected, given.api_key, given.authorization) else KEY_REFUSED


def is_public(path: str, public_paths: list[str]) -> bool:
    """Health routes, and the paths (or ``prefix*``) a deployment opened on purpose."""
    if path in HEALTH_PATHS:
        return True
    return any(path.startswith(p[:-1]) if p.endswith("*") else path == p for p in public_paths)
