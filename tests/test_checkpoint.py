"""The portable checkpoint and the snapshots: resume anywhere, refuse what cannot resume."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import time
from pathlib import Path

import httpx
import numpy as np
import torch

from model_format import load_card
from tests.conftest import PYTHON, REPO, TINY, run_module, serve, start_module
from training.run.checkpoint import MANIFEST_FILE, checkpoint_dir, load_checkpoint, load_manifest
from training.run.config import TrainConfig
from training.run.metrics import read_metrics
from training.run.replay import buffer_observations
from training.train import TrainingRun

VARYING = {"perf/wall_time_s", "perf/env_steps_per_s", "perf/updates_per_s"}  # timings differ run to run
# Long enough that a SIGTERM after the first checkpoint lands mid-run.
LONG = [*TINY, "--steps", "900", "--eval-every", "300", "--checkpoint-every", "300", "--seed", "1", "--threads", "1"]


def tensors_equal(a, b) -> bool:
    """Exact equality of nested state dicts (tensors compared bit for bit)."""
    if isinstance(a, dict):
        return set(a) == set(b) and all(tensors_equal(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(tensors_equal(x, y) for x, y in zip(a, b))
    if torch.is_tensor(a):
        return torch.equal(a, b)
    return a == b


def portable_copy(run: Path, dest: Path) -> Path:
    """What a fresh clone holds of a run: config.json and checkpoint/ only."""
    dest.mkdir(parents=True)
    shutil.copy2(run / "config.json", dest / "config.json")
    shutil.copytree(checkpoint_dir(run), checkpoint_dir(dest))
    return dest


def test_sigterm_and_resume_in_a_fresh_folder_continue_as_an_uninterrupted_run(tmp_path):
    # The uninterrupted run trains beside the one that is cut (one thread each: the numbers
    # do not depend on timing).
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    uninterrupted = start_module("training.train", *LONG, "--out", str(whole))
    proc = subprocess.Popen([PYTHON, "-m", "training.train", *LONG, "--out", str(cut)], cwd=REPO,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        deadline = time.time() + 120
        while not (checkpoint_dir(cut) / MANIFEST_FILE).exists() and time.time() < deadline:
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
        _, whole_err = uninterrupted.communicate(timeout=300)
    finally:
        proc.kill()
        uninterrupted.kill()
    assert uninterrupted.returncode == 0, whole_err[-3000:]
    assert proc.returncode == 128 + signal.SIGTERM and "continue with --resume" in err
    stopped = load_manifest(cut).step
    assert 300 <= stopped < 900
    # Another folder holding only the portable part; the original run folder is gone.
    fresh = portable_copy(cut, tmp_path / "elsewhere" / "run")
    shutil.rmtree(cut)
    resumed = run_module("training.train", *LONG, "--out", str(fresh), "--resume", check=True)
    assert f"at step {stopped:,}" in resumed.stderr and "bit for bit" in resumed.stderr

    a, manifest_a = load_checkpoint(whole)
    b, manifest_b = load_checkpoint(fresh)
    assert a.step == b.step == 900 and a.episodes == b.episodes and a.updates == b.updates
    assert tensors_equal(a.agent, b.agent)  # the same updates, to the last bit
    assert torch.equal(a.torch_rng, b.torch_rng) and a.action_space_rng == b.action_space_rng
    config = TrainConfig.from_dict(a.config)
    assert np.array_equal(
        buffer_observations(whole, config.env, config.buffer_size),
        buffer_observations(fresh, config.env, config.buffer_size),
    )
    first_a, first_b = manifest_a.chunks[0], manifest_b.chunks[0]  # both runs' steps 0-300
    assert (first_a.end, first_a.transitions_sha256) == (first_b.end, first_b.transitions_sha256)
    assert manifest_b.resumes[0]["step"] == stopped and manifest_b.resumes[0]["reproduced"] is True
    strip = lambda run: [{k: v for k, v in r.items() if k not in VARYING} for r in read_metrics(run)]  # noqa: E731
    # The resumed folder logs the evaluations from the resume on, identical to the whole run's.
    assert strip(fresh) == [r for r in strip(whole) if int(r["step"]) > stopped]


def test_the_replayed_buffer_is_the_buffer_the_run_trained_on(tmp_path):
    config = TrainConfig(
        env="MultiGoal-v0", steps=300, learning_starts=100, eval_every=300, eval_episodes=1,
        hidden_sizes=(16, 16), batch_size=16, checkpoint_every=120, buffer_size=250, threads=1,
    )  # fmt: skip
    run = TrainingRun(config, tmp_path / "run")
    run.run()
    resumed = TrainingRun(TrainConfig.from_dict(config.to_dict()), tmp_path / "run", resume=True)
    resumed.restore()
    for name in ("obs", "action", "reward", "next_obs", "terminated"):  # a full ring: the newest 250
        assert torch.equal(getattr(run.buffer, name), getattr(resumed.buffer, name)), name
    assert (resumed.buffer.position, resumed.buffer.size) == (run.buffer.position, run.buffer.size)
    assert np.array_equal(resumed.obs, run.obs) and resumed.episode_return == run.episode_return


def resume_argv(run: Path) -> list[str]:
    return [*TINY, "--seed", "0", "--steps", "600", "--out", str(run), "--resume"]


def resume_error(run: Path) -> str:
    """Resume ``run`` by the command line; it must be refused with one line and exit code 2,
    changing nothing."""
    return resume_errors([run], command_line=True)[run]


# One process resumes every folder in turn with training.train's main (what the command
# line runs), so that the refusals, which differ only in the check that fails, cost one
# process start instead of one each.
RESUME_EACH = """
import contextlib, io, json, sys
from training.train import main
results = []
for argv in json.loads(sys.argv[1]):
    with contextlib.redirect_stderr(io.StringIO()) as err:
        code = main(argv)
    results.append([code, err.getvalue()])
