"""``POST /act`` (JSON) and ``POST /act/raw`` (float32 bodies): thin adapters over the core.

Each translates its body into observations [B, obs_dim] float32 (the JSON lists, or the raw
bytes with the optional ``X-Trfp-Shape`` header), with the core's domain checks, and the
actions back into its own reply.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable, Coroutine
from typing import Any

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from fastapi.routing import APIRoute
from pydantic import BaseModel, Field, ValidationError

from model_format.runtime import OnnxPolicy
from service.core import Acted, ActingCore, check_batch_size, check_width
from service.errors import InvalidInput, UnsupportedMediaType, shown
from service.routes import Core, request_credentials, require_json_or_none
from service.schemas import ActRequest, ActResponse, ErrorBody, inline_refs
from service.settings import Settings

RAW_TYPE = "application/octet-stream"

router = APIRouter(tags=["act"])


def request_only(handler: Callable[[Request], Coroutine[Any, Any, Response]]) -> type[APIRoute]:
    """A route class that answers with ``handler(request)`` directly, without FastAPI's
    request handler: its dependency and parameter solving, body sniffing and response
    handling cost ~90 us a request on ``/act`` and ~0.15 ms on ``/act/raw`` (its query
    parameters) in process, and the handler does what of it applies. The OpenAPI document is still
    built from the route's declared endpoint."""

    class RequestOnlyRoute(APIRoute):
        def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
            return handler

    return RequestOnlyRoute


class RawQuery(BaseModel):
    """``/act/raw``'s query parameters, validated as FastAPI validates the declared
    ``Query`` parameters of ``act_raw`` (the same constraints; tests compare the answers)."""

    model: str | None = None
    steps: int | None = Field(None, ge=1)
    candidates: int | None = Field(None, ge=1)
    deterministic: bool = True
    seed: int | None = Field(None, ge=0, le=2**63 - 1)


def raw_query(request: Request) -> RawQuery:
    """The query parameters (a repeated one: its last value, as FastAPI reads it); refusals
    are the 422s FastAPI gives, each named under ``query``."""
    try:
        return RawQuery.model_validate(dict(request.query_params))
    except ValidationError as exc:
        raise RequestValidationError([e | {"loc": ("query", *e["loc"])} for e in exc.errors()]) from None


def observation_batch(policy: OnnxPolicy, settings: Settings, rows: list, field: str, single: bool) -> np.ndarray:
    """Validated float32 observations [B, obs_dim] from ``/act``'s lists of numbers; refusals name the row."""
    check_batch_size(settings, len(rows), field)
    obs_dim = policy.card.obs_dim
    for i, row in enumerate(rows):
        if len(row) != obs_dim:
            check_width(policy, len(row), field if single else f"{field}.{i}")
    with np.errstate(over="ignore"):  # 1e300 becomes inf in float32: refused below
        obs = np.asarray(rows, dtype=np.float32)
    if not np.isfinite(obs).all():
        raise InvalidInput("observation values must be finite float32 numbers (|x| < 3.4e38)", field)
    return obs


def shape_header(value: str, obs_dim: int) -> tuple[int, int]:
    """``X-Trfp-Shape: B,obs_dim`` as two integers."""
    try:
        rows, cols = (int(part) for part in value.split(","))
    except ValueError:
        raise InvalidInput(f"expected 'B,{obs_dim}' (two integers), got {shown(value)}", "x-trfp-shape") from None
    return rows, cols


def raw_observations(policy: OnnxPolicy, settings: Settings, body: bytes, shape: str | None) -> np.ndarray:
    """``/act/raw``'s body, raw little-endian float32, row-major: [B, obs_dim] float32.

    ``shape``, the ``X-Trfp-Shape: B,obs_dim`` header when sent, is checked against the
    model and the body.
    """
    obs_dim = policy.card.obs_dim
    if len(body) % 4:
        raise InvalidInput(f"{len(body)} bytes are not a whole number of float32 values (4 bytes each)", "body")
    values = len(body) // 4
    if shape is not None:
        rows, cols = shape_header(shape, obs_dim)
        check_width(policy, cols, "x-trfp-shape")
        if rows * cols != values:
            raise InvalidInput(f"shape {rows},{cols} holds {rows * cols} values, the body {values}", "x-trfp-shape")
    if values == 0:
        raise InvalidInput("the body holds no observation", "body")
    if values % obs_dim:
        raise InvalidInput(
            f"{values} float32 values are not whole observations of {obs_dim} (model {policy.name})", "body"
        )
    rows = values // obs_dim
    check_batch_size(settings, rows, "body")
    obs = np.frombuffer(body, dtype="<f4").reshape(rows, obs_dim).astype(np.float32, copy=False)
    if not np.isfinite(obs).all():
        raise InvalidInput("observation values must be finite float32 numbers", "body")
    return obs


def parse_act_request(raw: bytes) -> ActRequest:
    """The body, parsed and validated in one pass by pydantic's Rust core; refusals are
    the same 422s that FastAPI gives, each field named under ``body``."""
    try:
        return ActRequest.model_validate_json(raw)
    except ValidationError as exc:
        raise RequestValidationError([e | {"loc": ("body", *e["loc"])} for e in exc.errors()]) from None


@functools.lru_cache(maxsize=256)
def json_string(value: str) -> str:
    """``value`` as a JSON string, as ``json.dumps`` writes it (model names: a few, cached)."""
    return json.dumps(value)


