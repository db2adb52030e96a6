"""The Open Inference Protocol v2 (KServe / Triton) beside our own API.

Existing KServe and Triton clients can call the policy unchanged: one input
``observation`` (FP32, shape [B, obs_dim] or [obs_dim]); outputs ``action``
[B, act_dim] and ``q_value`` [B]; sampler options go in ``parameters``
(``steps``, ``candidates``, ``deterministic``, ``seed``).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt

from model_format.runtime import OnnxPolicy
from service.core import ActingCore, observation_batch
from service.errors import InvalidInput, OverLimit
from service.schemas import ErrorBody
from service.settings import Settings

MODEL_VERSION = "1"


class InferParameters(BaseModel):
    """Sampler options, as in ``POST /act``."""

    model_config = ConfigDict(extra="forbid")
    steps: StrictInt | None = Field(None, ge=1)
    candidates: StrictInt | None = Field(None, ge=1)
    deterministic: StrictBool = True
    seed: StrictInt | None = Field(None, ge=0, le=2**63 - 1)


class InferInput(BaseModel):
    """One input tensor; ``data`` is flat (row-major) or nested."""

    name: str
    shape: list[StrictInt] = Field(max_length=8)
    datatype: Literal["FP32", "FP64"]
    data: list


class InferRequest(BaseModel):
    """``POST /v2/models/{name}/infer``."""

    id: str | None = None
    inputs: list[InferInput] = Field(min_length=1, max_length=1)
    parameters: InferParameters = InferParameters()
    outputs: list[dict] | None = None


class InferOutput(BaseModel):
    """One output tensor, flat row-major ``data``."""

    name: str
    shape: list[int]
    datatype: str
    data: list[float]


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


def tensor_observations(policy: OnnxPolicy, settings: Settings, tensor: InferInput) -> np.ndarray:
    """The observations of the one input tensor, checked as ``/act`` checks its lists: the
    shape bounded and its product formed in Python ints, the data numbers only, and the
    declared datatype honoured (FP32 data must fit a float32)."""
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


@router.post(
    "/models/{name}/infer",
    response_model=InferResponse,
    responses={404: {"model": ErrorBody}, 401: {"model": ErrorBody}},
)
async def infer(request: Request, name: str, body: InferRequest) -> InferResponse:
    """Actions for the observations in the one input tensor."""
    core = _core(request)
    params = body.parameters
    done = await core.act(
        model=name,
        steps=params.steps,
        candidates=params.candidates,
        deterministic=params.deterministic,
        seed=params.seed,
        observations=lambda policy: tensor_observations(policy, core.settings, body.inputs[0]),
        api_key=request.headers.get("x-api-key"),
        authorization=request.headers.get("authorization"),
        disconnected=request.is_disconnected,
        field="inputs.0.data",
    )
    result, batch = done.result, done.obs.shape[0]
    return InferResponse(
        model_name=done.model,
        model_version=MODEL_VERSION,
        id=body.id,
        parameters={"steps": done.steps, "candidates": done.candidates, "nfe": result.nfe},
        outputs=[
            InferOutput(
                name="action",
                shape=[batch, result.actions.shape[1]],
                datatype="FP32",
                data=result.actions.ravel().tolist(),
            ),
            InferOutput(name="q_value", shape=[batch], datatype="FP32", data=result.q_values.tolist()),
        ],
    )
