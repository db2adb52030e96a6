"""Clients against a real uvicorn server on 127.0.0.1, run as a user would."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from clients.remote import GrpcPolicy, HttpPolicy, RemotePolicyError, remote_policy
from clients.rollout import make_vector_env, run_episodes, run_vector_episodes
from tests.conftest import REPO, SERVED_MODEL, free_port, run_module, serve

SHIPPED = REPO / "models"
EVAL = [sys.executable, str(REPO / "clients" / "eval.py")]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """Serves the shipped MultiGoal-v0, InvertedPendulum-v5 and Walker2d-v5 models."""
    models = tmp_path_factory.mktemp("served")
    shutil.copytree(SERVED_MODEL, models / SERVED_MODEL.name)
    for name in ("InvertedPendulum-v5", "Walker2d-v5"):
        if (SHIPPED / name).is_dir():
            shutil.copytree(SHIPPED / name, models / name)
    with serve(models) as url:
        yield url


def eval_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*EVAL, *args], cwd=REPO, capture_output=True, text=True, timeout=300)


def test_eval_cli_multigoal_reports_returns_latency_and_goals(server):
    proc = eval_cli("--env", "MultiGoal-v0", "--url", server, "--episodes", "3", "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["episodes"] == 3 and len(summary["returns"]) == 3
    assert summary["nfe"] == 7 * 4 and summary["steps"] == 4 and summary["candidates"] == 4
    assert summary["latency_ms_p50"] > 0 and summary["latency_ms_p99"] >= summary["latency_ms_p50"]
    assert sum(summary["goals_reached"].values()) == 3
    assert summary["act_requests"] == sum(summary["lengths"])


@pytest.mark.parametrize("extra", [[], ["--num-envs", "2"], ["--stochastic", "--steps", "2"]])
def test_eval_cli_same_seed_same_episodes(server, extra):
    args = ["--env", "MultiGoal-v0", "--url", server, "--episodes", "2", "--steps", "1", "--json", *extra]
    first, again, other = (eval_cli(*args, "--seed", seed) for seed in ("3", "3", "4"))
    assert first.returncode == again.returncode == other.returncode == 0, first.stderr
    returns = [json.loads(p.stdout)["returns"] for p in (first, again, other)]
    assert returns[0] == returns[1] and returns[0] != returns[2]


def test_eval_cli_human_output_with_options(server):
    args = ["--env", "MultiGoal-v0", "--url", server, "--episodes", "2", "--steps", "2", "--candidates", "2"]
    proc = eval_cli(*args, "--stochastic", "--num-envs", "2")
    assert proc.returncode == 0, proc.stderr
    assert "K=2 N=2 stochastic, NFE 6 per action" in proc.stdout  # a Heun prefix step and the tail's
    assert "return" in proc.stdout and "p50" in proc.stdout and "goals" in proc.stdout


@pytest.mark.skipif(not (SHIPPED / "InvertedPendulum-v5").is_dir(), reason="no shipped InvertedPendulum-v5")
def test_eval_cli_shipped_mujoco_model(server):
    proc = eval_cli("--env", "InvertedPendulum-v5", "--url", server, "--episodes", "2", "--steps", "1", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["return_mean"] == pytest.approx(1000.0)


@pytest.mark.skipif(not (SHIPPED / "Walker2d-v5").is_dir(), reason="no shipped Walker2d-v5")
def test_eval_cli_shipped_default_walker2d_is_the_in_process_episode(server):
    # The README's command with the shipped default model (one-step protocol, one seeded
    # episode) against the same episode acted in process: env seed 0, each step's noise
    # seed drawn from default_rng(0), as clients.rollout draws them. Served actions come
    # back as JSON floats that hold the float32 values exactly, so the returns are equal.
    from envs import make_env
    from envs import run_episodes as run_env_episodes
    from model_format.runtime import OnnxPolicy

    proc = eval_cli("--env", "Walker2d-v5", "--url", server, "--episodes", "1", "--steps", "1", "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["nfe"] == 4 and summary["model"] == "Walker2d-v5"
    policy, env, noise_seeds = OnnxPolicy(SHIPPED / "Walker2d-v5"), make_env("Walker2d-v5"), np.random.default_rng(0)
    card = policy.card.sampler

    def act(obs):
        seed = int(noise_seeds.integers(2**31))
        return policy.act(obs[None].astype(np.float32), 1, card.default_candidates, True, seed).actions[0]

    (episode,) = run_env_episodes(env, act, 1, 0)
    env.close()
    assert (
        summary["return_mean"] == episode.ret and summary["return_mean"] > 100
    )  # random actions: at most 23 over 20 episodes


class NotOurs(BaseHTTPRequestHandler):
    """A web server that is not a trfp service."""

    def do_GET(self):  # noqa: N802 - the stdlib's name
        self.send_response(404)
        self.send_header("content-type", "text/html")
        self.end_headers()
        self.wfile.write(b"<html>nothing here</html>")

    def log_message(self, *_args):
        pass


def test_eval_cli_errors_are_one_line_and_exit_2(server, model_dir):
    other = HTTPServer(("127.0.0.1", free_port()), NotOurs)
    threading.Thread(target=other.serve_forever, daemon=True).start()
    cases = [
        (["--env", "MultiGoal-v0", "--url", f"http://127.0.0.1:{free_port()}"], "cannot reach the policy service"),
        (["--env", "MultiGoal-v0", "--url", f"http://127.0.0.1:{other.server_port}"], "not a trfp policy service"),
        (["--env", "MultiGoal-v0", "--url", server, "--model", "nope"], "unknown model 'nope'"),
        (["--env", "NoSuchEnv-v0", "--url", server], "unknown or unusable env id 'NoSuchEnv-v0'"),
        (["--env", "Hopper-v5", "--url", server, "--model", "MultiGoal-v0"], "takes 2 observation values"),
        (["--env", "MultiGoal-v0", "--url", server, "--seed", "-1"], "--seed must be 0 or more"),
    ]
    try:
        for args, words in cases:
            proc = eval_cli(*args, "--episodes", "1")
            assert proc.returncode == 2, (args, proc.stderr)
            lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
            assert len(lines) == 1 and words in lines[0], proc.stderr
            assert "Traceback" not in proc.stderr
    finally:
        other.shutdown()
    with serve(model_dir, TRFP_API_KEY="k") as url:
        proc = eval_cli("--env", "MultiGoal-v0", "--url", url, "--episodes", "1")
        assert proc.returncode == 2 and "refused the API key (401)" in proc.stderr
        ok = eval_cli("--env", "MultiGoal-v0", "--url", url, "--episodes", "1", "--api-key", "k")
        assert ok.returncode == 0, ok.stderr


def test_remote_policy_predict_and_batch(server):
    import envs.multigoal  # noqa: F401  (registers MultiGoal-v0)

    env = gym.make("MultiGoal-v0")
    with HttpPolicy(server, model="MultiGoal-v0", steps=2, candidates=3, env=env) as policy:
        action = policy.predict(np.zeros(2))
        assert action.shape == (2,) and policy.nfe == (2 + 1) * 3
        batch = policy.predict_batch(np.zeros((5, 2)), seed=1)
        assert batch.shape == (5, 2) and (np.abs(batch) <= 1).all()
        first = policy.predict(np.zeros(2), seed=1)
        np.testing.assert_allclose(first, batch[0])
        results = run_episodes(env, policy, 2, seed=0)
        assert len(results) == 2 and all(r.length >= 1 for r in results)
    with pytest.raises(RemotePolicyError, match="takes 2 observation values"):
        HttpPolicy(server, model="MultiGoal-v0", env=gym.make("Hopper-v5"))


def test_remote_policy_raw_encoding_matches_json(server):
    obs = np.random.default_rng(0).standard_normal((4, 2))
    with (
        HttpPolicy(server, model="MultiGoal-v0", steps=2, candidates=3) as as_json,
        HttpPolicy(server, model="MultiGoal-v0", steps=2, candidates=3, encoding="raw") as as_raw,
    ):
        np.testing.assert_allclose(as_raw.predict_batch(obs, seed=3), as_json.predict_batch(obs, seed=3), atol=1e-6)
        np.testing.assert_allclose(as_raw.predict(obs[0], seed=3), as_json.predict(obs[0], seed=3), atol=1e-6)
        assert as_raw.nfe == as_json.nfe == (2 + 1) * 3 and as_raw.served["steps"] == 2
        with pytest.raises(RemotePolicyError, match="expects 2 numbers"):
            as_raw.predict_batch(np.zeros((2, 3)))
    with pytest.raises(RemotePolicyError, match="encoding must be"):
        HttpPolicy(server, encoding="msgpack")
    proc = eval_cli("--env", "MultiGoal-v0", "--url", server, "--episodes", "2", "--encoding", "raw", "--json")
    assert proc.returncode == 0, proc.stderr


def test_remote_policy_over_grpc_matches_http(grpc_server):
    url, target = grpc_server
    obs = np.random.default_rng(0).standard_normal((4, 2))
    with (
        HttpPolicy(url, model="MultiGoal-v0", steps=2, candidates=3, deterministic=False) as over_http,
        GrpcPolicy(target, model="MultiGoal-v0", steps=2, candidates=3, deterministic=False) as g,
    ):
        np.testing.assert_allclose(g.predict_batch(obs, seed=3), over_http.predict_batch(obs, seed=3), atol=1e-6)
        np.testing.assert_allclose(g.predict(obs[0], seed=3), over_http.predict(obs[0], seed=3), atol=1e-6)
        assert g.nfe == over_http.nfe and g.served == over_http.served and len(g.latencies_s) == 2
        with pytest.raises(RemotePolicyError, match="expects 2 numbers"):
            g.predict_batch(np.zeros((2, 3)))
    with remote_policy(target, "grpc") as default:  # no model named: the service's default
        assert isinstance(default, GrpcPolicy) and default.model == "MultiGoal-v0" and default.obs_dim == 2
    with pytest.raises(RemotePolicyError, match="transport must be 'http' or 'grpc', got 'udp'"):
        remote_policy(target, "udp")
    with pytest.raises(RemotePolicyError, match="cannot reach the gRPC service"):
        GrpcPolicy(f"127.0.0.1:{free_port()}", timeout_s=2)
    with pytest.raises(RemotePolicyError, match="host:port"):
        GrpcPolicy(url)
    with pytest.raises(RemotePolicyError, match="unknown model"):
        GrpcPolicy(target, model="nope")


def test_eval_cli_over_grpc_gives_the_http_episodes(grpc_server):
    url, target = grpc_server
    args = ["--env", "MultiGoal-v0", "--episodes", "2", "--steps", "1", "--json"]
    over_http = eval_cli(*args, "--url", url)
    over_grpc = eval_cli(*args, "--url", target, "--transport", "grpc")
    assert over_http.returncode == over_grpc.returncode == 0, over_grpc.stderr
    first, second = json.loads(over_http.stdout), json.loads(over_grpc.stdout)
    assert first["returns"] == second["returns"] and second["transport"] == "grpc"
    refused = eval_cli(*args, "--url", target, "--transport", "grpc", "--encoding", "raw")
    assert refused.returncode == 2 and "--encoding is for HTTP" in refused.stderr


@pytest.mark.skipif(shutil.which("node") is None or shutil.which("npm") is None, reason="node/npm not installed")
def test_node_grpc_example(grpc_server):
    _, target = grpc_server
    example = REPO / "clients/examples/grpc"
    if not (example / "node_modules").is_dir():
        install = subprocess.run(["npm", "ci", "--no-audit", "--no-fund"], cwd=example, capture_output=True,
                                 text=True, timeout=300)  # fmt: skip
        if install.returncode != 0:
            pytest.skip(f"npm ci failed (no registry?): {install.stderr.strip()[-300:]}")
    proc = subprocess.run(["node", str(example / "act.mjs"), target, "MultiGoal-v0"], capture_output=True,
                          text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    body = json.loads(proc.stdout)
    assert body["model"] == "MultiGoal-v0" and len(body["action"]) == 2 and body["nfe"] == 4


def test_vector_env_one_request_per_step(server):
    envs = make_vector_env("MultiGoal-v0", 3)
    with HttpPolicy(server, model="MultiGoal-v0", env=envs) as policy:
        results = run_vector_episodes(envs, policy, 5, seed=0)
        steps = max(r.length for r in results)
        assert len(results) == 5
        assert len(policy.latencies_s) >= steps  # one /act per vector step, not per sub-env
        assert len(policy.latencies_s) < sum(r.length for r in results)
    envs.close()


def test_curl_example(server):
    proc = subprocess.run(
        [str(REPO / "clients/examples/act.sh"), server, "MultiGoal-v0", "[0.5, -0.5]"],  # run as users do: executable
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert len(json.loads(proc.stdout)["action"]) == 2


@pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed")
def test_node_example(server):
    proc = subprocess.run(
        ["node", str(REPO / "clients/examples/act.mjs"), server, "MultiGoal-v0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    body = json.loads(proc.stdout)
    assert body["model"] == "MultiGoal-v0" and len(body["action"]) == 2


def test_record_video_of_an_env_that_cannot_render_is_refused(server, tmp_path):
    videos = tmp_path / "videos"
    proc = eval_cli("--env", "MultiGoal-v0", "--url", server, "--episodes", "1", "--record-video", str(videos))
    assert proc.returncode == 2 and "cannot render frames" in proc.stderr and "Traceback" not in proc.stderr
    (tmp_path / "afile").write_text("keep me")
    proc = eval_cli("--env", "InvertedPendulum-v5", "--url", server, "--record-video", str(tmp_path / "afile"))
    assert proc.returncode == 2 and "is a file; name a folder for the videos" in proc.stderr, proc.stderr
    assert (tmp_path / "afile").read_text() == "keep me"


@pytest.mark.skipif(not (SHIPPED / "InvertedPendulum-v5").is_dir(), reason="no shipped InvertedPendulum-v5")
def test_record_video_writes_an_mp4(server, tmp_path):
    videos = tmp_path / "videos"
    args = ["--env", "InvertedPendulum-v5", "--url", server, "--episodes", "1", "--steps", "1", "--json"]
    proc = eval_cli(*args, "--record-video", str(videos))
    if proc.returncode == 2 and "cannot render frames here" in proc.stderr:
        pytest.skip(f"no headless OpenGL here: {proc.stderr.strip()}")
    assert proc.returncode == 0, proc.stderr
    (video,) = json.loads(proc.stdout)["videos"]
    assert Path(video).stat().st_size > 1000
    # and the README's GIF is made from such a video
    from PIL import Image

    gif = tmp_path / "episode.gif"
    made = run_module("tools.episode_gif", video, "--out", str(gif), "--seconds", "1", "--fps", "10", "--width", "64")
    assert made.returncode == 0 and "wrote" in made.stdout, made.stderr
    with Image.open(gif) as image:
        assert image.width == 64 and 1 <= image.n_frames <= 10 and image.info["loop"] == 0


# Run in a child process: MuJoCo picks its OpenGL backend (MUJOCO_GL) when first imported.
FOLLOW_SCRIPT = """
import json, sys
import gymnasium as gym
import mujoco
from gymnasium.envs.mujoco.walker2d_v5 import Walker2dEnv
from clients.eval import make_eval_env
from envs import UsageError, make_env

