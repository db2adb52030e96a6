"""Train TRFP on a Gymnasium env.

    python -m training.train --env Hopper-v5 --steps 100000 --seed 0 --out runs/hopper-s0

The run folder gets ``config.json``, ``metrics.csv`` (one row per evaluation),
TensorBoard events in ``tb/``, the servable snapshots ``best/`` and ``last/`` (written at
every evaluation, ``training.export``) and the portable checkpoint ``checkpoint/``
(every ``--checkpoint-every`` steps, at the end, and on Ctrl-C or SIGTERM;
``training.run.checkpoint``). ``--resume`` continues the run exactly where it stopped, on
this machine or, from a copy of the folder, on another: the replay buffer is regenerated
from the recorded actions (``training.run.replay``).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from envs import UsageError, make_env, run_episodes, summarize
from training.algo.agent import TRFPAgent
from training.algo.buffer import ReplayBuffer
from training.algo.diagnostics import diagnostics
from training.algo.numerics import flush_subnormals
from training.algo.precision import cpu_bf16_matmul, resolve_precision
from training.export import write_snapshots
from training.run.checkpoint import (
    CONFIG_FILE,
    ActionLog,
    Checkpoint,
    CheckpointError,
    Manifest,
    checkpoint_dir,
    compatibility_problems,
    has_checkpoint,
    load_checkpoint,
    load_config,
    load_precision_changes,
    machine_name,
    remove_unlisted_files,
    save_checkpoint,
    save_config,
)
from training.run.config import TrainConfig, add_config_arguments, config_differences, config_from_args
from training.run.eval_protocols import EVAL_SEED_OFFSET, PROTOCOLS, protocol_steps
from training.run.files import check_run_folder, make_run_folder
from training.run.metrics import MetricsCSV, MetricsError, read_metrics, truncate_metrics
from training.run.replay import replay
from training.run.stop import StopRequest


def evaluate_protocols(agent: TRFPAgent, env, config: TrainConfig) -> dict[str, dict]:
    """Both protocols on the same episode seeds; returns per-protocol statistics (with the
    share of episodes that reach the env's time limit, where it has one)."""
    results = {}
    time_limit = env.spec.max_episode_steps if env.spec else None
    for protocol in PROTOCOLS:
        n_steps = protocol_steps(config.flow_steps, protocol)
        first_seed = config.seed + EVAL_SEED_OFFSET
        episodes = run_episodes(
            env, lambda obs, k=n_steps: agent.act(obs, k, config.eval_candidates), config.eval_episodes, first_seed
        )
        # MultiGoal-v0 is the paper's multimodality check: which goals are reached
        count_goals = config.env == "MultiGoal-v0"
        results[protocol] = summarize(episodes, n_steps, config.eval_candidates, first_seed, time_limit, count_goals)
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
    check_run_folder(out)
    if not resume:
        if out.exists() and any(out.iterdir()):
            raise UsageError(f"run folder {out} already exists; pass --resume to continue it or choose another --out")
        return False
    if not has_checkpoint(out):
        if (out / CONFIG_FILE).exists():
            raise UsageError(f"{out} has no checkpoint to resume yet; remove it to start over")
        return False  # nothing to resume: start the run
    try:
        saved = load_config(out)
    except ValueError as exc:  # e.g. a SAC baseline's folder (training.baselines --resume continues it)
        raise UsageError(f"{out}/{CONFIG_FILE} is not a training.train run's config ({exc})") from None
    diffs = config_differences(saved, config)
    if diffs:
        raise UsageError(f"{out} was run with another config; change back " + ", ".join(diffs))
    try:
        read_metrics(out)  # the log the run appends to must read back
    except MetricsError as exc:
        raise UsageError(str(exc)) from None
    return True


class TrainingRun:
    """One run folder being trained: set up (or restored), stepped, evaluated, checkpointed.

    ``run()`` is the loop of Algorithm 1: an env step with the stochastic sampler, then
    ``updates_per_step`` updates; every ``eval_every`` steps both evaluation protocols,
    one metrics row and the snapshots; a checkpoint every ``checkpoint_every`` steps and
    at every exit.
    """

    def __init__(self, config: TrainConfig, out: Path, resume: bool = False, command: str = ""):
        config.validate()
        self.device = resolve_device(config.device)
        self.config, self.out, self.command = config, out, command
        self.resuming = prepare_run_dir(out, config, resume)
        self.saved_precision = load_config(out).precision if self.resuming else None
        requested = config.precision
        config.precision = resolve_precision(requested, self.device, self.saved_precision)  # recorded in config.json
        if self.resuming and requested == "auto" and config.precision == "bf16" and not cpu_bf16_matmul():
            print(
                "note: this run trains in bf16, which this CPU has no bf16 matmul instructions for (emulated, "
                "much slower); pass --precision fp32 to switch it (recorded in config.json)",
                file=sys.stderr,
            )
        flush_subnormals()  # before torch starts its worker threads (training.algo.numerics)
        if config.threads:
            torch.set_num_threads(config.threads)
        self.env = make_env(config.env, seed=config.seed)
        self.eval_env = make_env(config.env)
        self.obs_dim, self.act_dim = self.env.observation_space.shape[0], self.env.action_space.shape[0]
        torch.manual_seed(config.seed)
        space = self.env.action_space
        self.agent = TRFPAgent(config, self.obs_dim, space.low, space.high, self.device)
        self.buffer = ReplayBuffer(min(config.buffer_size, config.steps), self.obs_dim, self.act_dim, self.device)
        self.step, self.wall_offset, self.episodes, self.last_eval = 0, 0.0, 0, {}
        self.updates, self.latest, self.best = 0, {}, None
        self.recent_returns: collections.deque[float] = collections.deque(maxlen=10)
        self.manifest = Manifest.fresh(config.env, self.obs_dim, self.act_dim, first_reset_seed=config.seed)
        self.action_log = ActionLog(start=0)

    def restore(self) -> None:
        """Continue from the portable checkpoint: networks, optimizers, RNG and counters
        from its state file, the replay buffer and the env's state by replaying its
        recorded actions."""
        try:
            state, manifest = load_checkpoint(self.out, map_location=self.device)
            problems = compatibility_problems(manifest, self.config.env, self.obs_dim, self.act_dim)
            if problems:
                raise CheckpointError(f"{self.out}: the checkpoint cannot continue here: " + "; ".join(problems))
            remove_unlisted_files(self.out, manifest)
            self.agent.load_state_dict(state.agent)
            report = replay(self.env, self.out, manifest, self.buffer.add)
        except CheckpointError as exc:
            raise UsageError(str(exc)) from None
        torch.set_rng_state(state.torch_rng.cpu())  # map_location may have moved it
        if self.device.type == "cuda" and state.cuda_rng is not None:
            # Every draw of a CUDA run is on this generator; manual_seed above reset it to the
            # run's first state. (A state file from a CPU run, or from before cuda_rng, has none.)
            torch.cuda.set_rng_state(state.cuda_rng.cpu(), self.device)
        self.env.action_space.np_random.bit_generator.state = json.loads(state.action_space_rng)
        self.step, self.wall_offset = state.step, state.wall_time_s
        self.episodes, self.updates, self.last_eval = state.episodes, state.updates, state.last_eval
        self.best, self.command = state.best_one_step, state.command or self.command
        self.obs, self.episode_return = report.obs, report.episode_return
        self.recent_returns.extend(report.returns)
        record = {
            "step": self.step,
            "reproduced": report.reproduced,
            "differing_chunks": len(report.differing_chunks),
            "end_mismatches": report.end_mismatches,
            "replay_s": round(report.seconds, 1),
            "precision": self.config.precision,
            "machine": machine_name(),
        }
        self.manifest = dataclasses.replace(manifest, resumes=[*manifest.resumes, record])
        self.action_log = ActionLog(start=self.step)
        print(f"resuming {self.out} at step {self.step:,}: {report.summary()}", file=sys.stderr)
        truncate_metrics(self.out, self.step)

    def state(self, finished: bool) -> Checkpoint:
        """Where the run stands now, as the checkpoint's state file holds it."""
        space = self.env.action_space
        return Checkpoint(
            config=self.config.to_dict(),
            step=self.step,
            finished=finished,
            wall_time_s=self.wall_offset + time.perf_counter() - self.started,
            episodes=self.episodes,
            updates=self.updates,
            last_eval=self.last_eval,
            best_one_step=self.best,
            command=self.command,
            obs_dim=self.obs_dim,
            action_low=space.low.tolist(),
            action_high=space.high.tolist(),
            agent=self.agent.state_dict(),
            torch_rng=torch.get_rng_state(),
            cuda_rng=torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None,
            action_space_rng=json.dumps(space.np_random.bit_generator.state),
        )

    def checkpoint(self, finished: bool) -> None:
        """Write the steps since the last checkpoint as a new chunk, then the state file
        and the manifest (``training.run.checkpoint``: a crash leaves the previous one whole)."""
        chunk = self.action_log.flush(checkpoint_dir(self.out), self.act_dim)
        if chunk is not None:
            self.manifest = dataclasses.replace(self.manifest, chunks=[*self.manifest.chunks, chunk])
        self.manifest = save_checkpoint(self.out, self.state(finished), self.manifest)

    def env_step(self) -> None:
        """One env step: random actions before ``learning_starts``, then the hybrid sampler.

        The action goes to the env as float32, exactly as the checkpoint records it, so a
        replay of the record steps the env the same way.
        """
        if self.step < self.config.learning_starts:
            action = self.env.action_space.sample()
        else:
            action = self.agent.explore(self.obs)
        action = np.asarray(action, np.float32)
        next_obs, reward, terminated, truncated, _ = self.env.step(action)
        self.buffer.add(self.obs, action, reward, next_obs, terminated)
        self.action_log.record(self.obs, action, reward, next_obs, terminated, truncated)
        self.episode_return += float(reward)
        self.obs = next_obs
        if terminated or truncated:
            self.recent_returns.append(self.episode_return)
            self.episodes += 1
            self.episode_return = 0.0
            self.obs, _ = self.env.reset()
        self.step += 1

    def update(self) -> None:
        """``updates_per_step`` updates once learning has started; keeps the last metrics."""
        if self.step > self.config.learning_starts:
            for _ in range(self.config.updates_per_step):
                self.latest = self.agent.update(self.buffer.sample(self.config.batch_size))
                self.updates += 1

    def evaluate_and_log(self) -> dict:
        """Both protocols, the diagnostics, one metrics row (CSV and TensorBoard), and the
        snapshots ``last/`` and ``best/``."""
        now = time.perf_counter()
        window_s = max(now - self.window[2], 1e-9)
        row = {
            "step": self.step,
            "perf/wall_time_s": round(self.wall_offset + now - self.started, 1),
            "perf/env_steps_per_s": round((self.step - self.window[0]) / window_s, 2),
            "perf/updates_per_s": round((self.updates - self.window[1]) / window_s, 2),
            "train/episodes": self.episodes,
        }
        self.window = (self.step, self.updates, now)
        if self.recent_returns:
            row["train/return"] = float(np.mean(self.recent_returns))
        self.last_eval = evaluate_protocols(self.agent, self.eval_env, self.config)
        for protocol, result in self.last_eval.items():
            row[f"eval/{protocol}_return_mean"] = result["return_mean"]
            row[f"eval/{protocol}_return_std"] = result["return_std"]
            if result["full_length"] is not None:
                row[f"eval/{protocol}_full_length"] = result["full_length"]
            for goal, visits in (result["goals"] or {}).items():
                row[f"eval/{protocol}_goals_{goal}"] = visits
        row.update({k: float(v) for k, v in self.latest.items()})
        if self.buffer.size >= self.config.batch_size:
            # On a forked RNG: the diagnostics leave the training's random stream alone.
            with torch.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []):
                row.update(diagnostics(self.agent, self.buffer.sample(self.config.batch_size)))
        self.metrics_csv.write(row)
        for key, value in row.items():
            if key != "step":
                self.writer.add_scalar(key, float(value), self.step)
        self.writer.flush()
        try:  # on a forked RNG too: building the export's networks draws initial weights
            with torch.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []):
                state = self.state(finished=self.step >= self.config.steps)
                self.best = write_snapshots(self.out, self.config, state, self.best)
        except RuntimeError as exc:  # export's parity check: the previous snapshots stay
            print(f"warning: no snapshot at step {self.step}: {exc}", file=sys.stderr)
        return row

    def run(self) -> dict:
        """Train to ``config.steps`` (or a stop signal); returns the last evaluation."""
        config, out = self.config, self.out
        make_run_folder(out)
        changes = load_precision_changes(out) if self.resuming else []
        if self.resuming:
            self.restore()
            if config.precision != self.saved_precision:
                changes.append({"step": self.step, "from": self.saved_precision, "to": config.precision})
        else:
            self.obs, _ = self.env.reset(seed=self.manifest.first_reset_seed)
            self.episode_return = 0.0
        save_config(out, config, changes)
        from torch.utils.tensorboard import SummaryWriter  # imported late: slow to import

        self.writer = SummaryWriter(str(out / "tb"), purge_step=self.step if self.resuming else None)
        self.metrics_csv = MetricsCSV(out)
        self.started = time.perf_counter()  # the replay is not training time
        self.window = (self.step, self.updates, self.started)  # (step, updates, time) at the last evaluation
        bar = tqdm(
            total=config.steps, initial=self.step, desc=config.env, unit="step", dynamic_ncols=True, mininterval=1.0
        )
        with StopRequest() as stop:
            try:
                while self.step < config.steps and not stop.signal:
                    self.env_step()
                    bar.update(1)
                    self.update()
                    if self.step % config.eval_every == 0 or self.step == config.steps:
                        row = self.evaluate_and_log()
                        bar.set_postfix(
                            sps=f"{row['perf/env_steps_per_s']:.1f}",
                            standard=f"{row['eval/standard_return_mean']:.1f}",
                            one_step=f"{row['eval/one_step_return_mean']:.1f}",
                        )
                    if self.step % config.checkpoint_every == 0 and self.step < config.steps:
                        self.checkpoint(finished=False)
            finally:
                bar.close()
                self.checkpoint(finished=self.step >= config.steps and not stop.signal)
                self.writer.close()
                self.env.close()
                self.eval_env.close()
        if stop.signal:
            print(f"stopped at step {self.step}; checkpoint saved in {out}; continue with --resume", file=sys.stderr)
            raise SystemExit(128 + stop.signal)
        return self.last_eval


def train(config: TrainConfig, out: Path, resume: bool = False, command: str = "") -> dict:
    """Run (or continue) training; returns the final evaluation."""
    return TrainingRun(config, out, resume, command).run()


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
