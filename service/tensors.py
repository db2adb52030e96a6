"""The Open Inference Protocol's one input tensor, checked into observations.

Shared by both OIP transports (HTTP ``/v2/models/{name}/infer`` and gRPC ``ModelInfer``):
the tensor is named ``observation``, FP32 (or FP64), shape ``[B, obs_dim]`` or
``[obs_dim]``, and its values arrive as nested JSON numbers, as typed values (gRPC
``contents``) or as raw little-endian bytes (Triton's binary extension, gRPC
``raw_input_contents``). Every refusal names the field at fault, as ``/act`` does.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from model_format.runtime import OnnxPolicy
from service.core import check_batch_size, check_width
from service.errors import InvalidInput, OverLimit, shown
from service.settings import Settings

INPUT_NAME = "observation"
OUTPUT_NAMES = ("action", "q_value")
# Every model has one version; the platform is what runs it.
MODEL_VERSION = "1"
PLATFORM = "onnxruntime_onnx"
# Little-endian numpy dtype of each datatype the input may have.
DATATYPES = {"FP32": np.dtype("<f4"), "FP64": np.dtype("<f8")}
# The dtype typed values are read into: FP32 values stay float32, FP64 ones are cast below.
TYPED = {"FP32": np.dtype(np.float32), "FP64": np.dtype(np.float64)}
# Shape entries past this are refused before any product is formed (no int64 overflow).
MAX_SHAPE_ENTRY = 1 << 20
FP32_MAX = float(np.finfo(np.float32).max)
FIELD = "inputs.0"
# The longest request ``id`` either transport takes (it is echoed in the reply).
MAX_ID_CHARS = 256


def _number(value) -> float:
    """A JSON number (no string, no boolean) that a float64 holds."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvalidInput(f"data must be numbers only, got {type(value).__name__} {value!r:.40}", f"{FIELD}.data")
    if isinstance(value, int) and abs(value) > FP32_MAX:
        raise InvalidInput(f"an integer of {len(str(abs(value)))} digits is out of range", f"{FIELD}.data")
    return float(value)


def flat_numbers(data: list, shape: Sequence[int], limit: int) -> list[float]:
    """``data`` as a flat list of numbers: flat already (row-major), or nested exactly as
    ``shape`` [B, obs_dim] says (B lists of obs_dim numbers). Nesting that contradicts the
    shape (rows transposed, ragged, deeper) is refused, not flattened into other
    observations; at most ``limit`` values are looked at."""
    if len(data) > limit:
        raise OverLimit(f"data holds more than the {limit} values a request may carry", f"{FIELD}.data")
    if not data or not isinstance(data[0], list):  # flat: a list inside is refused as not a number
        return [_number(value) for value in data]
    rows, width = (shape[0], shape[1]) if len(shape) == 2 else (None, None)
    if rows is None or len(data) != rows:
        raise InvalidInput(
            f"nested data must be one list per row of the shape {shown(list(shape))}, got {len(data)} entries",
            f"{FIELD}.data",
        )
    out: list[float] = []
    for i, row in enumerate(data):
        if not isinstance(row, list) or len(row) != width:
            got = f"{len(row)} entries" if isinstance(row, list) else type(row).__name__
            raise InvalidInput(f"row {i} of the data must be a list of {width} numbers, got {got}", f"{FIELD}.data")
        out.extend(_number(value) for value in row)
    return out


def tensor_observations(
    policy: OnnxPolicy,
    settings: Settings,
    *,
    name: str,
    shape: Sequence[int],
    datatype: str,
    data: list | None = None,
    typed: Sequence[float] | None = None,
    binary: bytes | None = None,
    binary_field: str = f"{FIELD}.parameters.binary_data_size",
) -> np.ndarray:
    """The observations [B, obs_dim] float32 of the input tensor, from exactly one of
    ``data`` (nested JSON numbers), ``typed`` (flat typed values) or ``binary`` (raw bytes).

    The shape is bounded and its product formed in Python ints before any value is read;
    binary bytes must be exactly what the shape needs; FP32 values must fit a float32.
    """
    if name != INPUT_NAME:
        raise InvalidInput(f"the input is named {INPUT_NAME!r}, got {shown(name)}", f"{FIELD}.name")
    dtype = DATATYPES.get(datatype)
    if dtype is None:
        raise InvalidInput(f"datatype must be FP32 or FP64, got {shown(datatype)}", f"{FIELD}.datatype")
    shape = list(shape)
    if len(shape) not in (1, 2) or min(shape) < 0 or max(shape) > MAX_SHAPE_ENTRY:
        raise InvalidInput(
            f"shape {shown(shape)} must be [B, obs_dim] or [obs_dim], each entry 0..{MAX_SHAPE_ENTRY}",
            f"{FIELD}.shape",
        )
    size = math.prod(shape)
    limit = settings.max_batch * policy.card.obs_dim
    if size > limit:
        raise OverLimit(
            f"shape {shown(shape)} holds {size} values; a request carries at most {limit}", f"{FIELD}.shape"
        )
    if binary is not None:
        if len(binary) != size * dtype.itemsize:
            raise InvalidInput(
                f"shape {shown(shape)} of {datatype} needs {size * dtype.itemsize} bytes, got {len(binary)}",
                binary_field,
            )
        values = np.frombuffer(binary, dtype=dtype)
    elif typed is not None:
        values = np.asarray(typed, dtype=TYPED[datatype])
    elif data is not None:
        values = np.asarray(flat_numbers(data, shape, limit), dtype=np.float64)
    else:
        raise InvalidInput("give the tensor's data, or its bytes with parameters.binary_data_size", f"{FIELD}.data")
    if values.size != size:
        message = f"shape {shown(shape)} holds {size} values: it does not match the data ({values.size} values)"
        raise InvalidInput(message, f"{FIELD}.shape")
    width = shape[-1]
    if width == 0 or size == 0:
        raise InvalidInput("the input holds no observation", f"{FIELD}.data")
    check_width(policy, width, f"{FIELD}.shape")
    rows = size // width
    check_batch_size(settings, rows, f"{FIELD}.shape")
    obs = values.reshape(rows, width)
    if obs.dtype != np.float32:  # FP64 values, or FP32 bytes on a big-endian host
        with np.errstate(over="ignore", invalid="ignore"):  # 1e300 becomes inf in float32: refused below
            obs = obs.astype(np.float32)
    if not np.isfinite(obs).all():
        raise InvalidInput(f"{datatype} data must be finite float32 numbers (|x| < 3.4e38)", f"{FIELD}.data")
    return obs


def tensor_metadata(policy: OnnxPolicy) -> dict[str, list[dict]]:
    """The model's inputs and outputs as the protocol lists them (``-1``: any batch size)."""
    card = policy.card
    return {
        "inputs": [{"name": INPUT_NAME, "datatype": "FP32", "shape": [-1, card.obs_dim]}],
        "outputs": [
            {"name": "action", "datatype": "FP32", "shape": [-1, card.act_dim]},
            {"name": "q_value", "datatype": "FP32", "shape": [-1]},
        ],
    }
