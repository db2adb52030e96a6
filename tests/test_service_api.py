"""The HTTP API of the policy service: /act, /act/raw, models, health, auth, limits, metrics."""

from __future__ import annotations

import json
import logging
import random
import subprocess
import sys

import httpx
import numpy as np
import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings

from service.schemas import ActResponse
from tests.conftest import REPO, default_float_mode, post

MODEL = "MultiGoal-v0"
RAW = {"content-type": "application/octet-stream"}


def test_single_observation(client):
    r = post(client, observation=[0.1, -0.2])
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["model"] == MODEL and body["steps"] == 4 and body["candidates"] == 4 and body["deterministic"]
    assert len(body["action"]) == 2 and isinstance(body["q_value"], float)
    assert "actions" not in body
    # The reply is written by hand on the hot path: it must be what the schema documents.
    assert ActResponse.model_validate(body).model_dump(exclude_none=True) == body
    batch = post(client, observations=[[0.1, -0.2], [0.3, 0.0]]).json()
    assert ActResponse.model_validate(batch).model_dump(exclude_none=True) == batch and "action" not in batch


@pytest.mark.parametrize(
    "steps, candidates, deterministic, nfe",
    [
        (4, 4, True, (3 * 2 + 1) * 4),
        (1, 4, True, 4),
        (2, 1, True, 2 + 1),
        (4, 2, False, (3 * 2 + 1) * 2),
        (8, 1, True, 7 * 2 + 1),  # seven Heun steps over the prefix, then the tail step
        (2, 3, False, (2 + 1) * 3),
    ],
)
def test_nfe_counts_every_actor_evaluation(client, steps, candidates, deterministic, nfe):
    r = post(client, observation=[0.0, 0.0], steps=steps, candidates=candidates, deterministic=deterministic)
    assert r.status_code == 200 and r.json()["nfe"] == nfe


@pytest.mark.parametrize("deterministic", [True, False])
def test_same_seed_same_actions(client, deterministic):
    body = {"observations": [[0.5, 0.5], [-1.0, 2.0]], "seed": 11, "deterministic": deterministic}
    a, b = post(client, **body).json(), post(client, **body).json()
    assert a["actions"] == b["actions"]
    c = post(client, **(body | {"seed": 12})).json()
    assert c["actions"] != a["actions"]


@pytest.mark.parametrize("deterministic", [True, False])
def test_batch_equals_one_by_one(client, deterministic):
    rows = [[0.1 * i, -0.3 * i] for i in range(6)]
    batch = post(client, observations=rows, seed=5, steps=2, deterministic=deterministic).json()
    for i, row in enumerate(rows):
        single = post(client, observation=row, seed=5 + i, steps=2, deterministic=deterministic).json()
        np.testing.assert_allclose(single["action"], batch["actions"][i], atol=1e-6)
        assert single["q_value"] == pytest.approx(batch["q_values"][i], abs=1e-5)


@pytest.mark.parametrize("deterministic", [True, False])
def test_actions_stay_inside_the_bounds(client, deterministic):
    rows = (np.random.default_rng(0).standard_normal((64, 2)) * 100).tolist()
    body = post(client, observations=rows, deterministic=deterministic, candidates=8).json()
    actions = np.array(body["actions"])
    assert actions.shape == (64, 2) and (np.abs(actions) <= 1.0).all()


