"""The Open Inference Protocol v2 over gRPC, against a real server, with clients we did not write."""

from __future__ import annotations

import shutil
import socket
import subprocess

import grpc
import httpx
import numpy as np
import pytest

from protocol import method_path, oip
from tests.conftest import PYTHON, REPO, SERVED_MODEL, free_port, serve
from tests.conftest import grpc_call as call

MODEL = "MultiGoal-v0"
OBS = np.array([[0.1, 0.2], [0.3, -0.4], [1.0, 2.0]], np.float32)


@pytest.fixture(scope="module")
def servers(tmp_path_factory):
    """(HTTP URL, gRPC target, models dir) of one real server with gRPC on."""
    models = tmp_path_factory.mktemp("models")
    shutil.copytree(SERVED_MODEL, models / MODEL)
    port = free_port()
    with serve(models, TRFP_GRPC_PORT=str(port)) as url:
        yield url, f"127.0.0.1:{port}", models


def infer_request(obs=OBS, raw: bool = True, datatype: str = "FP32", **params) -> object:
    request = oip.ModelInferRequest(model_name=MODEL)
    tensor = request.inputs.add(name="observation", datatype=datatype, shape=list(obs.shape))
    dtype = "<f4" if datatype == "FP32" else "<f8"
    if raw:
        request.raw_input_contents.append(np.asarray(obs, dtype).tobytes())
    elif datatype == "FP32":
        tensor.contents.fp32_contents.extend(np.ravel(obs).tolist())
    else:
        tensor.contents.fp64_contents.extend(np.ravel(obs).tolist())
    for key, value in params.items():
        if isinstance(value, bool):
            request.parameters[key].bool_param = value
        else:
            request.parameters[key].int64_param = value
    return request


def act(url: str, obs=OBS, **body) -> dict:
    return httpx.post(f"{url}/act", json={"observations": np.asarray(obs).tolist(), **body}, timeout=30).json()


def test_tritonclient_grpc_acts_as_act_does(servers):
    tritonclient = pytest.importorskip("tritonclient.grpc")
    url, target, _ = servers
    same = act(url, steps=1, seed=5)
    client = tritonclient.InferenceServerClient(target)
    assert client.is_server_live() and client.is_server_ready() and client.is_model_ready(MODEL)
    assert not client.is_model_ready("nope")
    meta = client.get_model_metadata(MODEL, as_json=True)
    assert meta["inputs"][0] == {"name": "observation", "datatype": "FP32", "shape": ["-1", "2"]}
    assert client.get_server_metadata().name == "trfp"
    tensor = tritonclient.InferInput("observation", list(OBS.shape), "FP32")
    tensor.set_data_from_numpy(OBS)
    result = client.infer(MODEL, [tensor], request_id="r7", parameters={"steps": 1, "seed": 5})
    np.testing.assert_allclose(result.as_numpy("action"), same["actions"], atol=1e-6)
    np.testing.assert_allclose(result.as_numpy("q_value"), same["q_values"], rtol=1e-5, atol=1e-5)
    reply = result.get_response()
    assert reply.id == "r7" and reply.parameters["nfe"].int64_param == same["nfe"]
    assert reply.parameters["candidates"].int64_param == same["candidates"]
    # Only the outputs asked for.
    only = client.infer(MODEL, [tensor], outputs=[tritonclient.InferRequestedOutput("q_value")])
    assert only.as_numpy("action") is None and only.as_numpy("q_value").shape == (3,)
    # Errors are gRPC statuses with the field named.
    with pytest.raises(tritonclient.InferenceServerException, match="NOT_FOUND"):
        client.infer("nope", [tensor])
    client.close()


@pytest.mark.parametrize("raw, datatype", [(True, "FP32"), (False, "FP32"), (True, "FP64"), (False, "FP64")])
def test_raw_and_typed_contents_in_fp32_and_fp64_give_the_same_actions(servers, raw, datatype):
    url, target, _ = servers
    same = act(url, steps=4, candidates=2, deterministic=False, seed=11)
    reply = call(target, "ModelInfer", infer_request(raw=raw, datatype=datatype, steps=4, candidates=2,
                                                     deterministic=False, seed=11))  # fmt: skip
    actions = np.frombuffer(reply.raw_output_contents[0], "<f4").reshape(3, 2)
    np.testing.assert_allclose(actions, same["actions"], atol=1e-6)
    assert [o.name for o in reply.outputs] == ["action", "q_value"] and list(reply.outputs[0].shape) == [3, 2]


