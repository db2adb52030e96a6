"""The Open Inference Protocol v2 routes."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest

from tests.conftest import post

MODEL = "MultiGoal-v0"


def test_open_inference_protocol_v2(client):
    assert client.get("/v2/health/live").json() == {"live": True}
    assert client.get("/v2/health/ready").json() == {"ready": True}
    meta = client.get(f"/v2/models/{MODEL}").json()
    assert meta["inputs"][0] == {"name": "observation", "datatype": "FP32", "shape": [-1, 2]}
    assert client.get(f"/v2/models/{MODEL}/ready").json()["ready"] is True
    assert client.get("/v2/models/nope/ready").status_code == 404
    body = {
        "id": "r1",
        "inputs": [
            {"name": "observation", "shape": [3, 2], "datatype": "FP32", "data": [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]}
        ],
        "parameters": {"steps": 1, "candidates": 4, "seed": 3},
    }
    r = client.post(f"/v2/models/{MODEL}/infer", json=body)
    assert r.status_code == 200, r.text
    out = {o["name"]: o for o in r.json()["outputs"]}
    assert out["action"]["shape"] == [3, 2] and len(out["action"]["data"]) == 6 and r.json()["id"] == "r1"
    # The same actions as /act with the same seed.
    same = post(client, observations=[[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]], steps=1, candidates=4, seed=3).json()
    np.testing.assert_allclose(np.array(out["action"]["data"]).reshape(3, 2), same["actions"], atol=1e-6)
    nested = body | {"inputs": [body["inputs"][0] | {"data": [[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]]}]}
    assert client.post(f"/v2/models/{MODEL}/infer", json=nested).json()["outputs"] == r.json()["outputs"]
    for bad, words in [
        ({"shape": [2, 2]}, "match the data"),
        ({"shape": [2, 3], "data": [0.0] * 6}, "expects 2 numbers"),
        ({"data": ["a"] * 6}, "must be numbers"),
        ({"name": "obs"}, "named 'observation'"),
        ({"datatype": "BYTES"}, "FP32"),
    ]:
        broken = body | {"inputs": [body["inputs"][0] | bad]}
        r = client.post(f"/v2/models/{MODEL}/infer", json=broken)
        assert r.status_code == 422 and words in r.json()["error"], (bad, r.text)
    assert client.post("/v2/models/nope/infer", json=body).status_code == 404


def test_tritonclient_http_infers_unchanged_in_json_and_binary(live_server):
    tritonclient = pytest.importorskip("tritonclient.http")
    obs = np.array([[0.1, 0.2], [0.3, -0.4], [1.0, 2.0]], np.float32)
    with httpx.Client(base_url=live_server) as http:
        same = http.post("/act", json={"observations": obs.tolist(), "steps": 1, "seed": 5}).json()
    client = tritonclient.InferenceServerClient(live_server.removeprefix("http://"))
    assert client.is_server_live() and client.is_server_ready() and client.is_model_ready(MODEL)
    assert client.get_model_metadata(MODEL)["inputs"][0]["shape"] == [-1, 2]
    for binary in (False, True):
        tensor = tritonclient.InferInput("observation", list(obs.shape), "FP32")
        tensor.set_data_from_numpy(obs, binary_data=binary)
        outputs = [tritonclient.InferRequestedOutput(n, binary_data=binary) for n in ("action", "q_value")]
        result = client.infer(MODEL, [tensor], outputs=outputs, request_id="r7", parameters={"steps": 1, "seed": 5})
        np.testing.assert_allclose(result.as_numpy("action"), same["actions"], atol=1e-6)
        np.testing.assert_allclose(result.as_numpy("q_value"), same["q_values"], rtol=1e-5, atol=1e-5)
        assert result.get_response()["id"] == "r7"
    # Only the outputs asked for; the default (no outputs) is both, binary with set_data_from_numpy's default.
    tensor = tritonclient.InferInput("observation", list(obs.shape), "FP32")
    tensor.set_data_from_numpy(obs)
    only = client.infer(MODEL, [tensor], outputs=[tritonclient.InferRequestedOutput("q_value")])
    assert only.as_numpy("action") is None and only.as_numpy("q_value").shape == (3,)
    both = client.infer(MODEL, [tensor])
    assert both.as_numpy("action").shape == (3, 2)


def _binary_body(header: dict, payload: bytes) -> tuple[bytes, dict]:
    head = json.dumps(header).encode()
    return head + payload, {"inference-header-content-length": str(len(head))}


@pytest.mark.parametrize(
    "header, payload, length, words",
    [
        (
            {"shape": [1, 2], "datatype": "FP32", "parameters": {"binary_data_size": 12}},
            b"\0" * 12,
            None,
            "needs 8 bytes",
        ),
        (
            {"shape": [1, 2], "datatype": "FP32", "parameters": {"binary_data_size": 8}},
            b"\0" * 4,
            None,
            "4 bytes follow",
        ),
        ({"shape": [1, 2], "datatype": "FP32"}, b"\0" * 8, None, "no binary_data_size"),
        (
            {"shape": [1, 2], "datatype": "FP32", "data": [0, 0], "parameters": {"binary_data_size": 8}},
            b"\0" * 8,
            None,
            "not both",
        ),
        (
            {"shape": [1, 2], "datatype": "FP32", "parameters": {"binary_data_size": 8}},
            b"\0" * 8,
            "999999",
            "within the body",
        ),
        ({"shape": [1, 2], "datatype": "FP32", "parameters": {"binary_data_size": 8}}, b"\0" * 8, "ten", "byte count"),
        # '²' passes str.isdigit, and int() refuses over 4300 digits: neither may be a 500.
        (
            {"shape": [1, 2], "datatype": "FP32", "parameters": {"binary_data_size": 8}},
            b"\0" * 8,
            b"\xb2",
            "byte count",
        ),
        ({"shape": [1, 2], "datatype": "FP32", "parameters": {"binary_data_size": 8}}, b"\0" * 8, "9" * 5000, "byte"),
        (
            {"shape": [1, 2], "datatype": "FP64", "parameters": {"binary_data_size": 8}},
            b"\0" * 8,
            None,
            "needs 16 bytes",
        ),
        (
            {"shape": [1, 2], "datatype": "FP32", "parameters": {"binary_data_size": 8}},
            np.array([np.nan, 0], "<f4").tobytes(),
            None,
            "finite",
        ),
    ],
)
def test_bad_binary_tensors_get_a_clear_422(client, header, payload, length, words):
    body, headers = _binary_body({"inputs": [{"name": "observation", **header}]}, payload)
    if length is not None:
        headers["inference-header-content-length"] = length
    r = client.post(f"/v2/models/{MODEL}/infer", content=body, headers=headers)
    assert r.status_code == 422 and words in r.json()["error"], r.text


def test_json_without_a_content_type_and_unknown_outputs(client):
    body = {"inputs": [{"name": "observation", "shape": [2], "datatype": "FP32", "data": [0.0, 0.0]}]}
    r = client.post(f"/v2/models/{MODEL}/infer", content=json.dumps(body).encode())  # no content-type
    assert r.status_code == 200 and r.json()["outputs"][0]["shape"] == [1, 2]
    r = client.post(f"/v2/models/{MODEL}/infer", json=body | {"outputs": [{"name": "velocity"}]})
    assert r.status_code == 422 and "outputs.0.name" in r.json()["error"]
    r = client.post(f"/v2/models/{MODEL}/infer", content=b"{not json")
    assert r.status_code == 422


def test_server_metadata_and_openapi_report_the_installed_version(client):
    from importlib.metadata import version

    expected = version("trfp")
    assert client.get("/v2").json()["version"] == expected
    assert client.get("/openapi.json").json()["info"]["version"] == expected


def test_repeated_outputs_and_unknown_fields_are_refused_by_name(client):
    tensor = {"name": "observation", "shape": [1, 2], "datatype": "FP32", "data": [0.0, 0.0]}
    cases = [
        ({"outputs": [{"name": "action"}, {"name": "action"}]}, "outputs.1.name", "each once"),  # as over gRPC
        ({"outputs": [{"name": "q_value"}, {"name": "action"}, {"name": "q_value"}]}, "outputs", ""),
        ({"paramters": {"steps": 1}}, "paramters", "Extra inputs"),
        ({"inputs": [tensor | {"contents": {"fp32_contents": [0.0, 0.0]}}]}, "inputs.0.contents", "Extra inputs"),
    ]
    for extra, field, words in cases:
        r = client.post(f"/v2/models/{MODEL}/infer", json={"inputs": [tensor]} | extra)
        assert r.status_code == 422 and r.json()["detail"][0]["field"] == field and words in r.json()["error"], r.text
    ok = client.post(f"/v2/models/{MODEL}/infer", json={"inputs": [tensor], "outputs": [{"name": "q_value"}]})
    assert ok.status_code == 200 and [o["name"] for o in ok.json()["outputs"]] == ["q_value"]
