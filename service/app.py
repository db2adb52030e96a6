"""The policy service: ``uvicorn service.app:app`` (``app = create_app()``).

Loads every model folder under ``TRFP_MODEL_DIR`` (default: the shipped ``models/``)
with ONNX Runtime and answers ``POST /act``, ``/act/raw`` and the Open Inference
Protocol, over HTTP and (with ``TRFP_GRPC_PORT``) gRPC. It never imports torch.
Layout: ``core`` (the transport-neutral acting core), ``errors`` (domain errors and
their HTTP codes), ``routes/`` (one module per HTTP concern; ``routes.act`` reads the
``/act`` and ``/act/raw`` bodies), ``grpc_server`` (the gRPC adapter), ``tensors`` (the
OIP input tensor), ``middleware``, ``batching``, ``registry``, ``settings``."""

from __future__ import annotations

import logging
import sys
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from model_format.version import VERSION
from service.batching import Batcher
from service.core import ActingCore
from service.drain import Drain
from service.errors import RETRY_AFTER_S, ClientGone, Overloaded, ServiceError, clipped, error_body, http_status
from service.grpc_server import check_port_free, start_grpc_server
from service.limits import body_limit, cached_body_limit
from service.middleware import AccessGate, BodyLimit, Metrics
from service.registry import ModelRegistry
from service.routes import act, health, models, oip
from service.schemas import ErrorBody
from service.settings import Settings

log = logging.getLogger("trfp.service")


def configure_logging(access_log: bool) -> None:
    """Service logs and JSON access lines to stdout, unless the host app set handlers."""
    logger = logging.getLogger("trfp")
    if not logger.handlers:
        handler = logging.StreamHandler(sys.stdout)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s %(message)s"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
    logging.getLogger("trfp.access").setLevel(logging.INFO if access_log else logging.WARNING)


def load_settings() -> Settings:
    """The ``TRFP_*`` settings; a bad one is named in one log line and startup stops."""
    try:
        return Settings()
    except ValidationError as exc:
        problems = "; ".join(f"TRFP_{str(e['loc'][0]).upper()}: {e['msg']}" for e in exc.errors())
        configure_logging(False)
        log.error("invalid settings: %s", problems)
        raise SystemExit(f"invalid settings: {problems}") from None


def _loc(error: dict) -> list:
    """The error's ``loc``, each name cut by ``clipped`` (an unknown key the client sent
    is a name here, and could be as long as the body)."""
    return [clipped(p) if isinstance(p, str) else p for p in error["loc"]]


def _field(error: dict) -> str:
    if error["type"] == "json_invalid":
        return "body"
    parts = [str(p) for p in _loc(error) if p != "body"]
    return ".".join(parts) or "body"


def _message(error: dict) -> str:
    if error["type"] == "json_invalid":
        return f"the body is not valid JSON ({error.get('ctx', {}).get('error', 'decode error')})"
    return error["msg"]


def install_error_handlers(app: FastAPI) -> None:
    """Every refusal answers ``{"error": ..., "detail": [...]}`` with the domain error's status."""

    @app.exception_handler(ServiceError)
    async def _refused(_request: Request, exc: ServiceError) -> JSONResponse:
        headers = {"retry-after": str(RETRY_AFTER_S)} if isinstance(exc, Overloaded) else None
        return JSONResponse(status_code=http_status(exc), content=error_body(exc), headers=headers)

    @app.exception_handler(ClientDisconnect)
    async def _client_left(request: Request, _exc: ClientDisconnect) -> JSONResponse:
        """A client that left while its body was arriving is recorded as one that left before
        its work started (499, nobody reads it): not a 500 with a traceback."""
        return await _refused(request, ClientGone("the client disconnected before its body arrived"))

    @app.exception_handler(RequestValidationError)
    async def _invalid_request(_request: Request, exc: RequestValidationError) -> JSONResponse:
        """422 naming each offending field and what it expects."""
        detail = [{"loc": _loc(e), "field": _field(e), "msg": _message(e), "type": e["type"]} for e in exc.errors()]
        summary = "; ".join(f"{d['field']}: {d['msg']}" for d in detail[:5])
        return JSONResponse(status_code=422, content={"error": summary, "detail": detail})

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return JSONResponse(
            status_code=exc.status_code, content={"error": str(exc.detail), "detail": []}, headers=exc.headers
        )


def create_app(settings: Settings | None = None) -> FastAPI:
    """The service app; ``settings`` default to the ``TRFP_*`` environment."""
    settings = settings or load_settings()
    if settings.grpc_port is not None:
        check_port_free(settings.grpc_host, settings.grpc_port)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        configure_logging(settings.access_log)
        if settings.api_key is None:
            log.warning(
                "TRFP_API_KEY is not set: every route is open to anyone who can reach this port "
                "(/act, /act/raw, /v2 inference, /models/reload, /metrics, /docs); set a key to close them"
            )
        registry = ModelRegistry(
            settings.model_dir,
            settings.ort_threads,
            settings.default_model,
            settings.ort_wide_threads,
            max_steps=settings.max_steps,
        )
        registry.load_all()
        batcher = Batcher(settings.batch_max_rows, settings.batch_wait_us) if settings.batching else None
        app.state.core = core = ActingCore(settings, registry, batcher)
        grpc_server = None
        if settings.grpc_port is not None:
            # Fixed for the server's life: TRFP_MAX_BODY_BYTES, else the default for the
            # models loaded now (a reload that adds a wider model is warned about).
            app.state.grpc_message_limit = limit = body_limit(settings, registry)
            grpc_server = await start_grpc_server(core, settings.grpc_host, settings.grpc_port, limit)
        drain = Drain(core, settings.drain_delay_s, settings.drain_timeout_s, grpc_server)
        drain.install()  # SIGTERM: readiness fails, then the ports close, then in-flight work finishes
        try:
            yield
        finally:
            await drain.close()

    app = FastAPI(
        title="trfp policy service",
        description="One-step flow policies (TRFP) served with ONNX Runtime.",
        version=VERSION,
        lifespan=lifespan,
        responses={422: {"model": ErrorBody}},
    )
    app.state.settings = settings
    core = lambda: getattr(app.state, "core", None)  # noqa: E731 - set by the lifespan
    app.add_middleware(BodyLimit, limit=cached_body_limit(settings, core))
    key = settings.api_key.get_secret_value() if settings.api_key else None
    app.add_middleware(  # before any body is read
        AccessGate, api_key=key, public_paths=settings.public_paths, allowed_origins=settings.allowed_origins
    )
    draining = lambda: core() is not None and core().draining
    app.add_middleware(Metrics, instance=settings.instance, closing=draining)  # outermost: counts 401s and 413s too
    install_error_handlers(app)
    for router in (act.router, oip.router, health.router, models.router):  # /act first: the hot route
        app.include_router(router)
    return app


app = create_app()
