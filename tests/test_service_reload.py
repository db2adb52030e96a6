"""Loading and reloading model folders: corrupt or tampered folders are refused while the
others load, and a reload never answers from a half-loaded model (requests see the old
version or the new one, whole; a folder rewritten while it loads cannot mix two versions)."""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from model_format import CARD_FILE, ONNX_FILES
from tests.conftest import post

MODEL = "MultiGoal-v0"
OBS = [[0.1, 0.2], [-0.3, 0.4]]


def other_version(folder: Path, dest: Path) -> Path:
    """A copy of the model folder with every float weight halved: the same shapes and card,
    other actions (a new version of the same model, as a retraining would give)."""
    onnx = pytest.importorskip("onnx")
    from onnx import numpy_helper

    shutil.copytree(folder, dest)
    card = json.loads((dest / CARD_FILE).read_text())
    for name in ONNX_FILES:
        graph = onnx.load(str(dest / name))
        for init in graph.graph.initializer:
            array = numpy_helper.to_array(init)
            if array.dtype == np.float32 and array.size > 1:
                init.CopyFrom(numpy_helper.from_array(array * np.float32(0.5), init.name))
        onnx.save(graph, str(dest / name))
        card["files"][name] = hashlib.sha256((dest / name).read_bytes()).hexdigest()
    card["training"]["wall_time_s"] = card["training"].get("wall_time_s", 0) + 1  # another card
    (dest / CARD_FILE).write_text(json.dumps(card))
    return dest


def install(version: Path, folder: Path, card_last: bool = True) -> None:
    """Copy ``version`` over ``folder`` file by file, the card last (as ``cp`` or rsync of a
    new version might): the folder is half old, half new while it runs."""
    for name in ONNX_FILES:
        shutil.copyfile(version / name, folder / name)
    if card_last:
        shutil.copyfile(version / CARD_FILE, folder / CARD_FILE)


def actions(registry, seed: int = 0) -> np.ndarray:
    policy = registry.models[MODEL]
    return policy.act(np.asarray(OBS, np.float32), 1, 4, True, seed=seed).actions


@pytest.fixture
def versions(model_dir, tmp_path):
    """(serving folder holding version A, a copy of A, version B)."""
    a = tmp_path / "a" / MODEL
    shutil.copytree(model_dir / MODEL, a)
    return model_dir / MODEL, a, other_version(a, tmp_path / "b" / MODEL)


def references(a: Path, b: Path) -> tuple[np.ndarray, np.ndarray]:
    from service.registry import ModelRegistry

    out = []
    for folder in (a, b):
        registry = ModelRegistry(folder.parent, 1, MODEL)
        registry.load_all()
        out.append(actions(registry))
    assert not np.allclose(out[0], out[1]), "the two versions must act differently"
    return out[0], out[1]


def test_a_folder_rewritten_while_it_loads_gives_one_whole_version(versions, monkeypatch):
    from model_format import runtime
    from service.registry import ModelRegistry

    serving, a, b = versions
    ref_a, ref_b = references(a, b)
    registry = ModelRegistry(serving.parent, 1, MODEL)
    registry.load_all()
    np.testing.assert_array_equal(actions(registry), ref_a)
    install(b, serving)
    original = runtime.Sessions.load

    def copy_lands_meanwhile(*args, **kwargs):
        # Version A's graphs land on disk after the loader checked B's: a loader that read
        # the files a second time would serve A's graphs under B's card, and never notice.
        install(a, serving, card_last=False)
        return original(*args, **kwargs)

    monkeypatch.setattr(runtime.Sessions, "load", copy_lands_meanwhile)
    registry.load_all()
    assert registry.refused == {}
    np.testing.assert_array_equal(actions(registry), ref_b)


def test_requests_during_reloads_get_the_old_or_the_new_version(versions, monkeypatch):
    from service.app import create_app

    serving, a, b = versions
    ref_a, ref_b = references(a, b)
    monkeypatch.setenv("TRFP_MODEL_DIR", str(serving.parent))
    monkeypatch.setenv("TRFP_BATCHING", "false")
    answers, reloads, stop = [], [], threading.Event()
    with TestClient(create_app()) as client:

        def switch_versions():
            for i in range(30):
                install(b if i % 2 == 0 else a, serving)  # not atomic: reloads may catch it half copied
                reloads.append(client.post("/models/reload").status_code)
            stop.set()

        switcher = threading.Thread(target=switch_versions)
        switcher.start()
        while not stop.is_set() or not answers:
            r = client.post("/act", json={"model": MODEL, "observations": OBS, "steps": 1, "seed": 0})
            answers.append((r.status_code, r.json().get("actions")))
        switcher.join()
    assert set(reloads) == {200}
    assert {status for status, _ in answers} == {200}, answers[:3]
    seen = {"a": 0, "b": 0}
    for _, got in answers:
        got = np.asarray(got, np.float32)
        if np.allclose(got, ref_a, atol=1e-6):
            seen["a"] += 1
        else:
            np.testing.assert_allclose(got, ref_b, atol=1e-6)  # B, whole, or a mix: fail
            seen["b"] += 1
    assert seen["b"] > 0, seen  # the reloads did take effect


