"""The service against hostile clients: one test (or more) per class of attack."""

from __future__ import annotations

import asyncio
import json
import shutil
import socket
import subprocess
import sys
import threading
import time

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from tests.conftest import REPO, post, serve, server_process

MODEL = "MultiGoal-v0"


def _app(monkeypatch, model_dir, **env):
    from service.app import create_app

    monkeypatch.setenv("TRFP_MODEL_DIR", str(model_dir))
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    return create_app()


# -- Body limit bypass: the bytes that arrive are counted, whatever the headers say.


def _raw_http(port: int, head: bytes, body_chunks: list[bytes]) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=20) as sock:
        sock.sendall(head)
        try:
            for chunk in body_chunks:
                sock.sendall(chunk)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server answered and closed early: what we want
        return sock.recv(65536)


# h11 counts the chunked body past the limit (413); httptools refuses a request carrying
# both Content-Length and Transfer-Encoding outright (400). Either way it is never parsed.
@pytest.mark.parametrize("parser, expected", [("h11", 413), ("httptools", 400)])
def test_a_chunked_body_with_a_small_content_length_is_counted(model_dir, parser, expected):
    body = json.dumps({"observations": [[0.0, 0.0]] * 2000}).encode()  # ~26 KB against a 4 KB limit
    chunked = [b"%x\r\n%s\r\n" % (len(body[i : i + 4096]), body[i : i + 4096]) for i in range(0, len(body), 4096)]
    with serve(model_dir, parser, TRFP_MAX_BODY_BYTES="4096", TRFP_MAX_BATCH="4096") as url:
        port = int(url.rsplit(":", 1)[1])
        head = (
            b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Content-Length: 10\r\nTransfer-Encoding: chunked\r\n\r\n"
        )
        reply = _raw_http(port, head, [*chunked, b"0\r\n\r\n"])
    status = int(reply.split(b" ", 2)[1])
    assert status == expected, reply[:300]  # never parsed as a request (was 200)


# -- Work before the key: the key is checked before a byte of the body is read.


def _http_scope(app, path: str, headers: list[tuple[bytes, bytes]], method: str = "POST") -> dict:
    return {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method, "scheme": "http",
        "path": path, "raw_path": path.encode(), "query_string": b"", "headers": headers,
        "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80), "app": app,
    }  # fmt: skip


@pytest.mark.parametrize(("length", "status"), [(b"0" * 5000 + b"0", 200), (b"9" * 5000, 413), (b"0" * 30 + b"7", 200)])
def test_a_content_length_of_thousands_of_digits_is_a_length_not_a_500(model_dir, monkeypatch, length, status):
    # int() refuses a string of more than 4300 digits: the length is read without it.
    app = _app(monkeypatch, model_dir, TRFP_API_KEY="k")
    sent = []

    async def receive():
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message):
        sent.append(message)

    asyncio.run(app(_http_scope(app, "/healthz", [(b"content-length", length)], method="GET"), receive, send))
    assert sent[0]["status"] == status, sent


def test_the_key_is_checked_before_the_body_is_read(model_dir, monkeypatch):
    app = _app(monkeypatch, model_dir, TRFP_API_KEY="k")
    reads, sent = [], []

    async def receive():
        reads.append(1)
        return {"type": "http.request", "body": b"[" * 65536, "more_body": True}

    async def send(message):
        sent.append(message)

    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": "/act",
        "raw_path": b"/act",
        "query_string": b"",
        "headers": [(b"content-type", b"application/json"), (b"content-length", b"100000")],
        "client": ("127.0.0.1", 1),
        "server": ("127.0.0.1", 80),
        "app": app,
    }
    asyncio.run(app(scope, receive, send))
    assert sent[0]["status"] == 401 and reads == []