print(json.dumps(results))
"""


def resume_errors(runs: list[Path], command_line: bool = False) -> dict[Path, str]:
    """The last stderr line of each refused resume (exit code 2, no traceback, the
    manifest unchanged), by folder."""
    before = {run: (checkpoint_dir(run) / MANIFEST_FILE).read_bytes() for run in runs}
    if command_line:
        procs = [run_module("training.train", *resume_argv(run)) for run in runs]
        results = [(proc.returncode, proc.stderr) for proc in procs]
    else:
        argv = json.dumps([resume_argv(run) for run in runs])
        proc = subprocess.run([PYTHON, "-c", RESUME_EACH, argv], cwd=REPO, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        results = json.loads(proc.stdout.strip().splitlines()[-1])
    errors = {}
    for run, (code, stderr) in zip(runs, results):
        assert code == 2 and "Traceback" not in stderr, (run, stderr)
        assert (checkpoint_dir(run) / MANIFEST_FILE).read_bytes() == before[run]
        errors[run] = stderr.strip().splitlines()[-1]
    return errors


def edit_manifest(run: Path, **changes) -> None:
    path = checkpoint_dir(run) / MANIFEST_FILE
    path.write_text(json.dumps(json.loads(path.read_text()) | changes))


def test_a_corrupt_truncated_or_foreign_checkpoint_is_refused_with_one_line(tiny_run, tmp_path):
    def copy(name: str) -> Path:
        return portable_copy(tiny_run, tmp_path / name)

    run = copy("chunk")
    chunk = checkpoint_dir(run) / load_manifest(run).chunks[1].file
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    error = resume_error(run)  # the real command line
    assert "is corrupt or truncated" in error and chunk.name in error

    expected = {}  # folder -> what its refusal must say
    run = copy("state")
    state = checkpoint_dir(run) / load_manifest(run).state_file
    state.write_bytes(state.read_bytes()[:1000])
    expected[run] = ["is corrupt or truncated"]
    exported = run_module("training.export", str(run), "--out", str(tmp_path / "m"))
    assert exported.returncode == 2 and "is corrupt or truncated" in exported.stderr
    assert not (tmp_path / "m").exists()

    run = copy("missing")
    (checkpoint_dir(run) / load_manifest(run).chunks[0].file).unlink()
    expected[run] = ["is missing"]

    run = copy("env")
    edit_manifest(run, env_id="Hopper-v5")
    expected[run] = ["written by a Hopper-v5 run, this run is MultiGoal-v0"]

    run = copy("shape")
    edit_manifest(run, obs_dim=3)
    expected[run] = ["3/2 dims, the env's 2/2"]

    run = copy("versions")
    manifest = json.loads((checkpoint_dir(run) / MANIFEST_FILE).read_text())
    edit_manifest(run, versions=manifest["versions"] | {"mujoco": "2.3.7"})
    expected[run] = ["mujoco 2.3.7", "another major version"]

    run = copy("format")
    edit_manifest(run, format=1)
    expected[run] = ["checkpoint format 1"]

    run = copy("json")
    (checkpoint_dir(run) / MANIFEST_FILE).write_text("{not json")
    expected[run] = ["is not valid JSON"]

    errors = resume_errors(list(expected))
    for run, phrases in expected.items():
        assert all(phrase in errors[run] for phrase in phrases), (run.name, errors[run])


def test_transitions_that_differ_from_the_record_are_reported_not_hidden(tiny_run, tmp_path):
    run = portable_copy(tiny_run, tmp_path / "run")
    manifest = json.loads((checkpoint_dir(run) / MANIFEST_FILE).read_text())
    manifest["chunks"][0]["transitions_sha256"] = "0" * 64  # as if another CPU stepped the env differently
    (checkpoint_dir(run) / MANIFEST_FILE).write_text(json.dumps(manifest))
    proc = run_module("training.train", *TINY, "--seed", "0", "--steps", "600", "--out", str(run), "--resume")
    assert proc.returncode == 0, proc.stderr
    assert "1 chunk(s) regenerate transitions that differ from the original run's" in proc.stderr
    record = load_manifest(run).resumes[-1]
    assert record["step"] == 400 and record["reproduced"] is False and record["differing_chunks"] == 1
    assert load_manifest(run).step == 600


def test_best_and_last_snapshots_follow_their_rule_and_serve(tiny_run):
    rows = read_metrics(tiny_run)
    returns = {int(r["step"]): float(r["eval/one_step_return_mean"]) for r in rows}
    best, last = load_card(tiny_run / "best"), load_card(tiny_run / "last")  # hashes checked
    assert last.training.snapshot.rule == "last" and last.training.snapshot.step == 400
    assert best.training.snapshot.rule == "best_one_step"
    assert best.training.snapshot.step == max(returns, key=returns.get)  # the first of equal bests
    assert best.training.snapshot.one_step_return_mean == max(returns.values())
    assert best.eval["one_step"].return_mean == max(returns.values())
    assert load_checkpoint(tiny_run)[0].best_one_step == {"step": best.training.snapshot.step,
                                                         "return_mean": max(returns.values())}  # fmt: skip
    # TRFP_MODEL_DIR pointed at the run folder serves both (checkpoint/ and tb/ hold no card).
    with serve(tiny_run) as url:
        listed = httpx.get(f"{url}/models").json()
        assert {m["name"] for m in listed["models"]} == {"best", "last"}
        for name in ("best", "last"):
            reply = httpx.post(f"{url}/act", json={"model": name, "observation": [0.5, -0.5], "steps": 1})
            assert reply.status_code == 200 and len(reply.json()["action"]) == 2


def test_a_kill_mid_snapshot_leaves_a_servable_folder(tiny_run, tmp_path):
    dest = tmp_path / "snap"
    shutil.copytree(tiny_run / "last", dest)
    writer = (
        "import sys\nfrom pathlib import Path\nfrom model_format import read_card, write_model_folder\n"
        "src = Path(sys.argv[1]); card = read_card(src)\n"
        "blobs = {n: (src / n).read_bytes() for n in card.onnx_files}\n"
        "i = 0\nwhile True:\n"
        "    i += 1\n"
        "    write_model_folder(sys.argv[2], card.model_copy(update={'name': f'v{i}'}), blobs)\n"
    )
    rng = np.random.default_rng(0)
    for _ in range(5):
        proc = subprocess.Popen([PYTHON, "-c", writer, str(tiny_run / "last"), str(dest)], cwd=REPO)
        deadline = time.time() + 1.0 + rng.uniform(0, 0.5)  # past interpreter start: mid-write of some folder
        while time.time() < deadline:  # a reader meanwhile always finds a whole folder
            load_card(dest)
        proc.kill()
        proc.wait()
        assert load_card(dest).name.startswith(("v", "MultiGoal")), "the folder must be whole"
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != "snap"]
    assert all(name.startswith(".snap.") for name in leftovers)  # hidden: never served


def test_resume_before_any_checkpoint_starts_the_run(tmp_path):
    out = tmp_path / "run"
    run_module("training.train", *TINY, "--steps", "200", "--out", str(out), "--resume", check=True)
    assert load_manifest(out).step == 200


def test_folders_are_swapped_in_one_atomic_step(tmp_path):
    from model_format.card import _exchange

    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    (a / "which").write_text("a"), (b / "which").write_text("b")
    assert _exchange(a, b), "renameat2(RENAME_EXCHANGE) is missing here: a reader may see no folder"
    assert ((a / "which").read_text(), (b / "which").read_text()) == ("b", "a")


def test_a_second_sigterm_while_stopping_does_not_kill_the_trainer_on_its_way_out():
    # A stopping sweep signals a trial's trainer twice (its Ray task and the driver itself):
    # the second signal, after the stop checkpoint, must not turn exit 143 into death by -15.
    code = (
        "import os, signal, sys\n"
        "from training.run.stop import StopRequest\n"
        "with StopRequest() as stop:\n"
        "    os.kill(os.getpid(), signal.SIGTERM)\n"
        "assert stop.signal == signal.SIGTERM\n"
        "os.kill(os.getpid(), signal.SIGTERM)  # after the block: the process is on its way out\n"
        "sys.exit(128 + stop.signal)\n"
    )
    proc = subprocess.run([PYTHON, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM, proc.stderr


def test_without_a_signal_the_previous_handlers_come_back():
    from training.run.stop import StopRequest

    before = signal.getsignal(signal.SIGTERM)
    with StopRequest():
        assert signal.getsignal(signal.SIGTERM) != before
    assert signal.getsignal(signal.SIGTERM) == before


def test_a_cuda_runs_generator_is_checkpointed_and_restored(tmp_path, monkeypatch):
    import io

    import training.train
    from training.run.checkpoint import save_checkpoint

    config = TrainConfig(
        env="MultiGoal-v0", steps=200, learning_starts=100, eval_every=200, eval_episodes=1,
        hidden_sizes=(16, 16), batch_size=16, checkpoint_every=200, threads=1, device="cpu",
    )  # fmt: skip
    run = TrainingRun(config, tmp_path / "run")
    run.run()
    # A CPU run's state file holds no CUDA record (the records it held before there was one),
    # and a state file without one loads: cuda_rng is None.
    state, manifest = load_checkpoint(run.out)
    raw = torch.load(io.BytesIO((checkpoint_dir(run.out) / manifest.state_file).read_bytes()), weights_only=True)
    assert state.cuda_rng is None and "cuda_rng" not in raw
    # What a CUDA run saves (no GPU here: torch.cuda's generator calls are stood in for).
    generator = torch.randint(0, 256, (16,), dtype=torch.uint8)
    saved, restored = [], []
    monkeypatch.setattr(torch.cuda, "get_rng_state", lambda device="cuda": saved.append(device) or generator.clone())
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda new, device="cuda": restored.append((new, device)))
    run.device = torch.device("cuda")
    save_checkpoint(run.out, run.state(finished=True), run.manifest)
    assert saved == [torch.device("cuda")] and torch.equal(load_checkpoint(run.out)[0].cuda_rng, generator)
    # A resume on CUDA puts it back on the run's device (after manual_seed reset it) ...
    monkeypatch.setattr(training.train, "load_checkpoint", lambda out, map_location: load_checkpoint(out))
    resumed = TrainingRun(TrainConfig.from_dict(config.to_dict()), run.out, resume=True)
    resumed.device = torch.device("cuda")
    resumed.restore()
    assert len(restored) == 1 and torch.equal(restored[0][0], generator) and restored[0][1] == torch.device("cuda")
    assert restored[0][0].device.type == "cpu"  # torch.cuda.set_rng_state takes a CPU tensor
    # ... and a resume on CPU leaves torch.cuda alone.
    TrainingRun(TrainConfig.from_dict(config.to_dict()), run.out, resume=True).restore()
    assert len(restored) == 1
