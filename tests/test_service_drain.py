"""A replica that gets SIGTERM, as a real ``uvicorn service.app:app`` on 127.0.0.1: readiness
fails at once, every request it accepted gets its answer, and it exits within the drain
timeout (service/drain.py). Timing bounds are generous: the test machines are shared."""

from __future__ import annotations

import signal
import threading
import time

import grpc
import httpx
import numpy as np

from protocol import oip
from tests.conftest import free_port, grpc_call, server_process

# The heaviest request the default limits allow (TRFP_MAX_WORK actor evaluations): about
# 0.4 s on an idle core and 2 s on a busy 2-core machine, and heavy calls run one at a time
# (TRFP_HEAVY_CONCURRENCY), so 20 of them keep the replica busy past the drain delay on
# either (8-40 s of work, inside the 120 s request timeout).
HEAVY = {"observations": [[0.1, 0.2]] * 1024, "steps": 32, "candidates": 4, "deterministic": False}
CHEAP = {"observation": [0.1, 0.2], "steps": 1}


def heavy_infer_request():
    request = oip.ModelInferRequest(model_name="MultiGoal-v0")
    request.inputs.add(name="observation", datatype="FP32", shape=[1024, 2])
    request.raw_input_contents.append(np.full((1024, 2), 0.1, "<f4").tobytes())
    request.parameters["steps"].int64_param = 32
    request.parameters["candidates"].int64_param = 4
    request.parameters["deterministic"].bool_param = False
    return request


def in_flight(url: str, grpc_target: str | None, http_requests: int) -> tuple[list[threading.Thread], dict]:
    """Start heavy requests (HTTP, and one gRPC call when a target is given) in threads;
    ``done[i]`` gets (status, time answered)."""
    done: dict = {}

    def http(i: int) -> None:
        try:
            status = httpx.post(f"{url}/act", json=HEAVY, timeout=300).status_code
        except httpx.HTTPError as exc:
            status = type(exc).__name__
        done[i] = (status, time.monotonic())

    def rpc() -> None:
        try:
            reply = grpc_call(grpc_target, "ModelInfer", heavy_infer_request(), timeout=300)
            status = 200 if reply.outputs else "empty"
        except grpc.RpcError as exc:
            status = exc.code().name
        done["grpc"] = (status, time.monotonic())

    threads = [threading.Thread(target=http, args=(i,)) for i in range(http_requests)]
    if grpc_target is not None:
        threads.append(threading.Thread(target=rpc))
    for thread in threads:
        thread.start()
    time.sleep(1.0)  # every request connected and sent: accepted before the signal
    return threads, done


def test_sigterm_fails_readiness_answers_every_accepted_request_and_exits(model_dir, tmp_path):
    delay, timeout = 1.5, 120.0
    port = free_port()
    env = {
        "TRFP_DRAIN_DELAY_S": str(delay),
        "TRFP_DRAIN_TIMEOUT_S": str(timeout),
        "TRFP_REQUEST_TIMEOUT_S": "120",  # queued heavy calls wait their turn: no 504 here
        "TRFP_GRPC_PORT": str(port),
    }
    target = f"127.0.0.1:{port}"
    with server_process(model_dir, log=tmp_path / "server.log", **env) as (url, proc):
        threads, done = in_flight(url, target, http_requests=20)
        signalled = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        time.sleep(0.2)
        # Readiness fails at once, on every transport, while the ports still accept ...
        assert httpx.get(f"{url}/readyz", timeout=30).status_code == 503
        assert httpx.get(f"{url}/v2/health/ready", timeout=30).status_code == 503
        assert grpc_call(target, "ServerReady", oip.ServerReadyRequest(), timeout=30).ready is False
        # ... and a request sent in the delay is still answered, closing its connection.
        late = httpx.post(f"{url}/act", json=CHEAP, timeout=30)
        assert late.status_code == 200 and late.headers["connection"] == "close"
        assert time.monotonic() - signalled < delay, "the checks above took longer than the drain delay"
        # Then the port closes: new connections are refused (a balancer retries them elsewhere).
        closed = None
        while closed is None and time.monotonic() < signalled + delay + 60:
            try:
                httpx.get(f"{url}/healthz", timeout=5)
                time.sleep(0.05)
            except httpx.ConnectError:
                closed = time.monotonic()
        assert closed is not None, "the port stayed open after the drain delay"
        for thread in threads:
            thread.join(timeout=300)
        proc.wait(timeout=timeout + 30)
        exited = time.monotonic()
    log = (tmp_path / "server.log").read_text()
    assert {key: status for key, (status, _) in done.items()} == {**dict.fromkeys(range(20), 200), "grpc": 200}, log
    # Some of that work was still running when the port closed: the drain finished it.
    assert max(at for _, at in done.values()) > closed, (done, closed)
    assert closed - signalled >= delay
    assert exited - signalled < delay + timeout
    assert proc.returncode == -signal.SIGTERM, log  # uvicorn re-raises the signal once it is done
    assert "SIGTERM: readiness fails now" in log and "Traceback" not in log, log


def test_the_drain_timeout_bounds_the_exit(model_dir, tmp_path):
    # 32 heavy requests queue up 13-60 s of work (one at a time); with a 1 s drain
    # timeout the process exits after the call that is running, dropping the rest.
    env = {"TRFP_DRAIN_DELAY_S": "0", "TRFP_DRAIN_TIMEOUT_S": "1", "TRFP_REQUEST_TIMEOUT_S": "600"}
    with server_process(model_dir, log=tmp_path / "server.log", **env) as (url, proc):
        threads, done = in_flight(url, None, http_requests=32)
        signalled = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=120)
        exited = time.monotonic()
        for thread in threads:
            thread.join(timeout=60)
    log = (tmp_path / "server.log").read_text()
    statuses = [status for status, _ in done.values()]
    assert exited - signalled < 15, (exited - signalled, log)
    assert statuses.count(200) < 16, statuses  # most were dropped, not computed
    assert "timeout graceful shutdown exceeded" in log, log
