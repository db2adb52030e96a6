"""Stable-Baselines3 SAC with TRFP's network sizes, for side-by-side results.

    python -m training.baselines --env Hopper-v5 --steps 100000 --seed 0 --out runs/sac-hopper-s0

Its hyperparameters are ``TrainConfig`` fields (``training.run.config``), handed to SB3
under SB3's names by one table (``SB3_FIELDS``): the flags set the fields in ``FLAGS``,
the others keep the trainer's defaults. So: the same 3x256 Mish actor and critics, batch
256, learning rates 3e-4, buffer 1e6, gamma 0.99, tau 0.005, one update per env step,
automatic temperature from 1.0 toward -dim(A), the same random steps before learning,
and the same evaluation episodes (seeds) as ``training.train``. SAC acts with its
deterministic (mean) action at evaluation.

Writes ``metrics.csv`` (``step``, ``eval/return_mean``, ...), ``config.json`` and, at the
end, ``sac.zip``. After every evaluation it writes a checkpoint (``checkpoints/step-N/``:
the SB3 model with its optimizers, the replay buffer, the RNG states), so ``--resume``
continues an interrupted run from its last evaluation, under the trainer's rule of what
may change (``RESUMABLE_FIELDS``). A resumed run starts a fresh episode, seeded by the
step it resumes at (as ``training.train`` does): it is reproducible from the checkpoint,
not identical to an uninterrupted run. The final state is kept as a checkpoint as well,
so ``--resume`` with a larger ``--steps`` extends a run. Every file goes through
``training.run.files`` (a temporary file, fsync, rename).
"""

from __future__ import annotations

import argparse
import json
import pickle
import random
import shlex
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

from envs import UsageError, make_env, run_episodes, summarize
from training.algo.numerics import flush_subnormals
from training.run.config import CONFIG_FILE, SAC_FLAGS, TrainConfig, check_flags, fixed_field_changes
from training.run.eval_protocols import EVAL_SEED_OFFSET
from training.run.files import atomic_open, atomic_write_bytes, atomic_write_text
from training.run.metrics import METRICS_FILE, MetricsCSV, read_metrics, truncate_metrics

CHECKPOINTS = "checkpoints"  # one complete folder per evaluation step; its state.json is written last
STATE_FILE = "state.json"
MODEL_FILE = "sac.zip"  # the final SB3 model
RUN_FILES = (CONFIG_FILE, METRICS_FILE, MODEL_FILE)  # what a run writes beside CHECKPOINTS
ALGORITHM = "SAC (stable-baselines3)"
# The TrainConfig fields the command line sets; config.json records all but device and threads.
FLAGS = SAC_FLAGS  # the TrainConfig fields set by flags (training.run.config)
RECORDED = FLAGS[:-2]
DEFAULT_STEPS = 100_000  # a baseline's budget; training.train's default is 1M
# SB3 SAC's argument -> the TrainConfig field it takes: the hyperparameters both trainers share.
SB3_FIELDS = {
    "learning_rate": "actor_lr",  # SB3 has one rate for actor, critics and temperature (sac_check)
    "buffer_size": "buffer_size",
    "learning_starts": "learning_starts",
    "batch_size": "batch_size",
    "tau": "tau",
    "gamma": "gamma",
    "gradient_steps": "updates_per_step",
    "seed": "seed",
    "device": "device",
}


def sac_config(args: argparse.Namespace) -> TrainConfig:
    """The ``TrainConfig`` of the parsed flags (``FLAGS``); every other field at its default."""
    values = {name: getattr(args, name) for name in FLAGS}
    values["hidden_sizes"] = tuple(values["hidden_sizes"])
    return TrainConfig(**values)


