"""The benchmarks and profilers of tools/ run and print their figures."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from model_format import read_card, transport_plan
from tests.conftest import REPO, SERVED_MODEL, call_main, run_module
from tools.episode_gif import main as episode_gif_main
from training.run.checkpoint import load_checkpoint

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


def test_service_bench_overhead_reports_every_goal_over_http_and_grpc(model_dir, capsys):
    # One real run (--json, --pin); its text report is the same figures through print_overhead.
    proc = run_module(
        "tools.serve_bench", "--overhead", "--model-dir", str(model_dir), "--requests", "20", "--json", "--pin"
    )
    assert proc.returncode == 0, proc.stderr
    assert "servers on CPU" in proc.stderr or "not pinned" in proc.stderr, proc.stderr
    figures = json.loads(proc.stdout)
    from tools.serve_bench import BATCH_CASES, OVERHEAD_GOALS, print_overhead

    assert figures["cpu"]["model"] and figures["cpu"]["cpus"] >= 1 and isinstance(figures["cpu"]["flags"], list)
    single = ("http", "http_echo", "http_echo_paused", "http_echo_model", "grpc", "grpc_echo", "grpc_echo_paused")
    single += ("grpc_echo_model", "in_process")
    assert {figures[case]["requests"] for case in single} == {20}, figures
    # the in-process calls run in the same alternating blocks as the served batches
    batches = [f"{prefix}_batch" for prefix, *_ in BATCH_CASES] + ["in_process_batch", "in_process_seeded_batch"]
    assert len({figures[case]["requests"] for case in batches}) == 1, batches
    assert figures["pause_us"] >= 1
    for transport in ("http", "grpc"):
        for key in ("overhead_us", "pause_cost_us", "beyond_model_echo_us"):
            assert math.isfinite(figures[f"{transport}_{key}"]), (transport, key)
        # the echo's model call is real work: it takes time, and the echo answers as before
        assert figures[f"{transport}_model_call_in_echo_us"] > 0, transport
    for prefix, *_ in BATCH_CASES:
        assert figures[f"{prefix}_batch_ratio"] > 0 and math.isfinite(figures[f"{prefix}_batch_overhead_us"]), prefix
    assert figures["in_process_obs_per_s"] > 0 and figures["in_process_seeded_obs_per_s"] > 0
    assert set(figures["goals"]) == {key for _label, key, *_ in OVERHEAD_GOALS}
    for key, goal in figures["goals"].items():
        assert goal["value"] == figures[key] and isinstance(goal["met"], bool), key
    for path in ("app_path_us", "grpc_path_us"):
        app = figures[path]
        assert 0 < app["echo"] and 0 < app["service_no_compute"] < app["service"] * 2, (path, app)
        assert 0 < app["compute"] < app["service"], (path, app)  # the ONNX call is timed inside the request

    print_overhead(figures)
    text = capsys.readouterr().out
    lines = text.splitlines()
    for label, *_ in OVERHEAD_GOALS:
        assert sum(line.strip().startswith(f"{label}: ") for line in lines) == 1, text
    assert lines[1].startswith("CPU: ") and " CPUs, flags " in lines[1], lines[1]
    for line in (
        "HTTP /act ",
        "FastAPI echo ",
        "FastAPI echo + pause ",
        "gRPC ModelInfer ",
        "grpc.aio echo ",
        "grpc.aio echo + pause ",
        "FastAPI echo + model call ",
        "grpc.aio echo + model call ",
        "in-process policy.act ",
        "p50 beyond the echo and the in-process call: HTTP ",
        "the model call inside the echoes: HTTP ",
        "p50 beyond the echo that makes the model call: HTTP ",
        "a pause of the call's p50 costs the echoes beyond itself: HTTP ",
        "ASGI apps in process",
        "inside the service's ASGI requests",
        "gRPC handlers in process",
        "inside the service's gRPC requests",
    ):
        assert any(line in row for row in lines), (line, text)
    batch_rows = [row for row in lines if row.lstrip().startswith("256x4")]
    # the served cases, then the in-process call without and with a seed
    assert len(batch_rows) == len(BATCH_CASES) + 2, text
    assert sum("seed=0" in row for row in batch_rows) == 3 and all("obs/s" in row for row in batch_rows), text


def test_the_echoes_make_the_request_s_model_call_when_asked(model_dir, monkeypatch):
    import asyncio

    from fastapi.testclient import TestClient

    import tools.serve_bench as bench
    from protocol import oip

    calls = []
    monkeypatch.setattr(bench, "_call_model", lambda *args: calls.append(args))
    monkeypatch.setattr(bench, "ECHO_MODEL_DIR", str(model_dir))
    body = {"model": "MultiGoal-v0", "observation": [0.5, -0.5], "steps": 2, "candidates": 3, "seed": 7}
    with TestClient(bench.echo_app) as client:
        plain = client.post("/act", json=body).json()
        called = client.post("/act", json=body, params={"call_model": "true"}).json()
    assert plain == called and calls == [(str(model_dir), "MultiGoal-v0", [[0.5, -0.5]], 2, 3, 7)]

    calls.clear()
    infer = bench.grpc_echo_infer(2, str(model_dir))
    plain = asyncio.run(infer(oip.ModelInferRequest.FromString(bench.infer_bytes(body)), None))
    called = asyncio.run(infer(oip.ModelInferRequest.FromString(bench.infer_bytes(body, call_model=True)), None))
    assert plain == called and len(calls) == 1
    ((folder, model, rows, steps, candidates, seed),) = calls
    assert (folder, model, rows.tolist(), steps, candidates, seed) == (
        str(model_dir),
        "MultiGoal-v0",
        [[0.5, -0.5]],
        2,
        3,
        7,
    )
    # and the real call runs on the shipped model
    monkeypatch.undo()
    bench._call_model(str(model_dir), "MultiGoal-v0", [[0.5, -0.5]], 2, 3, 7)


def test_throughput_bench_and_update_profile_print_their_figures():
    proc = run_module(
        "tools.train_bench",
        *["--updates", "3", "--steps", "3", "--warmup", "1", "--chunks", "2", "--threads", "1", "--json"],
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
    profile = run_module(
        "tools.profile_update", *["--threads", "1", "--rows", "3", "--warmup", "2", "--updates", "3", "--profiled", "3"]
    )
    assert profile.returncode == 0, profile.stderr
    assert "aten::" in profile.stdout and "GFLOP/s on 2.20 GFLOP" in profile.stdout


def _fake_run(folder, config: dict, rows: list[dict]) -> None:
    """A run folder as the trainer and training.baselines write it (config.json, metrics.csv)."""
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(config))
    header = list(rows[0])
    lines = [",".join(header)] + [",".join(str(r[k]) for k in header) for r in rows]
    (folder / "metrics.csv").write_text("\n".join(lines) + "\n")


def _fake_grid(root, returns: dict, seeds=(0, 1, 2), sac: dict | None = None, ablation: bool = True) -> None:
    """TRFP runs {(task, variant): (standard, one_step) per seed} at 50K and 100K, SAC runs
    {task: return per seed}, and an entropy-ablation run that must not count."""
    for (task, variant), values in returns.items():
        for seed, (standard, one_step) in zip(seeds, values):
            rows = [
                {"step": step, "standard_return_mean": standard * f, "one_step_return_mean": one_step * f}
                for step, f in ((50_000, 0.5), (100_000, 1.0))
            ]
            config = {"env": task, "seed": seed, "prefix_network": variant, "surrogate_u0": True}
            _fake_run(root / f"{task}-{variant}-s{seed}", config, rows)
    for task, values in (sac or {}).items():
        for seed, value in zip(seeds, values):
            config = {"env": task, "seed": seed, "algorithm": "SAC (stable-baselines3)"}
            _fake_run(root / f"{task}-sac-s{seed}", config, [{"step": 100_000, "return_mean": value}])
    if ablation:  # far ahead on every task: counted, it would flip the decision
        config = {"env": "A-v5", "seed": 0, "prefix_network": "shared", "surrogate_u0": False}
        _fake_run(
            root / "A-v5-nou0-s0", config, [{"step": 100_000, "standard_return_mean": 1e6, "one_step_return_mean": 1e6}]
        )


def test_prefix_decision_applies_the_fixed_rule(tmp_path):
    # One-step: separate ahead on A (1200 against 1000, task mean 1100), even on B (500):
    # scores 1200/1100 + 1 = 2.09 against 1000/1100 + 1 = 1.91, a gap of 0.18: separate.
    returns = {
        ("A-v5", "shared"): [(1000, 1000)] * 3,
        ("A-v5", "separate"): [(1000, 1200)] * 3,
        ("B-v5", "shared"): [(500, 490), (520, 500), (480, 510)],
        ("B-v5", "separate"): [(500, 500)] * 3,
    }
    _fake_grid(tmp_path / "a", returns, sac={"A-v5": [1100, 1100, 1100], "B-v5": [400, 600, 500]})
    proc = run_module("tools.prefix_decision", *map(str, sorted((tmp_path / "a").iterdir())))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "**Default: `separate`** (one_step scores" in proc.stdout
    assert "A-v5: one-step 1200.0 is 120% of standard (met); against SAC's mean 1100.0: met" in proc.stdout
    assert "B-v5: one-step 500.0 is 100% of standard (met); against SAC's mean 500.0: met" in proc.stdout

    # One-step within the margin, standard decides (shared ahead by 0.2 there).
    returns = {
        ("A-v5", "shared"): [(1200, 1000)] * 3,
        ("A-v5", "separate"): [(1000, 1000)] * 3,
        ("B-v5", "shared"): [(500, 500)] * 3,
        ("B-v5", "separate"): [(500, 510)] * 3,
    }
    _fake_grid(tmp_path / "b", returns)
    proc = run_module("tools.prefix_decision", *map(str, sorted((tmp_path / "b").iterdir())))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "**Default: `shared`** (standard scores" in proc.stdout
    assert "83% of standard (NOT met); SAC: 0 of 3 seeds, not checked" in proc.stdout

    # Both within the margin: shared stays.
    returns = {(t, v): [(1000, 1000)] * 3 for t in ("A-v5", "B-v5") for v in ("shared", "separate")}
    _fake_grid(tmp_path / "c", returns, ablation=False)
    proc = run_module("tools.prefix_decision", *map(str, sorted((tmp_path / "c").iterdir())))
    assert proc.returncode == 0 and "both protocols' scores within 0.1: shared stays" in proc.stdout


def test_prefix_decision_decides_nothing_on_part_of_the_grid(tmp_path):
    returns = {(t, v): [(1000, 1000)] * 3 for t in ("A-v5", "B-v5") for v in ("shared", "separate")}
    _fake_grid(tmp_path, returns, ablation=False)
    short = tmp_path / "B-v5-separate-s2" / "metrics.csv"  # stopped at 50K
    short.write_text("\n".join(short.read_text().splitlines()[:2]) + "\n")
    proc = run_module("tools.prefix_decision", *map(str, sorted(tmp_path.iterdir())))
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "not decided: 1 trial(s)" in proc.stdout and "- B-v5 separate seed 2" in proc.stdout
    assert "Default" not in proc.stdout
    (tmp_path / "notarun").mkdir()
    proc = run_module("tools.prefix_decision", str(tmp_path / "notarun"))
    assert proc.returncode == 2 and "is not a run folder" in proc.stderr and "Traceback" not in proc.stderr


def test_log_density_spread_repeats_the_logged_draw(tiny_run):
    proc = run_module("tools.log_density_spread", str(tiny_run), "--draws", "4", check=True)
    cells = [c.strip() for c in proc.stdout.splitlines()[2].strip("|").split("|")]
    assert cells[:3] == [tiny_run.name, f"{load_checkpoint(tiny_run)[0].step:,}", "4"]
    for cell in cells[3:5]:  # "mean +- std (min, max)" of the draws
        mean, rest = cell.split(" +- ")
        std, lo, hi = (float(x) for x in rest.replace("(", "").replace(")", "").replace(",", "").split())
        assert std > 0 and lo <= float(mean) <= hi, cell  # independent draws differ
    median, quantile, lowest = (float(x) for x in cells[5].split(", "))
    assert lowest <= quantile <= median and math.isfinite(float(cells[6]))
    for args, message in (
        ((str(REPO / "models" / "MultiGoal-v0"),), "is not a run folder"),
        ((str(tiny_run), "--draws", "1"), "--draws must be from 2 (a spread) to 10000"),
    ):
        bad = run_module("tools.log_density_spread", *args)
        assert bad.returncode == 2 and message in bad.stderr and "Traceback" not in bad.stderr


def test_residual_profile_gives_each_field_at_the_prefix_times(separate_run, tiny_run):
    run, _ = separate_run
    proc = run_module("tools.residual_profile", str(tiny_run), str(run), "--states", "64", check=True)
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in proc.stdout.splitlines()[2:]]
    sampler = read_card(separate_run[1]).sampler
    times = [f"{t:.3f}" for t in sorted({s.t0 for s in transport_plan(sampler.steps, sampler, False) if s.prefix})]
    times.append(f"{sampler.prefix_end:.3f}")
    for name, kind in ((tiny_run.name, "shared"), (run.name, "separate")):
        mine = [r for r in rows if r[0] == name and r[1] == kind]
        assert [r[2] for r in mine[:-1]] == times and "u_cut" in mine[-1][2] and float(mine[-1][3]) >= 0
        ode, sde = (np.array([float(r[i]) for r in mine[:-1]]) for i in (3, 4))
        assert np.isfinite(ode).all() and np.isfinite(sde).all()
        # One network is both fields when shared; two networks give two columns.
        assert (ode == sde).all() if kind == "shared" else (ode != sde).all(), (kind, ode, sde)
    bad = run_module("tools.residual_profile", str(REPO / "models" / "MultiGoal-v0"))
    assert bad.returncode == 2 and "is not a run folder" in bad.stderr and "Traceback" not in bad.stderr


def test_episode_gif_writes_the_first_seconds_scaled_and_refuses_bad_input(tmp_path):
    from moviepy import ImageSequenceClip
    from PIL import Image

    video = tmp_path / "episode.mp4"
    frames = [np.full((48, 64, 3), 8 * i, np.uint8) for i in range(30)]  # 3 s at 10 fps
    ImageSequenceClip(frames, fps=10).write_videofile(str(video), logger=None)
    gif = tmp_path / "episode.gif"
    proc = run_module(
        "tools.episode_gif", str(video), "--out", str(gif), "--seconds", "2", "--fps", "5", "--width", "32"
    )
    assert proc.returncode == 0 and "10 frames at 5 fps" in proc.stdout, proc.stderr
    with Image.open(gif) as image:
        assert (image.size, image.n_frames, image.info["duration"]) == ((32, 24), 10, 200)
        image.seek(9)
        assert np.asarray(image.convert("RGB")).mean() > np.asarray(Image.open(gif).convert("RGB")).mean()

    (tmp_path / "notes.mp4").write_text("not a video")
    for args, words in (
        ([str(tmp_path / "notes.mp4"), "--out", str(tmp_path / "x.gif")], "not a readable video"),
        ([str(tmp_path / "none.mp4"), "--out", str(tmp_path / "x.gif")], "no such video file"),
        ([str(video), "--out", str(tmp_path / "no" / "x.gif")], "does not exist"),
        ([str(video), "--out", str(tmp_path / "x.gif"), "--fps", "0"], "--fps from 1 to 60"),
        ([str(video), "--out", str(tmp_path / "x.gif"), "--fps", "100000"], "--fps from 1 to 60"),
        ([str(video), "--out", str(tmp_path / "x.gif"), "--seconds", "nan"], "--seconds must be in (0, 600]"),
        ([str(video), "--out", str(tmp_path / "x.gif"), "--width", "10000000000"], "--width from 16 to 4096"),
        ([str(video), "--out", str(tmp_path)], "is a folder; name the GIF file"),
    ):
        code, err = call_main(episode_gif_main, *args)
        assert code == 2 and words in err, (args, err)
        assert len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "x.gif").exists() and gif.stat().st_size > 0


def test_multigoal_modes_counts_each_draw_for_the_goal_it_points_at():
    from model_format.runtime import OnnxPolicy
    from tools.multigoal_modes import mode_counts

    counts = mode_counts(SERVED_MODEL, 500, 4, 7)
    actions = OnnxPolicy(SERVED_MODEL).act(np.zeros((500, 2), np.float32), 4, 1, True, 7).actions
    x, y = actions[:, 0], actions[:, 1]
    # The nearest goal direction is the quadrant split by the diagonals.
    by_quadrant = [np.sum((abs(x) > abs(y)) & (x > 0)), np.sum((abs(x) > abs(y)) & (x < 0)),
                   np.sum((abs(y) >= abs(x)) & (y > 0)), np.sum((abs(y) >= abs(x)) & (y < 0))]  # fmt: skip
    assert counts.tolist() == by_quadrant and counts.sum() == 500
    assert (counts > 0).sum() >= 2  # the shipped policy is multimodal at its start
    table = run_module("tools.multigoal_modes", str(SERVED_MODEL), "--draws", "100", check=True).stdout
    assert "| goal 0 (+5, +0) |" in table and str(SERVED_MODEL) in table
    refused = run_module("tools.multigoal_modes", str(REPO / "models" / "Hopper-v5"))
    assert refused.returncode == 2 and "not of MultiGoal-v0" in refused.stderr and "Traceback" not in refused.stderr
