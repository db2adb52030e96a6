"""Stable-Baselines3 SAC with TRFP's network sizes, for side-by-side results.

    python -m training.baselines --env Hopper-v5 --steps 100000 --seed 0 --out runs/sac-hopper-s0

Same 3x256 Mish actor and critics, batch 256, learning rates 3e-4, buffer 1e6,
gamma 0.99, tau 0.005, one update per env step, automatic temperature toward -dim(A),
the same random steps before learning, and the same evaluation episodes (seeds) as
``training.train``. SAC acts with its deterministic (mean) action at evaluation.
Writes ``metrics.csv`` (``step``, ``eval/return_mean``, ...), ``config.json`` and, at the
end, ``sac.zip``. After every evaluation it writes a checkpoint (``checkpoints/step-N/``:
the SB3 model with its optimizers, the replay buffer, the RNG states), so ``--resume``
continues an interrupted run from its last evaluation. A resumed run starts a fresh
episode, seeded by the step it resumes at (as ``training.train`` does): it is
reproducible from the checkpoint, not identical to an uninterrupted run. The final state
is kept as a checkpoint as well, so ``--resume`` with a larger ``--steps`` extends a run.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import random
import shlex
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from envs import UsageError, make_env, run_episodes, summarize
from training.algo.numerics import flush_subnormals
from training.run.config import check_flags
from training.run.eval_protocols import EVAL_SEED_OFFSET
from training.run.files import atomic_write_bytes, atomic_write_text
from training.run.metrics import METRICS_FILE, MetricsCSV, read_metrics, truncate_metrics

CHECKPOINTS = "checkpoints"  # one complete folder per evaluation step; its state.json is written last
STATE_FILE = "state.json"
RUN_FILES = ("config.json", METRICS_FILE, "sac.zip")  # what a run writes beside CHECKPOINTS
# Config fields a resumed run must share with the run it continues.
RESUME_FIELDS = (
    "env",
    "seed",
    "hidden_sizes",
    "batch_size",
    "learning_starts",
    "buffer_size",
    "eval_every",
    "eval_episodes",
)


def latest_checkpoint(out: Path) -> Path | None:
    """The newest complete checkpoint folder (one whose ``state.json`` exists), if any."""
    done = [d for d in (out / CHECKPOINTS).glob("step-*") if (d / STATE_FILE).exists()]
    return max(done, key=lambda d: int(d.name.removeprefix("step-")), default=None)


def save_sac_checkpoint(out: Path, model, step: int, wall_time_s: float) -> None:
    """Write ``checkpoints/step-N/`` (model, replay buffer, RNG states; ``state.json`` last),
    then drop older ones: a crash at any point leaves the previous complete checkpoint."""
    folder = out / CHECKPOINTS / f"step-{step:09d}"
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    model.save(folder / "model.zip")
    model.save_replay_buffer(folder / "replay_buffer.pkl")
    rng = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    atomic_write_bytes(folder / "rng.pkl", pickle.dumps(rng))
    state = {"step": step, "wall_time_s": wall_time_s}
    atomic_write_bytes(folder / STATE_FILE, (json.dumps(state) + "\n").encode())
    for old in (out / CHECKPOINTS).glob("step-*"):
        if old != folder:
            shutil.rmtree(old)


def _sac_config(args: argparse.Namespace, command: str) -> dict:
    return {
        "algorithm": "SAC (stable-baselines3)",
        "env": args.env,
        "steps": args.steps,
        "seed": args.seed,
        "hidden_sizes": list(args.hidden_sizes),
        "activation": "Mish",
        "batch_size": args.batch_size,
        "learning_starts": args.learning_starts,
        "buffer_size": args.buffer_size,
        "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes,
        "command": command,
    }


def _check_resumable(out: Path, config: dict) -> None:
    """Refuse to continue a run under other settings, naming the first that differs."""
    try:
        saved = json.loads((out / "config.json").read_text())
    except (OSError, ValueError) as exc:
        raise UsageError(f"{out}/config.json is not readable ({exc}); remove {out} to start over") from None
    for field in RESUME_FIELDS:
        if field in saved and saved[field] != config[field]:
            flag = "--" + field.replace("_", "-")
            raise UsageError(f"{flag} {config[field]} differs from the run's {saved[field]} in {out}/config.json")


def new_sac(args: argparse.Namespace, config: dict, env):
    """SB3 SAC with TRFP's sizes and the settings of the module docstring."""
    from stable_baselines3 import SAC

    return SAC(
        "MlpPolicy",
        env,
        learning_rate=3e-4,
        buffer_size=config["buffer_size"],
        learning_starts=args.learning_starts,
        batch_size=args.batch_size,
        tau=0.005,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        ent_coef="auto",
        policy_kwargs={
            "net_arch": {"pi": config["hidden_sizes"], "qf": config["hidden_sizes"]},
            "activation_fn": torch.nn.Mish,
        },
        seed=args.seed,
        device=args.device,
        verbose=0,
    )


