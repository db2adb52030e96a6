"""Pure ASGI middleware (cheaper per request than Starlette's BaseHTTPMiddleware)."""

from __future__ import annotations

import itertools
import json
import logging
import os
import re
import time
from collections.abc import Callable

from starlette.exceptions import HTTPException

from service.auth import credentials, is_public, key_refusal
from service.errors import shown
from service.metrics import observe_request

ACCESS_LOG = logging.getLogger("trfp.access")
# A client's X-Request-Id is kept only if it is 1 to 128 visible ASCII characters (no
# space, no control or non-ASCII byte); any other is replaced by one made here, never echoed.
REQUEST_ID_CHARS = 128
REQUEST_ID = re.compile(rb"[\x21-\x7e]{1,%d}" % REQUEST_ID_CHARS)


async def _reject(send, status: int, message: str) -> None:
    body = json.dumps({"error": message, "detail": []}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class BodyTooLarge(HTTPException):
    """Raised from ``receive`` once more bytes arrived than the limit allows (answered 413)."""

    def __init__(self, limit: int):
        super().__init__(413, f"the request body exceeds the limit of {limit} bytes (TRFP_MAX_BODY_BYTES)")


class BodyLimit:
    """413 for a request body over ``limit()`` bytes: a declared Content-Length over it is
    refused before reading, and the bytes that really arrive are counted whatever the
    headers say (a body sent chunked, or with both Content-Length and chunked encoding)."""

    def __init__(self, app, limit: Callable[[], int]):
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        """Refuse an over-long declared length; count the streamed bytes as the app reads them."""
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.limit()
        for name, value in scope.get("headers", []):
            if name == b"content-length" and value.isdigit():
                digits = value.lstrip(b"0")  # int() refuses a string of over 4300 digits
                if len(digits) > 18 or int(digits or b"0") > limit:
                    return await _reject(send, 413, BodyTooLarge(limit).detail)
        received = 0

        async def counted():
            nonlocal received
            event = await receive()
            if event["type"] == "http.request":
                received += len(event.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit)
            return event

        await self.app(scope, counted, send)


# Methods a web page of another origin may send with no say of ours: only these pass the
# origin check (they change nothing here).
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


def same_origin(origin: str, host: str | None) -> bool:
    """Whether a browser's ``Origin`` (``scheme://host[:port]``) names the host the request
    was sent to (the ``Host`` header): a page served here, such as ``/docs``."""
    netloc = origin.partition("://")[2]
    return host is not None and netloc != "" and netloc.lower() == host.lower()


class AccessGate:
    """Checked from the headers, before a byte of the body is read (a refused request costs
    nothing):

    - with an API key set, every route but the health routes (and ``public_paths``) needs it;
    - a request other than GET, HEAD or OPTIONS that a web page of another origin sent (its
      ``Origin`` header, which browsers add to every such request) is refused unless the
      origin is in ``allowed_origins``: a page can POST here without a CORS preflight (as
      text/plain, a form, or a body with no content type), so without this any page the
      operator opens could act or reload a key-less local service. Clients outside a
      browser (curl, httpx, tritonclient, Node) send no ``Origin`` and pass.
    """

    def __init__(self, app, api_key: str | None, public_paths: list[str], allowed_origins: list[str] = ()):
        self.app, self.api_key, self.public_paths = app, api_key, public_paths
        self.allowed_origins = frozenset(o.rstrip("/").lower() for o in allowed_origins)

    async def __call__(self, scope, receive, send):
        """401 without the key where one is needed, 403 for another origin's page."""
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        checks_key = self.api_key is not None and not is_public(scope["path"], self.public_paths)
        checks_origin = scope["method"] not in SAFE_METHODS
        if not (checks_key or checks_origin):
            return await self.app(scope, receive, send)
        headers = scope.get("headers", [])
        if checks_key:
            refused = key_refusal(self.api_key, credentials(headers))
            if refused is not None:
                return await _reject(send, 401, refused)
        origin = host = None
        if checks_origin:
            for name, value in headers:
                if name == b"origin":
                    origin = value.decode("latin-1")
                elif name == b"host":
                    host = value.decode("latin-1")
        if (
            checks_origin
            and origin is not None
            and not same_origin(origin, host)
            and origin.rstrip("/").lower() not in self.allowed_origins
        ):
            return await _reject(
                send,
                403,
                f"a request from a web page of another origin ({shown(origin)}) is refused; "
                "allow that origin with TRFP_ALLOWED_ORIGINS",
            )
        await self.app(scope, receive, send)


class Metrics:
    """Counts requests by route template and status, times them, and writes one JSON
    access-log line per request with its request id (``X-Request-Id``, taken from the
    request when it is 1 to 128 visible ASCII characters, else made here, and sent back);
    adds ``X-Trfp-Instance`` to every response, so replicas behind a balancer are told
    apart, and ``Connection: close`` while ``closing()`` (a draining replica: keep-alive
    clients reconnect elsewhere before its port closes). Outermost: 401s and 413s are
    counted too."""

    def __init__(self, app, instance: str, closing: Callable[[], bool] = lambda: False):
        self.app, self.instance, self.closing = app, (b"x-trfp-instance", instance.encode()), closing
        # Request ids: a random per-process prefix and a counter, 32 hex digits like a
        # uuid4 but without a urandom call per request.
        self.id_prefix, self.ids = os.urandom(8).hex(), itertools.count()

    async def __call__(self, scope, receive, send):
        """Observe the status and the latency of each HTTP request."""
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = time.perf_counter()
        request_id = next((v for k, v in scope.get("headers", ()) if k == b"x-request-id"), None)
        if request_id is None or REQUEST_ID.fullmatch(request_id) is None:  # absent, empty, long or odd: made here
            request_id = f"{self.id_prefix}{next(self.ids):016x}".encode()
        status = 500

        async def observing_send(event):
            nonlocal status
            if event["type"] == "http.response.start":
                status = event["status"]
                event["headers"] = [*event.get("headers", ()), (b"x-request-id", request_id), self.instance]
                if self.closing():
                    event["headers"].append((b"connection", b"close"))
            await send(event)

        try:
            await self.app(scope, receive, observing_send)
        finally:
            elapsed = time.perf_counter() - started
            route = getattr(scope.get("route"), "path", "unmatched")
            observe_request(route, str(status), elapsed)
            if ACCESS_LOG.isEnabledFor(logging.INFO):
                client = scope.get("client") or ("", 0)
                record = {
                    "request_id": request_id.decode("latin-1"),
                    "method": scope["method"],
                    "path": scope["path"],
                    "route": route,
                    "status": status,
                    "latency_ms": round(elapsed * 1e3, 3),
                    "client": client[0],
                }
                ACCESS_LOG.info(json.dumps(record))
