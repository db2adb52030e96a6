"""The policy service: ``uvicorn service.app:app``.

Loads every model folder under ``TRFP_MODEL_DIR`` (default: the shipped ``models/``)
with ONNX Runtime and answers ``POST /act``. It never imports torch.
"""

from __future__ import annotations

import hmac
import logging
import os
import socket
import sys
from contextlib import asynccontextmanager

from fastapi import Depends, FastAPI, HTTPException, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.acting import (
    RAW_TYPE,
    act_and_record,
    find_model,
    observation_batch,
    raw_observations,
    sampler_settings,
)
from service.batching import Batcher
from service.middleware import REGISTRY, BodyLimit, InstanceHeader, Metrics
from service.oip import build_router
from service.registry import ModelRegistry
from service.schemas import ActRequest, ActResponse, ErrorBody, ModelList
from service.settings import Settings

log = logging.getLogger("trfp.service")
# Named in every response's X-Trfp-Instance header, so replicas behind a balancer are told apart.
INSTANCE = os.environ.get("TRFP_INSTANCE") or socket.gethostname()


def configure_logging(access_log: bool) -> None:
    """Service logs and JSON access lines to stdout, unless the host app set handlers."""
    logger = logging.getLogger("trfp")
    if not logger.handlers:
        handler = logging.StreamHandler(sys.stdout)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s %(message)s"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
    logging.getLogger("trfp.access").setLevel(logging.INFO if access_log else logging.WARNING)


@asynccontextmanager
async def lifespan(app: FastAPI):
    """Read the settings and load the models once, before serving."""
    try:
        settings = Settings()
    except ValidationError as exc:  # a bad TRFP_* variable: say which, then stop
        problems = "; ".join(f"TRFP_{str(e['loc'][0]).upper()}: {e['msg']}" for e in exc.errors())
        configure_logging(False)
        log.error("invalid settings: %s", problems)
        raise SystemExit(f"invalid settings: {problems}") from None
    configure_logging(settings.access_log)
    registry = ModelRegistry(
        settings.model_dir, settings.ort_threads, settings.default_model, settings.ort_wide_threads
    )
    registry.load_all()
    app.state.settings, app.state.registry = settings, registry
    app.state.batcher = Batcher(settings.batch_max_rows, settings.batch_wait_us) if settings.batching else None
    yield


app = FastAPI(
    title="trfp policy service",
    description="One-step flow policies (TRFP) served with ONNX Runtime.",
    version="0.1.0",
    lifespan=lifespan,
    responses={422: {"model": ErrorBody}},
)
app.add_middleware(InstanceHeader, instance=INSTANCE)
app.add_middleware(BodyLimit, default=Settings.model_fields["max_body_bytes"].default)
app.add_middleware(Metrics)  # outermost: counts every answer, 413s included


def _field(error: dict) -> str:
    if error["type"] == "json_invalid":
        return "body"
    parts = [str(p) for p in error["loc"] if p != "body"]
    return ".".join(parts) or "body"


def _message(error: dict) -> str:
    if error["type"] == "json_invalid":
        return f"the body is not valid JSON ({error.get('ctx', {}).get('error', 'decode error')})"
    return error["msg"]


