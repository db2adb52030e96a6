"""Shared fixtures: a tiny real training run and its exported model folder."""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

REPO = Path(__file__).resolve().parent.parent
PYTHON = sys.executable

# A tiny but real run: small networks, a few hundred updates.
TINY = [
    "--env", "MultiGoal-v0", "--steps", "400", "--learning-starts", "200", "--eval-every", "200",
    "--eval-episodes", "2", "--hidden-sizes", "32", "32", "--batch-size", "32", "--checkpoint-every", "200",
]  # fmt: skip


def default_float_mode() -> None:
    """Clear flush-to-zero on this thread (glibc's ``fesetenv(FE_DFL_ENV)``).

    ONNX Runtime sessions made with ``session.set_denormal_as_zero`` (the service's) set
    FTZ/DAZ on the thread that creates them, and Hypothesis refuses to generate floats
    on a thread where subnormals cannot be represented.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("m")
    if name:
        ctypes.CDLL(name).fesetenv(ctypes.c_void_p(-1))  # FE_DFL_ENV is (const fenv_t *) -1


def run_module(module: str, *args: str, timeout: float = 300, check: bool = False) -> subprocess.CompletedProcess:
    """Run ``python -m module args`` from the repository root, as a user would."""
    proc = subprocess.run([PYTHON, "-m", module, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{module} {args} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


def call_main(main, *args: str) -> tuple[int, str]:
    """Call a command's ``main(argv)`` in this process: (exit code, stderr).

    For refusals, which happen before any work: the same code path as the command line
    without a fresh interpreter's imports. An exception escapes and fails the test, as a
    traceback on the command line would.
    """
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(list(args))
        except SystemExit as exc:  # argparse's own refusals
            code = exc.code
    return code, err.getvalue()


def start_module(module: str, *args: str) -> subprocess.Popen:
    """Start ``python -m module args`` from the repository root (stderr piped, as text),
    for a command that runs beside the test's others."""
    return subprocess.Popen(
        [PYTHON, "-m", module, *args], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory) -> Path:
    """A finished tiny MultiGoal-v0 run folder, trained by the real command line."""
    out = tmp_path_factory.mktemp("runs") / "tiny"
    run_module("training.train", *TINY, "--seed", "0", "--out", str(out), check=True)
    return out


@pytest.fixture(scope="session")
def separate_run(tmp_path_factory) -> tuple[Path, Path]:
    """A finished tiny run with a separate prefix network, and its exported model folder."""
    out = tmp_path_factory.mktemp("runs") / "separate"
    run_module("training.train", *TINY, "--seed", "0", "--prefix-network", "separate", "--out", str(out), check=True)
    model = tmp_path_factory.mktemp("models") / "MultiGoal-v0"
    run_module("training.export", str(out), "--out", str(model), check=True)
    return out, model


@pytest.fixture(scope="session")
def tiny_model(tiny_run, tmp_path_factory) -> Path:
    """The tiny run exported by the real export command, in a models dir of its own."""
    models = tmp_path_factory.mktemp("models")
    out = models / "MultiGoal-v0"
    run_module("training.export", str(tiny_run), "--out", str(out), check=True)
    return out


# The service and client tests serve the shipped MultiGoal-v0 model: no training run and
# no torch needed, so the serving install can run them.
SERVED_MODEL = REPO / "models" / "MultiGoal-v0"


@pytest.fixture
def shipped_model() -> Path:
    """The shipped MultiGoal-v0 folder (read only)."""
    return SERVED_MODEL


@pytest.fixture
def model_dir(tmp_path) -> Path:
    """A fresh models dir holding a copy of the shipped MultiGoal-v0 (tests may damage it)."""
    target = tmp_path / "models"
    target.mkdir()
    shutil.copytree(SERVED_MODEL, target / SERVED_MODEL.name)
    return target


@pytest.fixture
def client(model_dir, monkeypatch):
    """The service app (lifespan on) over ``model_dir``, through TestClient."""
    from fastapi.testclient import TestClient

    from service.app import create_app

    monkeypatch.setenv("TRFP_MODEL_DIR", str(model_dir))
    monkeypatch.setenv("TRFP_MAX_BATCH", "64")
    with TestClient(create_app()) as c:
        yield c


def post(client, **body):
    """``POST /act`` with a JSON body."""
    return client.post("/act", json=body)


@pytest.fixture(scope="module")
def grpc_server(tmp_path_factory):
    """(HTTP URL, gRPC target) of a server of the shipped MultiGoal-v0 with gRPC on."""
    models = tmp_path_factory.mktemp("served_grpc")
    shutil.copytree(SERVED_MODEL, models / SERVED_MODEL.name)
    port = free_port()
    with serve(models, TRFP_GRPC_PORT=str(port)) as url:
        yield url, f"127.0.0.1:{port}"


def grpc_call(target: str, method: str, request, metadata=None, timeout: float = 30):
    """One RPC with the protocol's messages, on a channel of its own (no client library in between)."""
    import grpc

    from protocol import method_path, oip

    request_type, response_type = oip.METHODS[method]
    with grpc.insecure_channel(target) as channel:
        stub = channel.unary_unary(
            method_path(method),
            request_serializer=request_type.SerializeToString,
            response_deserializer=response_type.FromString,
        )
        return stub(request, metadata=metadata, timeout=timeout)


@pytest.fixture
def live_server(model_dir):
    """A real uvicorn process over ``model_dir``; yields its URL."""
    with serve(model_dir) as url:
        yield url


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def serve(model_dir: Path, http: str = "auto", **env: str) -> Iterator[str]:
    """A real ``uvicorn service.app:app`` on 127.0.0.1 serving ``model_dir``; yields its URL.

    ``http`` picks uvicorn's HTTP parser (``h11``, ``httptools``, or ``auto``).
    """
    with server_process(model_dir, http, **env) as (url, _proc):
        yield url


@contextlib.contextmanager
def server_process(
    model_dir: Path, http: str = "auto", log: Path | None = None, **env: str
) -> Iterator[tuple[str, subprocess.Popen]]:
    """``serve``, yielding the URL and the process (for tests that signal it); ``log``
    receives its output. Test servers stop at once on SIGTERM (``TRFP_DRAIN_DELAY_S`` 0)
    unless ``env`` says otherwise."""
    port = free_port()
    environ = os.environ | {"TRFP_MODEL_DIR": str(model_dir), "TRFP_DRAIN_DELAY_S": "0"} | env
    output = open(log, "wb") if log is not None else subprocess.DEVNULL  # closed below
    proc = subprocess.Popen(
        [PYTHON, "-m", "uvicorn", "service.app:app", "--host", "127.0.0.1", "--port", str(port), "--http", http],
        cwd=REPO,
        env=environ,
        stdout=output,
        stderr=subprocess.STDOUT if log is not None else subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 60
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.time() > deadline or proc.poll() is not None:
                raise AssertionError("the server did not become ready")
            time.sleep(0.2)
        yield url, proc
    finally:
        if proc.poll() is None:
            proc.terminate()
        proc.wait(timeout=30)
        if log is not None:
            output.close()
