"""The Open Inference Protocol v2 routes."""

from __future__ import annotations

import numpy as np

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
