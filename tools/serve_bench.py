"""Service latency and throughput against a bare FastAPI echo, side by side.

    python -m tools.serve_bench [--model NAME] [--requests 400] [--seconds 5] [--json]
    python -m tools.serve_bench --overhead [--requests 2000]    the serving-overhead goals
    python -m tools.serve_bench --overhead --pin                 servers on a CPU of their own

Starts, on 127.0.0.1, the real service (``uvicorn service.app:app``) and a bare FastAPI
app whose one endpoint only parses and echoes a payload of the same shape
(``uvicorn tools.serve_bench:echo_app``), and the service with batching off; drives all
three with the same keep-alive httpx client, and reports p50/p99 latency and throughput
at concurrency 1 and 16 for ``/act`` with (K=1, N=4), (K=4, N=4), 8 observations at
(K=4, N=4) (where batching merges calls) and a batch of 256 observations at (K=1, N=4),
the K=1 and batch cases also in the raw float32 encoding (``/act/raw``, against the same
JSON echo), plus ONNX Runtime's own compute time for the same calls, measured in process.

``--overhead`` measures the serving overhead against the compute, HTTP and gRPC, and
names the CPU it ran on: the service's p50 (K=1, N=4, one client) beyond a bare FastAPI
echo and a bare ``grpc.aio`` echo servicer of the same message and beyond the same
``OnnxPolicy.act`` call made in process (its noise drawn), in microseconds; the echoes
also answer after holding their event loop for that call's p50 ("echo + pause"), which
tells what a pause of the compute's length costs each transport by itself, and after
making that same ``OnnxPolicy.act`` call ("echo + model call"), which tells what the call
costs inside a bare server of each transport: the service's p50 beyond that echo is the
cost of its own code, apart from how the model call behaves between requests. Then seeded
(``seed=0``) and unseeded 256 x 4 batches on ``/act/raw`` and gRPC raw contents against
the in-process call with the same noise (seeded or not): observations/s and the p50
beyond the call. Each group is driven in alternating blocks (``interleaved``), the
in-process calls among them, so the machine's drift moves them alike. It also calls the
ASGI apps and the gRPC handler in process, without sockets: the service, the service with
its ONNX Runtime call replaced by that call's answer, and the echo, which splits the
service's time into the serving layer's own cost and the compute.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import json
import logging
import os
import socket
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path

import numpy as np
from fastapi import FastAPI
from pydantic import BaseModel

from service.settings import SHIPPED_MODELS

# ---- the bare echo app: parse a payload shaped like /act's, answer one shaped like its reply.

echo_app = FastAPI()


class EchoRequest(BaseModel):
    """Same fields as ``/act``'s request."""

    observation: list[float] | None = None
    observations: list[list[float]] | None = None
    model: str | None = None
    steps: int | None = None
    candidates: int | None = None
    deterministic: bool = True
    seed: int | None = None


class EchoResponse(BaseModel):
    """Same fields as ``/act``'s reply."""

    model: str
    steps: int
    candidates: int
    deterministic: bool
    nfe: int
    action: list[float] | None = None
    q_value: float | None = None
    actions: list[list[float]] | None = None
    q_values: list[float] | None = None


ECHO_ACT_DIM = int(os.environ.get("TRFP_ECHO_ACT_DIM", "6"))
ECHO_MODEL_DIR = os.environ.get("TRFP_MODEL_DIR", str(SHIPPED_MODELS))


@functools.lru_cache(maxsize=8)
def default_policy(model_dir: str, model: str):
    """A model with the service's default thread settings (1 intra-op thread for small
    calls, 2 for large ones), loaded once per process."""
    from model_format.runtime import OnnxPolicy
    from service.settings import Settings

    defaults = Settings.model_fields
    return OnnxPolicy(Path(model_dir) / model, defaults["ort_threads"].default, defaults["ort_wide_threads"].default)


def _call_model(
    model_dir: str, model: str, rows: list | np.ndarray, steps: int, candidates: int, seed: int | None
) -> None:
    """The request's ``OnnxPolicy.act`` call, made inside an echo (its answer is dropped)."""
    default_policy(model_dir, model).act(np.asarray(rows, np.float32), steps, candidates, seed=seed)


def hold(pause_us: int) -> None:
    """Keep the CPU (and the event loop) busy for ``pause_us`` microseconds, as a model call
    made on the event loop does."""
    end = time.perf_counter() + pause_us / 1e6
    while time.perf_counter() < end:
        pass


@echo_app.post("/act", response_model=EchoResponse, response_model_exclude_none=True)
async def echo(body: EchoRequest, pause_us: int = 0, call_model: bool = False) -> EchoResponse:
    """Echo: actions are the first act_dim observation values (async: no thread-pool hop,
    the fastest a FastAPI endpoint answers); ``?pause_us=`` holds the loop that long first,
    ``?call_model=true`` makes the request's model call first."""
    if pause_us:
        hold(pause_us)
    if call_model:
        rows = body.observations or [body.observation or []]
        _call_model(ECHO_MODEL_DIR, body.model or "", rows, body.steps or 1, body.candidates or 1, body.seed)
    common = dict(
        model=body.model or "echo", steps=body.steps or 1, candidates=body.candidates or 1, deterministic=True
    )
    if body.observation is not None:
        return EchoResponse(**common, nfe=0, action=body.observation[:ECHO_ACT_DIM], q_value=0.0)
    rows = body.observations or []
    return EchoResponse(**common, nfe=0, actions=[r[:ECHO_ACT_DIM] for r in rows], q_values=[0.0] * len(rows))


