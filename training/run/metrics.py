"""The metrics CSV of a run folder (torch-free, so plotting needs no torch).

One row per evaluation, namespaced columns (``eval/...``, ``losses/...``, ``perf/...``,
``train/...``, ``diag/...``); a metric first seen in a later row adds its column.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

from training.run.files import atomic_write_text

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


class MetricsError(ValueError):
    """A ``metrics.csv`` that cannot be read back; the message names the file and line."""


def read_metrics(run_dir: Path) -> list[dict[str, str]]:
    """Rows of ``metrics.csv`` under namespaced names (empty if there is none).

    The file is rewritten whole at every evaluation, so a row with missing or extra
    fields, a step that is not an integer, or bytes that are not text mean damage: raised
    as ``MetricsError`` naming the file and line, never handed on as ``None`` values.
    """
    path = run_dir / METRICS_FILE
    if not path.exists():
        return []
    rows = []
    try:
        with open(path, newline="") as handle:
            reader = csv.DictReader(handle)
            for row in reader:
                if None in row or None in row.values():
                    raise MetricsError(
                        f"{path} line {reader.line_num}: not the {len(reader.fieldnames or ())} fields of its header "
                        "(a cut or damaged row)"
                    )
                step = row.get("step")
                if step is None or not step.isdigit():
                    raise MetricsError(f"{path} line {reader.line_num}: step {step!r:.40} is not a whole number")
                rows.append({LEGACY_METRICS.get(k, k): v for k, v in row.items()})
    except UnicodeDecodeError:
        raise MetricsError(f"{path} is not a text CSV file") from None
    except csv.Error as exc:
        raise MetricsError(f"{path} is not a CSV file ({exc})") from None
    except OSError as exc:
        raise MetricsError(f"cannot read {path}: {exc.strerror or exc}") from None
    return rows


def _write_rows(path: Path, rows: list[dict]) -> None:
    """Rewrite a metrics file atomically with every column any row has, in first-seen order."""
    fields = list(dict.fromkeys(k for row in rows for k in row))
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=fields, restval="")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(path, text.getvalue())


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
        if rows:
            with open(self.path, newline="") as handle:
                on_disk = next(csv.reader(handle), [])
            if on_disk != list(rows[0]):  # legacy names: rewrite under today's
                _write_rows(self.path, rows)

    def write(self, row: dict) -> None:
        """Add ``row``. The file is rewritten whole (``training.run.files``: a temporary file,
        fsync, rename), so it is complete after every evaluation, even across a crash; a
        run has a few hundred rows at most, so the rewrite costs nothing next to an evaluation."""
        _write_rows(self.path, [*read_metrics(self.path.parent), row])
