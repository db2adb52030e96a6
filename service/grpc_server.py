"""The Open Inference Protocol v2 over gRPC (``inference.GRPCInferenceService``).

Started beside the HTTP app when ``TRFP_GRPC_PORT`` is set (the convention: 8001 beside
HTTP on 8000), on the same event loop, over the same acting core: the same models and
reloads, sampler parameters (``steps``, ``candidates``, ``deterministic``, ``seed`` in
the request's ``parameters``), limits, key (``x-api-key`` or ``authorization: Bearer``
metadata) and metrics as ``/act``. Inputs come in ``raw_input_contents`` (little-endian)
or typed ``contents``; outputs go back in ``raw_output_contents``, as Triton sends them.

Refusals are gRPC status codes with the field at fault named in the details:
INVALID_ARGUMENT, NOT_FOUND, UNAUTHENTICATED, RESOURCE_EXHAUSTED (over a limit, and for
a message over the size limit, refused by gRPC before it is parsed), UNAVAILABLE (more
heavy requests waiting than TRFP_MAX_QUEUED), DEADLINE_EXCEEDED.
"""

from __future__ import annotations

import logging
import socket
import time
from collections.abc import Awaitable, Callable

import grpc

from model_format.version import VERSION
from protocol import SERVICE_NAME, method_path, oip
from service.auth import Credentials, credentials, is_public, key_refusal
from service.core import Acted, ActingCore
from service.errors import (
    ClientGone,
    DeadlineExceeded,
    InvalidInput,
    OverLimit,
    Overloaded,
    ServiceError,
    Unauthenticated,
    UnknownModel,
    UnsupportedMediaType,
    clipped,
    shown,
)
from service.metrics import REQUESTS, observe_request
from service.tensors import (
    MAX_ID_CHARS,
    MODEL_VERSION,
    OUTPUT_NAMES,
    PLATFORM,
    tensor_metadata,
    tensor_observations,
)

log = logging.getLogger("trfp.service")

GRPC_STATUS: dict[type[ServiceError], grpc.StatusCode] = {
    Unauthenticated: grpc.StatusCode.UNAUTHENTICATED,
    UnknownModel: grpc.StatusCode.NOT_FOUND,
    UnsupportedMediaType: grpc.StatusCode.INVALID_ARGUMENT,
    InvalidInput: grpc.StatusCode.INVALID_ARGUMENT,
    OverLimit: grpc.StatusCode.RESOURCE_EXHAUSTED,
    Overloaded: grpc.StatusCode.UNAVAILABLE,  # retryable, as a replica that is down
    ClientGone: grpc.StatusCode.CANCELLED,
    DeadlineExceeded: grpc.StatusCode.DEADLINE_EXCEEDED,
}
# Open without the key, as the HTTP health routes are.
HEALTH_METHODS = frozenset({"ServerLive", "ServerReady"})
# The route label of a refused call: one of the service's method paths, or this one for
# any other path a client sends (a label per client-chosen path would grow without bound).
UNMATCHED_ROUTE = "unmatched"
KNOWN_PATHS = frozenset(method_path(name) for name in oip.METHODS)
# As uvicorn's --limit-concurrency in the image: RPCs past it get RESOURCE_EXHAUSTED.
MAX_CONCURRENT_RPCS = 512
# Request parameters: name -> the InferParameter field it must use.
PARAMETERS = {"steps": "int", "candidates": "int", "deterministic": "bool", "seed": "int"}
INT64_MAX = 2**63 - 1


def grpc_status(exc: ServiceError) -> grpc.StatusCode:
    """The gRPC status code of a domain error."""
    return next(code for kind, code in GRPC_STATUS.items() if isinstance(exc, kind))


def sampler_parameters(parameters) -> dict:
    """``steps``, ``candidates``, ``deterministic`` and ``seed`` from the request's parameter
    map, each of the right kind and range; any other name is refused."""
    out: dict = {"steps": None, "candidates": None, "deterministic": True, "seed": None}
    for name, param in parameters.items():
        kind = PARAMETERS.get(name)
        if kind is None:
            message = f"unknown parameter {shown(name)}; trfp reads {', '.join(PARAMETERS)}"
            raise InvalidInput(message, f"parameters.{clipped(name)}")
        given = param.WhichOneof("parameter_choice")
        if kind == "bool":
            if given != "bool_param":
                raise InvalidInput(f"must be a bool_param, got {given or 'nothing'}", f"parameters.{name}")
            out[name] = param.bool_param
            continue
        if given not in ("int64_param", "uint64_param"):
            raise InvalidInput(f"must be an int64_param, got {given or 'nothing'}", f"parameters.{name}")
        value = param.int64_param if given == "int64_param" else param.uint64_param
        low = 0 if name == "seed" else 1
        if not low <= value <= INT64_MAX:
            raise InvalidInput(f"must be an integer from {low} to {INT64_MAX}, got {value}", f"parameters.{name}")
        out[name] = value
    return out