def sac_check(config: TrainConfig) -> None:
    """Raise ``UsageError`` naming the flag when a value is out of range or SB3 cannot take it."""
    try:
        config.validate()
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    checks = [
        (config.seed >= 0, "--seed must be 0 or more"),
        (
            config.actor_lr == config.critic_lr == config.alpha_lr,
            "SB3 SAC has one learning rate: actor_lr, critic_lr and alpha_lr must be equal",
        ),
    ]
    check_flags(checks, UsageError)


def sb3_arguments(config: TrainConfig) -> dict:
    """SB3 ``SAC``'s keyword arguments for ``config``: ``SB3_FIELDS``, and the settings SB3
    spells otherwise (the temperature, the network sizes)."""
    kwargs = {name: getattr(config, field) for name, field in SB3_FIELDS.items()}
    return kwargs | {
        "train_freq": 1,  # the updates after every env step, as training.train
        # A learned temperature; SB3's "auto" starts it at 1.0, "auto_X" at X.
        "ent_coef": "auto" if config.init_alpha == 1.0 else f"auto_{config.init_alpha}",
        "target_entropy": "auto" if config.target_entropy is None else config.target_entropy,  # auto: -dim(A)
        "policy_kwargs": {
            "net_arch": {"pi": list(config.hidden_sizes), "qf": list(config.critic_sizes)},
            "activation_fn": torch.nn.Mish,
        },
        "verbose": 0,
    }


def run_record(config: TrainConfig, command: str) -> dict:
    """``config.json`` of a run: the recorded fields (``RECORDED``) and what produced them."""
    values, record = config.to_dict(), {"algorithm": ALGORITHM}
    for name in RECORDED:
        record[name] = values[name]
        if name == "hidden_sizes":  # the key order that run folders have
            record["activation"] = "Mish"
    return record | {"command": command}


def latest_checkpoint(out: Path) -> Path | None:
    """The newest complete checkpoint folder (one whose ``state.json`` exists), if any."""
    done = [d for d in (out / CHECKPOINTS).glob("step-*") if (d / STATE_FILE).exists()]
    return max(done, key=lambda d: int(d.name.removeprefix("step-")), default=None)


def save_model(model: SAC, path: Path) -> None:
    """The SB3 model (networks and optimizers) at ``path``, written atomically."""
    with atomic_open(path) as handle:
        model.save(handle)


def save_sac_checkpoint(out: Path, model: SAC, step: int, wall_time_s: float) -> None:
    """Write ``checkpoints/step-N/`` (model, replay buffer, RNG states; ``state.json`` last),
    then drop older ones: a crash at any point leaves the previous complete checkpoint."""
    folder = out / CHECKPOINTS / f"step-{step:09d}"
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    save_model(model, folder / "model.zip")
    with atomic_open(folder / "replay_buffer.pkl") as handle:
        model.save_replay_buffer(handle)
    rng = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    atomic_write_bytes(folder / "rng.pkl", pickle.dumps(rng))
    atomic_write_text(folder / STATE_FILE, json.dumps({"step": step, "wall_time_s": wall_time_s}) + "\n")
    for old in (out / CHECKPOINTS).glob("step-*"):
        if old != folder:
            shutil.rmtree(old)


def _check_resumable(out: Path, record: dict) -> None:
    """Refuse to continue a run under other settings, naming the first that differs."""
    try:
        saved = json.loads((out / CONFIG_FILE).read_text())
    except (OSError, ValueError) as exc:
        raise UsageError(f"{out}/{CONFIG_FILE} is not readable ({exc}); remove {out} to start over") from None
    changed = fixed_field_changes(saved, record)
    if changed:
        field, flag = changed[0], "--" + changed[0].replace("_", "-")
        raise UsageError(f"{flag} {record[field]} differs from the run's {saved[field]} in {out}/{CONFIG_FILE}")


def new_sac(config: TrainConfig, env) -> SAC:
    """SB3 SAC with TRFP's sizes and the settings of the module docstring."""
    return SAC("MlpPolicy", env, **sb3_arguments(config))


