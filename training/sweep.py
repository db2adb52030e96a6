"""Sweeps on Ray: tasks x variants x seeds, each trial one resumable training run.

    python -m training.sweep SWEEP.toml [--address local|auto|ray://HOST:PORT] [--storage DIR]
                             [--dry-run] [--set FIELD=VALUE ...]

A sweep file (TOML) names the grid:

    name = "decoupled-prefix"
    tasks = ["Hopper-v5", "HalfCheetah-v5"]
    seeds = [0, 1, 2]
    [config]                        # TrainConfig fields of every trial: budget, evaluation
    steps = 100000
    eval_every = 10000
    eval_episodes = 20
    [variants.shared]               # one table per variant: the fields it changes
    prefix_network = "shared"
    [variants.sac]
    method = "sac"                  # Stable-Baselines3 SAC (training.baselines) instead
    tasks = ["Hopper-v5"]           # optional: the variant runs on these tasks only

Every combination is one trial: ``python -m training.train ... --resume`` (or
``training.baselines``) in its own folder ``STORAGE/TASK-VARIANT-sSEED`` with one torch
thread per CPU Ray gives it. Trials are Ray core tasks (``num_cpus=1``): each is a long,
self-checkpointing subprocess, so nothing of Ray Tune's search or schedulers is needed, and
a task Ray retries after a node failure resumes from the trial's checkpoint. Starting the
same command again continues unfinished trials and skips finished ones (``trial.json``);
a failed trial is reported with its last log lines and does not stop the others.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from envs import UsageError
from training.run.config import SAC_FLAGS, TrainConfig, check_flags
from training.run.files import atomic_write_text
from training.run.metrics import read_metrics

TRIAL_FILE = "trial.json"  # a trial's identity and status, in its folder
SWEEP_FILE = "sweep-{name}.json"  # the sweep's trials, in the storage folder (sweeps may share one)
LOG_FILE = "log.txt"


@dataclass
class Trial:
    """One run of the grid."""

    task: str
    variant: str
    seed: int
    method: str  # "trfp" or "sac"
    config: dict  # TrainConfig fields (all of them for TRFP)
    folder: str = ""

    @property
    def name(self) -> str:
        """``TASK-VARIANT-sSEED``: the folder name under the storage."""
        return f"{self.task}-{self.variant}-s{self.seed}"

    def command(self) -> list[str]:
        """The trainer's command line (resumable) for this trial."""
        if self.method == "sac":
            args = ["-m", "training.baselines", "--resume", "--threads", "1", "--out", self.folder]
            for key in SAC_FLAGS:
                if key == "threads":
                    continue  # one thread per trial, above
                value = self.config[key]
                flag = "--" + key.replace("_", "-")
                args += [flag, *map(str, value)] if isinstance(value, list | tuple) else [flag, str(value)]
            return args
        args = ["-m", "training.train", "--resume", "--out", self.folder]
        defaults = TrainConfig().to_dict()
        for f in dataclasses.fields(TrainConfig):
            value = self.config[f.name]
            if f.name == "threads":
                value = 1
            # Always on the line, whatever the defaults: what names the trial, and the choices
            # whose default has changed or may change (a trainer of another version than
            # this sweep must not train another arm).
            explicit = f.name in ("env", "seed", "steps", "threads", "surrogate_u0", "prefix_network")
            if not explicit and (value == defaults[f.name] or value is None):
                continue
            flag = "--" + f.name.replace("_", "-")
            if isinstance(value, bool):
                args.append(flag if value else "--no-" + f.name.replace("_", "-"))
            elif isinstance(value, list | tuple):
                args += [flag, *map(str, value)]
            else:
                args += [flag, str(value)]
        return args


@dataclass
class Sweep:
    """A sweep file, checked."""

    name: str
    trials: list[Trial] = field(default_factory=list)