# The typed contents field of each datatype the input may have.
TYPED_FIELDS = {"FP32": "fp32_contents", "FP64": "fp64_contents"}


def input_observations(core: ActingCore, request) -> Callable:
    """The transport's decoder for the acting core: the one input tensor, from raw bytes or
    typed contents, checked as the HTTP OIP route checks its tensor."""
    if len(request.inputs) != 1:
        raise InvalidInput(f"send exactly one input tensor ('observation'), got {len(request.inputs)}", "inputs")
    tensor = request.inputs[0]
    if tensor.parameters:
        raise InvalidInput("the input takes no parameters", "inputs.0.parameters")
    raw = request.raw_input_contents
    if len(raw) > 1:
        raise InvalidInput(f"one input, so at most one raw_input_contents entry, got {len(raw)}", "raw_input_contents")
    typed = binary = None
    if raw:
        if tensor.HasField("contents"):
            raise InvalidInput("give contents or raw_input_contents, not both", "inputs.0.contents")
        binary = raw[0]
    else:
        wanted = TYPED_FIELDS.get(tensor.datatype)
        if wanted is not None:  # another datatype is refused by name below
            filled = [f.name for f, _ in tensor.contents.ListFields()]
            if any(name != wanted for name in filled):
                message = f"a {tensor.datatype} tensor's values go in contents.{wanted}, got {', '.join(filled)}"
                raise InvalidInput(message, "inputs.0.contents")
            typed = getattr(tensor.contents, wanted)

    def decode(policy):
        return tensor_observations(
            policy,
            core.settings,
            name=tensor.name,
            shape=tensor.shape,
            datatype=tensor.datatype,
            typed=typed,
            binary=binary,
            binary_field="raw_input_contents.0",
        )

    return decode


def requested_outputs(request) -> tuple[str, ...]:
    """The outputs asked for, in order (both when none are named)."""
    if not request.outputs:
        return OUTPUT_NAMES
    names: list[str] = []
    for i, out in enumerate(request.outputs):
        if out.name not in OUTPUT_NAMES or out.name in names:
            message = f"outputs are {' and '.join(OUTPUT_NAMES)}, each once; got {shown(out.name)}"
            raise InvalidInput(message, f"outputs.{i}.name")
        if out.parameters:
            raise InvalidInput("trfp's outputs take no parameters", f"outputs.{i}.parameters")
        names.append(out.name)
    return tuple(names)


class ReplyTemplates:
    """ModelInferResponse bytes without ``id`` and the output contents, one per (model,
    sampler settings, batch, outputs): a reply parsed from them costs ~1 us where building
    its parameter map and output tensors costs ~5 us. At most ``size`` kept."""

    def __init__(self, size: int = 1024):
        self.size, self.templates = size, {}

    def reply(self, done: Acted, outputs: tuple[str, ...]):
        """A fresh reply of ``done``'s shape: name, version, parameters and output tensors set."""
        result, batch = done.result, done.obs.shape[0]
        key = (done.model, done.steps, done.candidates, result.nfe, batch, result.actions.shape[1], outputs)
        template = self.templates.get(key)
        if template is None:
            reply = oip.ModelInferResponse(model_name=done.model, model_version=MODEL_VERSION)
            for name, value in (("steps", done.steps), ("candidates", done.candidates), ("nfe", result.nfe)):
                reply.parameters[name].int64_param = int(value)
            for name in outputs:
                shape = [batch, result.actions.shape[1]] if name == "action" else [batch]
                reply.outputs.add(name=name, datatype="FP32", shape=shape)
            if len(self.templates) >= self.size:
                self.templates.clear()
            template = self.templates[key] = reply.SerializeToString()
        return oip.ModelInferResponse.FromString(template)


