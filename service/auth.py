"""The API key check, shared by the ASGI gate (before any body is read) and the acting core."""

from __future__ import annotations

import hmac

# Open without the key, whatever TRFP_PUBLIC_PATHS says: liveness and readiness probes.
HEALTH_PATHS = frozenset({"/healthz", "/readyz", "/v2/health/live", "/v2/health/ready"})


def key_matches(expected: str, api_key: str | None, authorization: str | None) -> bool:
    """Whether ``X-API-Key`` (or ``Authorization: Bearer``) carries ``expected``; constant-time."""
    given = api_key or ""
    if not given and authorization and authorization.lower().startswith("bearer "):
        given = authorization[7:].strip()
    return hmac.compare_digest(given.encode(), expected.encode())


def is_public(path: str, public_paths: list[str]) -> bool:
    """Health routes, and the paths (or ``prefix*``) a deployment opened on purpose."""
    if path in HEALTH_PATHS:
        return True
    return any(path.startswith(p[:-1]) if p.endswith("*") else path == p for p in public_paths)
