"""The clients send a call that got no answer again (bounded, with backoff), and never one
that was answered: against a real server behind a proxy that drops connections and closes
its port, and a fake server that answers chosen statuses."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import numpy as np
import pytest

from clients.remote import GrpcPolicy, HttpPolicy, RemotePolicyError
from tests.conftest import REPO
from tests.flaky_proxy import FlakyProxy

OBS = np.array([0.1, 0.2], np.float32)
FAST = {"backoff_s": 0.02, "max_backoff_s": 0.2}


@pytest.fixture(scope="module")
def server(grpc_server):
    """(HTTP port, gRPC port) of a real server of the shipped MultiGoal-v0."""
    url, target = grpc_server
    return int(url.rsplit(":", 1)[1]), int(target.rsplit(":", 1)[1])


@pytest.fixture
def http_proxy(server):
    proxy = FlakyProxy(server[0])
    yield proxy
    proxy.close()


@pytest.fixture
def grpc_proxy(server):
    proxy = FlakyProxy(server[1])
    yield proxy
    proxy.close()


def served_count(http_port: int, route: str, status: str) -> float:
    """``trfp_requests_total`` of a route and status, as the server counts them."""
    text = httpx.get(f"http://127.0.0.1:{http_port}/metrics", timeout=10).text
    pattern = rf'^trfp_requests_total\{{route="{re.escape(route)}",status="{status}"\}} (\S+)$'
    found = re.search(pattern, text, re.MULTILINE)
    return float(found.group(1)) if found else 0.0


@pytest.mark.parametrize("how", ["close", "reset"])
def test_a_dropped_connection_is_sent_again(http_proxy, how):
    with HttpPolicy(http_proxy.url, model="MultiGoal-v0", retries=5, **FAST) as policy:
        expected = policy.predict(OBS, seed=1)
        http_proxy.reset_connections()  # the replica behind died: its connections are gone
        http_proxy.drop_next(2, how)  # and the next two connections find it dying
        before = http_proxy.accepted
        np.testing.assert_array_equal(policy.predict(OBS, seed=1), expected)
    assert http_proxy.accepted - before == 3
    # Two dropped connections, and maybe the kept-alive one that was reset under the client.
    assert 2 <= sum(policy.retries_made.values()) <= 3, policy.retries_made
    kinds = {"ConnectError", "ReadError", "RemoteProtocolError", "WriteError"}  # as the drop meets the client
    assert set(policy.retries_made) <= kinds, policy.retries_made


def test_a_closed_port_is_tried_until_it_opens(http_proxy):
    with HttpPolicy(http_proxy.url, model="MultiGoal-v0", retries=8, **FAST) as policy:
        http_proxy.close_port()
        threading.Timer(0.3, http_proxy.open_port).start()  # a replica restarting
        started = time.monotonic()
        assert policy.predict(OBS, seed=1).shape == (2,)
        assert time.monotonic() - started >= 0.3
    assert policy.retries_made["ConnectError"] >= 1, policy.retries_made


def test_retries_are_bounded_and_can_be_turned_off(http_proxy):
    with HttpPolicy(http_proxy.url, model="MultiGoal-v0", retries=2, **FAST) as policy:
        http_proxy.reset_connections()
        http_proxy.drop_next(10)  # a replica that stays broken
        started = time.monotonic()
        with pytest.raises(RemotePolicyError):
            policy.predict(OBS)
        assert time.monotonic() - started < 5 and sum(policy.retries_made.values()) == 2
    http_proxy.drop_next(0)
    with HttpPolicy(http_proxy.url, model="MultiGoal-v0", retries=0) as policy:
        http_proxy.close_port()
        with pytest.raises(RemotePolicyError):
            policy.predict(OBS)
        assert not policy.retries_made


def test_unavailable_over_grpc_is_sent_again(grpc_proxy):
    # gRPC waits a little between two connection tries of a channel (measured: 0.4-0.6 s
    # to get past two dropped connections): more retries than the default, to be sure.
    with GrpcPolicy(grpc_proxy.target, model="MultiGoal-v0", retries=10, **FAST) as policy:
        expected = policy.predict(OBS, seed=2)
        grpc_proxy.reset_connections()
        grpc_proxy.drop_next(2, "reset")
        np.testing.assert_array_equal(policy.predict(OBS, seed=2), expected)
        assert policy.retries_made["UNAVAILABLE"] >= 1, policy.retries_made
        grpc_proxy.close_port()
        threading.Timer(0.3, grpc_proxy.open_port).start()
        np.testing.assert_array_equal(policy.predict(OBS, seed=2), expected)


def test_an_answered_grpc_call_is_never_sent_again(server, grpc_proxy):
    route = "/inference.GRPCInferenceService/ModelInfer"
    before = served_count(server[0], route, "INVALID_ARGUMENT")
    with GrpcPolicy(grpc_proxy.target, model="MultiGoal-v0", **FAST) as policy:
        with pytest.raises(RemotePolicyError, match="INVALID_ARGUMENT"):
            policy.predict(np.zeros(3, np.float32))  # MultiGoal-v0 takes 2 numbers
        assert not policy.retries_made
    assert served_count(server[0], route, "INVALID_ARGUMENT") == before + 1


class FakeService(BaseHTTPRequestHandler):
    """A trfp look-alike whose /act answers the statuses in ``statuses``, in order."""

    statuses: list[int] = []
    posts = 0

    def log_message(self, *_args) -> None:  # quiet
        pass

    def _json(self, status: int, body: dict) -> None:
        data = json.dumps(body).encode()
        self.send_response(status)
        self.send_header("content-type", "application/json")
        self.send_header("content-length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def do_GET(self) -> None:  # noqa: N802 - http.server's names
        if self.path == "/models":
            self._json(200, {"default": "m", "models": [], "refused": {}})
        else:
            self._json(200, {"name": "m", "obs_dim": 2, "act_dim": 2})

    def do_POST(self) -> None:  # noqa: N802
        self.rfile.read(int(self.headers["content-length"]))
        cls = type(self)
        cls.posts += 1
        status = cls.statuses.pop(0) if cls.statuses else 200
        body = {"action": [0.0, 0.0], "q_value": 0.0, "nfe": 1, "steps": 1, "candidates": 1, "deterministic": True}
        self._json(status, body if status == 200 else {"error": f"status {status}", "detail": []})


@pytest.fixture
def fake():
    server = ThreadingHTTPServer(("127.0.0.1", 0), FakeService)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    FakeService.posts = 0
    yield server, f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def test_502_and_503_are_sent_again(fake):
    server, url = fake
    FakeService.statuses = [503, 502]
    with HttpPolicy(url, **FAST) as policy:
        assert policy.predict(OBS).tolist() == [0.0, 0.0]
    assert FakeService.posts == 3 and policy.retries_made == {"http 503": 1, "http 502": 1}


@pytest.mark.parametrize("status", [400, 401, 404, 413, 422, 429, 500, 504])
def test_other_answers_are_never_sent_again(fake, status):
    server, url = fake
    FakeService.statuses = [status]
    with HttpPolicy(url, **FAST) as policy:
        with pytest.raises(RemotePolicyError, match=str(status)):
            policy.predict(OBS)
    assert FakeService.posts == 1 and not policy.retries_made


def test_eval_cli_retries_and_reports_it(http_proxy):
    args = [sys.executable, str(REPO / "clients" / "eval.py"), "--env", "MultiGoal-v0", "--url", http_proxy.url]
    args += ["--episodes", "1", "--steps", "1", "--json"]
    http_proxy.drop_next(1)  # the first connection the CLI makes
    proc = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert sum(json.loads(proc.stdout)["retries"].values()) == 1, proc.stdout
    http_proxy.drop_next(1)
    proc = subprocess.run([*args, "--retries", "0"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and proc.stderr.startswith("error: "), proc.stderr