def resume_sac(args: argparse.Namespace, checkpoint: Path, env) -> tuple[object, int, float]:
    """The model, replay buffer and RNG states of ``checkpoint``, on a fresh episode seeded
    by the step it resumes at; the run folder trimmed to that step. Returns the model, the
    step and the wall time so far."""
    from stable_baselines3 import SAC

    state = json.loads((checkpoint / STATE_FILE).read_text())
    done, wall_before = int(state["step"]), float(state["wall_time_s"])
    if done >= args.steps:
        raise UsageError(f"{args.out} has reached step {done}, at or past --steps {args.steps}")
    model = SAC.load(checkpoint / "model.zip", env=env, device=args.device)
    model.load_replay_buffer(checkpoint / "replay_buffer.pkl")
    rng = pickle.loads((checkpoint / "rng.pkl").read_bytes())
    random.setstate(rng["python"])
    np.random.set_state(rng["numpy"])
    torch.set_rng_state(rng["torch"])
    model._last_obs = None  # start a fresh episode (the env is new) ...
    model.env.seed(args.seed + done)  # ... seeded by the step it resumes at
    truncate_metrics(args.out, done)
    (args.out / "sac.zip").unlink(missing_ok=True)  # a finished run being extended
    saved = json.loads((args.out / "config.json").read_text())
    atomic_write_text(args.out / "config.json", json.dumps({**saved, "steps": args.steps}, indent=2) + "\n")
    print(f"resuming {args.out} from step {done}", file=sys.stderr)
    return model, done, wall_before


