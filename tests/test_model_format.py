"""The model folder contract: card schema, hashes, atomic writes, shipped models."""

from __future__ import annotations

import json
from pathlib import Path

import onnx
import pytest

from model_format import (
    CARD_FILE,
    ONNX_FILES,
    ModelCard,
    ModelFolderError,
    load_card,
    read_card,
    write_model_folder,
)

SHIPPED = Path(__file__).resolve().parent.parent / "models"


def test_card_round_trips_and_files_match(shipped_model):
    card = load_card(shipped_model)
    assert card.env_id == "MultiGoal-v0" and card.obs_dim == 2 and card.act_dim == 2
    assert set(card.files) == set(ONNX_FILES)
    assert {"standard", "one_step"} <= set(card.eval)
    assert card.training.command.startswith("python -m training.train")
    assert ModelCard.model_validate_json(card.model_dump_json()) == card


def test_folder_holds_only_the_card_and_onnx_files(shipped_model):
    # No pickles: every file is JSON or a loadable ONNX model.
    names = sorted(p.name for p in shipped_model.iterdir())
    assert names == sorted([CARD_FILE, *ONNX_FILES])
    json.loads((shipped_model / CARD_FILE).read_text())
    for name in ONNX_FILES:
        onnx.checker.check_model(onnx.load(str(shipped_model / name)))


def test_changed_file_fails_the_sha256_check(model_dir):
    folder = model_dir / "MultiGoal-v0"
    data = bytearray((folder / "actor.onnx").read_bytes())
    data[-1] ^= 0xFF
    (folder / "actor.onnx").write_bytes(bytes(data))
    with pytest.raises(ModelFolderError, match="actor.onnx does not match the sha256"):
        load_card(folder)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda c: c.update(format_version=99), "format_version 99 is not supported"),
        (lambda c: c["action"].update(low=[0.0]), "act_dim values"),
        (lambda c: c["action"].update(high=[float("inf"), 1.0]), "must be finite"),
        (lambda c: c["action"].update(low=[1.0, -1.0]), "below action.high"),
        (lambda c: c["sampler"].update(tail=9), "tail L=9 exceeds steps K=4"),
        (lambda c: c.update(unexpected=1), "unexpected"),
        (lambda c: c.pop("obs_dim"), "obs_dim"),
        (lambda c: c["eval"]["standard"].update(goals={"0": 51}), "counts of at most 50 episodes"),
        (lambda c: c["eval"]["standard"].update(goals={"5": 1}), "goals"),
    ],
)
def test_invalid_card_names_what_is_wrong(model_dir, change, message):
    path = model_dir / "MultiGoal-v0" / CARD_FILE
    card = json.loads(path.read_text())
    change(card)
    path.write_text(json.dumps(card))
    with pytest.raises(ModelFolderError, match=message):
        read_card(path.parent)


def test_card_that_is_not_json_is_refused(model_dir):
    (model_dir / "MultiGoal-v0" / CARD_FILE).write_text("{not json")
    with pytest.raises(ModelFolderError, match="not readable JSON"):
        read_card(model_dir / "MultiGoal-v0")


def test_write_replaces_a_folder_only_when_complete(shipped_model, tmp_path):
    card = read_card(shipped_model)
    blobs = {n: (shipped_model / n).read_bytes() for n in ONNX_FILES}
    dest = tmp_path / "m"
    write_model_folder(dest, card, blobs)
    assert load_card(dest) == card
    # A failing write leaves the old folder untouched and no temporary folder behind.
    with pytest.raises(ValueError, match="missing ONNX files"):
        write_model_folder(dest, card, {"actor.onnx": b"x"})
    assert load_card(dest) == card
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]


@pytest.mark.parametrize("folder", sorted(p for p in SHIPPED.iterdir() if p.is_dir()) if SHIPPED.is_dir() else [])
def test_shipped_models_are_valid_and_trained(folder):
    card = load_card(folder)
    assert card.name == folder.name == card.env_id
    # A shipped model is a finished run or a snapshot a rule picked during one.
    assert card.training.finished or card.training.snapshot is not None
    assert card.training.command.startswith("python -m training.train")
    assert {"standard", "one_step"} <= set(card.eval)
    for name in ONNX_FILES:
        assert (folder / name).stat().st_size < 2_000_000


def test_readme_table_of_shipped_models_is_what_their_cards_record():
    from service.settings import Settings
    from tests.conftest import REPO, run_module

    default = Settings.model_fields["default_model"].default
    models = sorted(str(p) for p in SHIPPED.iterdir() if p.is_dir())
    table = run_module("training.plot", "--models", *models, "--default", default, check=True).stdout.strip()
    assert table in (REPO / "README.md").read_text(), f"README's table is stale; print it with:\n{table}"


def test_models_table_renders_each_recorded_evaluation(tmp_path):
    from tests.conftest import run_module
    from training.plot import models_table

    walker = read_card(SHIPPED / "Walker2d-v5")
    walker.eval["standard"] = walker.eval["standard"].model_copy(update={"full_length": 0.62, "episodes": 50})
    walker.eval["one_step"] = walker.eval["one_step"].model_copy(update={"full_length": 0.5, "episodes": 50})
    folder = tmp_path / "Walker2d-v5"
    folder.mkdir()
    (folder / CARD_FILE).write_text(walker.model_dump_json())
    row = models_table([folder, SHIPPED / "MultiGoal-v0"], default="Walker2d-v5").splitlines()[2:]
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in row]
    standard, one_step = walker.eval["standard"], walker.eval["one_step"]
    assert cells[0] == [
        "`Walker2d-v5` (default)",
        f"{walker.training.env_steps:,}",
        "50",
        f"{standard.return_mean:.1f} +- {standard.return_std:.1f} (62% full length)",
        f"{one_step.return_mean:.1f} +- {one_step.return_std:.1f} (50% full length)",
        f"{walker.training.wall_time_s / 60:.1f} min",
    ]
    goals = read_card(SHIPPED / "MultiGoal-v0").eval["standard"].goals
    assert cells[1][0] == "`MultiGoal-v0`" and cells[1][3].endswith(
        "(goals " + " / ".join(str(goals[g]) for g in ("0", "1", "2", "3", "none")) + ")"
    )
    walker.eval.pop("one_step")
    (folder / CARD_FILE).write_text(walker.model_dump_json())
    for args, message in (
        ([str(folder)], "records no one_step evaluation"),
        ([str(tmp_path)], "no model.json"),
        ([str(folder), "--table"], "--models prints the model table only"),
    ):
        bad = run_module("training.plot", "--models", *args)
        assert bad.returncode == 2 and message in bad.stderr and "Traceback" not in bad.stderr
