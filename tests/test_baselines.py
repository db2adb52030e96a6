"""training.baselines: SB3 SAC beside TRFP, on the same command-line conventions."""

from __future__ import annotations

import io
import json
import shutil
import signal
import subprocess
import time
import zipfile
from pathlib import Path

import numpy as np
import torch

from tests.conftest import PYTHON, REPO, call_main, run_module, start_module
from training.baselines import SACRun, main
from training.run.checkpoint import MANIFEST_FILE, checkpoint_dir, load_manifest
from training.run.config import TrainConfig
from training.run.metrics import read_metrics

VARYING = {"perf/wall_time_s", "perf/env_steps_per_s"}  # timings differ run to run
# Long enough that a SIGTERM after the first checkpoint (step 300) lands mid-run.
LONG = ["--env", "MultiGoal-v0", "--steps", "900", "--learning-starts", "100", "--eval-every", "300",
        "--eval-episodes", "2", "--hidden-sizes", "32", "32", "--batch-size", "32", "--threads", "1"]  # fmt: skip


def test_sac_baseline_runs_and_plots_beside_trfp(tiny_run, tmp_path, monkeypatch):
    temp = tmp_path / "temp"  # the children's temp dir: SB3's logger leaves no folder there
    temp.mkdir()
    monkeypatch.setenv("TMPDIR", str(temp))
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
    code, err = call_main(main, *args, "--out", str(sac))
    assert code == 2 and "already exists" in err
    tiny_sac = [*args, "--eval-episodes", "2", "--hidden-sizes", "32", "32"]
    assert not list(temp.glob("SB3-*"))
    kept = run_module("training.baselines", *tiny_sac, "--out", str(sac), "--resume", check=True)
    assert "finished already" in kept.stderr and [int(r["step"]) for r in read_metrics(sac)] == [150, 300]
    # A run stopped at 150 resumes from its checkpoint (model, replayed buffer, RNG) up to 300,
    # exactly as the run that was not stopped.
    short = tmp_path / "short"
    run_module("training.baselines", *tiny_sac, "--steps", "150", "--out", str(short), check=True)
    assert load_manifest(short).step == 150
    resumed = run_module("training.baselines", *tiny_sac, "--out", str(short), "--resume", check=True)
    assert "resuming" in resumed.stderr and "at step 150" in resumed.stderr and "bit for bit" in resumed.stderr
    strip = lambda run: [{k: v for k, v in r.items() if k not in VARYING} for r in read_metrics(run)]  # noqa: E731
    assert [int(r["step"]) for r in read_metrics(short)] == [150, 300] and strip(short) == strip(sac)
    assert json.loads((short / "config.json").read_text())["steps"] == 300
    manifest = load_manifest(short)
    assert manifest.step == 300 and [c.file for c in manifest.chunks] == [c.file for c in load_manifest(sac).chunks]
    assert sorted(p.name for p in checkpoint_dir(short).glob("state-*")) == ["state-000000300.zip"]
    assert (short / "sac.zip").exists()
    for flag, value, message in [
        ("--batch-size", "64", "--batch-size 64 differs from the run's 256"),
        ("--steps", "150", "has reached step 300, at or past --steps 150"),
    ]:
        code, err = call_main(main, *tiny_sac, flag, value, "--out", str(short), "--resume")
        assert code == 2 and message in err, err
    assert [int(r["step"]) for r in read_metrics(short)] == [150, 300]
    # No checkpoint yet (stopped before its first evaluation): it starts over.
    (sac / "sac.zip").unlink()
    shutil.rmtree(checkpoint_dir(sac))
    redone = run_module("training.baselines", *tiny_sac, "--out", str(sac), "--resume", check=True)
    assert "starts over" in redone.stderr and [int(r["step"]) for r in read_metrics(sac)] == [150, 300]
    for flag, value, message in [
        ("--steps", "0", "--steps must be at least 1"),
        ("--eval-every", "0", "--eval-every must be at least 1"),
        ("--hidden-sizes", "0", "--hidden-sizes must be positive widths"),
    ]:
        code, err = call_main(main, *args, flag, value, "--out", str(tmp_path / "bad"))
        assert code == 2 and message in err, err
        assert not (tmp_path / "bad").exists()


def portable_copy(run: Path, dest: Path) -> Path:
    """What a fresh clone holds of a run: config.json and checkpoint/ only."""
    dest.mkdir(parents=True)
    shutil.copy2(run / "config.json", dest / "config.json")
    shutil.copytree(checkpoint_dir(run), checkpoint_dir(dest))
    return dest


def zip_tensors(run: Path, member: str) -> dict:
    """A ``.pth`` member (``policy.pth``: networks and target networks) of the run's state zip."""
    state = checkpoint_dir(run) / load_manifest(run).state_file
    with zipfile.ZipFile(state) as archive:
        return torch.load(io.BytesIO(archive.read(member)), weights_only=True)


