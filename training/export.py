"""Export a trained run to a self-describing model folder.

    python -m training.export RUN_DIR [--out models/NAME]
    python -m training.export --upgrade MODEL_DIR [MODEL_DIR ...]

Writes ``actor.onnx``, ``critic.onnx``, ``policy.onnx`` (plus ``prefix_actor.onnx`` for a
separate prefix network) and ``model.json`` (see ``model_format``) into a temporary
folder and renames it into place, after checking that ONNX Runtime reproduces the
PyTorch sampler on random inputs.

``--upgrade`` brings a model folder of an older format version to the current one in
place: a version 1 ``policy.onnx`` integrates on the grid ``i / steps``, which the step
rule (``model_format.transport_plan``) follows only for steps 1 and K, so the graph is
rebuilt from the folder's own weights, checked against PyTorch, as the old graph is for
steps 1 and K (so both give the same actions there and the card's recorded evaluations
stay true), and swapped in with a new card.

The trainer writes its snapshots with the same code (``write_snapshots``): at every
evaluation ``RUN/last/`` is the policy just evaluated and ``RUN/best/`` the one whose
one-step return (the protocol the product is about) beat every earlier evaluation of the
run, on its fixed evaluation seeds. Both are complete model folders, so
``TRFP_MODEL_DIR=RUN uvicorn service.app:app`` serves them as models ``best`` and ``last``
while the run trains, and either can be copied into ``models/`` as it is. The card's
``training.snapshot`` says which rule wrote it, at which step, with which return.
"""

from __future__ import annotations

import argparse
import copy
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import torch

from envs import UsageError
from model_format import (
    ACTOR_FILE,
    CARD_FILE,
    CRITIC_FILE,
    FORMAT_VERSION,
    POLICY_FILE,
    PREFIX_ACTOR_FILE,
    ActionSpec,
    EvalResult,
    ModelCard,
    ModelFolderError,
    SnapshotInfo,
    TimeEncoding,
    TrainingInfo,
    read_verified,
    transport_plan,
    write_model_folder,
)
from training.algo.agent import build_actors, build_critic, build_sampler
from training.algo.flow import score_candidates
from training.algo.networks import TIME_FREQUENCIES, FlowActor, TwinCritic, VelocityFields
from training.algo.onnx_graphs import (
    actor_model,
    critic_model,
    load_actor_weights,
    load_critic_weights,
    policy_model,
    prefix_actor_model,
)
from training.run.checkpoint import (
    CONFIG_FILE,
    Checkpoint,
    CheckpointError,
    has_checkpoint,
    load_checkpoint,
    load_config,
)
from training.run.config import TrainConfig

PARITY_TOLERANCE = 1e-5  # the least allowed gap, in half-widths of the action box
PARITY_ROUNDING = 4.0  # allowed gap: this many times float32 PyTorch's own rounding
TIE_TOLERANCE = 1e-5  # relative: scores this close are a tie for float32


def load_run(run_dir: Path, allow_unfinished: bool = False) -> tuple[TrainConfig, Checkpoint]:
    """Config and checkpoint state of a run folder, refusing anything unfit to export."""
    if not (run_dir / CONFIG_FILE).exists() or not has_checkpoint(run_dir):
        raise UsageError(f"{run_dir} is not a run folder with {CONFIG_FILE} and a checkpoint")
    try:
        config = load_config(run_dir)
        state, _ = load_checkpoint(run_dir)
    except CheckpointError as exc:
        raise UsageError(str(exc)) from None
    except Exception as exc:  # a corrupt config.json: say which, never a traceback
        raise UsageError(f"{run_dir}: cannot read the run ({type(exc).__name__}: {exc})") from None
    try:
        same = TrainConfig.from_dict(state.config) == config  # defaults fill keys added later
    except (TypeError, ValueError):
        same = False
    if not same:
        raise UsageError(f"{run_dir}: the checkpoint was written with another config than {CONFIG_FILE}")
    if not state.finished and not allow_unfinished:
        raise UsageError(
            f"{run_dir}: the checkpoint is unfinished (step {state.step} of {config.steps}); "
            "finish the run with --resume, or pass --allow-unfinished"
        )
    return config, state