def parse_value(text: str):
    """``--set`` values: JSON where it parses (300, [32, 32], true), else the string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def load_sweep(path: Path, overrides: dict) -> Sweep:
    """Read and check a sweep file; every problem is one UsageError naming it."""
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"no sweep file {path}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path} is not valid TOML ({exc})") from None
    except OSError as exc:  # a folder, no permission
        raise UsageError(f"cannot read the sweep file {path}: {exc.strerror or exc}") from None
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown_top = set(data) - {"name", "tasks", "seeds", "config", "variants"}
    if unknown_top:
        raise UsageError(
            f"{path}: unknown key {sorted(unknown_top)[0]!r} (expected name, tasks, seeds, config, variants)"
        )
    tasks, seeds = data.get("tasks", []), data.get("seeds", [])
    variants, shared = data.get("variants", {"default": {}}), data.get("config", {})
    check_flags(
        [
            (isinstance(data.get("name", ""), str), f"{path}: 'name' must be a string"),
            (isinstance(tasks, list) and len(tasks) > 0, f"{path}: the grid is empty: 'tasks' names no task"),
            (all(isinstance(t, str) for t in tasks), f"{path}: 'tasks' must be env ids (strings)"),
            (isinstance(seeds, list) and len(seeds) > 0, f"{path}: the grid is empty: 'seeds' names no seed"),
            (
                all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds),
                f"{path}: seeds must be integers >= 0",
            ),
            (isinstance(shared, dict), f"{path}: 'config' must be a table ([config])"),
            (isinstance(variants, dict) and len(variants) > 0, f"{path}: the grid is empty: no variant"),
            (
                all(isinstance(v, dict) for v in variants.values()),
                f"{path}: each variant must be a table ([variants.NAME])",
            ),
        ],
        UsageError,
    )
    for where, fields in [("config", shared), *((f"variants.{k}", v) for k, v in variants.items())]:
        bad = set(fields) - known - ({"method", "tasks"} if where.startswith("variants.") else set())
        if bad:
            raise UsageError(f"{path}: [{where}] has unknown field {sorted(bad)[0]!r} (TrainConfig fields, see --help)")
    bad = set(overrides) - known
    if bad:
        raise UsageError(f"--set {sorted(bad)[0]}: not a TrainConfig field")
    check_envs(path, tasks)
    sweep = Sweep(data.get("name", path.stem))
    for variant, fields in variants.items():
        fields = dict(fields)
        method = fields.pop("method", "trfp")
        if method not in ("trfp", "sac"):
            raise UsageError(f"{path}: [variants.{variant}] method must be 'trfp' or 'sac', got {method!r}")
        only = fields.pop("tasks", tasks)
        if not isinstance(only, list) or not all(isinstance(t, str) for t in only):
            raise UsageError(f"{path}: [variants.{variant}] tasks must be a list of env ids, got {only!r:.60}")
        if set(only) - set(tasks):
            raise UsageError(f"{path}: [variants.{variant}] tasks {sorted(set(only) - set(tasks))} are not in 'tasks'")
        for task in only:
            for seed in seeds:
                values = TrainConfig().to_dict() | shared | fields | overrides | {"env": task, "seed": seed}
                try:
                    config = TrainConfig.from_dict(values)
                    config.validate()
                except (TypeError, ValueError) as exc:
                    raise UsageError(f"{path}: trial {task}-{variant}-s{seed}: {exc}") from None
                sweep.trials.append(Trial(task, variant, seed, method, config.to_dict()))
    return sweep


def check_envs(path: Path, tasks: list[str]) -> None:
    """Refuse an unknown env id before anything starts."""
    import gymnasium as gym

    import envs.multigoal  # noqa: F401  (registers MultiGoal-v0)

    for task in tasks:
        try:
            gym.spec(task)
        except gym.error.Error as exc:
            raise UsageError(f"{path}: unknown env {task!r} ({exc})") from None


def trial_status(folder: Path) -> str:
    """``finished``, ``failed``, ``running`` (or interrupted), or ``pending``."""
    try:
        return json.loads((folder / TRIAL_FILE).read_text())["status"]
    except (OSError, ValueError, KeyError, TypeError):  # no record yet, or one cut short
        return "pending"


def _trial_process_setup() -> None:
    """In the trainer's process: SIGTERM (and so a checkpoint) if its Ray worker dies, and
    the normal priority back. Ray runs its workers at niceness 15, which a trial would
    inherit: measured here beside other jobs, a 10 s run took 239 s."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, 0)
    except OSError:  # lowering niceness needs CAP_SYS_NICE; then the trial keeps Ray's
        pass