# ---- the bare gRPC echo: a grpc.aio servicer that parses a ModelInferRequest and answers a
# ModelInferResponse of the service's shape (actions: the first act_dim observation values).


def grpc_echo_infer(act_dim: int, model_dir: str = ECHO_MODEL_DIR) -> Callable:
    """The echo's ModelInfer: actions are the first act_dim observation values; an int64
    parameter ``pause_us`` holds the loop that long first, a bool ``call_model`` makes the
    request's model call (its ``steps``, ``candidates`` and ``seed`` parameters) first."""
    from protocol import oip

    async def infer(request, _context):
        params = request.parameters
        if "pause_us" in params:
            hold(params["pause_us"].int64_param)
        rows = np.frombuffer(request.raw_input_contents[0], "<f4").reshape(list(request.inputs[0].shape))
        rows = rows.reshape(-1, rows.shape[-1])
        if "call_model" in params and params["call_model"].bool_param:
            seed = params["seed"].int64_param if "seed" in params else None
            steps, candidates = params["steps"].int64_param, params["candidates"].int64_param
            _call_model(model_dir, request.model_name, rows, steps, candidates, seed)
        actions = np.ascontiguousarray(rows[:, :act_dim])
        reply = oip.ModelInferResponse(model_name=request.model_name, model_version="1", id=request.id)
        for key in ("steps", "candidates", "nfe"):
            reply.parameters[key].int64_param = 1
        reply.outputs.add(name="action", datatype="FP32", shape=list(actions.shape))
        reply.outputs.add(name="q_value", datatype="FP32", shape=[len(rows)])
        reply.raw_output_contents.extend([actions.tobytes(), np.zeros(len(rows), "<f4").tobytes()])
        return reply

    return infer


async def _grpc_echo(port: int, act_dim: int, model_dir: str) -> None:
    import grpc

    from protocol import SERVICE_NAME, oip

    infer = grpc_echo_infer(act_dim, model_dir)

    async def live(_request, _context):
        return oip.ServerLiveResponse(live=True)

    handlers = {
        name: grpc.unary_unary_rpc_method_handler(
            fn,
            request_deserializer=oip.METHODS[name][0].FromString,
            response_serializer=oip.METHODS[name][1].SerializeToString,
        )
        for name, fn in (("ModelInfer", infer), ("ServerLive", live))
    }
    server = grpc.aio.server()
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))
    server.add_insecure_port(f"127.0.0.1:{port}")
    await server.start()
    await server.wait_for_termination()


# ---- running servers and clients


# --pin: the CPUs of the server processes (the client keeps the others), or None.
SERVER_CPUS: set[int] | None = None


def _popen(cmd: list[str], env: dict[str, str] | None = None) -> subprocess.Popen:
    """A helper server process, quiet, on ``SERVER_CPUS`` when pinned."""
    cpus = SERVER_CPUS
    pin = (lambda: os.sched_setaffinity(0, cpus)) if cpus else None
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=pin)


def pin_servers() -> str:
    """Servers on the last CPU, this client on the others (as if on another machine: on
    one core, client and server evict each other's caches). Returns what was done."""
    global SERVER_CPUS
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if len(cpus) < 2:
        return "--pin needs 2 CPUs or more and Linux: not pinned"
    SERVER_CPUS = {cpus[-1]}
    os.sched_setaffinity(0, set(cpus[:-1]))
    return f"servers on CPU {cpus[-1]}, client on CPU {','.join(map(str, cpus[:-1]))}"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """A uvicorn process on 127.0.0.1 for the duration of a ``with`` block; with ``grpc``,
    the service's gRPC port is on too (``self.target``)."""

    def __init__(self, app: str, env: dict[str, str], grpc: bool = False):
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.target = None
        if grpc:
            grpc_port = _free_port()
            self.target, env = f"127.0.0.1:{grpc_port}", env | {"TRFP_GRPC_PORT": str(grpc_port)}
        cmd = [sys.executable, "-m", "uvicorn", app, "--host", "127.0.0.1", "--port", str(self.port), "--no-access-log"]
        cmd += ["--log-level", "warning"]
        self.proc = _popen(cmd, os.environ | env)

    def __enter__(self) -> Server:
        import httpx

        deadline = time.time() + 60
        while time.time() < deadline:
            try:
                httpx.get(self.url + "/docs", timeout=1)
                return self
            except httpx.TransportError:
                time.sleep(0.2)
        self.proc.kill()
        raise RuntimeError(f"server did not start: {self.url}")

    def __exit__(self, *_exc) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=20)