def test_an_id_of_256_characters_is_echoed(servers):
    _, target, _ = servers
    request = infer_request()
    request.id = "i" * 256  # the HTTP route's limit too
    assert call(target, "ModelInfer", request).id == "i" * 256


def test_one_observation_and_the_default_model(servers):
    _, target, _ = servers
    request = infer_request(OBS[0])
    request.model_name = ""  # the service's default, as /act
    reply = call(target, "ModelInfer", request)
    assert reply.model_name == MODEL and list(reply.outputs[0].shape) == [1, 2]
    assert call(target, "ModelMetadata", oip.ModelMetadataRequest()).name == MODEL


def _with(**changes):
    def change(request):
        for key, value in changes.items():
            if key == "raw":
                del request.raw_input_contents[:]
                request.raw_input_contents.extend(value)
            elif key == "tensor":
                for name, v in value.items():
                    if name == "shape":
                        del request.inputs[0].shape[:]
                        request.inputs[0].shape.extend(v)
                    else:
                        setattr(request.inputs[0], name, v)
            elif key == "param":
                name, kind, v = value
                setattr(request.parameters[name], kind, v)
            elif key == "inputs":
                request.inputs.add(name="observation", datatype="FP32", shape=[1, 2])
            elif key == "output":
                request.outputs.add(name=value)
            elif key == "typed":
                request.inputs[0].contents.int_contents.extend([1, 2])
            else:
                setattr(request, key, value)
        return request

    return change


def _stochastic_one_step(request):
    # The tail is trained only after the prefix: a one-step stochastic request has no plan.
    request.parameters["steps"].int64_param = 1
    request.parameters["deterministic"].bool_param = False
    return request


