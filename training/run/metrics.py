"""The metrics CSV of a run folder (torch-free, so plotting needs no torch).

One row per evaluation, namespaced columns (``eval/...``, ``losses/...``, ``perf/...``,
``train/...``, ``diag/...``); a metric first seen in a later row adds its column.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

METRICS_FILE = "metrics.csv"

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
        rows = read_metrics(run_dir)
        self.fields = list(rows[0]) if rows else None
        if rows:
            with open(self.path, newline="") as handle:
                on_disk = next(csv.reader(handle), [])
            if on_disk != self.fields:  # legacy names: rewrite under today's
                _write_rows(self.path, rows)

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