class GrpcEcho:
    """The bare ``grpc.aio`` echo servicer in a process of its own (``self.target``)."""

    def __init__(self, act_dim: int, model_dir: Path = SHIPPED_MODELS):
        self.target = f"127.0.0.1:{_free_port()}"
        cmd = [sys.executable, "-m", "tools.serve_bench", "--grpc-echo", self.target.split(":")[1]]
        cmd += ["--echo-act-dim", str(act_dim), "--model-dir", str(model_dir)]
        self.proc = _popen(cmd)

    def __enter__(self) -> GrpcEcho:
        import grpc

        with grpc.insecure_channel(self.target) as channel:
            grpc.channel_ready_future(channel).result(timeout=60)
        return self

    def __exit__(self, *_exc) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=20)


def infer_bytes(body: dict, pause_us: int = 0, call_model: bool = False) -> bytes:
    """The ModelInferRequest of an ``/act`` body, serialized once (raw float32 input; the
    seed too when the body has one; ``pause_us`` and ``call_model`` for the echo)."""
    from protocol import oip

    rows = np.asarray(body.get("observations") or [body["observation"]], "<f4")
    request = oip.ModelInferRequest(model_name=body["model"], raw_input_contents=[rows.tobytes()])
    request.inputs.add(name="observation", datatype="FP32", shape=list(rows.shape))
    for key in ("steps", "candidates", "seed"):
        if body.get(key) is not None:
            request.parameters[key].int64_param = body[key]
    if pause_us:
        request.parameters["pause_us"].int64_param = pause_us
    if call_model:
        request.parameters["call_model"].bool_param = True
    return request.SerializeToString()


def encode(body: dict, raw: bool) -> tuple[str, dict, bytes, dict]:
    """Path, query, body bytes and headers of one request: JSON on ``/act``, or float32
    on ``/act/raw`` (options in the query)."""
    if not raw:
        return "/act", {}, json.dumps(body).encode(), {"content-type": "application/json"}
    rows = np.asarray(body.get("observations") or [body["observation"]], np.float32)
    params = {k: v for k, v in body.items() if k not in ("observation", "observations")}
    return "/act/raw", params, rows.astype("<f4").tobytes(), {"content-type": "application/octet-stream"}


def sequential(url: str, body: dict, requests: int, raw: bool = False) -> dict:
    """Concurrency 1: one keep-alive connection, one request after another."""
    import httpx

    with httpx.Client(base_url=url, timeout=30) as client:
        return interleaved({"only": http_sender(client, body, raw)}, requests, rounds=1)["only"]


def interleaved(senders: dict[str, Callable[[], object]], requests: int, rounds: int = 10) -> dict[str, dict]:
    """Concurrency 1 against each server in turn: ``rounds`` blocks of ``requests / rounds``
    requests, alternating, so a machine that speeds up or slows down during the run moves
    every server's figures alike (this shared VM drifts by ~30% over minutes)."""
    for send in senders.values():
        for _ in range(20):  # warm up
            send()
    latencies: dict[str, list[float]] = {name: [] for name in senders}
    walls = dict.fromkeys(senders, 0.0)
    for _ in range(rounds):
        for name, send in senders.items():
            block = time.perf_counter()
            for _ in range(max(1, requests // rounds)):
                started = time.perf_counter()
                send()
                latencies[name].append(time.perf_counter() - started)
            walls[name] += time.perf_counter() - block
    return {name: _summary(latencies[name], walls[name]) for name in senders}


def http_sender(
    client, body: dict, raw: bool = False, pause_us: int = 0, call_model: bool = False
) -> Callable[[], object]:
    """One ``/act`` (or ``/act/raw``) request over a keep-alive ``httpx.Client``
    (``pause_us``, ``call_model``: the echo's query parameters)."""
    path, params, payload, headers = encode(body, raw)
    if pause_us:
        params = params | {"pause_us": pause_us}
    if call_model:
        params = params | {"call_model": "true"}
    return lambda: client.post(path, content=payload, headers=headers, params=params).raise_for_status()


def grpc_sender(channel, body: dict, pause_us: int = 0, call_model: bool = False) -> Callable[[], object]:
    """One ModelInfer over a channel, from pre-serialized bytes (the client's own encoding
    is the same for every server, so it is left out)."""
    from protocol import method_path

    infer, payload = channel.unary_unary(method_path("ModelInfer")), infer_bytes(body, pause_us, call_model)
    return lambda: infer(payload, timeout=30)


async def _concurrent(url: str, body: dict, clients: int, seconds: float, raw: bool) -> dict:
    import httpx

    path, params, payload, headers = encode(body, raw)
    latencies: list[float] = []
    errors = 0
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=url, timeout=30, limits=limits, params=params) as client:
        stop = time.perf_counter() + seconds

        async def worker():
            nonlocal errors
            while time.perf_counter() < stop:
                t = time.perf_counter()
                try:
                    r = await client.post(path, content=payload, headers=headers)
                    errors += r.status_code != 200
                except httpx.HTTPError:
                    errors += 1
                latencies.append(time.perf_counter() - t)

        started = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(clients)))
        wall = time.perf_counter() - started
    return _summary(latencies, wall) | {"errors": errors}


def concurrent(url: str, body: dict, clients: int, seconds: float, raw: bool = False) -> dict:
    """``clients`` keep-alive connections sending as fast as answers come, for ``seconds``."""
    return asyncio.run(_concurrent(url, body, clients, seconds, raw))