def resume_sac(config: TrainConfig, out: Path, checkpoint: Path, env) -> tuple[SAC, int, float]:
    """The model, replay buffer and RNG states of ``checkpoint``, on a fresh episode seeded
    by the step it resumes at; the run folder trimmed to that step. Returns the model, the
    step and the wall time so far."""
    state = json.loads((checkpoint / STATE_FILE).read_text())
    done, wall_before = int(state["step"]), float(state["wall_time_s"])
    if done >= config.steps:
        raise UsageError(f"{out} has reached step {done}, at or past --steps {config.steps}")
    model = SAC.load(checkpoint / "model.zip", env=env, device=config.device)
    model.load_replay_buffer(checkpoint / "replay_buffer.pkl")
    rng = pickle.loads((checkpoint / "rng.pkl").read_bytes())
    random.setstate(rng["python"])
    np.random.set_state(rng["numpy"])
    torch.set_rng_state(rng["torch"])
    model._last_obs = None  # start a fresh episode (the env is new) ...
    model.env.seed(config.seed + done)  # ... seeded by the step it resumes at
    truncate_metrics(out, done)
    (out / MODEL_FILE).unlink(missing_ok=True)  # a finished run being extended
    saved = json.loads((out / CONFIG_FILE).read_text())
    atomic_write_text(out / CONFIG_FILE, json.dumps({**saved, "steps": config.steps}, indent=2) + "\n")
    print(f"resuming {out} from step {done}", file=sys.stderr)
    return model, done, wall_before


class EvaluateAndCheckpoint(BaseCallback):
    """SB3's hooks into a run: a ``metrics.csv`` row every ``eval_every`` steps and at the
    last, a checkpoint once per evaluated step. ``last_row`` is the latest row."""

    def __init__(self, config: TrainConfig, out: Path, eval_env, metrics: MetricsCSV, started: float, done: int):
        super().__init__()
        self.config, self.out, self.eval_env, self.metrics = config, out, eval_env, metrics
        self.started = started  # perf_counter() at the run's step 0 (the wall time before a resume counted)
        self.window = (done, time.perf_counter())  # step and time the next throughput is measured from
        self.saved = done  # the step of the latest checkpoint
        self.last_row: dict = {}

    def _on_step(self) -> bool:
        step = self.num_timesteps
        if step % self.config.eval_every == 0 or step == self.config.steps:
            self.last_row = self.evaluate(step)
        return True

    def _on_rollout_start(self) -> None:
        # Here the last step's transition is stored and its gradient step taken: the
        # state a resume continues from. Checkpoint once per evaluated step.
        step = self.num_timesteps
        if step > self.saved and step % self.config.eval_every == 0:
            save_sac_checkpoint(self.out, self.model, step, time.perf_counter() - self.started)
            self.saved = step

    def evaluate(self, step: int) -> dict:
        """The deterministic policy on the evaluation episodes: one row, written and printed."""
        cfg, now = self.config, time.perf_counter()
        sps = (step - self.window[0]) / max(now - self.window[1], 1e-9)
        self.window = (step, now)
        eval_seed = cfg.seed + EVAL_SEED_OFFSET
        act = lambda obs: self.model.predict(obs, deterministic=True)[0]  # noqa: E731
        episodes = run_episodes(self.eval_env, act, cfg.eval_episodes, seed=eval_seed)
        time_limit = self.eval_env.spec.max_episode_steps if self.eval_env.spec else None
        result = summarize(episodes, 1, 1, eval_seed, time_limit, count_goals=False)
        row = {
            "step": step,
            "perf/wall_time_s": round(now - self.started, 1),
            "perf/env_steps_per_s": round(sps, 2),
            "eval/return_mean": result["return_mean"],
            "eval/return_std": result["return_std"],
        }
        if result["full_length"] is not None:
            row["eval/full_length"] = result["full_length"]
        self.metrics.write(row)
        print(f"step {step}: return {row['eval/return_mean']:.1f} +- {row['eval/return_std']:.1f}", flush=True)
        return row


