"""The service's Prometheus collectors, shared by the HTTP middleware, the acting core and
the gRPC server: one registry per process, which ``/metrics`` serves."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Histogram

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


_CHILDREN: dict[tuple[str, str], tuple] = {}  # (route, status) -> (REQUESTS child, LATENCY child)


def observe_request(route: str, status: str, elapsed_s: float) -> None:
    """Count and time one answer (HTTP and gRPC alike). ``labels()`` takes a lock and
    formats its key: done once per (route, status), not per request."""
    children = _CHILDREN.get((route, status))
    if children is None:
        children = _CHILDREN[(route, status)] = (REQUESTS.labels(route, status), LATENCY.labels(route))
    children[0].inc()
    children[1].observe(elapsed_s)
