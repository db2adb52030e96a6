"""Stable-Baselines3 SAC with TRFP's network sizes, for side-by-side results.

    python -m training.baselines --env Hopper-v5 --steps 100000 --seed 0 --out runs/sac-hopper-s0

Same 3x256 Mish actor and critics, batch 256, learning rates 3e-4, buffer 1e6,
gamma 0.99, tau 0.005, one update per env step, automatic temperature toward -dim(A),
the same random steps before learning, and the same evaluation episodes (seeds) as
``training.train``. SAC acts with its deterministic (mean) action at evaluation.
Writes ``metrics.csv`` (``step``, ``eval/return_mean``, ...), ``config.json`` and ``sac.zip``.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from envs import UsageError, make_env, run_episodes
from training.config import check_flags
from training.metrics import MetricsCSV, read_metrics
from training.numerics import flush_subnormals
from training.protocols import EVAL_SEED_OFFSET


def train_sac(args: argparse.Namespace, command: str) -> dict:
    """Train SB3 SAC and evaluate it every ``args.eval_every`` steps."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    if args.out.exists() and any(args.out.iterdir()):
        if not args.resume:
            raise UsageError(f"run folder {args.out} already exists; choose another --out (or pass --resume)")
        rows = read_metrics(args.out)
        if (args.out / "sac.zip").exists() and rows:
            print(f"{args.out} has finished already", file=sys.stderr)
            return {k: float(v) for k, v in rows[-1].items()}
        # No replay-buffer checkpoint for SAC here: an unfinished run starts over.
        print(f"{args.out} is unfinished; SAC runs have no checkpoint, so it starts over", file=sys.stderr)
        shutil.rmtree(args.out)
    env, eval_env = make_env(args.env, seed=args.seed), make_env(args.env)
    flush_subnormals()  # SB3's torch too (training.numerics)
    if args.threads:
        torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    hidden = list(args.hidden_sizes)
    config = {
        "algorithm": "SAC (stable-baselines3)",
        "env": args.env,
        "steps": args.steps,
        "seed": args.seed,
        "hidden_sizes": hidden,
        "activation": "Mish",
        "batch_size": args.batch_size,
        "learning_starts": args.learning_starts,
        "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes,
        "command": command,
    }
    (args.out / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    model = SAC(
        "MlpPolicy",
        env,
        learning_rate=3e-4,
        buffer_size=1_000_000,
        learning_starts=args.learning_starts,
        batch_size=args.batch_size,
        tau=0.005,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        ent_coef="auto",
        policy_kwargs={"net_arch": {"pi": hidden, "qf": hidden}, "activation_fn": torch.nn.Mish},
        seed=args.seed,
        device=args.device,
        verbose=0,
    )
    metrics = MetricsCSV(args.out)
    started = time.perf_counter()
    last = {"result": {}, "window": (0, started)}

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
                returns = np.array([e.ret for e in episodes])
                row = {
                    "step": step,
                    "perf/wall_time_s": round(now - started, 1),
                    "perf/env_steps_per_s": round(sps, 2),
                    "eval/return_mean": float(returns.mean()),
                    "eval/return_std": float(returns.std()),
                }
                metrics.write(row)
                last["result"] = row
                print(f"step {step}: return {row['eval/return_mean']:.1f} +- {row['eval/return_std']:.1f}", flush=True)
            return True

    model.learn(total_timesteps=args.steps, callback=Evaluate())
    model.save(args.out / "sac.zip")
    env.close()
    eval_env.close()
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
    p.add_argument("--eval-every", type=int, default=5000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--device", default="auto")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument(
        "--resume", action="store_true", help="a finished --out is kept as it is; an unfinished one starts over"
    )
    args = p.parse_args(argv)
    checks = [
        (args.steps >= 1, "--steps must be at least 1"),
        (args.seed >= 0, "--seed must be 0 or more"),
        (min(args.hidden_sizes) >= 1, "--hidden-sizes must be positive widths"),
        (args.batch_size >= 1, "--batch-size must be at least 1"),
        (args.learning_starts >= 0, "--learning-starts must be 0 or more"),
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
