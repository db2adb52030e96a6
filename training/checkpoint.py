"""Run folders: config, metrics CSV and atomically written checkpoints."""

from __future__ import annotations

import csv
import json
import os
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


def save_checkpoint(run_dir: Path, state: dict) -> None:
    """Write ``checkpoint.pt`` atomically: a crash mid-write leaves the old one intact."""
    tmp = run_dir / f".{CHECKPOINT_FILE}.tmp-{os.getpid()}"
    torch.save(state, tmp)
    os.replace(tmp, run_dir / CHECKPOINT_FILE)


def load_checkpoint(run_dir: Path, map_location: str | torch.device = "cpu") -> dict:
    """Read ``checkpoint.pt`` with ``weights_only=True`` (tensors and plain data only)."""
    return torch.load(run_dir / CHECKPOINT_FILE, map_location=map_location, weights_only=True)


def read_metrics(run_dir: Path) -> list[dict[str, str]]:
    """Rows of ``metrics.csv`` (empty if there is none)."""
    path = run_dir / METRICS_FILE
    if not path.exists():
        return []
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def truncate_metrics(run_dir: Path, last_step: int) -> None:
    """Drop metric rows logged after ``last_step`` (they are redone after a resume)."""
    path = run_dir / METRICS_FILE
    rows = read_metrics(run_dir)
    if not rows:
        return
    kept = [row for row in rows if int(row["step"]) <= last_step]
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0].keys()))
        writer.writeheader()
        writer.writerows(kept)
    os.replace(tmp, path)


class MetricsCSV:
    """Appends one row per evaluation to ``metrics.csv``; columns fixed by the first row."""

    def __init__(self, run_dir: Path):
        self.path = run_dir / METRICS_FILE
        rows = read_metrics(run_dir)
        self.fields = list(rows[0].keys()) if rows else None

    def write(self, row: dict) -> None:
        """Append ``row`` and flush, so the file is complete after every evaluation."""
        new_file = self.fields is None
        if new_file:
            self.fields = list(row.keys())
        with open(self.path, "a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=self.fields, extrasaction="ignore")
            if new_file:
                writer.writeheader()
            writer.writerow(row)