def train_sac(config: TrainConfig, out: Path, resume: bool, command: str) -> dict:
    """Train SB3 SAC into ``out`` and evaluate (and checkpoint) it every ``config.eval_every``
    steps; ``resume``: continue ``out``. Returns the last metrics row."""
    record = run_record(config, command)
    checkpoint = None
    if out.exists() and any(out.iterdir()):
        if not resume:
            raise UsageError(f"run folder {out} already exists; choose another --out (or pass --resume)")
        if (out / CONFIG_FILE).exists():  # else only files of others (a sweep's trial.json): start
            _check_resumable(out, record)
            rows = read_metrics(out)
            if (out / MODEL_FILE).exists() and rows and int(rows[-1]["step"]) == config.steps:
                print(f"{out} has finished already", file=sys.stderr)
                return {k: float(v) for k, v in rows[-1].items()}
            checkpoint = latest_checkpoint(out)
            if checkpoint is None:
                print(f"{out} is unfinished and has no checkpoint yet, so it starts over", file=sys.stderr)
                for name in RUN_FILES:  # the run's own files only
                    (out / name).unlink(missing_ok=True)
                shutil.rmtree(out / CHECKPOINTS, ignore_errors=True)  # incomplete steps only
    env, eval_env = make_env(config.env, seed=config.seed), make_env(config.env)
    flush_subnormals()  # SB3's torch too (training.algo.numerics)
    if config.threads:
        torch.set_num_threads(config.threads)
    out.mkdir(parents=True, exist_ok=True)
    if checkpoint is None:
        atomic_write_text(out / CONFIG_FILE, json.dumps(record, indent=2) + "\n")
        model, done, wall_before = new_sac(config, env), 0, 0.0
    else:
        model, done, wall_before = resume_sac(config, out, checkpoint, env)
    hooks = EvaluateAndCheckpoint(config, out, eval_env, MetricsCSV(out), time.perf_counter() - wall_before, done)
    model.learn(total_timesteps=config.steps - done, callback=hooks, reset_num_timesteps=checkpoint is None)
    save_model(model, out / MODEL_FILE)
    # The final state stays as a checkpoint too, so a larger --steps can extend the run.
    save_sac_checkpoint(out, model, config.steps, time.perf_counter() - hooks.started)
    env.close()
    eval_env.close()
    if not hooks.last_row:  # resumed at the last evaluated step: nothing new logged
        return {k: float(v) for k, v in read_metrics(out)[-1].items()}
    return hooks.last_row


def main(argv: list[str] | None = None) -> int:
    """Entry point; user mistakes print one line and exit with code 2."""
    argv = sys.argv[1:] if argv is None else argv
    defaults = TrainConfig()
    p = argparse.ArgumentParser(prog="python -m training.baselines", description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default=defaults.env)
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS)
    p.add_argument("--seed", type=int, default=defaults.seed)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--hidden-sizes", type=int, nargs="+", default=list(defaults.hidden_sizes))
    p.add_argument("--batch-size", type=int, default=defaults.batch_size)
    p.add_argument("--learning-starts", type=int, default=defaults.learning_starts)
    p.add_argument(
        "--buffer-size", type=int, default=defaults.buffer_size, help="replay buffer capacity (as training.train)"
    )
    p.add_argument("--eval-every", type=int, default=defaults.eval_every)
    p.add_argument("--eval-episodes", type=int, default=defaults.eval_episodes)
    p.add_argument("--device", default=defaults.device)
    p.add_argument("--threads", type=int, default=defaults.threads)
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue --out from its last checkpoint (a finished run is kept as it is)",
    )
    args = p.parse_args(argv)
    try:
        config = sac_config(args)
        sac_check(config)
        result = train_sac(config, args.out, args.resume, "python -m training.baselines " + shlex.join(argv))
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"final: return {result['eval/return_mean']:.1f} +- {result['eval/return_std']:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