# How long a stopping sweep waits for its trials to write their stop checkpoints (an
# evaluation in progress finishes first: a few minutes on the largest tasks here).
STOP_TIMEOUT_S = 600.0


def run_trial(trial: Trial, repo: str) -> dict:
    """Run one trial to the end (resuming it); returns its status and last log lines.

    Cancelled by the sweep (``ray.cancel`` raises KeyboardInterrupt here), it sends the
    trainer SIGTERM and waits for its stop checkpoint before returning. A trainer that
    exits on SIGTERM or SIGINT, from here or from anyone else, leaves the trial
    ``stopped``: the next run of the sweep resumes it where it stopped.
    """
    # Ray cancels a running task by simulating SIGINT, which does nothing where SIGINT is
    # ignored: a sweep started as a background job of a script (`nohup ... &`) passes that
    # on to Ray's workers. Here the cancellation always becomes a KeyboardInterrupt.
    with contextlib.suppress(ValueError):  # not the main thread: then Ray handles it
        signal.signal(signal.SIGINT, signal.default_int_handler)
    folder = Path(trial.folder)
    folder.mkdir(parents=True, exist_ok=True)
    record = dataclasses.asdict(trial)
    atomic_write_text(folder / TRIAL_FILE, json.dumps(record | {"status": "running"}, indent=2))
    env = os.environ | {"OMP_NUM_THREADS": "1", "PYTHONPATH": repo}
    with open(folder / LOG_FILE, "ab") as log:
        proc = subprocess.Popen(
            [sys.executable, *trial.command()],
            cwd=repo,
            env=env,
            stdout=log,
            stderr=log,
            preexec_fn=_trial_process_setup,
        )
        # Where the trainer runs, so a stopping sweep on this host can signal it directly.
        running = record | {"status": "running", "host": socket.gethostname(), "pid": proc.pid}
        atomic_write_text(folder / TRIAL_FILE, json.dumps(running, indent=2))
        try:
            while proc.poll() is None:  # a blocking wait() would not see the cancellation
                time.sleep(0.5)
        except KeyboardInterrupt:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    tail = (folder / LOG_FILE).read_text(errors="replace").splitlines()[-5:]
    status = trial_outcome(proc.returncode)
    done = record | {"status": status, "returncode": proc.returncode}
    atomic_write_text(folder / TRIAL_FILE, json.dumps(done, indent=2))
    return {"name": trial.name, "status": status, "returncode": proc.returncode, "tail": tail}


# A trainer stopped by a signal checkpoints and exits with 128 + that signal (StopRequest).
STOP_EXIT_CODES = {128 + signal.SIGTERM, 128 + signal.SIGINT}


def trial_outcome(returncode: int) -> str:
    """A trial's status from its trainer's exit code: finished, stopped (it checkpointed on a
    signal and resumes), or failed (an error, or killed before it could checkpoint)."""
    if returncode == 0:
        return "finished"
    return "stopped" if returncode in STOP_EXIT_CODES else "failed"