@pytest.mark.parametrize(
    "body, status, field, words",
    [
        ({"observation": [0.1]}, 422, "observation", "expects 2 numbers per observation, got 1"),
        ({"observations": [[0.1, 0.2], [0.3]]}, 422, "observations.1", "expects 2 numbers per observation, got 1"),
        ({"observation": ["a", 1]}, 422, "observation.0", "valid number"),
        ({"observation": [[1, 2], 3]}, 422, "observation.0", "valid number"),
        ({"observation": [True, 1]}, 422, "observation.0", "valid number"),
        ({"observation": {"x": 1}}, 422, "observation", "valid array"),
        ({"observation": [1e300, 1]}, 422, "observation", "finite float32"),
        ({"observations": []}, 422, "body", "at least one observation"),
        ({}, 422, "body", "exactly one of 'observation'"),
        ({"observation": [1, 2], "observations": [[1, 2]]}, 422, "body", "exactly one of 'observation'"),
        ({"observations": [[0.0, 0.0]] * 65}, 422, "observations", "at most 64 observations"),
        ({"observation": [1, 2], "steps": 0}, 422, "steps", "greater than or equal to 1"),
        ({"observation": [1, 2], "steps": 33}, 422, "steps", "at most 32"),
        ({"observation": [1, 2], "steps": 1, "deterministic": False}, 422, "steps", "needs steps >= 2"),
        ({"observation": [1, 2], "steps": "4"}, 422, "steps", "valid integer"),
        ({"observation": [1, 2], "steps": 10**30}, 422, "steps", "at most 32"),
        ({"observation": [1, 2], "candidates": 0}, 422, "candidates", "greater than or equal to 1"),
        ({"observation": [1, 2], "candidates": 65}, 422, "candidates", "at most 64"),
        ({"observation": [1, 2], "deterministic": "yes"}, 422, "deterministic", "valid boolean"),
        ({"observation": [1, 2], "seed": -1}, 422, "seed", "greater than or equal to 0"),
        ({"observation": [1, 2], "temperature": 1}, 422, "temperature", "Extra inputs"),
        ({"observation": [1, 2], "model": "nope"}, 404, None, "unknown model 'nope'"),
    ],
)
def test_bad_input_gets_a_clear_4xx(client, body, status, field, words):
    r = post(client, **body)
    assert r.status_code == status, r.text
    payload = r.json()
    assert words in payload["error"]
    if field is not None:
        assert field in [d["field"] for d in payload["detail"]]


