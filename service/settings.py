"""Service settings, read from ``TRFP_*`` environment variables (pydantic-settings)."""

from __future__ import annotations

import socket
from pathlib import Path

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

# The models shipped with the repository: served with no configuration.
SHIPPED_MODELS = Path(__file__).resolve().parent.parent / "models"


class Settings(BaseSettings):
    """Every setting of the service; each is the env variable ``TRFP_<NAME>``."""

    model_config = SettingsConfigDict(env_prefix="TRFP_", protected_namespaces=())

    model_dir: Path = Field(SHIPPED_MODELS, description="folder of model folders to serve")
    default_model: str = Field(
        "Walker2d-v5", description="model used when a request names none (else the first loaded)"
    )
    ort_threads: int = Field(1, ge=1, description="ONNX Runtime intra-op threads per session")
    ort_wide_threads: int = Field(
        2, ge=1, description="threads of a second session per graph for large calls (>= 256 actor evaluations)"
    )
    max_batch: int = Field(1024, ge=1, description="most observations in one /act request")
    max_steps: int = Field(32, ge=1, description="largest 'steps' a request may ask for")
    max_candidates: int = Field(64, ge=1, description="largest 'candidates' a request may ask for")
    max_body_bytes: int | None = Field(
        None,
        ge=1024,
        description="largest request body in bytes (413 past it); default: the largest valid request of the "
        "loaded models (max_batch observations of the widest model as JSON, see service.limits)",
    )
    max_work: int = Field(
        262_144,
        ge=1,
        description="most actor evaluations one request may cost (rows x candidates x evaluations per candidate)",
    )
    request_timeout_s: float = Field(
        10.0, gt=0, description="a request still computing after this long is answered 504 and its work dropped"
    )
    drain_delay_s: float = Field(
        2.0,
        ge=0,
        le=300,
        description="after SIGTERM, keep serving this long with readiness failing (/readyz 503) so that balancers "
        "and orchestrators stop sending here, before the port closes (Kubernetes' preStop delay)",
    )
    drain_timeout_s: float = Field(
        10.0,
        gt=0,
        le=3600,
        description="once the port is closed after SIGTERM, the most time left for requests in flight (HTTP and "
        "gRPC) to finish before the process exits; at least TRFP_REQUEST_TIMEOUT_S lets every accepted request "
        "get its answer",
    )
    heavy_concurrency: int = Field(
        1, ge=1, description="calls of more than 64 actor evaluations running at once (others wait their turn)"
    )
    max_queued: int = Field(
        256,
        ge=1,
        description="most heavy requests (more than 64 actor evaluations, or stochastic) admitted at once, waiting "
        "or computing; past it a request is answered 503 with Retry-After (gRPC UNAVAILABLE) before it queues",
    )
    public_paths: list[str] = Field(
        default_factory=list,
        description="with a key set, paths open without it besides the health routes "
        "(e.g. /metrics, /docs, /openapi.json; a trailing * matches a prefix)",
    )
    allowed_origins: list[str] = Field(
        default_factory=list,
        description="web origins (scheme://host[:port]) whose pages may POST here, as JSON; a POST from any other "
        "page's origin gets 403 (a page served here, such as /docs, and clients outside a browser always pass)",
    )
    batching: bool = Field(True, description="merge concurrent /act calls of one model and setting into one call")
    batch_max_rows: int = Field(
        64, ge=1, description="most observations in one merged call (a larger request runs alone)"
    )
    batch_wait_us: int = Field(
        0, ge=0, le=1_000_000, description="hold a batch this long for more requests (0: a lone request never waits)"
    )
    access_log: bool = Field(True, description="one JSON line per request (request id, route, status, latency)")
    api_key: SecretStr | None = Field(
        None, description="if set, every route but the health routes needs this key (X-API-Key or Bearer)"
    )
    grpc_port: int | None = Field(
        None,
        ge=1,
        le=65535,
        description="also serve the Open Inference Protocol over gRPC on this port (convention: 8001); unset: no gRPC",
    )
    grpc_host: str = Field("127.0.0.1", description="address the gRPC server binds (0.0.0.0: every interface)")
    instance: str = Field(
        default_factory=socket.gethostname,
        description="named in every response's X-Trfp-Instance header (default: the host name)",
    )

    @field_validator("api_key")
    @classmethod
    def _key_not_empty(cls, key: SecretStr | None) -> SecretStr | None:
        # An empty TRFP_API_KEY would silently open the service (a compose file passing an
        # unset variable does that): refuse it; leave the variable unset to run without a key.
        if key is not None and not key.get_secret_value().strip():
            raise ValueError("is empty; set a key, or leave TRFP_API_KEY unset to run without one")
        # HTTP headers carry it as bytes: a non-ASCII key would never match what clients send.
        if key is not None and not (key.get_secret_value().isascii() and key.get_secret_value().isprintable()):
            raise ValueError("must be printable ASCII (it travels in an HTTP header)")
        return key
