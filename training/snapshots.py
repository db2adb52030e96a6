"""A run folder's servable snapshots, written at every evaluation.

``RUN/last/`` is the policy of the latest evaluation; ``RUN/best/`` the one whose one-step
return (the protocol the product is about) beat every earlier evaluation of the run, on
the run's fixed evaluation seeds. Both are complete model folders (``model_format``),
written atomically and parity checked like ``training.export`` output, so
``TRFP_MODEL_DIR=RUN uvicorn service.app:app`` serves them as models ``best`` and
``last`` at any moment, and either can be copied into ``models/`` as it is. The card's
``training.snapshot`` says which rule wrote it, at which step, with which return.
"""

from __future__ import annotations

from pathlib import Path

from model_format import SnapshotInfo
from training.checkpoint import Checkpoint
from training.config import TrainConfig
from training.export import export_state

BEST_DIR = "best"
LAST_DIR = "last"


def write_snapshots(run_dir: Path, config: TrainConfig, state: Checkpoint, best: dict | None) -> dict | None:
    """Write ``last/``, and ``best/`` if this evaluation beats every earlier one.

    ``best`` is ``{"step", "return_mean"}`` of the current ``best/`` (None before the first
    evaluation); returns the record after this evaluation.
    """
    one_step = float(state.last_eval["one_step"]["return_mean"])
    last = SnapshotInfo(rule="last", step=state.step, one_step_return_mean=one_step)
    export_state(config, state, run_dir / LAST_DIR, name=config.env, snapshot=last)
    if best is not None and one_step <= best["return_mean"]:
        return best
    chosen = SnapshotInfo(rule="best_one_step", step=state.step, one_step_return_mean=one_step)
    export_state(config, state, run_dir / BEST_DIR, name=config.env, snapshot=chosen)
    return {"step": state.step, "return_mean": one_step}