BAD = [
    (_stochastic_one_step, "INVALID_ARGUMENT", "stochastic request needs steps >= 2"),
    (_with(model_name="nope"), "NOT_FOUND", "unknown model 'nope'"),
    (_with(model_version="7"), "NOT_FOUND", "only version 1"),
    # A client's string echoed whole would overflow gRPC's 16 KB metadata limit.
    (_with(model_name="x" * 20_000), "NOT_FOUND", "unknown model '" + "x" * 64 + "'..."),
    (_with(model_version="v" * 20_000), "NOT_FOUND", "got '" + "v" * 64 + "'..."),
    (_with(model_name="m" * 20_000, model_version="2"), "NOT_FOUND", "model_version: model '" + "m" * 64 + "'..."),
    (_with(tensor={"shape": [1] * 20_000}), "INVALID_ARGUMENT", "inputs.0.shape: shape [1, 1,"),
    (_with(tensor={"shape": [1] * 2_000}), "INVALID_ARGUMENT", "inputs.0.shape: shape [1, 1,"),
    (_with(id="i" * 257), "INVALID_ARGUMENT", "id: must be at most 256 characters, got 257"),
    (_with(tensor={"name": "obs"}), "INVALID_ARGUMENT", "inputs.0.name"),
    (_with(tensor={"datatype": "INT32"}), "INVALID_ARGUMENT", "FP32 or FP64"),
    (_with(tensor={"shape": [3, 3]}), "INVALID_ARGUMENT", "needs 36 bytes"),
    (_with(tensor={"shape": [2, 3, 1]}), "INVALID_ARGUMENT", "inputs.0.shape"),
    (_with(tensor={"shape": [-1, 2]}), "INVALID_ARGUMENT", "inputs.0.shape"),
    (_with(tensor={"shape": [1 << 40, 2]}), "INVALID_ARGUMENT", "inputs.0.shape"),
    (_with(tensor={"shape": [3, 3]}, raw=[b"\0" * 36]), "INVALID_ARGUMENT", "expects 2 numbers"),
    (_with(raw=[b"\0" * 5]), "INVALID_ARGUMENT", "raw_input_contents.0"),
    (_with(raw=[b"\0" * 24, b"\0" * 24]), "INVALID_ARGUMENT", "raw_input_contents"),
    (_with(raw=[np.array([np.nan] * 6, "<f4").tobytes()]), "INVALID_ARGUMENT", "finite"),
    (_with(raw=[np.array([1e39] * 6, "<f8").tobytes()], tensor={"datatype": "FP64"}), "INVALID_ARGUMENT", "finite"),
    (_with(raw=[], typed=True), "INVALID_ARGUMENT", "fp32_contents"),
    (_with(typed=True), "INVALID_ARGUMENT", "not both"),
    (_with(raw=[]), "INVALID_ARGUMENT", "does not match"),
    (_with(inputs=True), "INVALID_ARGUMENT", "exactly one input"),
    (_with(output="velocity"), "INVALID_ARGUMENT", "outputs.0.name"),
    (_with(param=("stepz", "int64_param", 1)), "INVALID_ARGUMENT", "parameters.stepz"),
    (_with(param=("steps", "int64_param", 0)), "INVALID_ARGUMENT", "parameters.steps"),
    (_with(param=("steps", "string_param", "4")), "INVALID_ARGUMENT", "int64_param"),
    (_with(param=("seed", "int64_param", -1)), "INVALID_ARGUMENT", "parameters.seed"),
    (_with(param=("deterministic", "int64_param", 1)), "INVALID_ARGUMENT", "bool_param"),
    (_with(param=("steps", "int64_param", 33)), "RESOURCE_EXHAUSTED", "parameters.steps: steps must be at most 32"),
    (_with(param=("candidates", "int64_param", 65)), "RESOURCE_EXHAUSTED", "parameters.candidates: candidates"),
    (_with(tensor={"shape": [1025, 2]}, raw=[b"\0" * 8200]), "RESOURCE_EXHAUSTED", "at most"),
]


@pytest.mark.parametrize("bad, code, words", BAD)
def test_bad_requests_get_a_clear_status_and_the_server_stays_up(servers, bad, code, words):
    _, target, _ = servers
    with pytest.raises(grpc.RpcError) as caught:
        call(target, "ModelInfer", bad(infer_request()))
    assert caught.value.code().name == code and words in caught.value.details(), caught.value.details()
    assert len(caught.value.details()) < 500  # client input is quoted cut
    assert call(target, "ServerLive", oip.ServerLiveRequest()).live


def test_junk_bytes_never_crash_the_server(servers):
    _, target, _ = servers
    rng = np.random.default_rng(0)
    with grpc.insecure_channel(target) as channel:
        stub = channel.unary_unary(method_path("ModelInfer"))  # bytes in, bytes out
        codes = set()
        for size in (0, 1, 7, 64, 1000):
            for _ in range(5):
                try:
                    stub(rng.bytes(size), timeout=10)
                    codes.add("OK")
                except grpc.RpcError as exc:
                    codes.add(exc.code().name)
    assert codes <= {"OK", "INVALID_ARGUMENT", "NOT_FOUND"}, codes  # never INTERNAL
    assert call(target, "ServerLive", oip.ServerLiveRequest()).live


def test_reloads_and_metrics_are_shared_with_http(servers):
    url, target, models = servers
    from model_format import ONNX_FILES, read_card, write_model_folder

    card = read_card(models / MODEL)
    blobs = {n: (models / MODEL / n).read_bytes() for n in ONNX_FILES}
    write_model_folder(models / "second", card.model_copy(update={"name": "second"}), blobs)
    try:
        assert not call(target, "ModelReady", oip.ModelReadyRequest(name="second")).ready
        assert httpx.post(f"{url}/models/reload", timeout=30).status_code == 200
        assert call(target, "ModelReady", oip.ModelReadyRequest(name="second")).ready
    finally:
        shutil.rmtree(models / "second")
        httpx.post(f"{url}/models/reload", timeout=30)
    call(target, "ModelInfer", infer_request())
    text = httpx.get(f"{url}/metrics").text
    assert 'trfp_requests_total{route="/inference.GRPCInferenceService/ModelInfer",status="OK"}' in text
    assert 'route="/inference.GRPCInferenceService/ModelInfer",status="INVALID_ARGUMENT"' in text


