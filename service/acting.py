"""Checks shared by every route that acts (``/act`` and the Open Inference Protocol)."""

from __future__ import annotations

import numpy as np
from fastapi import HTTPException
from fastapi.exceptions import RequestValidationError

from service.batching import run_policy
from service.middleware import BATCH, NFE
from service.policy import Actions, OnnxPolicy
from service.registry import ModelRegistry
from service.settings import Settings

DEFAULT_CANDIDATES = 4


def invalid(field: str, message: str) -> RequestValidationError:
    """A 422 naming ``field``, in the same shape as pydantic's own errors."""
    return RequestValidationError([{"loc": ("body", field), "msg": message, "type": "value_error"}])


def find_model(registry: ModelRegistry, name: str | None) -> tuple[str, OnnxPolicy]:
    """The named (or default) model; 404 naming the loaded ones otherwise."""
    name = name or registry.default
    if name is None or name not in registry.models:
        raise HTTPException(404, f"unknown model {name!r}; loaded: {', '.join(sorted(registry.models)) or 'none'}")
    return name, registry.models[name]


def sampler_settings(
    policy: OnnxPolicy, settings: Settings, steps: int | None, candidates: int | None
) -> tuple[int, int]:
    """Steps and candidates of a request, defaults filled in and limits checked."""
    steps = steps if steps is not None else policy.card.sampler.steps
    candidates = candidates if candidates is not None else DEFAULT_CANDIDATES
    if steps > settings.max_steps:
        raise invalid("steps", f"steps must be at most {settings.max_steps}, got {steps}")
    if candidates > settings.max_candidates:
        raise invalid("candidates", f"candidates must be at most {settings.max_candidates}, got {candidates}")
    return steps, candidates


def observation_batch(policy: OnnxPolicy, settings: Settings, rows: list, field: str, single: bool) -> np.ndarray:
    """Validated float32 observations [B, obs_dim]; 422 naming the offending row."""
    if len(rows) > settings.max_batch:
        raise invalid(field, f"a batch holds at most {settings.max_batch} observations, got {len(rows)}")
    obs_dim = policy.card.obs_dim
    for i, row in enumerate(rows):
        if len(row) != obs_dim:
            where = field if single else f"{field}.{i}"
            raise invalid(where, f"model {policy.name} expects {obs_dim} numbers per observation, got {len(row)}")
    with np.errstate(over="ignore"):  # 1e300 becomes inf in float32: refused below
        obs = np.asarray(rows, dtype=np.float32)
    if not np.isfinite(obs).all():
        raise invalid(field, "observation values must be finite float32 numbers (|x| < 3.4e38)")
    return obs


RAW_TYPE = "application/octet-stream"


def raw_observations(policy: OnnxPolicy, settings: Settings, body: bytes, shape_header: str | None) -> np.ndarray:
    """Observations sent as raw little-endian float32, row-major: [B, obs_dim] float32.

    ``X-Trfp-Shape: B,obs_dim``, when sent, is checked against the model and the body.
    """
    obs_dim = policy.card.obs_dim
    if len(body) % 4:
        raise invalid("body", f"{len(body)} bytes are not a whole number of float32 values (4 bytes each)")
    values = len(body) // 4
    if shape_header is not None:
        try:
            rows, cols = (int(part) for part in shape_header.split(","))
        except ValueError:
            raise invalid("x-trfp-shape", f"expected 'B,{obs_dim}' (two integers), got {shape_header!r}") from None
        if cols != obs_dim:
            raise invalid("x-trfp-shape", f"model {policy.name} expects {obs_dim} numbers per observation, got {cols}")
        if rows * cols != values:
            raise invalid("x-trfp-shape", f"shape {rows},{cols} holds {rows * cols} values, the body {values}")
    if values == 0:
        raise invalid("body", "the body holds no observation")
    if values % obs_dim:
        raise invalid("body", f"{values} float32 values are not whole observations of {obs_dim} (model {policy.name})")
    rows = values // obs_dim
    if rows > settings.max_batch:
        raise invalid("body", f"a batch holds at most {settings.max_batch} observations, got {rows}")
    obs = np.frombuffer(body, dtype="<f4").reshape(rows, obs_dim).astype(np.float32, copy=False)
    if not np.isfinite(obs).all():
        raise invalid("body", "observation values must be finite float32 numbers")
    return obs


async def act_and_record(
    request_state,
    policy: OnnxPolicy,
    obs: np.ndarray,
    steps: int,
    candidates: int,
    deterministic: bool,
    seed: int | None,
) -> Actions:
    """Run the policy (through the batcher when batching is on) and record the metrics."""
    batcher = getattr(request_state, "batcher", None)
    if batcher is not None:
        result = await batcher.act(policy, obs, steps, candidates, deterministic, seed)
    else:
        u0, eps = policy.noise(obs.shape[0], steps, candidates, deterministic, seed)
        result = await run_policy(policy, obs, u0, eps, steps, deterministic)
    BATCH.observe(obs.shape[0])
    NFE.observe(result.nfe)
    return result