def build_card(name: str, config: TrainConfig, state: Checkpoint, snapshot: SnapshotInfo | None = None) -> ModelCard:
    """The model card of a run (file hashes are filled in when written)."""
    return ModelCard(
        name=name,
        env_id=config.env,
        obs_dim=state.obs_dim,
        act_dim=len(state.action_low),
        action=ActionSpec(low=state.action_low, high=state.action_high),
        time_encoding=TimeEncoding(frequencies=list(TIME_FREQUENCIES)),
        sampler=build_sampler(config),
        training=TrainingInfo(
            env_steps=state.step,
            seed=config.seed,
            finished=bool(state.finished),
            command=state.command,
            wall_time_s=round(float(state.wall_time_s), 1),
            config=config.to_dict(),
            snapshot=snapshot,
        ),
        eval={k: EvalResult(**v) for k, v in state.last_eval.items()},
    )


def build_networks(config: TrainConfig, state: Checkpoint) -> tuple[VelocityFields, TwinCritic]:
    """The velocity fields (v_ode, v_sde) and critics of a checkpoint, in eval mode on the CPU."""
    obs_dim, act_dim = state.obs_dim, len(state.action_low)
    actor, ode_actor = build_actors(config, obs_dim, act_dim)
    critic = build_critic(config, obs_dim, act_dim)
    actor.load_state_dict(state.agent["actor"])
    critic.load_state_dict(state.agent["critic"])
    if ode_actor is not None:
        ode_actor.load_state_dict(state.agent["ode_actor"])
    return evaluation_networks(actor, ode_actor, critic)


def evaluation_networks(
    actor: FlowActor, ode_actor: FlowActor | None, critic: TwinCritic
) -> tuple[VelocityFields, TwinCritic]:
    """The loaded networks as the exporter uses them: the fields (v_ode, v_sde) and the
    critics, in eval mode."""
    return VelocityFields((ode_actor or actor).eval(), actor.eval()), critic.eval()


def graph_metadata(card: ModelCard) -> dict[str, str]:
    """The metadata properties every graph of a model folder carries."""
    return {"trfp_model": card.name, "env_id": card.env_id, "format_version": str(card.format_version)}


def parity_gap(chosen: np.ndarray, candidates: np.ndarray, scores: np.ndarray) -> float:
    """How far ``chosen`` [B, A] is from the reference's choice among ``candidates``
    [B, N, A], in the units both are given in; infinite where ``chosen`` is not finite.

    Candidates whose scores tie with the best within float32 rounding count as the
    best: either runtime may round such a tie its own way.
    """
    if not np.isfinite(chosen).all():  # NaN: check_parity's max() would drop it
        return float("inf")
    best = scores.max(axis=1, keepdims=True)
    near_best = scores >= best - TIE_TOLERANCE * (1.0 + np.abs(best))
    distance = np.abs(candidates - chosen[:, None, :]).max(axis=2)
    return float(np.where(near_best, distance, np.inf).min(axis=1).max())


@dataclass(frozen=True)
class Parity:
    """``policy.onnx`` against PyTorch in float64, in half-widths of the action box.

    ``gap``: the graph's largest distance from the float64 reference's choice.
    ``allowed``: ``PARITY_ROUNDING`` times float32 PyTorch's own largest distance from the
    reference over every candidate (float32 rounding grows with the weights, so a fixed
    bound refuses correct graphs of a long run), and at least ``PARITY_TOLERANCE``.
    """

    gap: float
    allowed: float

    @property
    def ok(self) -> bool:
        """Whether the graph reproduces PyTorch within float32 rounding."""
        return self.gap <= self.allowed


def float64_copy(fields: VelocityFields, critic: TwinCritic) -> tuple[VelocityFields, TwinCritic]:
    """Float64 copies of the networks (a shared prefix stays one network)."""
    fields64 = copy.deepcopy(fields)  # one deepcopy: ``ode is sde`` survives it
    for network in {id(fields64.ode): fields64.ode, id(fields64.sde): fields64.sde}.values():
        network.double()
    return fields64, copy.deepcopy(critic).double()