def test_the_key_is_checked_before_the_message_is_read(model_dir):
    port = free_port()
    target = f"127.0.0.1:{port}"
    with serve(model_dir, TRFP_GRPC_PORT=str(port), TRFP_API_KEY="sekret", TRFP_MAX_WORK="1000",
               TRFP_MAX_BODY_BYTES="4096") as url:  # fmt: skip
        assert call(target, "ServerLive", oip.ServerLiveRequest()).live  # health: open
        assert call(target, "ServerReady", oip.ServerReadyRequest()).ready
        for method, request in (
            ("ModelMetadata", oip.ModelMetadataRequest(name=MODEL)),
            ("ModelInfer", infer_request()),
        ):
            for metadata in (
                None,
                (("x-api-key", "wrong"),),
                (("authorization", "Bearer wrong"),),
                (("x-api-key", "wrong"), ("x-api-key", "sekret")),  # sent twice: refused, whichever comes first
                (("x-api-key", "sekret"), ("x-api-key", "wrong")),
            ):
                with pytest.raises(grpc.RpcError) as caught:
                    call(target, method, request, metadata=metadata)
                assert caught.value.code() == grpc.StatusCode.UNAUTHENTICATED and "API key" in caught.value.details()
        # Junk bytes without the key are refused unread (UNAUTHENTICATED, not INVALID_ARGUMENT).
        with grpc.insecure_channel(target) as channel, pytest.raises(grpc.RpcError) as caught:
            channel.unary_unary(method_path("ModelInfer"))(b"\xff\xff junk", timeout=10)
        assert caught.value.code() == grpc.StatusCode.UNAUTHENTICATED
        # Paths a client makes up are counted under one label, not one series each.
        with grpc.insecure_channel(target) as channel:
            for junk in ("/x/aaaa", "/x/bbbb"):
                with pytest.raises(grpc.RpcError):
                    channel.unary_unary(junk)(b"", timeout=10)
        key = (("x-api-key", "sekret"),)
        metrics = httpx.get(f"{url}/metrics", headers={"x-api-key": "sekret"}).text
        assert "/x/" not in metrics and 'route="unmatched",status="UNAUTHENTICATED"} 2.0' in metrics
        assert call(target, "ModelInfer", infer_request(), metadata=key).model_name == MODEL
        assert call(target, "ModelInfer", infer_request(), metadata=(("authorization", "Bearer sekret"),)).outputs
        # The work limit and the message size limit.
        with pytest.raises(grpc.RpcError) as caught:
            call(target, "ModelInfer", infer_request(np.zeros((100, 2)), steps=4, candidates=8), metadata=key)
        assert caught.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "TRFP_MAX_WORK" in caught.value.details()
        with pytest.raises(grpc.RpcError) as caught:
            call(target, "ModelInfer", infer_request(np.zeros((1000, 2))), metadata=key)
        assert caught.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED


def test_a_request_past_its_deadline_gets_deadline_exceeded(model_dir):
    port = free_port()
    target = f"127.0.0.1:{port}"
    env = {"TRFP_REQUEST_TIMEOUT_S": "0.001", "TRFP_MAX_WORK": "100000000"}
    with serve(model_dir, TRFP_GRPC_PORT=str(port), **env):
        heavy = infer_request(np.zeros((1024, 2), np.float32), steps=32, candidates=16, deterministic=False)
        with pytest.raises(grpc.RpcError) as caught:
            call(target, "ModelInfer", heavy)
        assert caught.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        assert "TRFP_REQUEST_TIMEOUT_S" in caught.value.details()
        assert call(target, "ModelInfer", infer_request(steps=1)).outputs  # cheap requests still answer