def signal_local_trainers(folders: list[Path]) -> list[int]:
    """SIGTERM the trainers of these trials that run on this host; returns their pids.

    The sweep's stop does not rely on Ray's cancellation alone reaching a task: the trainer
    named in a running trial's ``trial.json`` is signalled directly, if its command line
    still names the trial's folder (so a reused pid is left alone). A second SIGTERM after
    the task's own is harmless: the trainer stops once, at its next step.
    """
    host, signalled = socket.gethostname(), []
    for folder in folders:
        try:
            record = json.loads((folder / TRIAL_FILE).read_text())
        except (OSError, json.JSONDecodeError):
            continue
        pid = record.get("pid")
        if record.get("status") != "running" or record.get("host") != host or not isinstance(pid, int):
            continue
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            if os.fsencode(str(folder)) not in cmdline:
                continue
            os.kill(pid, signal.SIGTERM)
        except (OSError, ValueError):  # gone already, or no /proc here
            continue
        signalled.append(pid)
    return signalled


def stop_trials(pending: dict) -> None:
    """Cancel the sweep's tasks, SIGTERM the trainers running here, and wait until the
    running trials have checkpointed: Ray's shutdown alone would kill the trainers first."""
    import ray

    refs = list(pending)
    for ref in refs:
        ray.cancel(ref)  # not force: a running task gets KeyboardInterrupt (run_trial)
    signalled = signal_local_trainers([Path(trial.folder) for trial in pending.values()])
    deadline = time.monotonic() + STOP_TIMEOUT_S
    ray.wait(refs, num_returns=len(refs), timeout=STOP_TIMEOUT_S)
    while signalled and time.monotonic() < deadline:  # in case Ray answered before they exited
        signalled = [pid for pid in signalled if _alive(pid)]
        time.sleep(0.5)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except OSError:
        return False
    return True


def progress_line(trial: Trial) -> str:
    """``task variant seed: status, step, last returns`` from the trial's metrics."""
    folder = Path(trial.folder)
    rows = read_metrics(folder)
    status = trial_status(folder)
    if not rows:
        return f"{trial.task:<16} {trial.variant:<16} s{trial.seed}  {status}"
    last = rows[-1]
    if "eval/return_mean" in last:
        returns = f"return {float(last['eval/return_mean']):.1f}"
    else:
        returns = (
            f"standard {float(last['eval/standard_return_mean']):.1f}  "
            f"one-step {float(last['eval/one_step_return_mean']):.1f}"
        )
    return f"{trial.task:<16} {trial.variant:<16} s{trial.seed}  {status:<8} step {int(last['step']):>8,}  {returns}"


def connect(address: str, cpus: int | None = None) -> None:
    """Start Ray here (``local``, with ``cpus`` CPUs: trials at once) or join a cluster
    (``auto``, ``ray://HOST:PORT``)."""
    import ray

    if address == "local":
        ray.init(num_cpus=cpus or os.cpu_count(), include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)


def run_sweep(
    sweep: Sweep,
    storage: Path,
    address: str,
    refresh_s: float,
    cpus: int | None = None,
    variants: list[str] | None = None,
) -> list[dict]:
    """Run the unfinished trials on Ray (only those of ``variants`` when given); returns each
    trial's result (finished ones skipped)."""
    import ray

    storage.mkdir(parents=True, exist_ok=True)
    atomic_write_text(
        storage / SWEEP_FILE.format(name=sweep.name),
        json.dumps({"name": sweep.name, "trials": [dataclasses.asdict(t) for t in sweep.trials]}, indent=2),
    )
    chosen = [t for t in sweep.trials if not variants or t.variant in variants]
    todo = [t for t in chosen if trial_status(Path(t.folder)) != "finished"]
    chosen_line = f"; variants {', '.join(variants)}: {len(chosen)} trials" if variants else ""
    finished = len(chosen) - len(todo)
    print(f"sweep {sweep.name}: {len(sweep.trials)} trials{chosen_line}, {finished} finished already", flush=True)
    if not todo:
        return []
    connect(address, cpus)
    remote = ray.remote(num_cpus=1, max_retries=3)(run_trial)
    repo = str(Path(__file__).resolve().parent.parent)
    pending = {remote.remote(t, repo): t for t in todo}
    results, shown = [], ""

    def interrupt(_signum, _frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)  # SIGTERM as Ctrl-C: the trials checkpoint, then Ray shuts down
    try:
        while pending:
            done, _ = ray.wait(list(pending), timeout=refresh_s)
            for ref in done:
                pending.pop(ref)
                results.append(ray.get(ref))
            block = "\n".join(progress_line(t) for t in sweep.trials)
            if block != shown:
                print(block + "\n", flush=True)
                shown = block
    except KeyboardInterrupt:
        print("stopping: the running trials write their checkpoints", file=sys.stderr, flush=True)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not cut the wait short
        stop_trials(pending)
        raise
    finally:
        ray.shutdown()
    return results