def test_the_default_body_limit_is_the_largest_valid_request(model_dir, monkeypatch):
    shutil.copytree(REPO / "models" / "Walker2d-v5", model_dir / "Walker2d-v5")
    with TestClient(_app(monkeypatch, model_dir)) as c:
        widest = [-1.2345678901234567e-30] * 17
        ok = c.post("/act", json={"model": "Walker2d-v5", "observations": [widest] * 1024, "steps": 1})
        assert ok.status_code == 200, ok.text[:200]  # the largest valid request fits
        over = c.post("/act", content=b" " * 1_000_000, headers={"content-type": "application/json"})
        assert over.status_code == 413 and "TRFP_MAX_BODY_BYTES" in over.json()["error"]  # 16 MB used to pass


def test_lists_are_bounded_in_the_schema(model_dir, monkeypatch):
    with TestClient(_app(monkeypatch, model_dir, TRFP_MAX_BODY_BYTES=str(10**7))) as c:
        r = post(c, observation=[0.0] * 70_000)
        assert r.status_code == 422 and "at most 65536" in r.json()["error"]


# -- An empty key is a configuration error; no key is allowed, loudly.


def test_an_empty_key_is_refused_and_no_key_is_logged(model_dir, monkeypatch, caplog):
    from service.settings import Settings

    with pytest.raises(ValidationError, match="empty"):
        Settings(api_key="")
    with pytest.raises(ValidationError, match="empty"):
        Settings(api_key="   ")
    with pytest.raises(ValidationError, match="printable ASCII"):
        Settings(api_key="clé")  # clients send header bytes: it could never match
    proc = subprocess.run(
        [sys.executable, "-m", "uvicorn", "service.app:app", "--port", "0"],
        cwd=REPO,
        env={"PATH": "/usr/bin:/bin", "TRFP_API_KEY": ""},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode != 0 and "TRFP_API_KEY" in proc.stdout + proc.stderr
    with caplog.at_level("WARNING", logger="trfp.service"), TestClient(_app(monkeypatch, model_dir)):
        pass
    assert "TRFP_API_KEY is not set" in caplog.text


def test_compose_never_passes_an_empty_key():
    compose = (REPO / "docker" / "compose.yaml").read_text()
    assert "TRFP_API_KEY:-}" not in compose and "${TRFP_API_KEY:?" in compose


# -- The OIP route validates its tensors the way /act validates observations.


@pytest.mark.parametrize(
    "tensor, status, words",
    [
        ({"shape": [1, 2], "datatype": "FP32", "data": [10**400, 0]}, 422, "out of range"),
        ({"shape": [2**62, 2**62], "datatype": "FP32", "data": [0, 0]}, 422, "shape"),
        ({"shape": [1, 2], "datatype": "FP32", "data": ["1.0", 0]}, 422, "numbers only"),
        ({"shape": [1, 2], "datatype": "FP32", "data": [True, 0]}, 422, "numbers only"),
        ({"shape": [1, 2], "datatype": "FP32", "data": [1e39, 0]}, 422, "float32"),
        ({"shape": [1, 2], "datatype": "INT64", "data": [1, 0]}, 422, "datatype"),
        ({"shape": [1, 2, 3, 4, 5, 6, 7, 8, 9], "datatype": "FP32", "data": [0]}, 422, "shape"),
        # Nesting must be the shape's, never flattened into other observations.
        ({"shape": [3, 2], "datatype": "FP32", "data": [[1, 2, 3], [4, 5, 6]]}, 422, "one list per row"),
        ({"shape": [2, 2], "datatype": "FP32", "data": [[1, 2], [3]]}, 422, "row 1"),
        ({"shape": [1, 2], "datatype": "FP32", "data": [[[1, 2]]]}, 422, "row 0"),
        ({"shape": [1, 2], "datatype": "FP32", "data": [[1], [2]]}, 422, "one list per row"),
        ({"shape": [2], "datatype": "FP32", "data": [[1, 2]]}, 422, "one list per row"),
        ({"shape": [1, 2], "datatype": "FP32", "data": [[1, [2]]]}, 422, "numbers only"),
        # Thousands of empty lists are refused by their count, not walked.
        ({"shape": [1, 2], "datatype": "FP32", "data": [[]] * 3000 + [[0, 0]]}, 422, "values a request"),
    ],
)
def test_bad_oip_tensors_get_a_4xx(client, tensor, status, words):
    body = {"inputs": [{"name": "observation", **tensor}]}
    r = client.post(f"/v2/models/{MODEL}/infer", json=body)
    assert r.status_code == status and words in r.json()["error"], r.text[:500]


def test_act_and_reload_take_json_or_no_content_type_only(client):
    # text/plain and forms are what a web page may POST cross-site without a preflight.
    body = json.dumps({"observation": [0.0, 0.0]})
    infer = json.dumps({"inputs": [{"name": "observation", "shape": [1, 2], "datatype": "FP32", "data": [0.0, 0.0]}]})
    infer_path = f"/v2/models/{MODEL}/infer"
    for content_type in ("text/plain", "application/x-www-form-urlencoded", "multipart/form-data; boundary=x"):
        r = client.post("/act", content=body, headers={"content-type": content_type})
        assert r.status_code == 415 and "application/json" in r.json()["error"], r.text
        assert client.post("/models/reload", content=b"a=b", headers={"content-type": content_type}).status_code == 415
        r = client.post(infer_path, content=infer, headers={"content-type": content_type})
        assert r.status_code == 415 and "application/octet-stream" in r.json()["error"], r.text
    # The OIP route also takes Triton's binary extension as application/octet-stream (aiohttp).
    for content_type in ("application/json", "application/octet-stream", None):
        headers = {"content-type": content_type} if content_type else {}
        assert client.post(infer_path, content=infer, headers=headers).status_code == 200, content_type
    for headers in ({"content-type": "application/json; charset=utf-8"}, {"content-type": "Application/JSON"}, {}):
        assert client.post("/act", content=body, headers=headers).status_code == 200, headers
    assert client.post("/models/reload").status_code == 200


def test_a_post_from_another_origins_page_is_refused_before_its_body_is_read(model_dir, monkeypatch):
    # A page may POST cross-site without a preflight also with no content type at all (an
    # ArrayBuffer body): the content-type rules cannot stop that, the Origin header does.
    body = json.dumps({"observation": [0.0, 0.0]})
    evil = {"origin": "https://evil.example"}
    with TestClient(_app(monkeypatch, model_dir, TRFP_ALLOWED_ORIGINS='["https://app.example"]')) as c:
        for path in ("/act", "/models/reload", f"/v2/models/{MODEL}/infer", "/act/raw"):
            r = c.post(path, content=body, headers=evil)
            assert r.status_code == 403 and "TRFP_ALLOWED_ORIGINS" in r.json()["error"], (path, r.text)
        assert c.post("/act", content=body, headers={"origin": "null"}).status_code == 403  # a sandboxed frame
        assert c.get("/models", headers=evil).status_code == 200  # reads change nothing
        for origin in ("http://testserver", "https://app.example", "https://APP.example/"):  # own page; allowed
            assert c.post("/act", content=body, headers={"origin": origin}).status_code == 200, origin
        assert c.post("/act", content=body).status_code == 200  # no browser, no Origin


def test_oip_data_flat_or_nested_as_its_shape_gives_the_same_actions(client):
    rows = [[0.1, -0.2], [0.3, 0.4]]
    answers = [
        client.post(f"/v2/models/{MODEL}/infer", json={"inputs": [{"name": "observation", "shape": [2, 2],
                    "datatype": "FP32", "data": data}], "parameters": {"seed": 3}})
        for data in (rows, [v for row in rows for v in row])
    ]  # fmt: skip
    assert [r.status_code for r in answers] == [200, 200]
    assert answers[0].json()["outputs"] == answers[1].json()["outputs"]


# -- Unbounded work: a work limit, a deadline, and heavy work bounded.


def test_work_over_the_limit_is_refused_naming_it(model_dir, monkeypatch):
    with TestClient(_app(monkeypatch, model_dir, TRFP_MAX_WORK="1000")) as c:
        r = post(c, observations=[[0.0, 0.0]] * 100, steps=4, candidates=4)  # 100 x 4 x 7 = 2800
        assert r.status_code == 422 and "TRFP_MAX_WORK" in r.json()["error"] and "2800" in r.json()["error"]
        assert post(c, observations=[[0.0, 0.0]] * 10, steps=4, candidates=4).status_code == 200  # 280


def test_a_request_past_its_deadline_gets_504(model_dir, monkeypatch):
    env = {"TRFP_REQUEST_TIMEOUT_S": "0.001", "TRFP_MAX_WORK": "100000000", "TRFP_MAX_BATCH": "1024"}
    with TestClient(_app(monkeypatch, model_dir, **env)) as c:
        r = post(c, observations=[[0.1, 0.2]] * 1024, steps=32, candidates=16, deterministic=False)
        assert r.status_code == 504 and "TRFP_REQUEST_TIMEOUT_S" in r.json()["error"]
        assert post(c, observation=[0.0, 0.0], steps=1).status_code == 200  # cheap requests still answer


def test_health_checks_answer_while_the_heaviest_allowed_request_runs(model_dir):
    # The heaviest request the default limits allow (max_work actor evaluations, stochastic)
    # runs in a worker thread; health checks must keep answering meanwhile, not after it.
    # With TRFP_MAX_QUEUED=1 a second heavy request is shed (503, Retry-After) instead of
    # queueing behind it, and a small deterministic one (inline, never queued) is answered.
    heavy = {"observations": [[0.1, 0.2]] * 1024, "steps": 32, "candidates": 4, "deterministic": False}
    with serve(model_dir, TRFP_MAX_QUEUED="1") as url:
        done = {}

        def run_heavy():
            started = time.perf_counter()
            done["status"] = httpx.post(f"{url}/act", json=heavy, timeout=120).status_code
            done["seconds"] = time.perf_counter() - started
            done["at"] = time.perf_counter()

        thread = threading.Thread(target=run_heavy)
        thread.start()
        time.sleep(0.2)
        answered = []
        with httpx.Client(base_url=url, timeout=10) as http:
            shed = http.post("/act", json={"observation": [0.0, 0.0], "deterministic": False})
            cheap = http.post("/act", json={"observation": [0.0, 0.0], "steps": 1})
            while thread.is_alive() and len(answered) < 50:
                r = http.get("/healthz")
                answered.append((r.status_code, time.perf_counter()))
                time.sleep(0.02)
        thread.join()
        after = httpx.post(f"{url}/act", json={"observation": [0.0, 0.0], "deterministic": False}, timeout=30)
    assert done["status"] == 200
    assert shed.status_code == 503 and shed.headers["retry-after"] == "1", shed.text
    assert "TRFP_MAX_QUEUED" in shed.json()["error"]
    assert cheap.status_code == 200 and after.status_code == 200  # the count went back down
    during = [t for status, t in answered if status == 200 and t < done["at"]]
    assert len(during) >= 3, (len(during), done)  # answered while the heavy request was still running


# -- Reloads never drop a live model; they run one at a time.


def test_reload_keeps_models_caught_mid_copy_and_when_the_dir_vanishes(model_dir, monkeypatch):
    with TestClient(_app(monkeypatch, model_dir)) as c:
        card = model_dir / MODEL / "model.json"
        saved = card.read_bytes()
        card.unlink()  # a folder being rewritten, caught without its card
        assert MODEL in [m["name"] for m in c.post("/models/reload").json()["models"]]
        assert post(c, observation=[0.0, 0.0]).status_code == 200
        card.write_bytes(saved)
        moved = model_dir.with_name("elsewhere")
        model_dir.rename(moved)  # the whole model dir gone for a moment
        assert post(c, observation=[0.0, 0.0]).status_code == 200
        c.post("/models/reload")
        assert post(c, observation=[0.0, 0.0]).status_code == 200
        moved.rename(model_dir)
        shutil.rmtree(model_dir / MODEL)  # really gone: dropped
        assert c.post("/models/reload").json()["models"] == []


def test_reloads_run_one_at_a_time(model_dir):
    from service.registry import ModelRegistry

    registry = ModelRegistry(model_dir, 1, MODEL)
    running, most = [0], [0]
    original = registry._load_all

    def slow():
        running[0] += 1
        most[0] = max(most[0], running[0])
        time.sleep(0.05)
        original()
        running[0] -= 1

    registry._load_all = slow
    threads = [threading.Thread(target=registry.load_all) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert most[0] == 1 and MODEL in registry.models


# -- Cards are checked at load, with the reason; no symlink leads out of the model dir.


def _variant(model_dir, name: str, edit) -> None:
    shutil.copytree(model_dir / MODEL, model_dir / name)
    card = json.loads((model_dir / name / "model.json").read_text())
    edit(card)
    (model_dir / name / "model.json").write_text(json.dumps(card))


def test_bad_cards_are_refused_at_load_with_the_reason(model_dir, monkeypatch, tmp_path):
    _variant(model_dir, "wrong-obs-dim", lambda c: c.update(obs_dim=3))
    _variant(model_dir, "infinite-bounds", lambda c: c["action"].update(high=[float("inf"), 1.0]))
    _variant(model_dir, "too-many-steps", lambda c: c["sampler"].update(steps=8))
    shutil.copytree(model_dir / MODEL, model_dir / "modèle")
    outside = tmp_path / "outside"
    shutil.copytree(model_dir / MODEL, outside)
    (model_dir / "linked").symlink_to(outside)
    with TestClient(_app(monkeypatch, model_dir, TRFP_MAX_STEPS="4")) as c:
        listing = c.get("/models").json()
        assert [m["name"] for m in listing["models"]] == [MODEL]
        refused = listing["refused"]
        assert "the actor graph takes obs of width" in refused["wrong-obs-dim"]  # the card disagrees with it
        assert "finite" in refused["infinite-bounds"]
        assert "TRFP_MAX_STEPS" in refused["too-many-steps"]
        assert "ASCII" in refused["modèle"]
        assert "symlink" in refused["linked"]


def test_a_folder_that_cannot_be_inspected_is_refused_and_the_others_load(model_dir, monkeypatch):
    shutil.copytree(model_dir / MODEL, model_dir / "looped")
    (model_dir / "looped" / "loop").symlink_to("loop")  # resolving it raises RuntimeError
    with TestClient(_app(monkeypatch, model_dir)) as c:
        listing = c.get("/models").json()
        assert [m["name"] for m in listing["models"]] == [MODEL]
        assert listing["refused"]["looped"] == "cannot inspect the folder (RuntimeError)"
        assert c.post("/models/reload").status_code == 200


# -- Non-finite outputs are an error the client sees, naming the row.


def test_non_finite_actions_are_a_422_naming_the_observation(client):
    r = post(client, observations=[[0.0, 0.0], [3e38, 3e38]], steps=1)
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "observations.1", r.text
    r = post(client, observation=[3e38, 3e38], deterministic=False)
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "observation"
    raw = np.array([[0, 0], [3e38, 3e38]], np.float32).tobytes()
    r = client.post("/act/raw", content=raw, headers={"content-type": "application/octet-stream"})
    assert r.status_code == 422 and "body" in r.json()["error"]


# -- What is public: no server path, no training command.


def test_no_response_shows_a_server_path_or_the_training_command(model_dir, monkeypatch):
    (model_dir / "broken").mkdir()
    (model_dir / "broken" / "model.json").write_text("{")
    (model_dir / "card-a-folder").mkdir()
    (model_dir / "card-a-folder" / "model.json").mkdir()  # reading it: IsADirectoryError, with its path
    with TestClient(_app(monkeypatch, model_dir)) as c:
        listing = c.get("/models")
        card = c.get(f"/models/{MODEL}").json()
    assert str(model_dir) not in listing.text and "broken" in listing.json()["refused"]
    assert "Is a directory" in listing.json()["refused"]["card-a-folder"]
    assert "command" not in card["training"] and "python -m training.train" not in listing.text


# -- Slow clients and the deployment.


def test_the_deployment_bounds_slow_clients_and_drops_privileges():
    nginx = (REPO / "docker" / "nginx.conf.template").read_text()
    for directive in ("server_tokens off", "limit_conn ", "limit_req ", "client_header_timeout", "client_body_timeout"):
        assert directive in nginx, directive
    compose = (REPO / "docker" / "compose.yaml").read_text()
    for key in ("read_only: true", "no-new-privileges", "cap_drop", "mem_limit", "pids_limit", "cpus", "/readyz"):
        assert key in compose, key
    dockerfile = (REPO / "docker" / "Dockerfile").read_text()
    assert "--timeout-keep-alive" in dockerfile and "uvicorn[standard]" in (REPO / "pyproject.toml").read_text()


# -- A client that leaves mid-body: recorded as gone (499), never a 500 or a traceback.


@pytest.mark.parametrize("parser", ["h11", "httptools"])
def test_a_client_that_leaves_mid_body_is_a_499_not_a_500(model_dir, tmp_path, parser):
    log = tmp_path / "server.log"
    routes = ["/act", "/act/raw", f"/v2/models/{MODEL}/infer"]
    with server_process(model_dir, parser, log=log) as (url, _proc):
        port = int(url.rsplit(":", 1)[1])
        for path in routes:
            with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
                sock.sendall(
                    b"POST %s HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                    b"Content-Length: 1000\r\n\r\n{" % path.encode()
                )
                time.sleep(0.1)  # the route is reading the body when the client leaves
        deadline = time.time() + 5
        while True:
            metrics = httpx.get(f"{url}/metrics").text
            gone = [line for line in metrics.splitlines() if line.startswith("trfp_requests_total") and "499" in line]
            if len(gone) == len(routes) or time.time() > deadline:
                break
            time.sleep(0.05)
    assert 'status="500"' not in metrics
    for path in ["/act", "/act/raw", "/v2/models/{name}/infer"]:
        assert any(f'route="{path}"' in line for line in gone), (path, gone)
    text = log.read_text()
    assert "Traceback" not in text and "ClientDisconnect" not in text, text[-2000:]
    access = [line.split("trfp.access ", 1)[1] for line in text.splitlines() if "trfp.access" in line]
    statuses = [json.loads(line)["status"] for line in access]
    assert statuses.count(499) == len(routes), statuses


# -- X-Request-Id: a client's id is echoed and logged only if it is short and plain.


def test_a_long_or_odd_request_id_is_replaced_not_echoed(model_dir, monkeypatch, caplog):
    kept = "Ab0._:-~!" + "x" * 119  # 128 visible ASCII characters
    refused = [b"a" * 129, b"a" * 100_000, b"\xff\xfe\xe9", b"a b", b"a\tb"]
    with TestClient(_app(monkeypatch, model_dir, TRFP_API_KEY="k")) as c, caplog.at_level("INFO", "trfp.access"):
        for path in ("/healthz", "/act", "/readyz"):  # open, refused without the key (401), open
            assert c.get(path, headers={"x-request-id": kept}).headers["x-request-id"] == kept
            for value in refused:
                caplog.clear()
                r = c.get(path, headers={"x-request-id": value})
                made = r.headers["x-request-id"]
                assert len(made) == 32 and int(made, 16) >= 0, (path, value[:10], made[:100])
                logged = json.loads(caplog.records[-1].getMessage())
                assert logged["request_id"] == made


# -- Messages that quote client input are bounded, and name the field as the client sent it.


def test_refusals_quote_client_input_cut_and_name_the_field_as_sent(model_dir, monkeypatch):
    huge = int("9" * 4300)  # the most digits pydantic reads
    obs = np.zeros((1, 2), "<f4").tobytes()
    with TestClient(_app(monkeypatch, model_dir, TRFP_MAX_WORK="1000")) as c:
        for name in ("steps", "candidates"):
            r = post(c, observation=[0.0, 0.0], **{name: huge})
            assert r.status_code == 422 and len(r.content) < 600, r.text[:200]
            assert r.json()["detail"][0]["field"] == name and "..." in r.json()["error"]
            r = c.post(
                f"/act/raw?{name}={'9' * 4000}", content=obs, headers={"content-type": "application/octet-stream"}
            )
            assert r.status_code == 422 and len(r.content) < 600, r.text[:200]
            detail = r.json()["detail"][0]
            assert detail["field"] == f"query.{name}" and detail["loc"] == ["query", name], detail
            tensor = {"name": "observation", "shape": [1, 2], "datatype": "FP32", "data": [0, 0]}
            r = c.post(f"/v2/models/{MODEL}/infer", json={"inputs": [tensor], "parameters": {name: huge}})
            assert r.status_code == 422 and len(r.content) < 600, r.text[:200]
            assert r.json()["detail"][0]["field"] == f"parameters.{name}", r.json()
        # The work limit names the fields it counts.
        r = post(c, observations=[[0.0, 0.0]] * 100, steps=4, candidates=4)
        assert [d["field"] for d in r.json()["detail"]] == ["observations", "steps", "candidates"], r.json()
        assert r.json()["error"].startswith("observations, steps, candidates: this request costs 2800")
        r = c.post(
            "/act/raw?steps=4&candidates=4", content=obs * 100, headers={"content-type": "application/octet-stream"}
        )
        assert [d["loc"] for d in r.json()["detail"]] == [["body", "body"], ["query", "steps"], ["query", "candidates"]]
        # An unknown key as long as the body is named cut, not echoed whole.
        r = post(c, observation=[0.0, 0.0], **{"k" * 100_000: 1})
        assert r.status_code == 422 and len(r.content) < 1000 and "kkk..." in r.json()["error"], r.text[:200]


# -- A key header sent twice: refused at the gate, before the body is read, whichever comes first.


@pytest.mark.parametrize(
    "keys",
    [
        [(b"x-api-key", b"wrong"), (b"x-api-key", b"k")],
        [(b"x-api-key", b"k"), (b"x-api-key", b"wrong")],
        [(b"x-api-key", b"k"), (b"x-api-key", b"k")],
        [(b"authorization", b"Bearer wrong"), (b"authorization", b"Bearer k")],
    ],
)
def test_a_repeated_key_header_is_refused_before_the_body_is_read(model_dir, monkeypatch, keys):
    app = _app(monkeypatch, model_dir, TRFP_API_KEY="k")
    reads, sent = [], []

    async def receive():
        reads.append(1)
        return {"type": "http.request", "body": json.dumps({"observation": [0.0, 0.0]}).encode(), "more_body": False}

    async def send(message):
        sent.append(message)

    headers = [(b"content-type", b"application/json"), (b"content-length", b"27"), *keys]
    asyncio.run(app(_http_scope(app, "/act", headers), receive, send))
    assert sent[0]["status"] == 401 and reads == [], sent
    assert b"more than one" in sent[1]["body"]
    with TestClient(app) as c:  # the open /readyz reads the key the same way: the count only
        ready = c.get("/readyz", headers=[(k.decode(), v.decode()) for k, v in keys]).json()
        assert "models" not in ready and ready["loaded"] == 1
