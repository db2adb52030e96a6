"""The benchmarks and profilers of tools/ run and print their figures."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.conftest import REPO, run_module

MODEL = "MultiGoal-v0"


def test_service_bench_runs_every_case_without_errors(model_dir):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "tools.serve_bench",
            "--model-dir",
            str(model_dir),
            "--requests",
            "5",
            "--seconds",
            "0.3",
        ]
        + ["--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert set(result["cases"]) == {
        "act K=1 N=4",
        "act K=1 N=4 raw",
        "act K=4 N=4",
        "8 obs K=4 N=4",
        "batch 256 K=1 N=4",
        "batch 256 K=1 N=4 raw",
    }
    for name, case in result["cases"].items():
        for label in ("service", "no batching", "echo"):
            assert case[label]["c1"]["requests"] == 5 and case[label]["c16"]["errors"] == 0, (name, label)
        assert case["p50_ratio_c1"] > 0 and case["ort_compute_ms"] > 0
    load = subprocess.run(
        [sys.executable, "-m", "tools.serve_bench", "--model-dir", str(model_dir), "--load", "1", "--clients", "4"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert load.returncode == 0 and "0 errors" in load.stdout, load.stdout + load.stderr


def test_service_bench_overhead_reports_every_goal_over_http_and_grpc(model_dir):
    proc = run_module("tools.serve_bench", "--overhead", "--model-dir", str(model_dir), "--requests", "20")
    assert proc.returncode == 0, proc.stderr
    from tools.serve_bench import OVERHEAD_GOALS

    for label, *_ in OVERHEAD_GOALS:
        assert label in proc.stdout, proc.stdout
    for line in (
        "HTTP /act",
        "FastAPI echo",
        "gRPC ModelInfer",
        "grpc.aio echo",
        "in-process",
        "ASGI apps in process",
        "inside the service's requests",
    ):
        assert line in proc.stdout
    proc = run_module(
        "tools.serve_bench", "--overhead", "--model-dir", str(model_dir), "--requests", "20", "--json", "--pin"
    )
    assert proc.returncode == 0, proc.stderr
    assert "servers on CPU" in proc.stderr or "not pinned" in proc.stderr, proc.stderr
    figures = json.loads(proc.stdout)
    assert figures["grpc"]["requests"] == figures["grpc_echo"]["requests"] == 20
    assert figures["grpc_batch_ratio"] > 0 and figures["raw_batch_ratio"] > 0
    # the in-process baseline runs in the same alternating blocks as the served batches
    batches = figures["in_process_batch"], figures["raw_batch"], figures["grpc_batch"]
    assert len({case["requests"] for case in batches}) == 1, batches
    app = figures["app_path_us"]
    assert 0 < app["echo"] and 0 < app["service_no_compute"] < app["service"] * 2, app
    assert 0 < app["compute"] < app["service"], app  # the ONNX call is timed inside the request


def test_throughput_bench_and_update_profile_print_their_figures():
    proc = run_module(
        "tools.train_bench", "--updates", "3", "--steps", "3", "--warmup", "1", "--threads", "1", "--json"
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    for algo in ("trfp", "sac"):
        assert result[algo]["updates_per_s"] > 0 and result[algo]["env_steps_per_s"] > 0
    assert result["trfp"]["update_flops"] == pytest.approx(2.2e9, rel=0.05)  # Hopper-v5 at the paper's sizes
    assert result["env_step_ratio"] == pytest.approx(
        result["trfp"]["env_steps_per_s"] / result["sac"]["env_steps_per_s"]
    )
    # bf16 and the alternating-chunk comparison of all three, which the goal lines use.
    assert result["trfp_bf16"]["updates_per_s"] > 0
    for case in ("fp32", "bf16", "sac"):
        assert result["interleaved"][case]["env_steps_per_s"] > 0 and result["interleaved"][case]["updates_per_s"] > 0
    assert result["interleaved_env_step_ratio"] == pytest.approx(
        result["interleaved"]["fp32"]["env_steps_per_s"] / result["interleaved"]["sac"]["env_steps_per_s"]
    )
    # The case from the shipped model's trained weights (where subnormals appear) runs by default.
    assert result["subnormals_flushed"] is True
    assert result["trained_weights"].endswith("Hopper-v5") and result["trfp_trained"]["updates_per_s"] > 0
    profile = run_module("tools.profile_update", "--threads", "1", "--rows", "3")
    assert profile.returncode == 0, profile.stderr
    assert "aten::" in profile.stdout and "GFLOP/s on 2.20 GFLOP" in profile.stdout
