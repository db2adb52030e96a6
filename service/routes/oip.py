"""The Open Inference Protocol v2 (KServe / Triton) beside our own API.

Existing KServe and Triton clients can call the policy unchanged: one input
``observation`` (FP32, shape [B, obs_dim] or [obs_dim]); outputs ``action``
[B, act_dim] and ``q_value`` [B]; sampler options go in ``parameters``
(``steps``, ``candidates``, ``deterministic``, ``seed``).

Triton's binary tensor data extension works both ways (what ``tritonclient.http`` sends
by default): with ``Inference-Header-Content-Length: N`` the body is N bytes of JSON, then
the input tensors' raw little-endian bytes in input order (each input's
``parameters.binary_data_size``); outputs asked for with ``parameters.binary_data`` (or
the request's ``binary_data_output``) come back the same way. The JSON may come with or
without a content type.
"""

from __future__ import annotations

import json
import re
from typing import Literal

from fastapi import APIRouter, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt, ValidationError

from model_format.version import VERSION
from service.errors import InvalidInput, shown
from service.routes import Core, request_credentials, require_media_type
from service.schemas import ErrorBody, inline_refs
from service.tensors import MAX_ID_CHARS, MODEL_VERSION, OUTPUT_NAMES, PLATFORM, tensor_metadata, tensor_observations


class InferParameters(BaseModel):
    """Sampler options, as in ``POST /act``, and Triton's ``binary_data_output``."""

    model_config = ConfigDict(extra="forbid")
    steps: StrictInt | None = Field(None, ge=1)
    candidates: StrictInt | None = Field(None, ge=1)
    deterministic: StrictBool = True
    seed: StrictInt | None = Field(None, ge=0, le=2**63 - 1)
    binary_data_output: StrictBool = False


class TensorParameters(BaseModel):
    """Triton's binary data extension on one tensor."""

    model_config = ConfigDict(extra="forbid")
    binary_data_size: StrictInt | None = Field(None, ge=0)
    binary_data: StrictBool | None = None


class InferInput(BaseModel):
    """One input tensor; ``data`` is flat (row-major) or nested, or the bytes are binary.
    Only the protocol's fields (``name``, ``shape``, ``datatype``, ``parameters``, ``data``)."""

    model_config = ConfigDict(extra="forbid")
    name: str
    shape: list[StrictInt] = Field(max_length=8)
    datatype: Literal["FP32", "FP64"]
    data: list | None = None
    parameters: TensorParameters = TensorParameters()


class RequestedOutput(BaseModel):
    """An output asked for by name; ``parameters.binary_data`` returns it as raw bytes."""

    model_config = ConfigDict(extra="forbid")
    name: Literal["action", "q_value"]
    parameters: TensorParameters = TensorParameters()


class InferRequest(BaseModel):
    """``POST /v2/models/{name}/infer``: only the protocol's fields (``id``, ``parameters``,
    ``inputs``, ``outputs``); a misspelt one is refused by name, not ignored."""

    model_config = ConfigDict(extra="forbid")
    id: str | None = Field(None, max_length=MAX_ID_CHARS)
    inputs: list[InferInput] = Field(min_length=1, max_length=1)
    parameters: InferParameters = InferParameters()
    outputs: list[RequestedOutput] | None = Field(None, max_length=2)


class InferOutput(BaseModel):
    """One output tensor, flat row-major ``data`` (or ``parameters.binary_data_size`` bytes)."""

    name: str
    shape: list[int]
    datatype: str
    data: list[float] | None = None
    parameters: dict | None = None


class InferResponse(BaseModel):
    """The actions and their critic scores."""

    model_name: str
    model_version: str
    id: str | None = None
    parameters: dict
    outputs: list[InferOutput]


router = APIRouter(prefix="/v2", tags=["open inference protocol v2"])


@router.get("")
def server_metadata() -> dict:
    """Server name and version."""
    return {"name": "trfp", "version": VERSION, "extensions": []}


@router.get("/health/live")
def live() -> dict:
    """The process answers."""
    return {"live": True}


@router.get("/health/ready", responses={503: {"model": ErrorBody}})
def ready(request: Request, core: Core):
    """Ready once a model is loaded, until SIGTERM (503 while draining)."""
    reason = core.not_ready()
    if reason is not None:
        return JSONResponse(status_code=503, content={"ready": False, "error": reason})
    return {"ready": True}


@router.get("/models/{name}", responses={404: {"model": ErrorBody}})
def model_metadata(name: str, request: Request, core: Core) -> dict:
    """Inputs and outputs of a model."""
    name, policy = core.find_model(name)
    return {"name": name, "versions": [MODEL_VERSION], "platform": PLATFORM, **tensor_metadata(policy)}


