"""Shared fixtures: a tiny real training run and its exported model folder."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PYTHON = sys.executable

# A tiny but real run: small networks, a few hundred updates.
TINY = [
    "--env", "MultiGoal-v0", "--steps", "400", "--learning-starts", "200", "--eval-every", "200",
    "--eval-episodes", "2", "--hidden-sizes", "32", "32", "--batch-size", "32", "--checkpoint-every", "200",
]  # fmt: skip


def run_module(module: str, *args: str, timeout: float = 300, check: bool = False) -> subprocess.CompletedProcess:
    """Run ``python -m module args`` from the repository root, as a user would."""
    proc = subprocess.run(
        [PYTHON, "-m", module, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"{module} {args} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory) -> Path:
    """A finished tiny MultiGoal-v0 run folder, trained by the real command line."""
    out = tmp_path_factory.mktemp("runs") / "tiny"
    run_module("training.train", *TINY, "--seed", "0", "--out", str(out), check=True)
    return out


@pytest.fixture(scope="session")
def tiny_model(tiny_run, tmp_path_factory) -> Path:
    """The tiny run exported by the real export command, in a models dir of its own."""
    models = tmp_path_factory.mktemp("models")
    out = models / "MultiGoal-v0"
    run_module("training.export", str(tiny_run), "--out", str(out), check=True)
    return out


@pytest.fixture
def model_dir(tiny_model, tmp_path) -> Path:
    """A fresh models dir holding a copy of the tiny model (tests may damage it)."""
    target = tmp_path / "models"
    target.mkdir()
    shutil.copytree(tiny_model, target / tiny_model.name)
    return target