def test_corrupt_and_tampered_folders_are_refused_and_others_load(model_dir, monkeypatch, caplog):
    import shutil

    shutil.copytree(model_dir / MODEL, model_dir / "tampered")
    (model_dir / "tampered" / "critic.onnx").write_bytes(b"\x00" * 100)
    (model_dir / "broken").mkdir()
    (model_dir / "broken" / "model.json").write_text("{")
    monkeypatch.setenv("TRFP_MODEL_DIR", str(model_dir))
    from service.app import create_app

    app = create_app()

    with caplog.at_level(logging.ERROR, logger="trfp.service"), TestClient(app) as c:
        listing = c.get("/models").json()
        assert [m["name"] for m in listing["models"]] == [MODEL]
        assert "sha256" in listing["refused"]["tampered"] and "JSON" in listing["refused"]["broken"]
        assert post(c, observation=[0.0, 0.0]).status_code == 200
        assert post(c, observation=[0.0, 0.0], model="tampered").status_code == 404
    logged = caplog.text
    assert "refused model folder tampered" in logged and "refused model folder broken" in logged


def test_not_ready_without_models(tmp_path, monkeypatch):
    monkeypatch.setenv("TRFP_MODEL_DIR", str(tmp_path))
    from service.app import create_app

    app = create_app()

    with TestClient(app) as c:
        assert c.get("/healthz").status_code == 200
        assert c.get("/readyz").status_code == 503
        r = post(c, observation=[0.0, 0.0])
        assert r.status_code == 404 and "loaded: none" in r.json()["error"]


def test_reload_picks_up_new_and_replaced_models_and_keeps_the_old_when_refused(model_dir, monkeypatch):
    from model_format import ONNX_FILES, read_card, write_model_folder

    monkeypatch.setenv("TRFP_MODEL_DIR", str(model_dir))
    from service.app import create_app

    app = create_app()

    source = model_dir / MODEL
    card = read_card(source)
    blobs = {n: (source / n).read_bytes() for n in ONNX_FILES}
    with TestClient(app) as c:
        before = post(c, observation=[0.3, 0.3], seed=1).json()
        write_model_folder(model_dir / "second", card.model_copy(update={"name": "second"}), blobs)
        listing = c.post("/models/reload").json()
        assert [m["name"] for m in listing["models"]] == [MODEL, "second"]
        assert post(c, observation=[0.3, 0.3], seed=1, model="second").json()["action"] == before["action"]
        # A replaced folder that is corrupt is refused; the old version keeps serving.
        (source / "policy.onnx").write_bytes(b"garbage")
        (source / "model.json").write_text((source / "model.json").read_text().replace('"seed": 0', '"seed": 9'))
        listing = c.post("/models/reload").json()
        assert MODEL in listing["refused"] and MODEL in [m["name"] for m in listing["models"]]
        assert post(c, observation=[0.3, 0.3], seed=1).json()["action"] == before["action"]
        # A removed folder is dropped.
        import shutil

        shutil.rmtree(model_dir / "second")
        assert "second" not in [m["name"] for m in c.post("/models/reload").json()["models"]]


def test_reload_needs_the_api_key(model_dir, monkeypatch):
    monkeypatch.setenv("TRFP_MODEL_DIR", str(model_dir))
    monkeypatch.setenv("TRFP_API_KEY", "k")
    from service.app import create_app

    app = create_app()

    with TestClient(app) as c:
        assert c.post("/models/reload").status_code == 401
        assert c.post("/models/reload", headers={"x-api-key": "k"}).status_code == 200
        # With a key, only the health routes stay open unless TRFP_PUBLIC_PATHS opens more.
        for path in ("/metrics", "/docs", "/openapi.json", "/models", "/v2"):
            assert c.get(path).status_code == 401, path
            assert c.get(path, headers={"x-api-key": "k"}).status_code == 200, path
        for path in ("/healthz", "/readyz", "/v2/health/live", "/v2/health/ready"):
            assert c.get(path).status_code == 200, path
    monkeypatch.setenv("TRFP_PUBLIC_PATHS", '["/metrics", "/doc*"]')
    with TestClient(create_app()) as c:
        assert c.get("/metrics").status_code == 200 and c.get("/docs").status_code == 200
        assert c.get("/openapi.json").status_code == 401