@router.get("/models/{name}/ready", responses={404: {"model": ErrorBody}})
def model_ready(name: str, request: Request, core: Core) -> dict:
    """A loaded model is ready."""
    name, _ = core.find_model(name)
    return {"name": name, "ready": True}


def parse_infer_request(raw: bytes, header_length: str | None) -> tuple[InferRequest, bytes | None]:
    """The JSON request and, with the binary data extension, the one input's raw bytes."""
    binary = None
    if header_length is not None:
        # ASCII digits only (str.isdigit also takes '²'), and few enough for int().
        if not re.fullmatch(r"[0-9]{1,18}", header_length.strip()) or int(header_length) > len(raw):
            message = f"Inference-Header-Content-Length {shown(header_length)} must be a byte count within the body"
            raise InvalidInput(message, "inference-header-content-length")
        raw, binary = raw[: int(header_length)], raw[int(header_length) :]
    try:
        request = InferRequest.model_validate_json(raw)
    except ValidationError as exc:
        raise RequestValidationError([e | {"loc": ("body", *e["loc"])} for e in exc.errors()]) from None
    named: list[str] = []
    for i, out in enumerate(request.outputs or ()):
        if out.name in named:  # as gRPC refuses it
            raise InvalidInput(
                f"outputs are {' and '.join(OUTPUT_NAMES)}, each once; got {shown(out.name)}", f"outputs.{i}.name"
            )
        named.append(out.name)
    size = request.inputs[0].parameters.binary_data_size
    if size is None and binary:
        raise InvalidInput("binary bytes follow the JSON but the input has no binary_data_size", "inputs.0.parameters")
    if size is not None:
        if binary is None or size != len(binary):
            have = 0 if binary is None else len(binary)
            raise InvalidInput(f"binary_data_size {size} but {have} bytes follow the JSON", "inputs.0.parameters")
        if request.inputs[0].data is not None:
            raise InvalidInput("give data or binary_data_size, not both", "inputs.0.data")
    return request, binary


def infer_reply(request: InferRequest, done) -> tuple[bytes, bytes]:
    """The JSON reply and the binary section (outputs asked for as binary, in order)."""
    result, batch = done.result, done.obs.shape[0]
    tensors = {
        "action": (result.actions.astype("<f4"), [batch, result.actions.shape[1]]),
        "q_value": (result.q_values.astype("<f4"), [batch]),
    }
    wanted = request.outputs or [RequestedOutput(name="action"), RequestedOutput(name="q_value")]
    outputs, binary = [], b""
    for out in wanted:
        array, shape = tensors[out.name]
        as_binary = out.parameters.binary_data
        if as_binary is None:
            as_binary = request.parameters.binary_data_output
        if as_binary:
            chunk = array.tobytes()
            binary += chunk
            outputs.append(
                {"name": out.name, "shape": shape, "datatype": "FP32", "parameters": {"binary_data_size": len(chunk)}}
            )
        else:
            outputs.append({"name": out.name, "shape": shape, "datatype": "FP32", "data": array.ravel().tolist()})
    reply = {
        "model_name": done.model,
        "model_version": MODEL_VERSION,
        "id": request.id,
        "parameters": {"steps": done.steps, "candidates": done.candidates, "nfe": result.nfe},
        "outputs": outputs,
    }
    return json.dumps(reply, separators=(",", ":")).encode(), binary


@router.post(
    "/models/{name}/infer",
    response_model=InferResponse,
    responses={404: {"model": ErrorBody}, 401: {"model": ErrorBody}},
    openapi_extra={
        "requestBody": {
            "content": {"application/json": {"schema": inline_refs(InferRequest.model_json_schema())}},
            "required": True,
        }
    },
)
async def infer(request: Request, core: Core, name: str) -> Response:
    """Actions for the observations in the one input tensor (JSON, or Triton's binary extension)."""
    # JSON (KServe clients), or Triton's binary extension: tritonclient sends it with no
    # content type over geventhttpclient and as application/octet-stream over aiohttp.
    require_media_type(request, "application/json", "application/octet-stream")
    body, binary = parse_infer_request(await request.body(), request.headers.get("inference-header-content-length"))
    params, tensor = body.parameters, body.inputs[0]
    done = await core.act(
        model=name,
        steps=params.steps,
        candidates=params.candidates,
        deterministic=params.deterministic,
        seed=params.seed,
        observations=lambda policy: tensor_observations(
            policy,
            core.settings,
            name=tensor.name,
            shape=tensor.shape,
            datatype=tensor.datatype,
            data=tensor.data,
            binary=binary,
        ),
        credentials=request_credentials(request),
        disconnected=request.is_disconnected,
        field="inputs.0.data",
        options="parameters.",
    )
    reply, binary_out = infer_reply(body, done)
    if not binary_out:
        return Response(reply, media_type="application/json")
    return Response(
        reply + binary_out,
        media_type="application/octet-stream",
        headers={"inference-header-content-length": str(len(reply))},
    )
