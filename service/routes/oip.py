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
import math
from typing import Literal

import numpy as np
from fastapi import APIRouter, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt, ValidationError

from model_format.runtime import OnnxPolicy
from service.core import ActingCore, observation_batch
from service.errors import InvalidInput, OverLimit
from service.schemas import ErrorBody
from service.settings import Settings

MODEL_VERSION = "1"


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
    """One input tensor; ``data`` is flat (row-major) or nested, or the bytes are binary."""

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
    """``POST /v2/models/{name}/infer``."""

    id: str | None = Field(None, max_length=256)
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


def _core(request: Request) -> ActingCore:
    return request.app.state.core


# Shape entries past this are refused before any product is formed (no int64 overflow).
MAX_SHAPE_ENTRY = 1 << 20
FP32_MAX = float(np.finfo(np.float32).max)


def flat_numbers(data: list, limit: int) -> list[float]:
    """``data`` flattened, each value checked to be a JSON number (no string, no boolean) that
    a float64 holds; at most ``limit`` values are looked at."""
    out: list[float] = []
    stack = [iter(data)]
    while stack:
        for value in stack[-1]:
            if isinstance(value, list):
                stack.append(iter(value))
                break
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise InvalidInput(
                    f"data must be numbers only, got {type(value).__name__} {value!r:.40}", "inputs.0.data"
                )
            if isinstance(value, int) and abs(value) > FP32_MAX:
                raise InvalidInput(f"an integer of {len(str(abs(value)))} digits is out of range", "inputs.0.data")
            out.append(float(value))
            if len(out) > limit:
                raise OverLimit(f"data holds more than the {limit} values a request may carry", "inputs.0.data")
        else:
            stack.pop()
    return out


def tensor_observations(
    policy: OnnxPolicy, settings: Settings, tensor: InferInput, binary: bytes | None = None
) -> np.ndarray:
    """The observations of the one input tensor, checked as ``/act`` checks its lists: the
    shape bounded and its product formed in Python ints, the data numbers only (or exactly
    the binary bytes the shape needs), and the declared datatype honoured (FP32 data must
    fit a float32)."""
    if tensor.name != "observation":
        raise InvalidInput(f"the input is named 'observation', got {tensor.name!r}", "inputs.0.name")
    shape = tensor.shape
    if len(shape) not in (1, 2) or any(d < 0 or d > MAX_SHAPE_ENTRY for d in shape):
        raise InvalidInput(
            f"shape {shape} must be [B, obs_dim] or [obs_dim], each entry 0..{MAX_SHAPE_ENTRY}", "inputs.0.shape"
        )
    size = math.prod(shape)
    limit = settings.max_batch * policy.card.obs_dim
    if size > limit:
        raise OverLimit(f"shape {shape} holds {size} values; a request carries at most {limit}", "inputs.0.shape")
    if binary is not None:
        itemsize = 4 if tensor.datatype == "FP32" else 8
        if len(binary) != size * itemsize:
            message = (
                f"shape {shape} of {tensor.datatype} needs {size * itemsize} bytes, binary_data_size is {len(binary)}"
            )
            raise InvalidInput(message, "inputs.0.parameters.binary_data_size")
        values = np.frombuffer(binary, dtype="<f4" if itemsize == 4 else "<f8").astype(np.float64).tolist()
    elif tensor.data is None:
        raise InvalidInput("give the tensor's data, or its bytes with parameters.binary_data_size", "inputs.0.data")
    else:
        values = flat_numbers(tensor.data, limit)
    if len(values) != size:
        message = f"shape {shape} holds {size} values: it does not match the data ({len(values)} values)"
        raise InvalidInput(message, "inputs.0.shape")
    data = np.asarray(values, dtype=np.float64)
    if tensor.datatype == "FP32" and not (np.abs(data) <= FP32_MAX).all():
        raise InvalidInput("FP32 data must be finite float32 numbers (|x| < 3.4e38)", "inputs.0.data")
    if shape[-1] == 0 or size == 0:
        raise InvalidInput("the input holds no observation", "inputs.0.data")
    rows = data.reshape(-1, shape[-1])
    return observation_batch(policy, settings, rows.tolist(), "inputs.0.data", single=len(shape) == 1)


