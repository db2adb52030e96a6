"""The real training command line with tiny budgets."""

from __future__ import annotations

import dataclasses
import json
import math
import re
import shutil

import numpy as np
import pytest
import torch

from envs import make_env, run_episodes
from tests.conftest import TINY, call_main, run_module, start_module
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
    # The two runs train side by side, one thread each.
    args = [*TINY, "--seed", "3", "--threads", "1"]
    runs = [start_module("training.train", *args, "--out", str(tmp_path / name)) for name in ("a", "b")]
    for proc in runs:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err[-3000:]
    rows = [[{k: v for k, v in r.items() if k not in VARYING} for r in read_metrics(tmp_path / n)] for n in "ab"]
    assert rows[0] == rows[1]


def test_a_bf16_run_records_its_precision_resumes_in_fp32_and_exports(tmp_path):
    # A new run with the default (auto) trains beside the rest of the test.
    auto = tmp_path / "auto"
    auto_run = start_module("training.train", *TINY, "--steps", "200", "--out", str(auto))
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
    # The new run with the default picks bf16 where the CPU multiplies it in hardware.
    _, err = auto_run.communicate(timeout=300)
    assert auto_run.returncode == 0, err[-3000:]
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
        (["--tail-steps", "0"], "--tail-steps 0 needs --surrogate-u0 (the paper's accounting"),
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


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("seed", -1, "--seed must be an integer from 0 to 4294967295"),
        ("seed", 10**20, "--seed must be an integer from 0 to 4294967295"),
        ("critic_lr", math.nan, "learning rates (--actor-lr, --critic-lr, --alpha-lr) must be positive finite"),
        ("alpha_lr", math.inf, "learning rates"),
        ("init_alpha", math.inf, "--init-alpha must be a positive finite number"),
        ("fm_weight", math.nan, "--fm-weight must be a finite number"),
        ("target_entropy", math.nan, "--target-entropy must be a finite number"),
        ("hidden_sizes", (10**12,), "--hidden-sizes must be positive widths, at most 65536"),
        ("device", "bogus", "--device must be auto, cpu, cuda, cuda:N or mps"),
        ("tail_steps", 0, "--tail-steps 0 needs --surrogate-u0"),
    ],
)
def test_values_that_would_fail_later_are_refused_by_name(field, value, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        dataclasses.replace(TrainConfig(), **{field: value}).validate()


def test_an_out_that_cannot_be_a_run_folder_is_one_line(tiny_model, tmp_path):
    from training.train import main

    afile = tmp_path / "afile"
    afile.write_text("keep me")
    for out, message in [(afile, "is a file, not a run folder"), (tiny_model, "is a model folder")]:
        for resume in ([], ["--resume"]):
            code, err = call_main(main, *TINY, "--out", str(out), *resume)
            assert code == 2 and message in err, err
    assert afile.read_text() == "keep me" and sorted(p.name for p in tiny_model.iterdir()) == sorted(
        ["model.json", "actor.onnx", "critic.onnx", "policy.onnx"]
    )


def test_a_damaged_config_is_refused_on_resume_naming_the_file(tiny_run, tmp_path):
    from training.train import main

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    for text, message in [
        ("[1, 2]", "is not a training.train run's config (a config is a mapping of fields, got list)"),
        ('{"hidden_sizes": 5}', "config key 'hidden_sizes' must be a list of integers, got 5"),
        ("{not json", "config.json is not valid JSON"),
    ]:
        (run / "config.json").write_text(text)
        code, err = call_main(main, *TINY, "--out", str(run), "--resume")
        assert code == 2 and message in err, err
    shutil.copy2(tiny_run / "config.json", run / "config.json")
    (run / "metrics.csv").write_text("step,eval/return_mean\nabc,1\n")
    code, err = call_main(main, *TINY, "--out", str(run), "--resume")
    assert code == 2 and "metrics.csv line 2: step 'abc' is not a whole number" in err, err


def test_resume_with_another_config_is_refused_and_changes_nothing(tiny_run):
    before = {p.name: p.stat().st_mtime_ns for p in tiny_run.iterdir()}
    proc = run_module("training.train", *TINY, "--gamma", "0.9", "--out", str(tiny_run), "--resume")
    assert proc.returncode == 2
    assert "was run with another config; change back --gamma (run has 0.99, asked 0.9)" in proc.stderr
    assert {p.name: p.stat().st_mtime_ns for p in tiny_run.iterdir()} == before


def test_existing_run_folder_needs_resume(tiny_run):
    proc = run_module("training.train", *TINY, "--out", str(tiny_run))
    assert proc.returncode == 2 and "pass --resume" in proc.stderr


def test_resume_of_another_trainers_folder_is_one_line(tiny_run, tmp_path):
    # A SAC baseline's folder (its config has the baseline's keys) handed to training.train.
    sac = tmp_path / "sac"
    shutil.copytree(tiny_run / "checkpoint", sac / "checkpoint")
    (sac / "config.json").write_text(json.dumps({"algorithm": "sac", "env": "MultiGoal-v0"}))
    proc = run_module("training.train", *TINY, "--out", str(sac), "--resume")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.strip() == (
        f"error: {sac}/config.json is not a training.train run's config (unknown config keys: ['algorithm'])"
    )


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


def test_a_config_written_before_surrogate_u0_existed_reads_as_the_papers_accounting():
    # Configs without the field predate --no-surrogate-u0: their runs counted log N(u0).
    data = TrainConfig().to_dict()
    del data["surrogate_u0"]
    assert TrainConfig.from_dict(data).surrogate_u0 is True
    assert TrainConfig.from_dict(TrainConfig().to_dict()).surrogate_u0 is False  # a written field is kept
    from tests.conftest import REPO
    from training.run.checkpoint import load_config

    for name in ("ablation-IP-notail-s0", "ablation-IP-notail-s1"):  # the L=0 ablation, run with --surrogate-u0
        config = load_config(REPO / "docs" / "runs" / name)
        assert (config.tail_steps, config.surrogate_u0) == (0, True)


def test_the_tail_off_ablation_is_accepted_with_the_papers_accounting():
    # L = 0 under the tail-only accounting is refused (above); with log N(u0) it is the ablation.
    TrainConfig(tail_steps=0, surrogate_u0=True).validate()