def test_a_taken_grpc_port_stops_startup_in_one_line(model_dir):
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        proc = subprocess.run(
            [PYTHON, "-m", "uvicorn", "service.app:app", "--port", str(free_port())],
            cwd=REPO,
            env={"PATH": "/usr/bin:/bin", "TRFP_MODEL_DIR": str(model_dir), "TRFP_GRPC_PORT": str(port)},
            capture_output=True,
            text=True,
            timeout=60,
        )
    output = proc.stdout + proc.stderr
    assert proc.returncode != 0 and "TRFP_GRPC_PORT" in output and "Traceback" not in output, output


def test_the_protocol_descriptor_set_is_compiled_from_the_proto(tmp_path):
    protoc = pytest.importorskip("grpc_tools.protoc")
    from protocol import DESCRIPTOR_SET, PROTO

    out = tmp_path / "set.binpb"
    rel = PROTO.relative_to(REPO)
    assert protoc.main(["protoc", f"-I{REPO}", f"--descriptor_set_out={out}", str(rel)]) == 0
    assert out.read_bytes() == DESCRIPTOR_SET.read_bytes(), "protocol/ is stale: run make proto"


def test_every_domain_error_has_an_http_and_a_grpc_status():
    # A refusal without a mapping would surface as a 500 / INTERNAL instead of its status.
    from service.errors import ServiceError, http_status
    from service.grpc_server import grpc_status

    kinds = ServiceError.__subclasses__()
    assert len(kinds) >= 8
    for kind in kinds:
        error = kind("x")
        assert 400 <= http_status(error) < 600 and grpc_status(error) != grpc.StatusCode.OK, kind


def test_a_call_without_the_key_is_refused_before_its_message_arrives(model_dir):
    import threading

    port = free_port()
    target = f"127.0.0.1:{port}"
    stop = threading.Event()

    def silent():  # a client that opens the call and never sends its message
        stop.wait()
        return
        yield

    with serve(model_dir, TRFP_GRPC_PORT=str(port), TRFP_API_KEY="sekret"):
        channels = [grpc.insecure_channel(target) for _ in range(6)]
        try:
            calls = [
                channels[i % 6]
                .stream_unary(method_path("ModelInfer"))
                .future(silent(), metadata=(("x-api-key", "wrong"),), timeout=20)
                for i in range(520)  # more than the server's 512 concurrent RPCs
            ]
            codes = {call.exception(timeout=10).code() for call in calls}
            assert codes == {grpc.StatusCode.UNAUTHENTICATED}  # each refused with its message still unsent
            assert call(target, "ServerLive", oip.ServerLiveRequest(), timeout=5).live
            assert call(target, "ServerReady", oip.ServerReadyRequest(), timeout=5).ready
        finally:
            stop.set()
            for channel in channels:
                channel.close()


def test_a_reload_past_the_grpc_message_limit_fixed_at_startup_is_warned_about(model_dir, tmp_path):
    from tests.conftest import server_process

    port = free_port()
    log = tmp_path / "server.log"
    with server_process(model_dir, log=log, TRFP_GRPC_PORT=str(port)) as (url, _proc):
        shutil.copytree(REPO / "models" / "Walker2d-v5", model_dir / ".Walker2d-v5.tmp")
        (model_dir / ".Walker2d-v5.tmp").rename(model_dir / "Walker2d-v5")  # atomically, as export does
        assert httpx.post(f"{url}/models/reload", timeout=60).status_code == 200
        request = infer_request(np.zeros((100, 17), np.float32))
        request.model_name = "Walker2d-v5"
        assert call(f"127.0.0.1:{port}", "ModelInfer", request).model_name == "Walker2d-v5"  # served, within the limit
    text = log.read_text()
    assert "messages up to 131072 bytes (fixed until a restart)" in text  # 1024 x 2 x 32 + 64 KiB
    warned = [line for line in text.splitlines() if "WARNING" in line and "gRPC message size limit" in line]
    assert len(warned) == 1 and "model Walker2d-v5 serves" in warned[0], text[-2000:]  # not MultiGoal-v0
    assert "143360 bytes" in warned[0] and "TRFP_MAX_BODY_BYTES" in warned[0]