@pytest.mark.parametrize(
    "raw", [b"not json", b'{"observation": [NaN, 1]}', b'{"observation": [Infinity, 1]}', b"[1, 2]", b""]
)
def test_bodies_that_are_not_a_request_get_422(client, raw):
    r = client.post("/act", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["error"]


def test_random_junk_never_gets_a_5xx(client):
    rng = random.Random(0)
    atoms = [None, True, "x", 1, -1, 0.5, 1e308, [], {}, [1.0, 2.0], [[1.0, 2.0]], 10**20, "MultiGoal-v0"]
    keys = ["observation", "observations", "model", "steps", "candidates", "deterministic", "seed", "other"]
    for _ in range(300):
        body = {rng.choice(keys): rng.choice(atoms) for _ in range(rng.randint(0, 5))}
        r = client.post("/act", content=json.dumps(body), headers={"content-type": "application/json"})
        assert r.status_code < 500, (body, r.text)


def test_model_routes_health_and_docs(client):
    models = client.get("/models").json()
    assert models["default"] == MODEL and [m["name"] for m in models["models"]] == [MODEL]
    card = client.get(f"/models/{MODEL}").json()
    assert card["obs_dim"] == 2 and card["sampler"]["steps"] == 4
    assert client.get("/models/nope").status_code == 404
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json() == {"status": "ready", "loaded": 1, "models": [MODEL]}
    assert "/act" in client.get("/openapi.json").json()["paths"]
    assert client.get("/docs").status_code == 200


def test_raw_query_reads_the_declared_query_parameters(client):
    # /act/raw's requests are answered by act_raw_direct, whose RawQuery must validate what
    # the documented Query parameters of act_raw declare.
    from service.routes.act import RawQuery

    def constraints(schema: dict) -> dict:
        return {k: v for k, v in schema.items() if k not in ("title", "description") and (k, v) != ("default", None)}

    declared = client.get("/openapi.json").json()["paths"]["/act/raw"]["post"]["parameters"]
    assert {p["name"]: constraints(p["schema"]) for p in declared if p["in"] == "query"} == {
        name: constraints(schema) for name, schema in RawQuery.model_json_schema()["properties"].items()
    }
    raw = {"content-type": "application/octet-stream"}
    bad = client.post("/act/raw?steps=0&seed=x&steps=2&candidates=0", content=b"", headers=raw)
    assert bad.status_code == 422 and [(d["field"], d["type"]) for d in bad.json()["detail"]] == [
        ("query.candidates", "greater_than_equal"),
        ("query.seed", "int_parsing"),
    ]  # a repeated parameter: its last value, as FastAPI reads it


def test_api_key(model_dir, monkeypatch):
    monkeypatch.setenv("TRFP_MODEL_DIR", str(model_dir))
    monkeypatch.setenv("TRFP_API_KEY", "s3cret")
    from service.app import create_app

    app = create_app()

    with TestClient(app) as c:
        assert post(c, observation=[0.0, 0.0]).status_code == 401
        wrong = c.post("/act", json={"observation": [0.0, 0.0]}, headers={"x-api-key": "nope"})
        assert wrong.status_code == 401 and "API key" in wrong.json()["error"]
        assert c.post("/act", json={"observation": [0, 0]}, headers={"x-api-key": "s3cret"}).status_code == 200
        bearer = {"authorization": "Bearer s3cret"}
        assert c.post("/act", json={"observation": [0, 0]}, headers=bearer).status_code == 200
        assert c.get("/healthz").status_code == 200
        # Readiness is open to probes, but names the models only to a client with the key.
        assert c.get("/readyz").json() == {"status": "ready", "loaded": 1}
        assert c.get("/readyz", headers={"x-api-key": "nope"}).json() == {"status": "ready", "loaded": 1}
        assert c.get("/readyz", headers=bearer).json()["models"] == [MODEL]
        raw = np.zeros(2, np.float32).tobytes()
        assert c.post("/act/raw", content=raw, headers={"content-type": "application/octet-stream"}).status_code == 401
        keyed = {"content-type": "application/octet-stream", "x-api-key": "s3cret"}
        assert c.post("/act/raw", content=raw, headers=keyed).status_code == 200


def test_service_imports_and_serves_without_torch(model_dir):
    script = f"""
import sys
sys.modules["torch"] = None  # any import of torch now fails
import os
os.environ["TRFP_MODEL_DIR"] = {str(model_dir)!r}
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from service.app import app
with TestClient(app) as c:
    r = c.post("/act", json={{"observation": [0.0, 0.0], "deterministic": False}})
    assert r.status_code == 200, r.text
assert not any(m == "torch" or m.startswith("torch.") for m in sys.modules if sys.modules[m] is not None)
print("ok")
"""
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stderr


def test_real_uvicorn_server(live_server):
    with httpx.Client(base_url=live_server, timeout=10) as http:
        r = http.post("/act", json={"observation": [1.0, -1.0], "steps": 1, "candidates": 4, "seed": 0})
        assert r.status_code == 200 and len(r.json()["action"]) == 2
        assert http.post("/act", content=b"{", headers={"content-type": "application/json"}).status_code == 422
        assert http.get("/models").json()["default"] == MODEL


def test_body_over_the_limit_gets_413_naming_it(model_dir, monkeypatch):
    monkeypatch.setenv("TRFP_MODEL_DIR", str(model_dir))
    monkeypatch.setenv("TRFP_MAX_BODY_BYTES", "2048")
    from service.app import create_app

    app = create_app()

    with TestClient(app) as c:
        r = post(c, observations=[[0.0, 0.0]] * 400)
        assert r.status_code == 413 and "limit of 2048 bytes" in r.json()["error"]

        def chunks():  # no Content-Length: counted as it streams
            yield b'{"observations": ['
            for _ in range(400):
                yield b"[0.0, 0.0],"
            yield b"[0.0, 0.0]]}"

        r = c.post("/act", content=chunks(), headers={"content-type": "application/json"})
        assert r.status_code == 413
        assert post(c, observation=[0.0, 0.0]).status_code == 200


def test_metrics_in_prometheus_format(client):
    post(client, observations=[[0.0, 0.0]] * 3, steps=1, candidates=2)
    post(client, observation=[0.0])
    text = client.get("/metrics").text
    assert 'trfp_requests_total{route="/act",status="200"}' in text
    assert 'trfp_requests_total{route="/act",status="422"}' in text
    assert "trfp_request_seconds_bucket" in text
    assert "trfp_act_batch_size_count" in text and "trfp_act_nfe_sum" in text


def test_schemathesis_finds_no_server_error(model_dir, monkeypatch):
    monkeypatch.setenv("TRFP_MODEL_DIR", str(model_dir))
    from service.app import create_app

    app = create_app()

    with TestClient(app):  # the lifespan loads the models
        default_float_mode()  # Hypothesis needs subnormal floats on this thread
        schema = schemathesis.openapi.from_asgi("/openapi.json", app)
        operations = [result.ok() for result in schema.get_all_operations()]
        assert any(op.path == "/act" for op in operations)
        statuses = []
        for operation in operations:

            @given(case=operation.as_strategy())
            @settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck), database=None)
            def check(case):
                response = case.call()
                statuses.append(response.status_code)
                assert response.status_code < 500, (case.method, case.path, case.body, response.text)

            check()
    assert len(statuses) > 50 and 422 in statuses and 200 in statuses