def _summary(latencies: list[float], wall: float) -> dict:
    ms = np.array(latencies) * 1e3
    return {
        "requests": int(ms.size),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "requests_per_s": ms.size / wall,
    }


def in_process_sender(model_dir: Path, model: str, body: dict) -> Callable[[], object]:
    """The request's ``OnnxPolicy.act`` call made in process, its noise drawn as the service
    draws it (seeded when the body has a seed), with the service's default thread settings."""
    policy = default_policy(str(model_dir), model)
    rows = body.get("observations") or [body["observation"]]
    obs = np.asarray(rows, np.float32)
    return lambda: policy.act(obs, body["steps"], body["candidates"], seed=body.get("seed"))


def ort_compute_ms(model_dir: Path, model: str, body: dict, repeats: int = 200) -> float:
    """ONNX Runtime's own time per call for the same request, in process."""
    call = in_process_sender(model_dir, model, body)
    for _ in range(10):
        call()
    started = time.perf_counter()
    for _ in range(repeats):
        call()
    return (time.perf_counter() - started) / repeats * 1e3


P50 = Callable[[], Awaitable[float]]  # one p50 measurement of a server, microseconds


async def compute_split(policy, obs: np.ndarray, body: dict, service_p50: P50, echo_p50: P50) -> dict:
    """Interleaved over 5 rounds: the service's p50 (``service_p50()``), the p50 of the ONNX
    Runtime call inside those requests, the service's p50 with that call replaced by its
    answer, and the echo's (``echo_p50()``); each the median of its rounds, microseconds."""
    answer, computing = policy.act(obs, body["steps"], body["candidates"]), policy.act_with_noise
    calls: list[float] = []

    def timed(*args, **kwargs):
        started = time.perf_counter()
        result = computing(*args, **kwargs)
        calls.append(time.perf_counter() - started)
        return result

    figures: dict[str, list[float]] = {"service": [], "service_no_compute": [], "echo": [], "compute": []}
    try:
        for _ in range(5):
            calls.clear()
            policy.act_with_noise = timed
            figures["service"].append(await service_p50())
            figures["compute"].append(float(np.percentile(calls, 50) * 1e6))
            policy.act_with_noise = lambda *_args, **_kw: answer
            figures["service_no_compute"].append(await service_p50())
            policy.act_with_noise = computing
            figures["echo"].append(await echo_p50())
    finally:
        policy.act_with_noise = computing
    return {name: float(np.median(values)) for name, values in figures.items()}


