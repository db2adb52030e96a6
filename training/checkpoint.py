"""Run folders: the config and atomically written checkpoints (a typed record).

The metrics CSV has its own torch-free module, ``training.metrics``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from training.config import CONFIG_FILE, TrainConfig
from training.files import atomic_write_bytes

CHECKPOINT_FILE = "checkpoint.pt"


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