def test_raw_float32_encoding_gives_the_json_actions(client):
    obs = np.array([[0.1, 0.2], [0.3, -0.4], [0.5, 0.6]], np.float32)
    for deterministic in ("true", "false"):
        params = {"steps": 2, "candidates": 3, "seed": 5, "deterministic": deterministic}
        r = client.post("/act/raw", params=params, content=obs.astype("<f4").tobytes(), headers=RAW)
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == "application/octet-stream" and r.headers["x-trfp-shape"] == "3,2"
        assert r.headers["x-trfp-model"] == MODEL and r.headers["x-trfp-steps"] == "2"
        values = np.frombuffer(r.content, "<f4")
        actions, q = values[:6].reshape(3, 2), values[6:]
        same = post(
            client, observations=obs.tolist(), steps=2, candidates=3, seed=5, deterministic=deterministic == "true"
        )
        np.testing.assert_allclose(actions, same.json()["actions"], atol=1e-6)
        np.testing.assert_allclose(q, same.json()["q_values"], rtol=1e-5, atol=1e-5)
        assert r.headers["x-trfp-nfe"] == str(same.json()["nfe"])
    shaped = client.post("/act/raw", content=obs.tobytes(), headers=RAW | {"x-trfp-shape": "3,2"})
    assert shaped.status_code == 200


@pytest.mark.parametrize(
    "content, headers, params, status, words",
    [
        (b"\0" * 10, RAW, {}, 422, "not a whole number of float32"),
        (np.zeros(3, np.float32).tobytes(), RAW, {}, 422, "not whole observations of 2"),
        (b"", RAW, {}, 422, "no observation"),
        (np.zeros(4, np.float32).tobytes(), RAW | {"x-trfp-shape": "2,3"}, {}, 422, "expects 2 numbers"),
        (np.zeros(4, np.float32).tobytes(), RAW | {"x-trfp-shape": "1,2"}, {}, 422, "holds 2 values, the body 4"),
        (np.zeros(4, np.float32).tobytes(), RAW | {"x-trfp-shape": "two"}, {}, 422, "two integers"),
        (np.array([np.nan, 0], np.float32).tobytes(), RAW, {}, 422, "finite"),
        (np.zeros(2 * 65, np.float32).tobytes(), RAW, {}, 422, "at most 64 observations"),
        (np.zeros(2, np.float32).tobytes(), {"content-type": "application/json"}, {}, 415, "application/octet-stream"),
        (np.zeros(2, np.float32).tobytes(), RAW, {"steps": 0}, 422, "steps"),
        (np.zeros(2, np.float32).tobytes(), RAW, {"steps": 99}, 422, "at most 32"),
        (np.zeros(2, np.float32).tobytes(), RAW, {"model": "nope"}, 404, "unknown model"),
    ],
)
def test_raw_encoding_bad_input_gets_a_clear_4xx(client, content, headers, params, status, words):
    r = client.post("/act/raw", content=content, headers=headers, params=params)
    assert r.status_code == status, r.text
    assert words in r.json()["error"], r.json()


def test_access_log_line_with_request_id_and_latency(client, caplog):
    with caplog.at_level(logging.INFO, logger="trfp.access"):
        r = client.post("/act", json={"observation": [0.0, 0.0]}, headers={"x-request-id": "abc-123"})
    assert r.headers["x-request-id"] == "abc-123"
    line = json.loads([rec.message for rec in caplog.records if rec.name == "trfp.access"][-1])
    assert line["request_id"] == "abc-123" and line["route"] == "/act" and line["status"] == 200
    assert line["latency_ms"] > 0
    assert len(client.get("/healthz").headers["x-request-id"]) == 32  # made here when absent


def test_shipped_default_model_is_served_with_no_configuration(monkeypatch):
    """`make serve` sets nothing: the default named in settings and compose must be shipped and served."""
    from model_format import load_card
    from service.settings import SHIPPED_MODELS, Settings

    for name in ("TRFP_MODEL_DIR", "TRFP_DEFAULT_MODEL"):
        monkeypatch.delenv(name, raising=False)
    default = Settings().default_model
    card = load_card(SHIPPED_MODELS / default)
    compose = (REPO / "docker" / "compose.yaml").read_text()
    assert f"TRFP_DEFAULT_MODEL: ${{TRFP_DEFAULT_MODEL:-{default}}}" in compose
    from service.app import create_app

    app = create_app()

    with TestClient(app) as c:
        assert c.get("/models").json()["default"] == default
        r = c.post("/act", json={"observation": [0.0] * card.obs_dim, "steps": 1, "seed": 0})
        assert r.status_code == 200, r.text
        assert r.json()["model"] == default and len(r.json()["action"]) == card.act_dim