class FixedArguments(Walker2dEnv):  # a custom env that takes no camera_name
    def __init__(self, render_mode=None):
        super().__init__(render_mode=render_mode)

gym.register("FixedArguments-v0", entry_point=FixedArguments, max_episode_steps=1000)

def body_pixels(frame):  # the bodies' brown: the floor is green-white and black, the sky blue-grey
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    return int(((r - b > 40) & (r > 80)).sum())

def seen(make):  # one env at a time: one OpenGL context current
    env = make()
    base = env.unwrapped
    env.reset(seed=0)
    at_start = body_pixels(base.render())
    base.data.qpos[0] += 5.0  # the walker 5 m further on
    mujoco.mj_forward(base.model, base.data)
    moved = body_pixels(base.render())
    env.close()
    return [at_start, moved]

try:
    recorder = seen(lambda: make_eval_env("Walker2d-v5", 1, sys.argv[1]))
except UsageError as exc:
    print(exc, file=sys.stderr)
    sys.exit(77)  # no headless OpenGL here
print(json.dumps({
    "recorder": recorder,
    "plain": seen(lambda: make_env("Walker2d-v5", render_mode="rgb_array")),  # Gymnasium's default view
    "custom": seen(lambda: make_eval_env("FixedArguments-v0", 1, sys.argv[1] + "-custom")),
}))
"""


def test_recorded_frames_follow_the_walker(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-c", FOLLOW_SCRIPT, str(tmp_path / "videos")],
        cwd=REPO,
        env=os.environ | {"MUJOCO_GL": "egl"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    if proc.returncode == 77:
        pytest.skip(f"no headless OpenGL here: {proc.stderr.strip()}")
    assert proc.returncode == 0, proc.stderr
    seen = json.loads(proc.stdout)
    start, moved = seen["recorder"]
    assert start > 500 and moved > 0.8 * start, seen  # the recording's camera followed the body
    # Gymnasium 1.4's default view loses the body ([1133, 0] here): it is what the recorder avoids.
    assert seen["plain"][0] > 500, seen
    assert seen["custom"] == seen["plain"], seen  # an env without camera_name: recorded as before


def test_clients_import_no_torch_and_no_onnxruntime():
    script = (
        "import sys; sys.modules['torch'] = None; sys.modules['onnxruntime'] = None\n"
        "import clients.remote, clients.rollout, clients.eval, clients.grpc_client\n"
        "print('ok')"
    )
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip() == "ok", proc.stderr