def train_sac(args: argparse.Namespace, command: str) -> dict:
    """Train SB3 SAC and evaluate (and checkpoint) it every ``args.eval_every`` steps."""
    from stable_baselines3.common.callbacks import BaseCallback

    config = _sac_config(args, command)
    checkpoint = None
    if args.out.exists() and any(args.out.iterdir()):
        if not args.resume:
            raise UsageError(f"run folder {args.out} already exists; choose another --out (or pass --resume)")
        if (args.out / "config.json").exists():  # else only files of others (a sweep's trial.json): start
            _check_resumable(args.out, config)
            rows = read_metrics(args.out)
            if (args.out / "sac.zip").exists() and rows and int(rows[-1]["step"]) == args.steps:
                print(f"{args.out} has finished already", file=sys.stderr)
                return {k: float(v) for k, v in rows[-1].items()}
            checkpoint = latest_checkpoint(args.out)
            if checkpoint is None:
                print(f"{args.out} is unfinished and has no checkpoint yet, so it starts over", file=sys.stderr)
                for name in RUN_FILES:  # the run's own files only
                    (args.out / name).unlink(missing_ok=True)
                shutil.rmtree(args.out / CHECKPOINTS, ignore_errors=True)  # incomplete steps only
    env, eval_env = make_env(args.env, seed=args.seed), make_env(args.env)
    flush_subnormals()  # SB3's torch too (training.algo.numerics)
    if args.threads:
        torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    if checkpoint is None:
        atomic_write_text(args.out / "config.json", json.dumps(config, indent=2) + "\n")
        model, done, wall_before = new_sac(args, config, env), 0, 0.0
    else:
        model, done, wall_before = resume_sac(args, checkpoint, env)
    metrics = MetricsCSV(args.out)
    started = time.perf_counter() - wall_before
    last = {"result": {}, "window": (done, time.perf_counter()), "saved": done}

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            step = self.num_timesteps
            if step % args.eval_every == 0 or step == args.steps:
                now = time.perf_counter()
                sps = (step - last["window"][0]) / max(now - last["window"][1], 1e-9)
                last["window"] = (step, now)
                episodes = run_episodes(
                    eval_env,
                    lambda obs: model.predict(obs, deterministic=True)[0],
                    args.eval_episodes,
                    seed=args.seed + EVAL_SEED_OFFSET,
                )
                time_limit = eval_env.spec.max_episode_steps if eval_env.spec else None
                result = summarize(episodes, 1, 1, args.seed + EVAL_SEED_OFFSET, time_limit, count_goals=False)
                row = {
                    "step": step,
                    "perf/wall_time_s": round(now - started, 1),
                    "perf/env_steps_per_s": round(sps, 2),
                    "eval/return_mean": result["return_mean"],
                    "eval/return_std": result["return_std"],
                }
                if result["full_length"] is not None:
                    row["eval/full_length"] = result["full_length"]
                metrics.write(row)
                last["result"] = row
                print(f"step {step}: return {row['eval/return_mean']:.1f} +- {row['eval/return_std']:.1f}", flush=True)
            return True

        def _on_rollout_start(self) -> None:
            # Here the last step's transition is stored and its gradient step taken: the
            # state a resume continues from. Checkpoint once per evaluated step.
            step = self.num_timesteps
            if step > last["saved"] and step % args.eval_every == 0:
                save_sac_checkpoint(args.out, model, step, time.perf_counter() - started)
                last["saved"] = step

    model.learn(total_timesteps=args.steps - done, callback=Evaluate(), reset_num_timesteps=checkpoint is None)
    tmp = args.out / f".sac.zip.tmp-{os.getpid()}.zip"
    model.save(tmp)
    os.replace(tmp, args.out / "sac.zip")
    # The final state stays as a checkpoint too, so a larger --steps can extend the run.
    save_sac_checkpoint(args.out, model, args.steps, time.perf_counter() - started)
    env.close()
    eval_env.close()
    if not last["result"]:  # resumed at the last evaluated step: nothing new logged
        last["result"] = {k: float(v) for k, v in read_metrics(args.out)[-1].items()}
    return last["result"]


def main(argv: list[str] | None = None) -> int:
    """Entry point; user mistakes print one line and exit with code 2."""
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog="python -m training.baselines", description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--hidden-sizes", type=int, nargs="+", default=[256, 256, 256])
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--learning-starts", type=int, default=5000)
    p.add_argument("--buffer-size", type=int, default=1_000_000, help="replay buffer capacity (as training.train)")
    p.add_argument("--eval-every", type=int, default=5000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--device", default="auto")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue --out from its last checkpoint (a finished run is kept as it is)",
    )
    args = p.parse_args(argv)
    checks = [
        (args.steps >= 1, "--steps must be at least 1"),
        (args.seed >= 0, "--seed must be 0 or more"),
        (min(args.hidden_sizes) >= 1, "--hidden-sizes must be positive widths"),
        (args.batch_size >= 1, "--batch-size must be at least 1"),
        (args.learning_starts >= 0, "--learning-starts must be 0 or more"),
        (args.buffer_size >= 1, "--buffer-size must be at least 1"),
        (args.eval_every >= 1, "--eval-every must be at least 1"),
        (args.eval_episodes >= 1, "--eval-episodes must be at least 1"),
        (args.threads >= 0, "--threads must be 0 or more"),
    ]
    try:
        check_flags(checks, UsageError)
        result = train_sac(args, "python -m training.baselines " + shlex.join(argv))
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"final: return {result['eval/return_mean']:.1f} +- {result['eval/return_std']:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
