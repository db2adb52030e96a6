"""The request size limits: the HTTP body limit, which follows reloads, and the gRPC
message size limit, which gRPC fixes when its server starts."""

from __future__ import annotations

from collections.abc import Callable

from service.core import ActingCore
from service.registry import ModelRegistry
from service.settings import Settings

# Bytes of one observation value as JSON at most ("-1.2345678901234567e-308," is 25).
JSON_BYTES_PER_VALUE = 32
BODY_OVERHEAD_BYTES = 64 * 1024


def body_limit(settings: Settings, registry: ModelRegistry | None) -> int:
    """TRFP_MAX_BODY_BYTES, else the largest valid request of the loaded models: max_batch
    observations of the widest model as JSON, plus room for the other fields."""
    if settings.max_body_bytes is not None:
        return settings.max_body_bytes
    widest = max((p.card.obs_dim for p in registry.models.values()), default=1) if registry else 1
    return settings.max_batch * widest * JSON_BYTES_PER_VALUE + BODY_OVERHEAD_BYTES


def cached_body_limit(settings: Settings, core: Callable[[], ActingCore | None]) -> Callable[[], int]:
    """``body_limit`` for the models loaded now, computed again only when a reload swaps the
    registry's dict of models (it scans every model: ~10 us a request otherwise)."""
    cached: list = [object(), 0]  # [the models dict the limit was computed for, the limit]

    def limit() -> int:
        acting = core()
        registry = acting.registry if acting is not None else None
        models = registry.models if registry is not None else None
        if models is not cached[0]:
            cached[:] = [models, body_limit(settings, registry)]
        return cached[1]

    return limit


# Bytes of one observation value in a gRPC request at most (FP64 typed or raw contents),
# and room for the rest of the message (the id of at most 256 characters, the
# parameters, the names and shape).
GRPC_BYTES_PER_VALUE = 8
GRPC_OVERHEAD_BYTES = 4096


def largest_grpc_request(settings: Settings, obs_dim: int) -> int:
    """The size of the largest valid ModelInfer message for a model of ``obs_dim``: max_batch
    observations as FP64, plus the rest of the message."""
    return settings.max_batch * obs_dim * GRPC_BYTES_PER_VALUE + GRPC_OVERHEAD_BYTES


def over_grpc_limit(settings: Settings, registry: ModelRegistry, limit: int) -> dict[str, int]:
    """The loaded models whose largest valid gRPC request is over ``limit`` bytes, the
    message size limit the gRPC server started with (a reload can add a wider model
    than any loaded at startup; grpc's options cannot change on a running server), each
    with that request's size, by name."""
    sizes = {name: largest_grpc_request(settings, p.card.obs_dim) for name, p in sorted(registry.models.items())}
    return {name: size for name, size in sizes.items() if size > limit}