class InferenceServicer:
    """The six RPCs of the protocol that trfp serves, over the acting core."""

    def __init__(self, core: ActingCore):
        self.core, self.templates = core, ReplyTemplates()

    async def ServerLive(self, request, context):  # noqa: N802 - the protocol's RPC names
        """The process answers."""
        return oip.ServerLiveResponse(live=True)

    async def ServerReady(self, request, context):  # noqa: N802
        """Ready once a model is loaded, until SIGTERM (not ready while draining)."""
        return oip.ServerReadyResponse(ready=self.core.not_ready() is None)

    async def ServerMetadata(self, request, context):  # noqa: N802
        """Server name and version."""
        return oip.ServerMetadataResponse(name="trfp", version=VERSION)

    async def ModelReady(self, request, context):  # noqa: N802
        """Whether the named model is loaded (an unknown one is not ready)."""
        return oip.ModelReadyResponse(ready=request.name in self.core.registry.models)

    async def ModelMetadata(self, request, context):  # noqa: N802
        """Inputs and outputs of a model (an empty name: the default model, as ``/act``)."""
        name, policy = self.core.find_model(request.name or None)
        self._check_version(name, request.version, "version")
        tensors = {
            side: [oip.ModelMetadataResponse.TensorMetadata(**t) for t in listed]
            for side, listed in tensor_metadata(policy).items()
        }
        return oip.ModelMetadataResponse(name=name, versions=[MODEL_VERSION], platform=PLATFORM, **tensors)

    async def ModelInfer(self, request, context):  # noqa: N802
        """Actions (and critic scores) for the observations of the one input tensor; an empty
        ``model_name`` is the default model, as in ``/act``."""
        self._check_version(request.model_name, request.model_version, "model_version")
        if len(request.id) > MAX_ID_CHARS:  # echoed in the reply: refused before any work, as over HTTP
            raise InvalidInput(f"must be at most {MAX_ID_CHARS} characters, got {len(request.id)}", "id")
        params = sampler_parameters(request.parameters)
        outputs = requested_outputs(request)
        # Without a key nothing reads the metadata: no tuple of it made per call.
        given = Credentials()
        if self.core.settings.api_key is not None:
            given = credentials(context.invocation_metadata() or ())

        async def gone() -> bool:
            return context.cancelled()

        done = await self.core.act(
            model=request.model_name or None,
            observations=input_observations(self.core, request),
            credentials=given,
            disconnected=gone,
            field="inputs.0.data",
            options="parameters.",
            **params,
        )
        reply = self.templates.reply(done, outputs)
        if request.id:
            reply.id = request.id
        result = done.result
        for name in outputs:
            array = result.actions if name == "action" else result.q_values
            reply.raw_output_contents.append(array.astype("<f4", copy=False).tobytes())
        return reply

    @staticmethod
    def _check_version(name: str, version: str, field: str) -> None:
        if version not in ("", MODEL_VERSION):
            raise UnknownModel(f"model {shown(name)} has only version {MODEL_VERSION}, got {shown(version)}", field)


class Undecodable:
    """A request whose bytes are not the RPC's message (refused INVALID_ARGUMENT, not INTERNAL)."""

    def __init__(self, message_name: str, error: Exception):
        self.message_name, self.error = message_name, error


def lenient_decoder(request_type: type) -> Callable[[bytes], object]:
    """``request_type.FromString``, giving an ``Undecodable`` instead of raising: gRPC would
    answer a deserializer's exception with INTERNAL."""

    def decode(data: bytes):
        try:
            return request_type.FromString(data)
        except Exception as exc:  # protobuf's DecodeError, or a nested-message error
            return Undecodable(request_type.DESCRIPTOR.name, exc)

    return decode


def _observed(method: str, handler: Callable[..., Awaitable], instance: str) -> Callable[..., Awaitable]:
    """The RPC with its domain errors turned into status codes, counted and timed in the
    same metrics as the HTTP routes (route: the method path; status: the code's name), and
    the replica named in the ``x-trfp-instance`` trailing metadata (as the HTTP header)."""
    route = method_path(method)
    trailer = (("x-trfp-instance", instance),)

    async def rpc(request, context: grpc.aio.ServicerContext):
        started, status = time.perf_counter(), grpc.StatusCode.OK
        context.set_trailing_metadata(trailer)
        try:
            if isinstance(request, Undecodable):
                raise InvalidInput(f"the request bytes are not a {request.message_name} message ({request.error})")
            return await handler(request, context)
        except ServiceError as exc:
            status = grpc_status(exc)
            await context.abort(status, exc.located())
        except grpc.aio.AbortError:
            raise
        except Exception:  # a bug: logged here, a plain INTERNAL for the client (no traceback)
            log.exception("gRPC %s failed", method)
            status = grpc.StatusCode.INTERNAL
            await context.abort(status, "internal error (logged by the service)")
        finally:
            observe_request(route, status.name, time.perf_counter() - started)

    return rpc