def check_parity(actor: VelocityFields, critic: TwinCritic, card: ModelCard, models: dict[str, bytes]) -> Parity:
    """``policy.onnx`` against PyTorch on random inputs, at steps 1 and K (``Parity``)."""
    import onnxruntime as ort

    session = ort.InferenceSession(models[POLICY_FILE], providers=["CPUExecutionProvider"])
    actor64, critic64 = float64_copy(actor, critic)
    rng = np.random.default_rng(0)
    low, high = np.asarray(card.action.low, np.float64), np.asarray(card.action.high, np.float64)
    half_width = (high - low) / 2  # only differences are compared: no centre to subtract
    gap, rounding = 0.0, 0.0
    for steps, candidates in ((1, 4), (card.sampler.steps, 4)):
        obs = rng.standard_normal((8, card.obs_dim)).astype(np.float32)
        noise = rng.standard_normal((8, candidates, card.act_dim)).astype(np.float32)
        onnx_action, _ = session.run(None, {"obs": obs, "noise": noise, "steps": np.array(steps, np.int64)})
        plan = transport_plan(steps, card.sampler, stochastic=False)
        ref_actions, ref_scores = score_candidates(
            actor64,
            critic64,
            torch.from_numpy(obs).double(),
            torch.from_numpy(noise).double(),
            plan,
            torch.from_numpy(half_width),
            torch.from_numpy((high + low) / 2),
        )
        f32_actions, _ = score_candidates(
            actor,
            critic,
            torch.from_numpy(obs),
            torch.from_numpy(noise),
            plan,
            torch.tensor(half_width, dtype=torch.float32),
            torch.tensor((high + low) / 2, dtype=torch.float32),
        )
        reference = ref_actions.numpy() / half_width
        gap = max(gap, parity_gap(onnx_action / half_width, reference, ref_scores.numpy()))
        rounding = max(rounding, float(np.abs(f32_actions.numpy() / half_width - reference).max()))
    return Parity(gap=gap, allowed=max(PARITY_TOLERANCE, PARITY_ROUNDING * rounding))


def require_parity(parity: Parity, what: str) -> None:
    """Refuse, writing nothing, a graph that does not reproduce PyTorch."""
    if not parity.ok:
        raise RuntimeError(
            f"{what} differs from PyTorch by {parity.gap:.2e} half-widths of the action box"
            f" (allowed {parity.allowed:.2e}); nothing written"
        )


def export_state(
    config: TrainConfig, state: Checkpoint, out: Path, name: str | None = None, snapshot: SnapshotInfo | None = None
) -> ModelCard:
    """Write the model folder ``out`` of a run's state (atomically, parity checked)."""
    card = build_card(name or out.name, config, state, snapshot)
    fields, critic = build_networks(config, state)
    metadata = graph_metadata(card)
    models = {
        ACTOR_FILE: actor_model(fields.sde, metadata),
        CRITIC_FILE: critic_model(critic, card.obs_dim, card.act_dim, metadata),
        POLICY_FILE: policy_model(fields, critic, card, metadata),
    }
    if fields.separate:
        models[PREFIX_ACTOR_FILE] = prefix_actor_model(fields.ode, metadata)
    blobs = {name: model.SerializeToString() for name, model in models.items()}
    require_parity(check_parity(fields, critic, card, blobs), "policy.onnx")
    return write_model_folder(out, card, blobs)


def export_run(run_dir: Path, out: Path, allow_unfinished: bool = False) -> ModelCard:
    """Export ``run_dir`` to the model folder ``out``; returns the written card."""
    config, state = load_run(run_dir, allow_unfinished)
    return export_to(config, state, out)


def export_to(config: TrainConfig, state: Checkpoint, out: Path) -> ModelCard:
    """``export_state`` for the command line: ``out`` may be an existing model folder
    (replaced whole once the new one is complete), not any other path; refusals and write
    errors are one ``UsageError``."""
    try:
        return export_state(config, state, out)
    except FileExistsError as exc:
        raise UsageError(f"--out {exc}") from None
    except OSError as exc:
        raise UsageError(f"cannot write {out}: {exc.strerror or exc}") from None


