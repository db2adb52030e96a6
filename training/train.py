"""Train TRFP on a Gymnasium env.

    python -m training.train --env Hopper-v5 --steps 100000 --seed 0 --out runs/hopper-s0

The run folder gets ``config.json``, ``metrics.csv`` (one row per evaluation),
TensorBoard events in ``tb/`` and ``checkpoint.pt`` (written atomically every
``--checkpoint-every`` steps, at the end, and on Ctrl-C or SIGTERM). ``--resume``
continues an interrupted run, replay buffer included.
"""

from __future__ import annotations

import argparse
import collections
import shlex
import signal
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from training.agent import TRFPAgent
from training.buffer import ReplayBuffer
from training.checkpoint import (
    CHECKPOINT_FILE,
    CONFIG_FILE,
    MetricsCSV,
    load_checkpoint,
    load_config,
    save_checkpoint,
    save_config,
    truncate_metrics,
)
from training.config import TrainConfig, add_config_arguments, config_differences, config_from_args
from training.diagnostics import diagnostics
from training.envs import UsageError, make_env, run_episodes
from training.numerics import flush_subnormals

CHECKPOINT_FORMAT = 1
# Evaluation protocols of the paper (Sec. 4.5): tail dropped, Q-guided selection.
PROTOCOLS = ("standard", "one_step")
METRIC_FIELDS = (
    "step", "wall_time_s", "env_steps_per_s", "updates_per_s", "episodes", "train_return",
    "standard_return_mean", "standard_return_std", "one_step_return_mean", "one_step_return_std",
    "critic_loss", "actor_loss", "fm_loss", "alpha", "log_prob", "q_mean",
    # training.diagnostics, on a replay batch at each evaluation
    "residual_t0", "residual_prefix_end", "one_step_gap", "rl_fm_grad_ratio", "rl_fm_grad_cosine",
    "surrogate_log_prob", "mc_log_prob",
)  # fmt: skip
EVAL_SEED_OFFSET = 100_000


def protocol_steps(config: TrainConfig, protocol: str) -> int:
    """K of an evaluation protocol: the training K (standard) or 1 (one-step)."""
    return config.flow_steps if protocol == "standard" else 1


def evaluate(agent: TRFPAgent, env, config: TrainConfig) -> dict[str, dict]:
    """Both protocols on the same episode seeds; returns per-protocol statistics."""
    results = {}
    for protocol in PROTOCOLS:
        n_steps = protocol_steps(config, protocol)
        episodes = run_episodes(
            env,
            lambda obs, k=n_steps: agent.act(obs, k, config.eval_candidates),
            config.eval_episodes,
            seed=config.seed + EVAL_SEED_OFFSET,
        )
        returns = np.array([e.ret for e in episodes])
        results[protocol] = {
            "steps": n_steps,
            "candidates": config.eval_candidates,
            "episodes": len(episodes),
            "return_mean": float(returns.mean()),
            "return_std": float(returns.std()),
        }
    return results