def single_reply(done: Acted) -> str:
    """``/act``'s reply to one observation: the bytes ``json.dumps(reply, separators=(",",
    ":"))`` writes for the same fields in the same order, formatted directly (~3 us less).
    ``json`` writes a finite float as its ``repr``, and ``check_outputs`` passed only
    finite actions and scores."""
    result = done.result
    action = ",".join(map(repr, result.actions[0].tolist()))
    return (
        f'{{"model":{json_string(done.model)},"steps":{done.steps},"candidates":{done.candidates},'
        f'"deterministic":{"true" if done.deterministic else "false"},"nfe":{result.nfe},'
        f'"action":[{action}],"q_value":{float(result.q_values[0])!r}}}'
    )


async def act(request: Request) -> Response:
    """Sample actions for one observation or a batch."""
    # The hot path: the route reads its own body (no FastAPI request handler, no JSON
    # decoded twice; pydantic's Rust core validates it) and sends its own reply (FastAPI
    # would re-validate a returned model).
    core: ActingCore = request.app.state.core
    require_json_or_none(request)
    body = parse_act_request(await request.body())
    single = body.observation is not None
    field = "observation" if single else "observations"
    rows = [body.observation] if single else body.observations
    done = await core.act(
        model=body.model,
        steps=body.steps,
        candidates=body.candidates,
        deterministic=body.deterministic,
        seed=body.seed,
        observations=lambda policy: observation_batch(policy, core.settings, rows, field, single),
        credentials=request_credentials(request),
        disconnected=request.is_disconnected,
        field=field,
    )
    result = done.result
    if single:
        return Response(single_reply(done), media_type="application/json")
    # ActResponse's fields, written by the json module: no model built per request (the
    # schema above documents the reply; tests check the two agree).
    reply = {
        "model": done.model,
        "steps": done.steps,
        "candidates": done.candidates,
        "deterministic": done.deterministic,
        "nfe": result.nfe,
    }
    reply["actions"], reply["q_values"] = result.actions.tolist(), result.q_values.tolist()
    return Response(json.dumps(reply, separators=(",", ":")), media_type="application/json")


# /act first: routes are matched in order, and it is the hot one.
router.add_api_route(
    "/act",
    act,
    methods=["POST"],
    route_class_override=request_only(act),
    response_model=ActResponse,
    responses={404: {"model": ErrorBody}, 401: {"model": ErrorBody}},
    openapi_extra={
        "requestBody": {
            "content": {"application/json": {"schema": inline_refs(ActRequest.model_json_schema())}},
            "required": True,
        }
    },
)


async def act_raw(
    request: Request,
    core: Core,
    model: str | None = Query(None, description="model name (default: the service's default model)"),
    steps: int | None = Query(None, ge=1, description="K transport steps (default: the model's K)"),
    candidates: int | None = Query(None, ge=1, description="N candidates (default: the model's)"),
    deterministic: bool = Query(True, description="false: the full hybrid sampler"),
    seed: int | None = Query(None, ge=0, le=2**63 - 1, description="row i of the batch uses seed + i"),
) -> Response:
    """``/act`` for high-rate clients: the body is raw little-endian float32 observations
    ([B, obs_dim], row-major; ``X-Trfp-Shape: B,obs_dim`` optional), the options are query
    parameters, and the reply is raw float32 too. Errors answer JSON, as on ``/act``."""
    # The declaration FastAPI documents; requests are answered by act_raw_direct.
    return await answer_raw(request, core, model, steps, candidates, deterministic, seed)


async def act_raw_direct(request: Request) -> Response:
    """``act_raw`` with its query parameters read by ``raw_query``."""
    query = raw_query(request)
    core: ActingCore = request.app.state.core
    return await answer_raw(request, core, query.model, query.steps, query.candidates, query.deterministic, query.seed)


async def answer_raw(
    request: Request,
    core: ActingCore,
    model: str | None,
    steps: int | None,
    candidates: int | None,
    deterministic: bool,
    seed: int | None,
) -> Response:
    """``/act/raw``'s answer, its query parameters validated."""

    def decode(policy):
        content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if content_type != RAW_TYPE:
            raise UnsupportedMediaType(
                f"send the observations as {RAW_TYPE} (little-endian float32), got {shown(content_type)}"
            )
        return raw_observations(policy, core.settings, body, request.headers.get("x-trfp-shape"))

    body = await request.body()
    done = await core.act(
        model=model,
        steps=steps,
        candidates=candidates,
        deterministic=deterministic,
        seed=seed,
        observations=decode,
        credentials=request_credentials(request),
        disconnected=request.is_disconnected,
        field="body",
        options="query.",
    )
    result = done.result
    payload = result.actions.astype("<f4", copy=False).tobytes() + result.q_values.astype("<f4", copy=False).tobytes()
    headers = {
        "x-trfp-shape": f"{done.obs.shape[0]},{result.actions.shape[1]}",
        "x-trfp-model": done.model,
        "x-trfp-steps": str(done.steps),
        "x-trfp-candidates": str(done.candidates),
        "x-trfp-nfe": str(result.nfe),
    }
    return Response(payload, media_type=RAW_TYPE, headers=headers)


router.add_api_route(
    "/act/raw",
    act_raw,
    methods=["POST"],
    route_class_override=request_only(act_raw_direct),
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