@app.exception_handler(RequestValidationError)
async def _invalid_request(_request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 naming each offending field and what it expects."""
    detail = [{"loc": list(e["loc"]), "field": _field(e), "msg": _message(e), "type": e["type"]} for e in exc.errors()]
    summary = "; ".join(f"{d['field']}: {d['msg']}" for d in detail[:5])
    return JSONResponse(status_code=422, content={"error": summary, "detail": detail})


@app.exception_handler(StarletteHTTPException)
async def _http_error(_request: Request, exc: StarletteHTTPException) -> JSONResponse:
    """Every HTTP error answers the same ``{"error": ...}`` shape."""
    return JSONResponse(
        status_code=exc.status_code, content={"error": str(exc.detail), "detail": []}, headers=exc.headers
    )


# Dependencies are async: FastAPI would run a sync one in the thread pool, a hop per request.
async def registry_of(request: Request) -> ModelRegistry:
    """The loaded models."""
    return request.app.state.registry


async def settings_of(request: Request) -> Settings:
    """The service settings."""
    return request.app.state.settings


def check_api_key(request: Request, settings: Settings) -> None:
    """401 unless the request carries the configured key (constant-time comparison)."""
    if settings.api_key is None:
        return
    given = request.headers.get("x-api-key") or ""
    auth = request.headers.get("authorization") or ""
    if not given and auth.lower().startswith("bearer "):
        given = auth[7:].strip()
    if not hmac.compare_digest(given.encode(), settings.api_key.get_secret_value().encode()):
        raise HTTPException(401, "missing or wrong API key (send X-API-Key or Authorization: Bearer)")


async def require_api_key(request: Request, settings: Settings = Depends(settings_of)) -> None:
    """``check_api_key`` as a dependency, for the admin routes."""
    check_api_key(request, settings)


# /act first: routes are matched in order, and it is the hot one.
@app.post(
    "/act",
    tags=["act"],
    response_model=ActResponse,
    responses={404: {"model": ErrorBody}, 401: {"model": ErrorBody}},
)
async def act(request: Request, body: ActRequest) -> Response:
    """Sample actions for one observation or a batch."""
    # The hot path: no dependencies to solve and no second validation of the reply
    # (FastAPI would re-validate a returned model); pydantic's Rust core writes the JSON.
    state = request.app.state
    check_api_key(request, state.settings)
    name, policy = find_model(state.registry, body.model)
    steps, candidates = sampler_settings(policy, state.settings, body.steps, body.candidates)
    single = body.observation is not None
    field = "observation" if single else "observations"
    rows = [body.observation] if single else body.observations
    obs = observation_batch(policy, state.settings, rows, field, single)
    result = await act_and_record(state, policy, obs, steps, candidates, body.deterministic, body.seed)
    common = dict(model=name, steps=steps, candidates=candidates, deterministic=body.deterministic, nfe=result.nfe)
    if single:
        reply = ActResponse.model_construct(
            **common, action=result.actions[0].tolist(), q_value=float(result.q_values[0])
        )
    else:
        reply = ActResponse.model_construct(
            **common, actions=result.actions.tolist(), q_values=result.q_values.tolist()
        )
    return Response(reply.model_dump_json(exclude_none=True), media_type="application/json")


@app.post(
    "/act/raw",
    tags=["act"],
    response_class=Response,
    responses={
        200: {
            "content": {RAW_TYPE: {}},
            "description": "actions [B, act_dim] then q_values [B], little-endian float32; "
            "headers X-Trfp-Shape (B,act_dim), X-Trfp-Model, X-Trfp-Steps, X-Trfp-Candidates, X-Trfp-Nfe",
        },
        404: {"model": ErrorBody},
        401: {"model": ErrorBody},
        415: {"model": ErrorBody},
    },
    openapi_extra={"requestBody": {"content": {RAW_TYPE: {"schema": {"type": "string", "format": "binary"}}}}},
)
async def act_raw(
    request: Request,
    model: str | None = Query(None, description="model name (default: the service's default model)"),
    steps: int | None = Query(None, ge=1, description="K transport steps (default: the model's K)"),
    candidates: int | None = Query(None, ge=1, description="N candidates (default 4)"),
    deterministic: bool = Query(True, description="false: the full hybrid sampler"),
    seed: int | None = Query(None, ge=0, le=2**63 - 1, description="row i of the batch uses seed + i"),
) -> Response:
    """``/act`` for high-rate clients: the body is raw little-endian float32 observations
    ([B, obs_dim], row-major; ``X-Trfp-Shape: B,obs_dim`` optional), the options are query
    parameters, and the reply is raw float32 too. Errors answer JSON, as on ``/act``."""
    state = request.app.state
    check_api_key(request, state.settings)
    name, policy = find_model(state.registry, model)
    steps, candidates = sampler_settings(policy, state.settings, steps, candidates)
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type != RAW_TYPE:
        raise HTTPException(415, f"send the observations as {RAW_TYPE} (little-endian float32), got {content_type!r}")
    obs = raw_observations(policy, state.settings, await request.body(), request.headers.get("x-trfp-shape"))
    result = await act_and_record(state, policy, obs, steps, candidates, deterministic, seed)
    payload = result.actions.astype("<f4", copy=False).tobytes() + result.q_values.astype("<f4", copy=False).tobytes()
    headers = {
        "x-trfp-shape": f"{obs.shape[0]},{policy.card.act_dim}",
        "x-trfp-model": name,
        "x-trfp-steps": str(steps),
        "x-trfp-candidates": str(candidates),
        "x-trfp-nfe": str(result.nfe),
    }
    return Response(payload, media_type=RAW_TYPE, headers=headers)


app.include_router(build_router(require_api_key))


@app.get("/healthz", tags=["health"])
def healthz() -> dict:
    """Liveness: the process answers."""
    return {"status": "ok"}


@app.get("/readyz", tags=["health"], responses={503: {"model": ErrorBody}})
def readyz(registry: ModelRegistry = Depends(registry_of)):
    """Readiness: at least one model is loaded."""
    if not registry.models:
        return JSONResponse(status_code=503, content={"error": "no model is loaded", "detail": []})
    return {"status": "ready", "models": sorted(registry.models)}


@app.get("/models", tags=["models"], response_model=ModelList)
def list_models(registry: ModelRegistry = Depends(registry_of)) -> ModelList:
    """The loaded model cards, the default model, and refused folders with the reason."""
    cards = [registry.models[name].card.model_dump() | {"name": name} for name in sorted(registry.models)]
    return ModelList(default=registry.default, models=cards, refused=registry.refused)


@app.post(
    "/models/reload",
    tags=["models"],
    response_model=ModelList,
    responses={401: {"model": ErrorBody}},
    dependencies=[Depends(require_api_key)],
)
def reload_models(registry: ModelRegistry = Depends(registry_of)) -> ModelList:
    """Rescan the model dir without a restart: new and replaced folders are loaded; a
    folder that fails to load is refused and its previous version, if any, keeps serving."""
    registry.load_all()
    return list_models(registry)


@app.get("/metrics", tags=["health"], response_class=Response)
def metrics() -> Response:
    """Prometheus text format: requests by route and status, latencies, batch sizes, NFE."""
    return Response(generate_latest(REGISTRY), media_type=CONTENT_TYPE_LATEST)


@app.get("/models/{name}", tags=["models"], responses={404: {"model": ErrorBody}})
def model_card(name: str, registry: ModelRegistry = Depends(registry_of)) -> dict:
    """One model card (``model.json``)."""
    name, policy = find_model(registry, name)
    return policy.card.model_dump() | {"name": name}