router = APIRouter(prefix="/v2", tags=["open inference protocol v2"])


@router.get("")
def server_metadata() -> dict:
    """Server name and version."""
    return {"name": "trfp", "version": "0.1.0", "extensions": []}


@router.get("/health/live")
def live() -> dict:
    """The process answers."""
    return {"live": True}


@router.get("/health/ready", responses={503: {"model": ErrorBody}})
def ready(request: Request):
    """Ready once a model is loaded."""
    if not _core(request).registry.models:
        return JSONResponse(status_code=503, content={"ready": False, "error": "no model is loaded"})
    return {"ready": True}


@router.get("/models/{name}", responses={404: {"model": ErrorBody}})
def model_metadata(name: str, request: Request) -> dict:
    """Inputs and outputs of a model."""
    name, policy = _core(request).find_model(name)
    card = policy.card
    return {
        "name": name,
        "versions": [MODEL_VERSION],
        "platform": "onnxruntime_onnx",
        "inputs": [{"name": "observation", "datatype": "FP32", "shape": [-1, card.obs_dim]}],
        "outputs": [
            {"name": "action", "datatype": "FP32", "shape": [-1, card.act_dim]},
            {"name": "q_value", "datatype": "FP32", "shape": [-1]},
        ],
    }


@router.get("/models/{name}/ready", responses={404: {"model": ErrorBody}})
def model_ready(name: str, request: Request) -> dict:
    """A loaded model is ready."""
    name, _ = _core(request).find_model(name)
    return {"name": name, "ready": True}


def inline_refs(schema: dict) -> dict:
    """A JSON schema with its ``$defs`` substituted in place (the route reads its body itself,
    so FastAPI does not list these models among the OpenAPI components)."""
    defs = schema.pop("$defs", {})

    def resolve(node):
        if isinstance(node, dict):
            if "$ref" in node:
                return resolve(defs[node["$ref"].rsplit("/", 1)[-1]])
            return {k: resolve(v) for k, v in node.items()}
        if isinstance(node, list):
            return [resolve(v) for v in node]
        return node

    return resolve(schema)


def parse_infer_request(raw: bytes, header_length: str | None) -> tuple[InferRequest, bytes | None]:
    """The JSON request and, with the binary data extension, the one input's raw bytes."""
    binary = None
    if header_length is not None:
        if not header_length.strip().isdigit() or int(header_length) > len(raw):
            message = f"Inference-Header-Content-Length {header_length!r} must be a byte count within the body"
            raise InvalidInput(message, "inference-header-content-length")
        raw, binary = raw[: int(header_length)], raw[int(header_length) :]
    try:
        request = InferRequest.model_validate_json(raw)
    except ValidationError as exc:
        raise RequestValidationError([e | {"loc": ("body", *e["loc"])} for e in exc.errors()]) from None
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
async def infer(request: Request, name: str) -> Response:
    """Actions for the observations in the one input tensor (JSON, or Triton's binary extension)."""
    core = _core(request)
    body, binary = parse_infer_request(await request.body(), request.headers.get("inference-header-content-length"))
    params = body.parameters
    done = await core.act(
        model=name,
        steps=params.steps,
        candidates=params.candidates,
        deterministic=params.deterministic,
        seed=params.seed,
        observations=lambda policy: tensor_observations(policy, core.settings, body.inputs[0], binary),
        api_key=request.headers.get("x-api-key"),
        authorization=request.headers.get("authorization"),
        disconnected=request.is_disconnected,
        field="inputs.0.data",
    )
    reply, binary_out = infer_reply(body, done)
    if not binary_out:
        return Response(reply, media_type="application/json")
    return Response(
        reply + binary_out,
        media_type="application/octet-stream",
        headers={"inference-header-content-length": str(len(reply))},
    )
