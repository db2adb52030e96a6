"""Liveness, readiness and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.metrics import REGISTRY
from service.routes import request_credentials
from service.schemas import ErrorBody

router = APIRouter(tags=["health"])


@router.get("/healthz")
def healthz() -> dict:
    """Liveness: the process answers."""
    return {"status": "ok"}


@router.get("/readyz", responses={503: {"model": ErrorBody}})
def readyz(request: Request):
    """Readiness: at least one model is loaded, and no SIGTERM received (503 while draining).

    The route is open without the key (probes carry none): with a key set, the names of
    the loaded models are listed only to a request that carries it; others get the count."""
    core = request.app.state.core
    reason = core.not_ready()
    if reason is not None:
        return JSONResponse(status_code=503, content={"error": reason, "detail": []})
    models = core.registry.models
    answer = {"status": "ready", "loaded": len(models)}
    if core.key_given(request_credentials(request)):
        answer["models"] = sorted(models)
    return answer


@router.get("/metrics", response_class=Response)
def metrics() -> Response:
    """Prometheus text format: requests by route and status, latencies, batch sizes, NFE."""
    return Response(generate_latest(REGISTRY), media_type=CONTENT_TYPE_LATEST)