def resolve_device(name: str) -> torch.device:
    """``auto`` picks CUDA when available."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda asked for, but torch sees no CUDA device; use --device cpu")
    return torch.device(name)


def prepare_run_dir(out: Path, config: TrainConfig, resume: bool) -> bool:
    """Check the run folder against ``--resume``; return whether to resume from it."""
    has_checkpoint = (out / CHECKPOINT_FILE).exists()
    if not resume:
        if out.exists() and any(out.iterdir()):
            raise UsageError(f"run folder {out} already exists; pass --resume to continue it or choose another --out")
        return False
    if not has_checkpoint:
        if (out / CONFIG_FILE).exists():
            raise UsageError(f"{out} has no checkpoint to resume yet; remove it to start over")
        return False  # nothing to resume: start the run
    saved = load_config(out)
    diffs = config_differences(saved, config)
    if diffs:
        raise UsageError(f"{out} was run with another config; change back " + ", ".join(diffs))
    return True


def train(config: TrainConfig, out: Path, resume: bool = False, command: str = "") -> dict:
    """Run (or continue) training; returns the final evaluation."""
    config.validate()
    resuming = prepare_run_dir(out, config, resume)
    device = resolve_device(config.device)
    flush_subnormals()  # before torch starts its worker threads (training.numerics)
    if config.threads:
        torch.set_num_threads(config.threads)

    env = make_env(config.env, seed=config.seed)
    eval_env = make_env(config.env)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    torch.manual_seed(config.seed)
    agent = TRFPAgent(config, obs_dim, env.action_space.low, env.action_space.high, device)
    buffer = ReplayBuffer(min(config.buffer_size, config.steps), obs_dim, act_dim, device)

    start_step, wall_offset, episodes, last_eval = 0, 0.0, 0, {}
    out.mkdir(parents=True, exist_ok=True)
    if resuming:
        state = load_checkpoint(out, map_location=device)
        agent.load_state_dict(state["agent"])
        buffer.load_state_dict(state["buffer"])
        torch.set_rng_state(state["torch_rng"].cpu())  # map_location may have moved it
        start_step, wall_offset = state["step"], state["wall_time_s"]
        episodes, last_eval = state["episodes"], state["last_eval"]
        command = state.get("command", command)
        truncate_metrics(out, start_step)
    save_config(out, config)

    from torch.utils.tensorboard import SummaryWriter  # imported late: slow to import

    writer = SummaryWriter(str(out / "tb"), purge_step=start_step if resuming else None)
    metrics_csv = MetricsCSV(out)
    recent_returns: collections.deque[float] = collections.deque(maxlen=10)

    stop = {"signal": 0}

    def request_stop(signum, _frame):
        stop["signal"] = signum

    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}

    def checkpoint(step: int, finished: bool) -> None:
        save_checkpoint(
            out,
            {
                "format": CHECKPOINT_FORMAT,
                "config": config.to_dict(),
                "step": step,
                "finished": finished,
                "wall_time_s": wall_offset + time.perf_counter() - started,
                "episodes": episodes,
                "last_eval": last_eval,
                "command": command,
                "obs_dim": obs_dim,
                "action_low": env.action_space.low.tolist(),
                "action_high": env.action_space.high.tolist(),
                "agent": agent.state_dict(),
                "buffer": buffer.state_dict(),
                "torch_rng": torch.get_rng_state(),
            },
        )

    # A resumed run starts a fresh episode, seeded by the step it resumes at.
    obs, _ = env.reset(seed=config.seed + start_step)
    if resuming:
        env.action_space.seed(config.seed + start_step)
    episode_return, updates, latest = 0.0, 0, {}
    started = time.perf_counter()
    window = (start_step, 0, started)  # (step, updates, time) at the last report
    step = start_step
    bar = tqdm(
        total=config.steps, initial=start_step, desc=config.env, unit="step", dynamic_ncols=True, mininterval=1.0
    )
    try:
        while step < config.steps and not stop["signal"]:
            if step < config.learning_starts:
                action = env.action_space.sample()
            else:
                action = agent.explore(obs)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            buffer.add(obs, action, reward, next_obs, terminated)
            episode_return += float(reward)
            obs = next_obs
            if terminated or truncated:
                recent_returns.append(episode_return)
                episodes += 1
                episode_return = 0.0
                obs, _ = env.reset()
            step += 1
            bar.update(1)

            if step > config.learning_starts:
                for _ in range(config.updates_per_step):
                    latest = agent.update(buffer.sample(config.batch_size))
                    updates += 1

            if step % config.eval_every == 0 or step == config.steps:
                now = time.perf_counter()
                sps = (step - window[0]) / max(now - window[2], 1e-9)
                ups = (updates - window[1]) / max(now - window[2], 1e-9)
                window = (step, updates, now)
                last_eval = evaluate(agent, eval_env, config)
                row = {
                    "step": step,
                    "wall_time_s": round(wall_offset + now - started, 1),
                    "env_steps_per_s": round(sps, 2),
                    "updates_per_s": round(ups, 2),
                    "episodes": episodes,
                    "train_return": float(np.mean(recent_returns)) if recent_returns else "",
                }
                for protocol, result in last_eval.items():
                    row[f"{protocol}_return_mean"] = result["return_mean"]
                    row[f"{protocol}_return_std"] = result["return_std"]
                row.update({k: float(v) for k, v in latest.items()})
                if buffer.size >= config.batch_size:
                    # On a forked RNG: the diagnostics leave the training's random stream alone.
                    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
                        row.update(diagnostics(agent, buffer.sample(config.batch_size)))
                metrics_csv.write({k: row.get(k, "") for k in METRIC_FIELDS})
                for key, value in row.items():
                    if key != "step" and value != "":
                        writer.add_scalar(key, float(value), step)
                writer.flush()
                bar.set_postfix(
                    sps=f"{sps:.1f}",
                    ups=f"{ups:.1f}",
                    standard=f"{last_eval['standard']['return_mean']:.1f}",
                    one_step=f"{last_eval['one_step']['return_mean']:.1f}",
                )
            if step % config.checkpoint_every == 0 and step < config.steps:
                checkpoint(step, finished=False)
    finally:
        bar.close()
        finished = step >= config.steps and not stop["signal"]
        checkpoint(step, finished=finished)
        writer.close()
        env.close()
        eval_env.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    if stop["signal"]:
        print(f"stopped at step {step}; checkpoint saved in {out}; continue with --resume", file=sys.stderr)
        raise SystemExit(128 + stop["signal"])
    return last_eval


def build_parser() -> argparse.ArgumentParser:
    """The command line: run options plus one flag per ``TrainConfig`` field."""
    parser = argparse.ArgumentParser(
        prog="python -m training.train",
        description="Train a Truncated Rectified Flow Policy (TRFP) on a Gymnasium env.",
    )
    parser.add_argument("--out", type=Path, default=None, help="run folder (default: runs/ENV-sSEED)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    add_config_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point; user mistakes print one line and exit with code 2."""
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    config = config_from_args(args)
    out = args.out or Path("runs") / f"{config.env}-s{config.seed}"
    command = "python -m training.train " + shlex.join(argv)
    try:
        try:
            config.validate()
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        result = train(config, out, resume=args.resume, command=command)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for protocol, res in result.items():
        print(
            f"{protocol}: K={res['steps']} N={res['candidates']} "
            f"return {res['return_mean']:.1f} +- {res['return_std']:.1f} over {res['episodes']} episodes"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
