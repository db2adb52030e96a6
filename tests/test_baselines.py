"""training.baselines: SB3 SAC beside TRFP, on the same command-line conventions."""

from __future__ import annotations

import json
import shutil

from tests.conftest import run_module
from training.run.metrics import read_metrics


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