class KeyGate(grpc.aio.ServerInterceptor):
    """With a key set, every RPC but the health ones needs it, checked from the call's
    metadata alone, before its request message arrives: a call without the key is refused
    at once and holds no slot of ``MAX_CONCURRENT_RPCS`` (a client that never sends its
    message cannot crowd out the open health RPCs)."""

    def __init__(self, api_key: str | None, public_paths: list[str]):
        self.api_key, self.public_paths = api_key, public_paths

    async def intercept_service(self, continuation, details: grpc.HandlerCallDetails):
        """Pass the call on, or answer UNAUTHENTICATED without waiting for its message."""
        method = details.method.rsplit("/", 1)[-1]
        if self.api_key is None or method in HEALTH_METHODS or is_public(details.method, self.public_paths):
            return await continuation(details)
        refused = key_refusal(self.api_key, credentials(details.invocation_metadata or ()))
        if refused is None:
            return await continuation(details)
        route = details.method if details.method in KNOWN_PATHS else UNMATCHED_ROUTE
        REQUESTS.labels(route, grpc.StatusCode.UNAUTHENTICATED.name).inc()

        async def refuse(_requests, context: grpc.aio.ServicerContext):
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, refused)

        # A stream-unary handler starts as soon as the call does (a unary-unary one would
        # first wait for the whole message); no deserializer: any bytes that came stay unread.
        return grpc.stream_unary_rpc_method_handler(refuse)


def service_handler(core: ActingCore) -> grpc.GenericRpcHandler:
    """The protocol's service: each RPC decoded and encoded with the protocol's messages."""
    servicer = InferenceServicer(core)
    handlers = {
        name: grpc.unary_unary_rpc_method_handler(
            _observed(name, getattr(servicer, name), core.settings.instance),
            request_deserializer=lenient_decoder(request_type),
            response_serializer=response_type.SerializeToString,
        )
        for name, (request_type, response_type) in oip.METHODS.items()
    }
    return grpc.method_handlers_generic_handler(SERVICE_NAME, handlers)


def check_port_free(host: str, port: int) -> None:
    """Refuse, in one line (``SystemExit``), a gRPC address that cannot be bound, before the
    app starts (a failure inside the lifespan would print a traceback)."""
    try:
        with socket.create_server((host, port)):
            pass
    except OSError as exc:
        raise SystemExit(f"TRFP_GRPC_PORT: cannot listen on {host}:{port} ({exc.strerror or exc})") from None


async def start_grpc_server(core: ActingCore, host: str, port: int, max_message_bytes: int) -> grpc.aio.Server:
    """The gRPC server listening on ``host:port``; a port that cannot be bound is refused
    in one line (``SystemExit``), as a bad setting is."""
    settings = core.settings
    key = settings.api_key.get_secret_value() if settings.api_key else None
    server = grpc.aio.server(
        # Interceptors cost every call: the gate is there only when a key is set.
        interceptors=[KeyGate(key, settings.public_paths)] if key is not None else None,
        maximum_concurrent_rpcs=MAX_CONCURRENT_RPCS,
        options=[
            ("grpc.max_receive_message_length", max_message_bytes),
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.so_reuseport", 0),  # a second server on a taken port fails, not shares it
        ],
    )
    server.add_generic_rpc_handlers((service_handler(core),))
    try:
        server.add_insecure_port(f"{host}:{port}")
    except RuntimeError as exc:
        raise SystemExit(f"TRFP_GRPC_PORT: cannot listen on {host}:{port} ({exc})") from None
    await server.start()
    log.info(
        "gRPC (Open Inference Protocol v2) on %s:%d, messages up to %d bytes (fixed until a restart)",
        host,
        port,
        max_message_bytes,
    )
    return server
