"""Sweeps on local Ray: a tiny grid run, interrupted, resumed, and tabulated; bad sweep files."""

from __future__ import annotations

import functools
import json
import os
import re
import signal
import subprocess
import time

import pytest

from tests.conftest import PYTHON, REPO, call_main, run_module
from training.run.metrics import read_metrics

pytest.importorskip("ray")

TINY_SWEEP = """
name = "tiny"
tasks = ["MultiGoal-v0"]
seeds = [0, 1]
[config]
steps = 600
learning_starts = 100
eval_every = 300
eval_episodes = 2
hidden_sizes = [32, 32]
batch_size = 32
checkpoint_every = 100
[variants.shared]
prefix_network = "shared"
[variants.separate]
prefix_network = "separate"
"""


def _statuses(storage) -> dict[str, str]:
    out = {}
    for trial in storage.glob("*/trial.json"):
        out[trial.parent.name] = json.loads(trial.read_text())["status"]
    return out


def test_a_tiny_sweep_interrupted_and_resumed_finishes_every_trial_once(tmp_path):
    sweep, storage = tmp_path / "tiny.toml", tmp_path / "storage"
    sweep.write_text(TINY_SWEEP.replace("seeds = [0, 1]", "seeds = [0]"))  # one trial per variant
    args = ["-m", "training.sweep", str(sweep), "--storage", str(storage), "--refresh", "1"]
    first = subprocess.Popen([PYTHON, *args], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while time.time() < deadline and first.poll() is None and "running" not in _statuses(storage).values():
        time.sleep(0.5)
    first.send_signal(signal.SIGTERM)
    first.communicate(timeout=120)
    again = subprocess.run([PYTHON, *args], cwd=REPO, capture_output=True, text=True, timeout=400)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "2 of 2 trials finished" in again.stdout
    assert _statuses(storage) == {"MultiGoal-v0-shared-s0": "finished", "MultiGoal-v0-separate-s0": "finished"}
    for name in ("MultiGoal-v0-shared-s0", "MultiGoal-v0-separate-s0"):
        assert [int(r["step"]) for r in read_metrics(storage / name)] == [300, 600], name
    third = subprocess.run([PYTHON, *args], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert third.returncode == 0 and "2 finished already" in third.stdout  # finished trials are skipped
    table = run_module("training.plot", str(storage), "--table", check=True).stdout
    assert "| MultiGoal-v0 shared | 1 |" in table and "| MultiGoal-v0 separate | 1 |" in table
    figure = run_module("training.plot", str(storage), "--out", str(tmp_path / "curves.png"), check=True)
    assert "wrote" in figure.stdout and (tmp_path / "curves.png").stat().st_size > 10_000


def test_sigterm_to_the_sweep_lets_the_running_trial_write_its_stop_checkpoint(tmp_path):
    # A budget that cannot finish and no periodic checkpoint: the only checkpoint the trial
    # can have is the one it writes when the sweep stops it.
    long_sweep = TINY_SWEEP.replace("seeds = [0, 1]", "seeds = [0]").replace("steps = 600", "steps = 1000000")
    long_sweep = long_sweep.replace("checkpoint_every = 100", "checkpoint_every = 1000000").replace(
        "eval_every = 300", "eval_every = 1000000"
    )
    sweep, storage = tmp_path / "long.toml", tmp_path / "storage"
    sweep.write_text(long_sweep.split("[variants.separate]")[0])
    args = ["-m", "training.sweep", str(sweep), "--storage", str(storage), "--refresh", "1", "--cpus", "1"]
    # Started as a script's background job (`nohup python -m training.sweep ... &`): SIGINT
    # ignored, which Ray's workers inherit, so Ray's cancellation alone would not stop the trial.
    no_sigint = functools.partial(signal.signal, signal.SIGINT, signal.SIG_IGN)
    driver = subprocess.Popen(
        [PYTHON, *args], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=no_sigint
    )
    log = storage / "MultiGoal-v0-shared-s0" / "log.txt"
    deadline = time.time() + 240
    while (
        time.time() < deadline and driver.poll() is None and "step/s" not in (log.read_text() if log.exists() else "")
    ):
        time.sleep(0.5)  # the trainer is past its start-up and stepping
    driver.send_signal(signal.SIGTERM)
    _, err = driver.communicate(timeout=300)
    assert driver.returncode == 130, err[-2000:]
    trial = storage / "MultiGoal-v0-shared-s0"
    stopped_at = re.search(r"stopped at step (\d+)", log.read_text())
    assert stopped_at, log.read_text()[-2000:]
    manifest = json.loads((trial / "checkpoint" / "manifest.json").read_text())
    assert manifest["step"] == int(stopped_at.group(1)) > 0
    assert json.loads((trial / "trial.json").read_text())["status"] == "stopped"


def test_a_trainer_stopped_from_outside_is_reported_stopped_and_the_others_run(tmp_path):
    # `pkill -TERM -f training.train` on one trial mid-sweep: it checkpoints and is stopped,
    # the sweep runs the next trial and then exits 1 (not every trial is finished).
    sweep, storage = tmp_path / "two.toml", tmp_path / "storage"
    two = TINY_SWEEP.replace("seeds = [0, 1]", "seeds = [0]").split("[variants.shared]")[0]
    sweep.write_text(two + '[variants.long]\nsteps = 1000000\n[variants.short]\nsteps = 300\n')  # fmt: skip
    args = ["-m", "training.sweep", str(sweep), "--storage", str(storage), "--refresh", "1", "--cpus", "1"]
    driver = subprocess.Popen([PYTHON, *args], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    long_trial = storage / "MultiGoal-v0-long-s0"
    deadline = time.time() + 240
    while time.time() < deadline and "step/s" not in (
        (long_trial / "log.txt").read_text() if (long_trial / "log.txt").exists() else ""
    ):
        time.sleep(0.5)
    os.kill(json.loads((long_trial / "trial.json").read_text())["pid"], signal.SIGTERM)
    out, err = driver.communicate(timeout=300)
    assert driver.returncode == 1, err[-2000:]
    assert "stopped MultiGoal-v0-long-s0: run the same command again" in err and "FAILED" not in err, err[-2000:]
    assert "1 of 2 trials finished, 0 failed and 1 stopped this time" in out, out[-2000:]
    assert _statuses(storage) == {"MultiGoal-v0-long-s0": "stopped", "MultiGoal-v0-short-s0": "finished"}


def test_a_trainer_stopped_by_a_signal_leaves_its_trial_stopped_not_failed():
    from training.sweep import trial_outcome

    assert trial_outcome(0) == "finished"
    assert trial_outcome(128 + signal.SIGTERM) == trial_outcome(128 + signal.SIGINT) == "stopped"
    assert trial_outcome(1) == trial_outcome(-signal.SIGKILL) == "failed"  # an error, or no checkpoint


def test_the_stopping_sweep_signals_only_this_hosts_trainers_of_its_trials(tmp_path):
    import socket

    from training.sweep import TRIAL_FILE, signal_local_trainers

    # Stand-ins for trainers: they exit 143 on SIGTERM; their command line names a folder.
    code = "import signal, sys, time; signal.signal(signal.SIGTERM, lambda *_: sys.exit(143)); time.sleep(60)"
    folders = [tmp_path / name for name in ("ours", "other-host", "reused-pid", "finished")]
    procs = []
    for folder in folders:
        folder.mkdir()
        named = folder if folder.name != "reused-pid" else tmp_path / "someone-else"
        procs.append(subprocess.Popen([PYTHON, "-c", code, "--out", str(named)]))
    host = socket.gethostname()
    records = [
        {"status": "running", "host": host, "pid": procs[0].pid},
        {"status": "running", "host": host + "-elsewhere", "pid": procs[1].pid},
        {"status": "running", "host": host, "pid": procs[2].pid},  # pid of a process not this trial's
        {"status": "finished", "host": host, "pid": procs[3].pid},
    ]
    for folder, record in zip(folders, records):
        (folder / TRIAL_FILE).write_text(json.dumps(record))
    (tmp_path / "no-record").mkdir()
    time.sleep(0.5)  # the handlers are installed
    try:
        assert signal_local_trainers([*folders, tmp_path / "no-record"]) == [procs[0].pid]
        assert procs[0].wait(timeout=30) == 143
        time.sleep(0.5)
        assert [proc.poll() for proc in procs[1:]] == [None, None, None]
    finally:
        for proc in procs:
            proc.kill()
            proc.wait()


def test_a_fresh_sweep_folder_runs_its_sac_trials_and_a_failing_trial_is_reported(tmp_path):
    sweep, storage = tmp_path / "mixed.toml", tmp_path / "new"
    one_seed = TINY_SWEEP.replace("seeds = [0, 1]", "seeds = [0]").replace("steps = 600", "steps = 300")
    sweep.write_text(one_seed.split("[variants.shared]")[0] + '[variants.shared]\nprefix_network = "shared"\n'
                     '[variants.sac]\nmethod = "sac"\n[variants.gpu]\ndevice = "cuda"\n')  # fmt: skip
    # --variant runs only the variants named: the failing one (no CUDA here) is not started.
    # The sweep writes trial.json and log.txt into a trial's folder before the trainer starts:
    # the SAC baseline must start there as training.train does, and keep those files.
    only = run_module("training.sweep", str(sweep), "--storage", str(storage), "--cpus", "1", "--refresh", "1",
                      "--variant", "shared", "--variant", "sac", timeout=600)  # fmt: skip
    assert only.returncode == 0, only.stdout[-2000:] + only.stderr[-2000:]
    assert "sweep tiny: 3 trials; variants shared, sac: 2 trials, 0 finished already" in only.stdout
    assert "2 of 3 trials finished, 0 failed and 0 stopped this time" in only.stdout
    assert _statuses(storage) == {"MultiGoal-v0-shared-s0": "finished", "MultiGoal-v0-sac-s0": "finished"}
    assert [int(r["step"]) for r in read_metrics(storage / "MultiGoal-v0-sac-s0")] == [300]
    assert (storage / "MultiGoal-v0-sac-s0" / "log.txt").stat().st_size > 0
    assert not (storage / "MultiGoal-v0-gpu-s0").exists()
    proc = subprocess.run(
        [PYTHON, "-m", "training.sweep", str(sweep), "--storage", str(storage), "--refresh", "1"],
        cwd=REPO, capture_output=True, text=True, timeout=400,
    )  # fmt: skip
    if "FAILED" not in proc.stderr:
        pytest.skip("this machine has CUDA: the failing variant ran")
    assert proc.returncode == 1 and "FAILED MultiGoal-v0-gpu-s0" in proc.stderr and "CUDA" in proc.stderr


def test_dry_run_lists_the_trials_with_overrides(tmp_path):
    sweep = tmp_path / "tiny.toml"
    sweep.write_text(TINY_SWEEP)
    proc = run_module(
        "training.sweep", str(sweep), "--storage", str(tmp_path / "s"), "--dry-run", "--set", "steps=50",
        "--set", "hidden_sizes=[8, 8]", check=True,
    )  # fmt: skip
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 4 and all("--steps 50" in line and "--hidden-sizes 8 8" in line for line in lines)
    assert not (tmp_path / "s").exists()
    only = run_module("training.sweep", str(sweep), "--dry-run", "--variant", "separate", check=True)
    assert [line.split()[0] for line in only.stdout.strip().splitlines()] == [
        "MultiGoal-v0-separate-s0",
        "MultiGoal-v0-separate-s1",
    ]
    unknown = run_module("training.sweep", str(sweep), "--dry-run", "--variant", "shard")
    assert unknown.returncode == 2 and "--variant 'shard': " in unknown.stderr
    assert "has the variants shared, separate" in unknown.stderr


def test_a_sac_trial_gets_every_field_the_baseline_takes(tmp_path):
    sweep = tmp_path / "sac.toml"
    sweep.write_text(
        TINY_SWEEP.replace("batch_size = 32", "batch_size = 32\nbuffer_size = 5000")
        + '[variants.sac]\nmethod = "sac"\n'
    )
    proc = run_module("training.sweep", str(sweep), "--storage", str(tmp_path / "s"), "--dry-run", check=True)
    sac = [line for line in proc.stdout.splitlines() if "-sac-s" in line]
    assert len(sac) == 2 and all("training.baselines" in line for line in sac)
    for line in sac:  # the sweep's values, not the baseline's defaults
        assert "--buffer-size 5000" in line and "--batch-size 32" in line and "--hidden-sizes 32 32" in line
        assert line.count("--threads") == 1 and "--threads 1" in line


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda s: s.replace("eval_episodes = 2", "eval_episodez = 2"), "unknown field 'eval_episodez'"),
        (lambda s: s.replace('tasks = ["MultiGoal-v0"]', 'tasks = ["NoSuchEnv-v9"]'), "unknown env 'NoSuchEnv-v9'"),
        (lambda s: s.replace("seeds = [0, 1]", "seeds = []"), "the grid is empty"),
        (lambda s: s.replace('prefix_network = "separate"', 'prefix_network = "separate"\ntail_steps = 0'), "tail"),
        (lambda s: s + "\n[variants.x]\nmethod = 'ppo'\n", "method must be"),
        (lambda s: "not toml [", "not valid TOML"),
        (lambda s: s.replace('tasks = ["MultiGoal-v0"]', "tasks = [1]"), "'tasks' must be env ids"),
        (lambda s: s.replace("seeds = [0, 1]", "seeds = [true]"), "seeds must be integers >= 0"),
        (lambda s: s.replace('name = "tiny"', "name = 5"), "'name' must be a string"),
        (lambda s: s + "\n[variants]\nother = 1\n", "each variant must be a table"),
        (lambda s: s.replace("steps = 600", 'steps = "600"'), "config key 'steps' must be an integer"),
        (lambda s: s + '\n[variants.y]\ntasks = "MultiGoal-v0"\n', "tasks must be a list of env ids"),
    ],
)
def test_a_bad_sweep_file_is_refused_before_anything_starts(tmp_path, edit, words):
    from training.sweep import main

    sweep, storage = tmp_path / "bad.toml", tmp_path / "storage"
    sweep.write_text(edit(TINY_SWEEP))
    code, err = call_main(main, str(sweep), "--storage", str(storage))
    assert code == 2 and words in err, err
    assert len(err.strip().splitlines()) == 1 and not storage.exists()
    assert call_main(main, str(tmp_path / "bad.toml"), "--set", "stepz=3")[0] == 2