def main(argv: list[str] | None = None) -> int:
    """Entry point: a bad sweep file or flag prints one line and exits 2 before anything starts."""
    p = argparse.ArgumentParser(prog="python -m training.sweep", description=__doc__.split("\n\n")[0])
    p.add_argument("sweep", type=Path, help="a sweep file (TOML)")
    p.add_argument("--address", default="local", help="local (start Ray here), auto, or ray://HOST:PORT")
    p.add_argument("--storage", type=Path, default=None, help="trial folders go here (default: runs/sweeps/NAME)")
    p.add_argument("--dry-run", action="store_true", help="list the trials and their commands, start nothing")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a field in every trial")
    p.add_argument("--refresh", type=float, default=30.0, help="seconds between progress blocks")
    p.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="NAME",
        help="run only this variant's trials (repeatable); the others are left as they are",
    )
    p.add_argument(
        "--cpus",
        type=int,
        default=None,
        help="with --address local: CPUs Ray may use, so trials at once (default: all)",
    )
    args = p.parse_args(argv)
    try:
        overrides = {}
        for item in args.set:
            key, sep, value = item.partition("=")
            if not sep:
                raise UsageError(f"--set {item!r}: expected FIELD=VALUE")
            overrides[key] = parse_value(value)
        sweep = load_sweep(args.sweep, overrides)
        names = list(dict.fromkeys(t.variant for t in sweep.trials))
        args.variant = list(dict.fromkeys(args.variant))  # a name given twice counts once
        for variant in args.variant:
            if variant not in names:
                raise UsageError(f"--variant {variant!r}: {args.sweep} has the variants {', '.join(names)}")
        storage = args.storage or Path("runs") / "sweeps" / sweep.name
        if storage.exists() and not storage.is_dir():
            raise UsageError(f"--storage {storage} is a file, not a folder of trials")
        for trial in sweep.trials:
            trial.folder = str((storage / trial.name).resolve())
        if args.dry_run:
            for trial in sweep.trials:
                if args.variant and trial.variant not in args.variant:
                    continue
                status = trial_status(Path(trial.folder))
                print(f"{trial.name:<40} {status:<9} python {' '.join(trial.command())}")
            return 0
        if args.cpus is not None and (args.cpus < 1 or args.address != "local"):
            raise UsageError("--cpus must be at least 1 and goes with --address local (a cluster has its own)")
        results = run_sweep(sweep, storage, args.address, args.refresh, args.cpus, args.variant)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: the trials checkpointed; run the same command again to continue", file=sys.stderr)
        return 130
    failed = [r for r in results if r["status"] == "failed"]
    for result in failed:
        print(f"FAILED {result['name']} (exit {result['returncode']}):", file=sys.stderr)
        for line in result["tail"]:
            print(f"    {line}", file=sys.stderr)
    stopped = [r for r in results if r["status"] == "stopped"]  # a trainer signalled: it checkpointed
    for result in stopped:
        print(f"stopped {result['name']}: run the same command again to continue it", file=sys.stderr)
    finished = sum(trial_status(Path(t.folder)) == "finished" for t in sweep.trials)
    print(
        f"sweep {sweep.name}: {finished} of {len(sweep.trials)} trials finished, {len(failed)} failed "
        f"and {len(stopped)} stopped this time"
    )
    for trial in sweep.trials:
        print(progress_line(trial))
    return 1 if failed or stopped else 0


if __name__ == "__main__":
    sys.exit(main())
