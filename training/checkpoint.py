"""Run folders: config, metrics CSV and atomically written checkpoints (a typed record)."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from training.config import TrainConfig

CONFIG_FILE = "config.json"
CHECKPOINT_FILE = "checkpoint.pt"
METRICS_FILE = "metrics.csv"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, then rename over ``path``."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def save_config(run_dir: Path, config: TrainConfig) -> None:
    """Write ``config.json`` (atomically)."""
    atomic_write_bytes(run_dir / CONFIG_FILE, (json.dumps(config.to_dict(), indent=2) + "\n").encode())


def load_config(run_dir: Path) -> TrainConfig:
    """Read ``config.json`` of a run folder."""
    return TrainConfig.from_dict(json.loads((run_dir / CONFIG_FILE).read_text()))


CHECKPOINT_FORMAT = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be read back: corrupt, another format, or missing fields."""


@dataclass
class Checkpoint:
    """Everything ``checkpoint.pt`` holds: where the run stands and the state to continue it."""

    config: dict  # TrainConfig.to_dict() of the run
    step: int  # env steps taken
    finished: bool  # reached config["steps"]
    wall_time_s: float
    episodes: int
    last_eval: dict  # protocol -> EvalResult fields, of the last evaluation
    command: str  # the command line that started the run
    obs_dim: int
    action_low: list[float]
    action_high: list[float]
    agent: dict  # TRFPAgent.state_dict()
    buffer: dict  # ReplayBuffer.state_dict()
    torch_rng: torch.Tensor
    format: int = CHECKPOINT_FORMAT


def save_checkpoint(run_dir: Path, checkpoint: Checkpoint) -> None:
    """Write ``checkpoint.pt`` atomically: a crash mid-write leaves the old one intact."""
    tmp = run_dir / f".{CHECKPOINT_FILE}.tmp-{os.getpid()}"
    torch.save({f.name: getattr(checkpoint, f.name) for f in dataclasses.fields(Checkpoint)}, tmp)
    os.replace(tmp, run_dir / CHECKPOINT_FILE)


def load_checkpoint(run_dir: Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read ``checkpoint.pt`` (``weights_only``: tensors and plain data) and check its format."""
    path = run_dir / CHECKPOINT_FILE
    try:
        raw = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{run_dir} has no {CHECKPOINT_FILE}") from None
    except Exception as exc:  # truncated or not a torch file
        raise CheckpointError(f"{path} is not readable ({type(exc).__name__}: {exc})") from None
    if not isinstance(raw, dict):
        raise CheckpointError(f"{path} does not hold a checkpoint record")
    if raw.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path} has checkpoint format {raw.get('format')!r}; this code reads format {CHECKPOINT_FORMAT}"
        )
    names = {f.name for f in dataclasses.fields(Checkpoint)}
    missing = sorted(names - set(raw))
    if missing:
        raise CheckpointError(f"{path} lacks {', '.join(missing)}")
    return Checkpoint(**{k: v for k, v in raw.items() if k in names})


# Column names before metrics were namespaced: read back under today's names, so older
# run folders (docs/runs) plot and tabulate with the new ones.
LEGACY_METRICS = {
    "wall_time_s": "perf/wall_time_s",
    "env_steps_per_s": "perf/env_steps_per_s",
    "updates_per_s": "perf/updates_per_s",
    "episodes": "train/episodes",
    "train_return": "train/return",
    "standard_return_mean": "eval/standard_return_mean",
    "standard_return_std": "eval/standard_return_std",
    "one_step_return_mean": "eval/one_step_return_mean",
    "one_step_return_std": "eval/one_step_return_std",
    "return_mean": "eval/return_mean",
    "return_std": "eval/return_std",
    "critic_loss": "losses/critic",
    "actor_loss": "losses/actor",
    "fm_loss": "losses/fm",
    "alpha": "train/alpha",
    "log_prob": "train/log_prob",
    "q_mean": "train/q_mean",
    **{
        name: f"diag/{name}"
        for name in (
            "residual_t0",
            "residual_prefix_end",
            "one_step_gap",
            "rl_fm_grad_ratio",
            "rl_fm_grad_cosine",
            "surrogate_log_prob",
            "mc_log_prob",
        )
    },
}


def read_metrics(run_dir: Path) -> list[dict[str, str]]:
    """Rows of ``metrics.csv`` under namespaced names (empty if there is none)."""
    path = run_dir / METRICS_FILE
    if not path.exists():
        return []
    with open(path, newline="") as handle:
        return [{LEGACY_METRICS.get(k, k): v for k, v in row.items()} for row in csv.DictReader(handle)]


def _write_rows(path: Path, rows: list[dict]) -> None:
    """Rewrite a metrics file atomically with every column any row has, in first-seen order."""
    fields = list(dict.fromkeys(k for row in rows for k in row))
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields, restval="")
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def truncate_metrics(run_dir: Path, last_step: int) -> None:
    """Drop metric rows logged after ``last_step`` (they are redone after a resume)."""
    rows = read_metrics(run_dir)
    if rows:
        _write_rows(run_dir / METRICS_FILE, [row for row in rows if int(row["step"]) <= last_step])


class MetricsCSV:
    """One row per evaluation in ``metrics.csv``; a metric first seen later adds its column."""

    def __init__(self, run_dir: Path):
        self.path = run_dir / METRICS_FILE
        self.fields = list(read_metrics(run_dir)[0]) if self.path.exists() and read_metrics(run_dir) else None
        if self.fields is not None:
            with open(self.path, newline="") as handle:
                on_disk = next(csv.reader(handle), [])
            if on_disk != self.fields:  # legacy names: rewrite under today's
                _write_rows(self.path, read_metrics(run_dir))

    def write(self, row: dict) -> None:
        """Append ``row`` and flush, so the file is complete after every evaluation."""
        if self.fields is not None and not set(row) <= set(self.fields):
            _write_rows(self.path, [*read_metrics(self.path.parent), row])  # a new column: rewrite with it
            self.fields = list(read_metrics(self.path.parent)[0])
            return
        new_file = self.fields is None
        if new_file:
            self.fields = list(row.keys())
        with open(self.path, "a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=self.fields, restval="")
            if new_file:
                writer.writeheader()
            writer.writerow(row)