def test_a_sweep_path_or_storage_of_the_wrong_kind_is_refused(tmp_path):
    from training.sweep import main

    sweep, afile = tmp_path / "tiny.toml", tmp_path / "afile"
    sweep.write_text(TINY_SWEEP)
    afile.write_text("x")
    for args, words in [
        ([str(tmp_path)], "cannot read the sweep file"),
        ([str(sweep), "--storage", str(afile), "--dry-run"], "is a file, not a folder of trials"),
        ([str(sweep), "--set", "hidden_sizes=[16,", "--dry-run"], "config key 'hidden_sizes' must be a list"),
    ]:
        code, err = call_main(main, *args)
        assert code == 2 and words in err, (args, err)


def test_a_failed_write_leaves_the_old_file_whole(tmp_path, monkeypatch):
    import os

    from training.run.files import atomic_write_text

    path = tmp_path / "trial.json"
    atomic_write_text(path, '{"status": "running"}')

    def disk_full(_fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", disk_full)
    with pytest.raises(OSError):
        atomic_write_text(path, '{"status": "finished"}')
    assert json.loads(path.read_text()) == {"status": "running"}
    assert [p.name for p in tmp_path.iterdir()] == ["trial.json"]  # no temporary left behind


def test_every_shipped_sweep_pins_the_entropy_accounting():
    # The sweeps reproduce logged results: a TRFP variant that took the trainer's default
    # accounting would silently train another arm (and refuse to resume its trials) the
    # day that default changes.
    import tomllib

    for path in sorted((REPO / "sweeps").glob("*.toml")):
        data = tomllib.loads(path.read_text())
        for name, fields in data["variants"].items():
            if fields.get("method", "trfp") == "trfp":
                assert "surrogate_u0" in data.get("config", {}) | fields, f"{path.name} [variants.{name}]"


def test_a_trials_command_names_its_accounting_and_prefix_whatever_the_defaults():
    from training.run.config import TrainConfig
    from training.sweep import Trial

    for surrogate, flag in ((True, "--surrogate-u0"), (False, "--no-surrogate-u0")):
        config = TrainConfig(env="Hopper-v5", surrogate_u0=surrogate).to_dict()
        command = Trial("Hopper-v5", "v", 0, "trfp", config, "/tmp/x").command()
        assert flag in command and "--prefix-network" in command, command