def test_sigterm_and_resume_in_a_fresh_folder_continue_as_an_uninterrupted_run(tmp_path):
    # The uninterrupted run trains beside the one that is cut (one thread each: the numbers
    # do not depend on timing).
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    uninterrupted = start_module("training.baselines", *LONG, "--out", str(whole))
    proc = subprocess.Popen([PYTHON, "-m", "training.baselines", *LONG, "--out", str(cut)], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        deadline = time.time() + 240
        while not (checkpoint_dir(cut) / MANIFEST_FILE).exists() and time.time() < deadline:
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
        _, whole_err = uninterrupted.communicate(timeout=300)
    finally:
        proc.kill()
        uninterrupted.kill()
    assert uninterrupted.returncode == 0, whole_err[-3000:]
    assert proc.returncode == 128 + signal.SIGTERM and "continue with --resume" in err, err[-2000:]
    stopped = load_manifest(cut).step
    assert 300 <= stopped < 900
    fresh = portable_copy(cut, tmp_path / "elsewhere" / "run")
    shutil.rmtree(cut)
    resumed = run_module("training.baselines", *LONG, "--out", str(fresh), "--resume", check=True)
    assert f"at step {stopped:,}" in resumed.stderr and "bit for bit" in resumed.stderr

    a, b = load_manifest(whole), load_manifest(fresh)
    assert a.step == b.step == 900 and b.resumes[0]["step"] == stopped and b.resumes[0]["reproduced"] is True
    assert a.chunks[0] == b.chunks[0]  # steps 0-300: the same actions, the same transitions
    assert (a.chunks[-1].file, a.chunks[-1].sha256) == (b.chunks[-1].file, b.chunks[-1].sha256)  # 600-900 too
    policy_a, policy_b = zip_tensors(whole, "policy.pth"), zip_tensors(fresh, "policy.pth")
    assert policy_a.keys() == policy_b.keys() and all(torch.equal(policy_a[k], policy_b[k]) for k in policy_a)
    strip = lambda run: [{k: v for k, v in r.items() if k not in VARYING} for r in read_metrics(run)]  # noqa: E731
    # The resumed folder logs the evaluations from the resume on, identical to the whole run's.
    assert strip(fresh) == [r for r in strip(whole) if int(r["step"]) > stopped]
    assert (fresh / "sac.zip").exists()


def test_the_replayed_buffer_is_the_buffer_the_run_trained_on(tmp_path):
    config = TrainConfig(
        env="MultiGoal-v0", steps=300, learning_starts=100, eval_every=120, eval_episodes=1,
        hidden_sizes=(16, 16), batch_size=16, buffer_size=250, threads=1,
    )  # fmt: skip
    run = SACRun(config, tmp_path / "run")
    run.run()
    resumed = SACRun(TrainConfig.from_dict(config.to_dict()), tmp_path / "run", resume=True)
    resumed.restore()
    a, b = run.model.replay_buffer, resumed.model.replay_buffer
    assert (a.pos, a.full) == (b.pos, b.full) == (50, True)  # a full ring: the newest 250 of 300
    for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert b.timeouts.any()  # MultiGoal's 50-step limit: SB3's timeout flags are regenerated too
    assert np.array_equal(run.model._last_obs, resumed.model._last_obs)
    assert resumed.model.num_timesteps == 300 and resumed.model._n_updates == run.model._n_updates


def resume_error(run: Path, *extra: str) -> str:
    """Resume ``run``; it must be refused with one line and exit code 2."""
    code, err = call_main(main, *LONG, *extra, "--out", str(run), "--resume")
    assert code == 2, err
    lines = [line for line in err.strip().splitlines() if line.startswith("error:")]
    assert len(lines) == 1, err
    return lines[0]


def test_a_corrupt_or_old_checkpoint_is_refused_with_one_line(tmp_path):
    run = tmp_path / "run"
    run_module("training.baselines", *LONG, "--steps", "300", "--out", str(run), check=True)
    manifest = load_manifest(run)
    chunk = checkpoint_dir(run) / manifest.chunks[0].file
    data = chunk.read_bytes()
    chunk.write_bytes(data[:-10])
    line = resume_error(run)
    assert "is corrupt or truncated" in line and chunk.name in line
    chunk.write_bytes(data)
    state = checkpoint_dir(run) / manifest.state_file
    state.rename(state.with_suffix(".pt"))
    manifest_path = checkpoint_dir(run) / MANIFEST_FILE
    text = manifest_path.read_text()
    manifest_path.write_text(text.replace(manifest.state_file, state.with_suffix(".pt").name))
    assert "holds a checkpoint of python -m training.train" in resume_error(run)
    manifest_path.write_text(text.replace('"format": 2', '"format": 1'))
    assert "has checkpoint format 1; this code reads format 2" in resume_error(run)
    old = tmp_path / "old"  # the older layout: checkpoints/step-N/ with a pickled buffer
    (old / "checkpoints" / "step-000000300").mkdir(parents=True)
    shutil.copy2(run / "config.json", old / "config.json")
    line = resume_error(old)
    assert "older checkpoint format" in line and "no longer reads" in line


def test_a_training_train_folder_is_never_started_over_as_a_sac_run(tiny_run, tmp_path):
    # training.train's folder with no checkpoint yet (stopped before the first): resuming it
    # as a baseline would start over and clobber its config.json and metrics.csv.
    run = tmp_path / "trfp"
    run.mkdir()
    for name in ("config.json", "metrics.csv"):
        shutil.copy2(tiny_run / name, run / name)
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    line = resume_error(run)
    assert "config.json is not a SAC baseline's config (a training.train run?)" in line, line
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before
    # A bad device is refused before any folder is made.
    code, err = call_main(main, *LONG, "--device", "bogus", "--out", str(tmp_path / "new"))
    assert code == 2 and "--device must be auto, cpu, cuda, cuda:N or mps" in err and not (tmp_path / "new").exists()