def upgrade_folder(folder: Path) -> ModelCard | None:
    """Rebuild an older format version's ``policy.onnx`` in place (the module docstring);
    None when ``folder`` is already current. Raises ``ModelFolderError`` for a folder that
    is not a readable model folder, and ``RuntimeError``, writing nothing, when the new
    graph, or the old one at steps 1 and K, does not reproduce PyTorch."""
    verified = read_verified(folder)
    card = verified.card
    if card.format_version == FORMAT_VERSION:
        return None
    try:
        config = TrainConfig.from_dict(card.training.config)
    except ValueError as exc:
        raise ModelFolderError(f"{folder}: its card's training config cannot rebuild the networks: {exc}") from None
    actor, ode_actor = build_actors(config, card.obs_dim, card.act_dim)
    critic = build_critic(config, card.obs_dim, card.act_dim)
    protos = {name: onnx.load_model_from_string(data) for name, data in verified.graphs.items()}
    try:
        load_actor_weights(protos[ACTOR_FILE], actor)
        load_critic_weights(protos[CRITIC_FILE], critic)
        if ode_actor is not None:
            load_actor_weights(protos[PREFIX_ACTOR_FILE], ode_actor)
    except (ValueError, KeyError) as exc:
        raise ModelFolderError(f"{folder}: its graphs do not fit its card's network sizes ({exc})") from None
    fields, critic = evaluation_networks(actor, ode_actor, critic)
    new_card = card.model_copy(update={"format_version": FORMAT_VERSION})
    blobs = dict(verified.graphs)
    blobs[POLICY_FILE] = policy_model(fields, critic, new_card, graph_metadata(new_card)).SerializeToString()
    # Both graphs against PyTorch at steps 1 and K, where the two grids agree: the rebuilt
    # one must reproduce it, and the old one must have, so the recorded evaluations hold.
    for which, graphs in (("rebuilt", blobs), ("old", verified.graphs)):
        require_parity(check_parity(fields, critic, new_card, graphs), f"{folder}: the {which} policy.onnx")
    return write_model_folder(folder, new_card, blobs)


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


def main(argv: list[str] | None = None) -> int:
    """Entry point; user mistakes print one line and exit with code 2."""
    parser = argparse.ArgumentParser(prog="python -m training.export", description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path, nargs="?", help="a run folder written by training.train")
    parser.add_argument("--out", type=Path, default=None, help="model folder to write (default: models/ENV_ID)")
    parser.add_argument(
        "--allow-unfinished", action="store_true", help="export a checkpoint of a run that has not reached --steps"
    )
    parser.add_argument(
        "--upgrade",
        type=Path,
        nargs="+",
        metavar="MODEL_DIR",
        help=f"bring model folders of an older format version to version {FORMAT_VERSION}, in place",
    )
    args = parser.parse_args(argv)
    if (args.run_dir is None) == (args.upgrade is None):
        parser.error("give either RUN_DIR or --upgrade MODEL_DIR ...")
    if args.upgrade is not None:
        if args.out is not None or args.allow_unfinished:
            parser.error("--out and --allow-unfinished go with RUN_DIR; --upgrade rewrites each folder in place")
        return upgrade_main(args.upgrade)
    try:
        config, state = load_run(args.run_dir, args.allow_unfinished)
        out = args.out or Path("models") / config.env
        replacing = (out / CARD_FILE).is_file()
        card = export_to(config, state, out)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    sizes = ", ".join(f"{n} {(out / n).stat().st_size / 1e6:.2f} MB" for n in card.files)
    print(f"wrote {out} ({sizes})" + (", replacing the model folder that was there" if replacing else ""))
    return 0


def upgrade_main(folders: list[Path]) -> int:
    """``--upgrade``: each folder brought to the current format version, or one line saying
    why not (exit code 2 if any was refused)."""
    status = 0
    for folder in folders:
        try:
            card = upgrade_folder(folder)
        except (ModelFolderError, RuntimeError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            status = 2
            continue
        except OSError as exc:
            print(f"error: cannot write {folder}: {exc.strerror or exc}", file=sys.stderr)
            status = 2
            continue
        if card is None:
            print(f"{folder} is already format version {FORMAT_VERSION}")
        else:
            print(f"upgraded {folder} to format version {FORMAT_VERSION} (policy.onnx rebuilt)")
    return status


if __name__ == "__main__":
    sys.exit(main())