def app_path_us(model_dir: Path, model: str, body: dict, requests: int) -> dict:
    """The ASGI apps called in process (no sockets, no uvicorn): p50 microseconds per /act
    of the service, of the service with its ONNX Runtime call replaced by that call's
    answer, and of the echo, interleaved over 5 rounds; ``compute`` is the p50 of the ONNX
    Runtime call itself inside the service's requests. The second minus the third is the
    serving layer's own cost (middleware, routing, checks, metrics, JSON) over a bare app;
    the first minus ``compute`` is the same layer with the compute between its requests
    (each evicts the other from the caches)."""
    from service.app import create_app, load_settings

    quiet = logging.StreamHandler(sys.stderr)  # the service logs to stdout; --json owns it here
    quiet.setLevel(logging.WARNING)
    logging.getLogger("trfp").addHandler(quiet)

    raw = json.dumps(body).encode()
    headers = [(b"host", b"bench"), (b"content-type", b"application/json"), (b"content-length", str(len(raw)).encode())]
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST", "scheme": "http",
             "path": "/act", "raw_path": b"/act", "query_string": b"", "root_path": "", "headers": headers,
             "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 2)}  # fmt: skip

    async def call(app) -> None:
        statuses = []

        async def receive():
            return {"type": "http.request", "body": raw, "more_body": False}

        async def send(message):
            if message["type"] == "http.response.start":
                statuses.append(message["status"])

        await app(dict(scope), receive, send)
        if statuses != [200]:
            raise RuntimeError(f"in-process /act answered {statuses}")

    async def p50(app) -> float:
        for _ in range(max(50, requests // 10)):
            await call(app)
        times = []
        for _ in range(requests):
            started = time.perf_counter()
            await call(app)
            times.append(time.perf_counter() - started)
        return float(np.percentile(times, 50) * 1e6)

    async def run() -> dict:
        service = create_app(
            load_settings().model_copy(
                update={"model_dir": model_dir, "access_log": False, "api_key": None, "grpc_port": None}
            )
        )
        async with service.router.lifespan_context(service):
            policy = service.state.core.registry.models[model]
            obs = np.asarray([body["observation"]], np.float32)
            return await compute_split(policy, obs, body, lambda: p50(service), lambda: p50(echo_app))

    return asyncio.run(run())


def grpc_path_us(model_dir: Path, model: str, body: dict, requests: int) -> dict:
    """The gRPC handlers called in process (no sockets, no ``grpc.aio``): p50 microseconds
    per ModelInfer of the service's handler (request bytes decoded, the metrics wrapper, the
    reply encoded), of the same with its ONNX Runtime call replaced by that call's answer,
    and of the bare echo's handler, interleaved over 5 rounds; ``compute`` is the p50 of the
    ONNX Runtime call inside the service's calls. The second minus the third is the gRPC
    adapter's and the core's own cost over a bare servicer."""
    from protocol import method_path, oip
    from service.app import create_app, load_settings
    from service.grpc_server import service_handler

    class Details:
        method, invocation_metadata = method_path("ModelInfer"), ()

    class Context:
        """The part of ``grpc.aio.ServicerContext`` the handlers use."""

        def set_trailing_metadata(self, _metadata) -> None:
            pass

        def invocation_metadata(self) -> tuple:
            return ()

        def cancelled(self) -> bool:
            return False

        async def abort(self, code, details: str) -> None:
            raise RuntimeError(f"in-process ModelInfer answered {code}: {details}")

    payload, context = infer_bytes(body), Context()

    async def p50(handler, decode, encode) -> float:
        async def call() -> None:
            encode(await handler(decode(payload), context))

        for _ in range(max(50, requests // 10)):
            await call()
        times = []
        for _ in range(requests):
            started = time.perf_counter()
            await call()
            times.append(time.perf_counter() - started)
        return float(np.percentile(times, 50) * 1e6)

    async def run() -> dict:
        settings = load_settings().model_copy(
            update={"model_dir": model_dir, "access_log": False, "api_key": None, "grpc_port": None}
        )
        service = create_app(settings)
        async with service.router.lifespan_context(service):
            core = service.state.core
            handler = service_handler(core).service(Details())
            infer = handler.unary_unary, handler.request_deserializer, handler.response_serializer
            echo = grpc_echo_infer(core.registry.models[model].card.act_dim)
            echo_infer = echo, oip.ModelInferRequest.FromString, oip.ModelInferResponse.SerializeToString
            policy = core.registry.models[model]
            obs = np.asarray([body["observation"]], np.float32)
            return await compute_split(policy, obs, body, lambda: p50(*infer), lambda: p50(*echo_infer))

    return asyncio.run(run())


# CPU flags that decide how fast ONNX Runtime and the interpreter run here.
CPU_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16")


def cpu_info() -> dict:
    """The CPU the bench ran on: model name, logical CPUs this process may use, the flags of
    ``CPU_FLAGS`` it has (from /proc/cpuinfo; the platform's name elsewhere)."""
    import platform

    model, flags = None, set()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = (part.strip() for part in line.partition(":"))
            if key == "model name" and model is None:
                model = value
            elif key == "flags" and not flags:
                flags = set(value.split())
    model = model or platform.processor() or platform.machine()
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"model": model, "cpus": cpus, "flags": [f for f in CPU_FLAGS if f in flags]}


# The serving-overhead goals: (name, figure, bound, direction, unit).
OVERHEAD_GOALS = (
    ("HTTP /act K=1 N=4 p50 beyond the FastAPI echo and in-process call", "http_overhead_us", 100, "<=", "us"),
    ("gRPC ModelInfer K=1 N=4 p50 beyond the grpc.aio echo and in-process call", "grpc_overhead_us", 100, "<=", "us"),
    ("/act/raw seeded 256x4 K=1 obs/s / in-process seeded call", "raw_seeded_batch_ratio", 0.8, ">=", "x"),
    ("gRPC raw seeded 256x4 K=1 obs/s / in-process seeded call", "grpc_seeded_batch_ratio", 0.8, ">=", "x"),
    ("/act/raw 256x4 K=1 obs/s / in-process call", "raw_batch_ratio", 0.8, ">=", "x"),
    ("gRPC raw 256x4 K=1 obs/s / in-process call", "grpc_batch_ratio", 0.8, ">=", "x"),
)
# The batch cases: (figure prefix, label, seeded).
BATCH_CASES = (("raw", "/act/raw", False), ("raw_seeded", "/act/raw", True), ("grpc", "gRPC raw", False),
               ("grpc_seeded", "gRPC raw", True))  # fmt: skip


def p50_us(call: Callable[[], object], repeats: int) -> float:
    """The p50 of ``repeats`` calls, in microseconds (after 10 unmeasured)."""
    for _ in range(10):
        call()
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        call()
        times.append(time.perf_counter() - started)
    return float(np.percentile(times, 50) * 1e6)


def overhead(model_dir: Path, model: str, card, requests: int, env: dict[str, str]) -> dict:
    """The serving overhead against the compute, all from this one run: the service's p50
    beyond a bare echo and the in-process call on each transport (K=1 N=4, one client), and
    its observations/s on seeded and unseeded 256 x 4 batches against the same
    ``OnnxPolicy.act`` call made in process, noise included."""
    import grpc
    import httpx

    rng = np.random.default_rng(0)
    one = {"model": model, "observation": rng.standard_normal(card.obs_dim).round(4).tolist(), "steps": 1}
    one["candidates"] = 4
    batch = one | {"observations": rng.standard_normal((256, card.obs_dim)).round(4).tolist()}
    del batch["observation"]
    seeded = batch | {"seed": 0}
    in_process = in_process_sender(model_dir, model, one)
    # The echoes' pause: the in-process call's p50, measured before the servers start.
    pause_us = max(1, round(p50_us(in_process, 200)))
    out: dict = {"model": model, "requests": requests, "cpu": cpu_info(), "pause_us": pause_us}
    with contextlib.ExitStack() as stack:
        service = stack.enter_context(Server("service.app:app", env, grpc=True))
        echo = stack.enter_context(Server("tools.serve_bench:echo_app", env))
        grpc_echo = stack.enter_context(GrpcEcho(card.act_dim, model_dir))
        to_service = stack.enter_context(httpx.Client(base_url=service.url, timeout=30))
        to_echo = stack.enter_context(httpx.Client(base_url=echo.url, timeout=30))
        channel = stack.enter_context(grpc.insecure_channel(service.target))
        echo_channel = stack.enter_context(grpc.insecure_channel(grpc_echo.target))
        senders = {
            "http": http_sender(to_service, one),
            "http_echo": http_sender(to_echo, one),
            "http_echo_paused": http_sender(to_echo, one, pause_us=pause_us),
            "http_echo_model": http_sender(to_echo, one, call_model=True),
            "grpc": grpc_sender(channel, one),
            "grpc_echo": grpc_sender(echo_channel, one),
            "grpc_echo_paused": grpc_sender(echo_channel, one, pause_us=pause_us),
            "grpc_echo_model": grpc_sender(echo_channel, one, call_model=True),
            "in_process": in_process,
        }
        out.update(interleaved(senders, requests))
        # The in-process calls go in the same alternating blocks as the served ones: measured
        # after them, the VM's drift moved the batch ratios by 0.1 from run to run.
        batched = {
            "raw_batch": http_sender(to_service, batch, raw=True),
            "raw_seeded_batch": http_sender(to_service, seeded, raw=True),
            "grpc_batch": grpc_sender(channel, batch),
            "grpc_seeded_batch": grpc_sender(channel, seeded),
            "in_process_batch": in_process_sender(model_dir, model, batch),
            "in_process_seeded_batch": in_process_sender(model_dir, model, seeded),
        }
        out.update(interleaved(batched, max(40, requests // 5), rounds=10))
    out["app_path_us"] = app_path_us(model_dir, model, one, requests)
    out["grpc_path_us"] = grpc_path_us(model_dir, model, one, requests)
    compute_ms = out["in_process"]["p50_ms"]
    for transport in ("http", "grpc"):
        echo_ms = out[f"{transport}_echo"]["p50_ms"]
        out[f"{transport}_overhead_us"] = (out[transport]["p50_ms"] - echo_ms - compute_ms) * 1e3
        out[f"{transport}_pause_cost_us"] = (out[f"{transport}_echo_paused"]["p50_ms"] - echo_ms) * 1e3 - pause_us
        # The model call inside a bare server, against the same call in a hot loop here.
        model_echo_ms = out[f"{transport}_echo_model"]["p50_ms"]
        out[f"{transport}_model_call_in_echo_us"] = (model_echo_ms - echo_ms) * 1e3
        out[f"{transport}_beyond_model_echo_us"] = (out[transport]["p50_ms"] - model_echo_ms) * 1e3
        out[f"{transport}_p50_ratio"] = out[transport]["p50_ms"] / echo_ms
    out["grpc_vs_http_p50"] = out["grpc"]["p50_ms"] / out["http"]["p50_ms"]
    for seed in ("", "seeded_"):
        in_process_case = out[f"in_process_{seed}batch"]
        out[f"in_process_{seed}obs_per_s"] = in_process_case["requests_per_s"] * 256
        for transport in ("raw", "grpc"):
            case = out[f"{transport}_{seed}batch"]
            out[f"{transport}_{seed}batch_ratio"] = case["requests_per_s"] / in_process_case["requests_per_s"]
            out[f"{transport}_{seed}batch_overhead_us"] = (case["p50_ms"] - in_process_case["p50_ms"]) * 1e3
    out["goals"] = {key: {"value": out[key], "bound": bound, "met": goal_met(out[key], bound, direction)}
                    for _label, key, bound, direction, _unit in OVERHEAD_GOALS}  # fmt: skip
    return out


def goal_met(value: float, bound: float, direction: str) -> bool:
    """Whether ``value`` is on the right side of ``bound``."""
    return value <= bound if direction == "<=" else value >= bound


def print_overhead(out: dict) -> None:
    """The overhead figures and each goal, met or not."""
    cpu = out["cpu"]
    print(f"serving overhead, model {out['model']}, one client, {out['requests']} requests per case")
    flags = " ".join(cpu["flags"]) or "none of " + " ".join(CPU_FLAGS)
    print(f"CPU: {cpu['model']}, {cpu['cpus']} CPUs, flags {flags}")
    pause = f"+ pause {out['pause_us']} us"
    cases = (("http", "HTTP /act"), ("http_echo", "FastAPI echo"), ("http_echo_paused", f"FastAPI echo {pause}"),
             ("grpc", "gRPC ModelInfer"), ("grpc_echo", "grpc.aio echo"),
             ("grpc_echo_paused", f"grpc.aio echo {pause}"), ("http_echo_model", "FastAPI echo + model call"),
             ("grpc_echo_model", "grpc.aio echo + model call"), ("in_process", "in-process policy.act"))  # fmt: skip
    for key, label in cases:
        print(f"  K=1 N=4  {label:28} p50 {out[key]['p50_ms']:.3f} ms  p99 {out[key]['p99_ms']:.3f} ms")
    print(
        f"  K=1 N=4  p50 beyond the echo and the in-process call: HTTP {out['http_overhead_us']:.0f} us, "
        f"gRPC {out['grpc_overhead_us']:.0f} us"
    )
    print(
        f"  K=1 N=4  a pause of the call's p50 costs the echoes beyond itself: "
        f"HTTP {out['http_pause_cost_us']:.0f} us, gRPC {out['grpc_pause_cost_us']:.0f} us"
    )
    print(
        f"  K=1 N=4  the model call inside the echoes: HTTP {out['http_model_call_in_echo_us']:.0f} us, "
        f"gRPC {out['grpc_model_call_in_echo_us']:.0f} us "
        f"(in a loop in process: {out['in_process']['p50_ms'] * 1e3:.0f} us)"
    )
    print(
        f"  K=1 N=4  p50 beyond the echo that makes the model call: HTTP {out['http_beyond_model_echo_us']:.0f} us, "
        f"gRPC {out['grpc_beyond_model_echo_us']:.0f} us"
    )
    print(
        f"  K=1 N=4  p50 / echo p50: HTTP {out['http_p50_ratio']:.2f}x, gRPC {out['grpc_p50_ratio']:.2f}x; "
        f"gRPC / HTTP {out['grpc_vs_http_p50']:.2f}x"
    )
    for key, label in (("app_path_us", "ASGI apps"), ("grpc_path_us", "gRPC handlers")):
        app = out[key]
        print(
            f"  K=1 N=4  {label} in process (p50): service {app['service']:.0f} us, service with its ONNX call "
            f"replaced by the answer {app['service_no_compute']:.0f} us, echo {app['echo']:.0f} us "
            f"(serving layer over the echo: {app['service_no_compute'] - app['echo']:.0f} us)"
        )
        print(
            f"  K=1 N=4  inside the service's {label.split()[0]} requests: ONNX call {app['compute']:.0f} us, the rest "
            f"{app['service'] - app['compute']:.0f} us (alone: {app['service_no_compute']:.0f} us)"
        )
    for prefix, label, seeded in BATCH_CASES:
        case = out[f"{prefix}_batch"]
        print(
            f"  256x4    {label:10} {'seed=0' if seeded else 'no seed':8} {case['requests_per_s'] * 256:9.0f} obs/s  "
            f"p50 {case['p50_ms']:.2f} ms, {out[f'{prefix}_batch_overhead_us']:.0f} us beyond the in-process call"
        )
    for seed, label in (("", "no seed"), ("seeded_", "seed=0")):
        case = out[f"in_process_{seed}batch"]
        print(f"  256x4    {'in-process':10} {label:8} {out[f'in_process_{seed}obs_per_s']:9.0f} obs/s  "
              f"p50 {case['p50_ms']:.2f} ms (policy.act, noise included)")  # fmt: skip
    for label, key, bound, direction, unit in OVERHEAD_GOALS:
        value, met = out[key], out["goals"][key]["met"]
        figure = f"{value:.0f} us" if unit == "us" else f"{value:.2f}x"
        figure += f" (goal {direction} {bound}{' us' if unit == 'us' else 'x'})"
        print(f"  {label}: {figure} {'met' if met else 'NOT met'}")


def main(argv: list[str] | None = None) -> int:
    """Run every case against both servers and print the comparison."""
    p = argparse.ArgumentParser(prog="python -m tools.serve_bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--model-dir", type=Path, default=SHIPPED_MODELS)
    p.add_argument("--model", default=None, help="model to drive (default: Walker2d-v5 if shipped, else the largest)")
    p.add_argument("--requests", type=int, default=400, help="requests per case at concurrency 1")
    p.add_argument("--seconds", type=float, default=5.0, help="duration of each concurrency-16 case")
    p.add_argument(
        "--load", type=float, default=0.0, metavar="SECONDS", help="only a load test of --clients for SECONDS"
    )
    p.add_argument("--clients", type=int, default=32, help="concurrent clients of the load test")
    p.add_argument(
        "--overhead", action="store_true", help="only the serving-overhead goals (HTTP and gRPC against echoes)"
    )
    p.add_argument("--pin", action="store_true", help="servers on the last CPU, the client on the others")
    p.add_argument("--json", action="store_true")
    p.add_argument("--grpc-echo", type=int, default=None, metavar="PORT", help=argparse.SUPPRESS)
    p.add_argument("--echo-act-dim", type=int, default=6, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.grpc_echo is not None:  # the helper process of GrpcEcho
        asyncio.run(_grpc_echo(args.grpc_echo, args.echo_act_dim, str(args.model_dir)))
        return 0

    from model_format import ModelFolderError, read_card

    if args.pin:
        print(pin_servers(), file=sys.stderr)

    if not args.model_dir.is_dir():
        print(f"error: --model-dir {args.model_dir} is not a folder of model folders", file=sys.stderr)
        return 2
    try:
        cards = {d.name: read_card(d) for d in sorted(args.model_dir.iterdir()) if (d / "model.json").exists()}
    except ModelFolderError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not cards or (args.model is not None and args.model not in cards):
        found = f"no model {args.model!r}; it has {', '.join(cards)}" if cards else "no folder holding a model.json"
        print(f"error: --model-dir {args.model_dir} has {found}", file=sys.stderr)
        return 2
    model = args.model or ("Walker2d-v5" if "Walker2d-v5" in cards else max(cards, key=lambda n: cards[n].obs_dim))
    card = cards[model]
    rng = np.random.default_rng(0)
    obs = rng.standard_normal(card.obs_dim).round(4).tolist()
    batch = rng.standard_normal((256, card.obs_dim)).round(4).tolist()
    # name: (body, raw). Raw cases send float32 to /act/raw; the echo always parses JSON.
    cases = {
        "act K=1 N=4": ({"model": model, "observation": obs, "steps": 1, "candidates": 4}, False),
        "act K=1 N=4 raw": ({"model": model, "observation": obs, "steps": 1, "candidates": 4}, True),
        "act K=4 N=4": ({"model": model, "observation": obs, "steps": 4, "candidates": 4}, False),
        "8 obs K=4 N=4": ({"model": model, "observations": batch[:8], "steps": 4, "candidates": 4}, False),
        "batch 256 K=1 N=4": ({"model": model, "observations": batch, "steps": 1, "candidates": 4}, False),
        "batch 256 K=1 N=4 raw": ({"model": model, "observations": batch, "steps": 1, "candidates": 4}, True),
    }
    env = {"TRFP_MODEL_DIR": str(args.model_dir), "TRFP_ACCESS_LOG": "false", "TRFP_ECHO_ACT_DIM": str(card.act_dim)}
    if args.overhead:
        result = overhead(args.model_dir, model, card, args.requests, env)
        print(json.dumps(result)) if args.json else print_overhead(result)
        return 0
    if args.load > 0:
        with Server("service.app:app", env) as service:
            result = concurrent(service.url, cases["act K=1 N=4"][0], args.clients, args.load)
        result |= {"model": model, "clients": args.clients, "seconds": args.load}
        if args.json:
            print(json.dumps(result))
        else:
            print(
                f"load: {args.clients} clients for {args.load:.0f} s on /act (K=1, N=4, {model}): "
                f"{result['requests']} requests, {result['errors']} errors, p50 {result['p50_ms']:.2f} ms, "
                f"p99 {result['p99_ms']:.2f} ms, {result['requests_per_s']:.0f} req/s"
            )
        return 1 if result["errors"] else 0
    results: dict = {"model": model, "obs_dim": card.obs_dim, "cases": {}}
    with (
        Server("service.app:app", env) as service,
        Server("service.app:app", env | {"TRFP_BATCHING": "false"}) as unbatched,
        Server("tools.serve_bench:echo_app", env) as bare,
    ):
        for name, (body, raw) in cases.items():
            rows = len(body.get("observations") or [1])
            case = {"ort_compute_ms": ort_compute_ms(args.model_dir, model, body), "raw": raw}
            for label, server in (("service", service), ("no batching", unbatched), ("echo", bare)):
                encoded = raw and label != "echo"
                case[label] = {
                    "c1": sequential(server.url, body, args.requests, encoded),
                    "c16": concurrent(server.url, body, 16, args.seconds, encoded),
                }
            case["p50_ratio_c1"] = case["service"]["c1"]["p50_ms"] / case["echo"]["c1"]["p50_ms"]
            case["throughput_ratio_c16"] = (
                case["service"]["c16"]["requests_per_s"] / case["echo"]["c16"]["requests_per_s"]
            )
            case["batching_gain_c16"] = (
                case["service"]["c16"]["requests_per_s"] / case["no batching"]["c16"]["requests_per_s"]
            )
            case["actions_per_s_c1"] = case["service"]["c1"]["requests_per_s"] * rows
            case["echo_observations_per_s_c1"] = case["echo"]["c1"]["requests_per_s"] * rows
            case["actions_ratio_c1"] = case["actions_per_s_c1"] / case["echo_observations_per_s_c1"]
            results["cases"][name] = case
    if args.json:
        print(json.dumps(results))
        return 0
    print(f"model {model} (obs_dim {card.obs_dim}), service vs bare FastAPI echo on 127.0.0.1")
    head = f"{'case':24}{'':12}{'p50 ms':>9}{'p99 ms':>9}{'req/s':>9}{'c16 p50':>9}{'c16 req/s':>11}{'errors':>8}"
    print(head)
    for name, case in results["cases"].items():
        for label in ("service", "no batching", "echo"):
            c1, c16 = case[label]["c1"], case[label]["c16"]
            print(
                f"{name:24}{label:12}{c1['p50_ms']:9.2f}{c1['p99_ms']:9.2f}{c1['requests_per_s']:9.0f}"
                f"{c16['p50_ms']:9.2f}{c16['requests_per_s']:11.0f}{c16['errors']:8d}"
            )
        print(
            f"{'':24}service/echo: p50 c1 {case['p50_ratio_c1']:.2f}x, actions/s c1 {case['actions_ratio_c1']:.2f}x, "
            f"throughput c16 {case['throughput_ratio_c16']:.2f}x; batching c16 {case['batching_gain_c16']:.2f}x; "
            f"ORT compute {case['ort_compute_ms']:.3f} ms/call"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
