"""The real training command line with tiny budgets."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from envs import make_env, run_episodes
from tests.conftest import TINY, run_module
from training.run.checkpoint import load_checkpoint
from training.run.config import TrainConfig
from training.run.metrics import read_metrics

VARYING = {"perf/wall_time_s", "perf/env_steps_per_s", "perf/updates_per_s"}  # timings differ run to run


def test_tiny_run_writes_a_complete_run_folder(tiny_run):
    assert {"config.json", "metrics.csv", "checkpoint", "best", "last", "tb"} <= {p.name for p in tiny_run.iterdir()}
    rows = read_metrics(tiny_run)
    assert [int(r["step"]) for r in rows] == [200, 400]
    assert float(rows[-1]["losses/critic"]) > 0 and rows[-1]["eval/standard_return_mean"]
    # MultiGoal-v0 has a time limit: each protocol logs the share of episodes reaching it.
    assert all(0 <= float(rows[-1][f"eval/{p}_full_length"]) <= 1 for p in ("standard", "one_step"))
    # ... and, MultiGoal-v0 being the multimodality check, where each of the 2 episodes ended.
    for protocol in ("standard", "one_step"):
        visits = [int(rows[-1][f"eval/{protocol}_goals_{g}"]) for g in ("0", "1", "2", "3", "none")]
        assert sum(visits) == 2 and min(visits) >= 0
    state, manifest = load_checkpoint(tiny_run)
    assert state.finished and state.step == 400 and manifest.step == 400
    assert [(c.start, c.end) for c in manifest.chunks] == [(0, 200), (200, 400)]  # one chunk per checkpoint
    assert TrainConfig.from_dict(json.loads((tiny_run / "config.json").read_text())).hidden_sizes == (32, 32)
    assert any((tiny_run / "tb").iterdir())


def test_help_lists_every_hyperparameter():
    out = run_module("training.train", "--help", check=True).stdout
    for flag in [
        "--hidden-sizes", "--critic-hidden-sizes", "--batch-size", "--learning-starts", "--eval-every",
        "--eval-episodes", "--device",
        "--resume", "--flow-steps", "--tail-steps", "--solver", "--fm-weight", "--no-straightening",
        "--eval-candidates", "--gamma", "--buffer-size", "--actor-lr", "--critic-lr", "--alpha-lr",
        "--target-entropy", "--tau",
    ]:  # fmt: skip
        assert flag in out, flag


def test_same_seed_gives_the_same_numbers(tmp_path):
    rows = []
    for name in ("a", "b"):
        run_module("training.train", *TINY, "--seed", "3", "--threads", "1", "--out", str(tmp_path / name), check=True)
        rows.append([{k: v for k, v in r.items() if k not in VARYING} for r in read_metrics(tmp_path / name)])
    assert rows[0] == rows[1]


def test_a_bf16_run_records_its_precision_resumes_in_fp32_and_exports(tmp_path):
    out = tmp_path / "run"
    run_module("training.train", *TINY, "--steps", "200", "--precision", "bf16", "--out", str(out), check=True)
    assert json.loads((out / "config.json").read_text())["precision"] == "bf16"
    state, _ = load_checkpoint(out)
    assert all(v.dtype == torch.float32 for v in state.agent["actor"].values())  # fp32 masters are saved
    run_module("training.train", *TINY, "--steps", "400", "--precision", "fp32", "--out", str(out), "--resume",
               check=True)  # fmt: skip
    assert load_checkpoint(out)[0].step == 400
    # The switch is recorded in config.json with the step it happened at.
    assert json.loads((out / "config.json").read_text())["precision_changes"] == [
        {"step": 200, "from": "bf16", "to": "fp32"}
    ]
    run_module("training.export", str(out), "--out", str(tmp_path / "model"), check=True)
    # The default (auto) keeps a resumed run's precision: this one was switched to fp32.
    run_module("training.train", *TINY, "--steps", "600", "--out", str(out), "--resume", check=True)
    assert json.loads((out / "config.json").read_text())["precision"] == "fp32"
    assert load_checkpoint(out)[0].step == 600
    assert len(json.loads((out / "config.json").read_text())["precision_changes"]) == 1
    # A new run with the default picks bf16 where the CPU multiplies it in hardware.
    auto = tmp_path / "auto"
    run_module("training.train", *TINY, "--steps", "200", "--out", str(auto), check=True)
    from training.algo.precision import cpu_bf16_matmul

    expected = "bf16" if cpu_bf16_matmul() else "fp32"
    assert json.loads((auto / "config.json").read_text())["precision"] == expected


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env", "NoSuchEnv-v0"], "unknown or unusable env id 'NoSuchEnv-v0'"),
        (["--env", "CartPole-v1"], "Discrete action space; TRFP needs a continuous Box"),
        (["--flow-steps", "0"], "--flow-steps (K) must be at least 1"),
        (["--tail-steps", "5"], "--tail-steps (L=5) must not exceed --flow-steps (K=4)"),
        (["--batch-size", "0"], "--batch-size must be at least 1"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, args, message):
    out = tmp_path / "run"
    proc = run_module("training.train", *TINY, *args, "--out", str(out))
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"error: {proc.stderr.strip()[7:]}"]
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()


def test_resume_with_another_config_is_refused_and_changes_nothing(tiny_run):
    before = {p.name: p.stat().st_mtime_ns for p in tiny_run.iterdir()}
    proc = run_module("training.train", *TINY, "--gamma", "0.9", "--out", str(tiny_run), "--resume")
    assert proc.returncode == 2
    assert "was run with another config; change back --gamma (run has 0.99, asked 0.9)" in proc.stderr
    assert {p.name: p.stat().st_mtime_ns for p in tiny_run.iterdir()} == before


def test_existing_run_folder_needs_resume(tiny_run):
    proc = run_module("training.train", *TINY, "--out", str(tiny_run))
    assert proc.returncode == 2 and "pass --resume" in proc.stderr


def test_multigoal_passes_gymnasiums_env_checker():
    from gymnasium.utils.env_checker import check_env

    env = make_env("MultiGoal-v0")
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    # Walking straight to the goal at (5, 0) reaches it and ends the episode with the bonus.
    for _ in range(5):
        obs, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0]))
    assert terminated and info["goal"] == 0


def test_short_run_beats_a_random_policy_by_a_clear_margin(tmp_path):
    out = tmp_path / "ip"
    args = [
        "--env", "InvertedPendulum-v5", "--steps", "3000", "--learning-starts", "1000", "--eval-every", "3000",
        "--eval-episodes", "5", "--hidden-sizes", "64", "64", "--batch-size", "128", "--threads", "1",
        "--seed", "0", "--out", str(out),
    ]  # fmt: skip
    run_module("training.train", *args, check=True, timeout=400)
    final = read_metrics(out)[-1]
    env = make_env("InvertedPendulum-v5", seed=0)
    random_return = np.mean([e.ret for e in run_episodes(env, lambda o: env.action_space.sample(), 20, seed=100_000)])
    for protocol in ("standard", "one_step"):
        trained = float(final[f"eval/{protocol}_return_mean"])
        assert trained > 3 * random_return + 20, (protocol, trained, random_return)


def test_plot_draws_learning_curves(tiny_run, tmp_path):
    out = tmp_path / "curves.png"
    proc = run_module("training.plot", str(tiny_run), str(tiny_run / "metrics.csv"), "--out", str(out), check=True)
    assert "wrote" in proc.stdout and out.stat().st_size > 10_000
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = run_module("training.plot", str(tmp_path), "--out", str(tmp_path / "x.png"))
    assert bad.returncode == 2 and "has no metrics.csv" in bad.stderr


def test_plot_table_gives_mean_and_std_over_seeds(tiny_run, tmp_path):
    import csv

    rows = read_metrics(tiny_run)
    finals = []
    for seed, shift, share in ((0, 0.0, "0.5"), (1, 10.0, "1.0")):
        run = tmp_path / f"run-s{seed}"
        run.mkdir()
        config = json.loads((tiny_run / "config.json").read_text()) | {"seed": seed}
        (run / "config.json").write_text(json.dumps(config))
        shifted = [r | {"eval/standard_return_mean": str(float(r["eval/standard_return_mean"]) + shift)} for r in rows]
        shifted[-1]["eval/standard_full_length"] = share
        with open(run / "metrics.csv", "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(shifted)
        finals.append(float(shifted[-1]["eval/standard_return_mean"]))
    proc = run_module("training.plot", str(tmp_path / "run-s0"), str(tmp_path / "run-s1"), "--table", check=True)
    row = next(line for line in proc.stdout.splitlines() if "TRFP" in line)
    mean_std = f"{np.mean(finals):.1f} +- {np.std(finals):.1f}"
    assert f"| 2 | {int(rows[-1]['step']):,} | {mean_std} (75% of episodes reach the time limit) |" in row
    assert run_module("training.plot", str(tiny_run)).returncode == 2  # neither --out nor --table


def test_plot_diagnostics_tabulates_every_evaluation_from_the_log(tiny_run):
    from training.plot import DIAGNOSTICS, diagnostics_table

    rows = read_metrics(tiny_run)
    proc = run_module("training.plot", str(tiny_run), "--diagnostics", check=True)
    lines = [line for line in proc.stdout.splitlines() if "TRFP" in line]
    assert len(lines) == len(rows)
    for line, row in zip(lines, rows):
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[1] == "0" and cells[2] == f"{int(row['step']):,}"
        assert cells[3:] == [form.format(float(row[key])) if row.get(key) else "-" for key, _, form in DIAGNOSTICS]
    assert cells[3] != "-" and cells[-1] != "-"  # the residual and alpha are logged
    every = int(rows[-1]["step"])
    assert len(diagnostics_table([tiny_run], every).splitlines()) == 2 + 1
    bad = run_module("training.plot", str(tiny_run), "--diagnostics", "--every", "-5")
    assert bad.returncode == 2 and "--every must be 0 or more" in bad.stderr


MUJOCO_TASKS = [
    "Ant-v5", "HalfCheetah-v5", "Hopper-v5", "Humanoid-v5", "InvertedDoublePendulum-v5",
    "InvertedPendulum-v5", "Pusher-v5", "Reacher-v5", "Swimmer-v5", "Walker2d-v5",
]  # fmt: skip


@pytest.mark.parametrize("env_id", MUJOCO_TASKS)
def test_agent_drives_every_mujoco_task_of_the_paper(env_id):
    from training.algo.agent import TRFPAgent
    from training.algo.buffer import ReplayBuffer

    env = make_env(env_id, seed=0)
    obs, _ = env.reset(seed=0)
    low, high = env.action_space.low, env.action_space.high
    agent = TRFPAgent(TrainConfig(env=env_id, hidden_sizes=(32, 32)), obs.shape[0], low, high, torch.device("cpu"))
    buffer = ReplayBuffer(8, obs.shape[0], len(low), torch.device("cpu"))
    for act in (agent.explore(obs), agent.act(obs, 1, 4), agent.act(obs, 4, 4)):
        assert act.shape == low.shape and np.all(act >= low) and np.all(act <= high)
        next_obs, reward, terminated, _, _ = env.step(act)
        buffer.add(obs, act, reward, next_obs, terminated)
        obs = next_obs
    metrics = agent.update(buffer.sample(4))
    assert all(torch.isfinite(v) for v in metrics.values())
    env.close()


def test_sac_baseline_runs_and_plots_beside_trfp(tiny_run, tmp_path):
    sac = tmp_path / "sac"
    args = [
        "--env",
        "MultiGoal-v0",
        "--steps",
        "300",
        "--learning-starts",
        "200",
        "--eval-every",
        "150",
        "--buffer-size",
        "1000",
    ]
    run_module(
        "training.baselines", *args, "--eval-episodes", "2", "--hidden-sizes", "32", "32", "--out", str(sac), check=True
    )
    rows = read_metrics(sac)
    assert [int(r["step"]) for r in rows] == [150, 300] and (sac / "sac.zip").exists()
    out = tmp_path / "both.png"
    run_module("training.plot", str(tiny_run), str(sac), "--out", str(out), check=True)
    assert out.stat().st_size > 10_000
    again = run_module("training.baselines", *args, "--out", str(sac))
    assert again.returncode == 2 and "already exists" in again.stderr
    tiny_sac = [*args, "--eval-episodes", "2", "--hidden-sizes", "32", "32"]
    kept = run_module("training.baselines", *tiny_sac, "--out", str(sac), "--resume", check=True)
    assert "finished already" in kept.stderr and [int(r["step"]) for r in read_metrics(sac)] == [150, 300]
    # A run stopped at 150 resumes from its checkpoint (model, buffer, RNG) up to 300.
    short = tmp_path / "short"
    run_module("training.baselines", *tiny_sac, "--steps", "150", "--out", str(short), check=True)
    assert [p.name for p in (short / "checkpoints").iterdir()] == ["step-000000150"]
    resumed = run_module("training.baselines", *tiny_sac, "--out", str(short), "--resume", check=True)
    assert "resuming" in resumed.stderr and "from step 150" in resumed.stderr
    rows, straight = read_metrics(short), read_metrics(sac)
    assert [int(r["step"]) for r in rows] == [150, 300] and rows[0]["eval/return_mean"] == straight[0][
        "eval/return_mean"
    ]
    assert json.loads((short / "config.json").read_text())["steps"] == 300
    assert [p.name for p in (short / "checkpoints").iterdir()] == ["step-000000300"]
    assert (short / "sac.zip").exists()
    for flag, value, message in [
        ("--batch-size", "64", "--batch-size 64 differs from the run's 256"),
        ("--steps", "150", "has reached step 300, at or past --steps 150"),
    ]:
        refused = run_module("training.baselines", *tiny_sac, flag, value, "--out", str(short), "--resume")
        assert refused.returncode == 2 and message in refused.stderr and "Traceback" not in refused.stderr
    assert [int(r["step"]) for r in read_metrics(short)] == [150, 300]
    # No checkpoint yet (stopped before its first evaluation): it starts over.
    (sac / "sac.zip").unlink()
    shutil.rmtree(sac / "checkpoints")
    redone = run_module("training.baselines", *tiny_sac, "--out", str(sac), "--resume", check=True)
    assert "starts over" in redone.stderr and [int(r["step"]) for r in read_metrics(sac)] == [150, 300]
    for flag, value, message in [
        ("--steps", "0", "--steps must be at least 1"),
        ("--eval-every", "0", "--eval-every must be at least 1"),
        ("--hidden-sizes", "0", "--hidden-sizes must be positive widths"),
    ]:
        bad = run_module("training.baselines", *args, flag, value, "--out", str(tmp_path / "bad"))
        assert bad.returncode == 2 and message in bad.stderr and "Traceback" not in bad.stderr, bad.stderr
        assert not (tmp_path / "bad").exists()
