"""Pure ASGI middleware (cheaper per request than Starlette's BaseHTTPMiddleware)."""

from __future__ import annotations

import json
import logging
import time
import uuid

from prometheus_client import CollectorRegistry, Counter, Histogram

ACCESS_LOG = logging.getLogger("trfp.access")

# One registry per process: /metrics serves it.
REGISTRY = CollectorRegistry()
REQUESTS = Counter("trfp_requests", "HTTP requests by route and status", ["route", "status"], registry=REGISTRY)
LATENCY = Histogram(
    "trfp_request_seconds",
    "HTTP request latency by route",
    ["route"],
    buckets=(0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5),
    registry=REGISTRY,
)
BATCH = Histogram(
    "trfp_act_batch_size", "observations per /act request", buckets=(1, 2, 4, 8, 16, 64, 256, 1024), registry=REGISTRY
)
NFE = Histogram(
    "trfp_act_nfe",
    "actor evaluations per action (all candidates)",
    buckets=(1, 4, 8, 16, 32, 64, 256),
    registry=REGISTRY,
)


class InstanceHeader:
    """Adds ``X-Trfp-Instance`` to every response, so replicas behind a balancer are told apart."""

    def __init__(self, app, instance: str):
        self.app, self.header = app, (b"x-trfp-instance", instance.encode())

    async def __call__(self, scope, receive, send):
        """Pass the request on; add the header to the response start."""
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def send_with_header(message):
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", []), self.header]
            await send(message)

        await self.app(scope, receive, send_with_header)


async def _reject(send, status: int, message: str) -> None:
    body = json.dumps({"error": message, "detail": []}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class BodyLimit:
    """Answers 413 for a request body over ``limit`` bytes, declared or streamed."""

    def __init__(self, app, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        """Check Content-Length first, then count the bytes as they arrive."""
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.limit
        message = f"the request body exceeds the limit of {limit} bytes (TRFP_MAX_BODY_BYTES)"
        declared = None
        for name, value in scope.get("headers", []):
            if name == b"content-length" and value.isdigit():
                declared = int(value)
        if declared is not None:  # the server enforces the declared length
            if declared > limit:
                return await _reject(send, 413, message)
            return await self.app(scope, receive, send)
        # No Content-Length (chunked): read the body up to the limit, then replay it.
        chunks, size = [], 0
        while True:
            event = await receive()
            if event["type"] != "http.request":
                return  # the client went away
            chunks.append(event.get("body", b""))
            size += len(chunks[-1])
            if size > limit:
                return await _reject(send, 413, message)
            if not event.get("more_body", False):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


class Metrics:
    """Counts requests by route template and status, times them, and writes one JSON
    access-log line per request with its request id (``X-Request-Id``, taken from the
    request or made here, and sent back)."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        """Observe the status and the latency of each HTTP request."""
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = time.perf_counter()
        request_id = next((v.decode("latin-1") for k, v in scope.get("headers", []) if k == b"x-request-id"), None)
        request_id = request_id or uuid.uuid4().hex
        status = {"code": 500}

        async def observing_send(event):
            if event["type"] == "http.response.start":
                status["code"] = event["status"]
                event["headers"] = [*event.get("headers", []), (b"x-request-id", request_id.encode("latin-1"))]
            await send(event)

        try:
            await self.app(scope, receive, observing_send)
        finally:
            elapsed = time.perf_counter() - started
            route = getattr(scope.get("route"), "path", "unmatched")
            REQUESTS.labels(route, str(status["code"])).inc()
            LATENCY.labels(route).observe(elapsed)
            if ACCESS_LOG.isEnabledFor(logging.INFO):
                client = scope.get("client") or ("", 0)
                record = {
                    "request_id": request_id,
                    "method": scope["method"],
                    "path": scope["path"],
                    "route": route,
                    "status": status["code"],
                    "latency_ms": round(elapsed * 1e3, 3),
                    "client": client[0],
                }
                ACCESS_LOG.info(json.dumps(record))
