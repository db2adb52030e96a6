"""The model folder: the one contract between trainer, service and clients.

A model folder holds:

- ``model.json``: the model card below (``ModelCard``), everything needed to act;
- ``actor.onnx``: one evaluation of the flow actor, ``(obs, u, t) -> (velocity, sigma)``;
- ``critic.onnx``: the twin critics, ``(obs, action) -> (q1, q2)``;
- ``policy.onnx``: the whole deterministic sampler plus Q-guided selection in one graph,
  ``(obs, noise, steps) -> (action, q_value)``;
- ``prefix_actor.onnx``, only when ``sampler.prefix_network == "separate"``: the ODE prefix
  field v_ode, ``(obs, u, t) -> velocity``, used on prefix steps (``Step.prefix``) while
  ``actor.onnx`` (v_sde) serves the tail steps. With ``"shared"`` one network is both.

This module depends on pydantic and the standard library only, so the trainer (which
writes folders), the service (which reads them) and tests all share one definition.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

# Version 2: ``policy.onnx`` follows ``transport_plan``'s rule for every step count. A
# version 1 graph integrates on the grid i / steps, which agrees with it only for steps 1
# and K: runtimes read version 1 folders and sample other step counts step by step.
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
CARD_FILE = "model.json"
ACTOR_FILE = "actor.onnx"
CRITIC_FILE = "critic.onnx"
POLICY_FILE = "policy.onnx"
PREFIX_ACTOR_FILE = "prefix_actor.onnx"
ONNX_FILES = (ACTOR_FILE, CRITIC_FILE, POLICY_FILE)
# Float slack of the step rule's comparisons of grid times with (K-L)/K.
TIME_TOLERANCE = 1e-6


class ModelFolderError(Exception):
    """A model folder is missing, corrupt, or does not match its card."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ActionSpec(_Strict):
    """How the flow's pre-squash state ``u`` becomes an env action.

    ``action = tanh(u) * (high - low) / 2 + (high + low) / 2``, elementwise.
    """

    low: list[float]
    high: list[float]
    squash: Literal["tanh"] = "tanh"


class TimeEncoding(_Strict):
    """How the actor sees flow time ``t`` in [0, 1] (computed inside ``actor.onnx``).

    Features are ``[t, sin(w_1 t), ..., sin(w_m t), cos(w_1 t), ..., cos(w_m t)]``.
    """

    kind: Literal["fourier"] = "fourier"
    frequencies: list[float]


class SamplerSpec(_Strict):
    """The hybrid sampler the policy was trained with (paper Sec. 4.1)."""

    steps: int = Field(ge=1, description="K, total flow steps in training")
    tail: int = Field(ge=0, description="L, stochastic tail steps (the last L of K)")
    solver: Literal["heun", "euler"] = Field(description="prefix ODE solver")
    default_candidates: int = Field(ge=1, description="N for Q-guided selection")
    selection: Literal["min_q"] = Field("min_q", description="candidates are scored by min(q1, q2); the best is kept")
    prefix_network: Literal["shared", "separate"] = Field(
        "shared",
        description="'shared': one network is v_ode and v_sde; 'separate': prefix steps use prefix_actor.onnx (v_ode)",
    )

    @property
    def prefix_end(self) -> float:
        """(K-L)/K, the end of the deterministic ODE prefix on [0, 1]."""
        return (self.steps - self.tail) / self.steps

    @model_validator(mode="after")
    def _tail_fits(self) -> SamplerSpec:
        if self.tail > self.steps:
            raise ValueError(f"tail L={self.tail} exceeds steps K={self.steps}")
        if self.prefix_network == "separate" and self.tail == 0:
            raise ValueError("prefix_network 'separate' needs a stochastic tail (tail >= 1)")
        return self


class EvalResult(_Strict):
    """Return of one evaluation protocol: the last one of training, or an offline
    evaluation recorded by ``training.evaluate --record``."""

    steps: int
    candidates: int
    episodes: int
    return_mean: float
    return_std: float
    # Share of the episodes that reach the env's time limit (Walker2d-v5: 1000 steps
    # without falling); None where the env has no time limit or the run predates it.
    full_length: float | None = Field(None, ge=0, le=1)
    # Env seed of the first episode (episode i uses first_env_seed + i); None in cards
    # written before it was recorded.
    first_env_seed: int | None = None
    # MultiGoal-v0: how many of the episodes ended at each goal ("0"-"3") or at none
    # ("none"); None for other envs and in cards written before it was recorded.
    goals: dict[Literal["0", "1", "2", "3", "none"], int] | None = None

    @model_validator(mode="after")
    def _goal_visits_fit(self) -> EvalResult:
        counts = list((self.goals or {}).values())
        if counts and (min(counts) < 0 or sum(counts) > self.episodes):
            raise ValueError(f"goals {self.goals} must be counts of at most {self.episodes} episodes")
        return self


class SnapshotInfo(_Strict):
    """Why the trainer wrote this folder (a snapshot of a run in progress).

    ``best_one_step``: the evaluation at ``step`` had the highest one-step return of the
    run so far, on the run's fixed evaluation seeds; ``last``: the latest evaluation.
    """

    rule: Literal["best_one_step", "last"]
    step: int
    one_step_return_mean: float


class TrainingInfo(_Strict):
    """Where the model came from."""

    algorithm: Literal["TRFP"] = "TRFP"
    env_steps: int
    seed: int
    finished: bool
    command: str
    wall_time_s: float
    config: dict
    # Set in the run folder's best/ and last/ snapshots; None for a folder written by
    # training.export.
    snapshot: SnapshotInfo | None = None


class ModelCard(_Strict):
    """Everything a runtime needs to act with a model folder, in any language."""

    format_version: int = FORMAT_VERSION
    name: str
    env_id: str
    obs_dim: int = Field(ge=1)
    act_dim: int = Field(ge=1)
    action: ActionSpec
    time_encoding: TimeEncoding
    sampler: SamplerSpec
    training: TrainingInfo
    eval: dict[str, EvalResult] = Field(default_factory=dict, description="final returns keyed by protocol name")
    files: dict[str, str] = Field(default_factory=dict, description="sha256 hex digest of each ONNX file")

    def policy_graph_plans(self, n_steps: int) -> bool:
        """Whether ``policy.onnx`` samples ``n_steps`` by ``transport_plan``'s rule (every
        count from format version 2; a version 1 graph only steps 1 and K)."""
        return self.format_version >= 2 or n_steps in (1, self.sampler.steps)

    @model_validator(mode="after")
    def _consistent(self) -> ModelCard:
        if self.format_version not in READABLE_VERSIONS:
            raise ValueError(
                f"format_version {self.format_version} is not supported (this code reads versions "
                f"{', '.join(map(str, READABLE_VERSIONS))})"
            )
        if len(self.action.low) != self.act_dim or len(self.action.high) != self.act_dim:
            raise ValueError("action.low and action.high must each have act_dim values")
        if any(lo >= hi for lo, hi in zip(self.action.low, self.action.high)):
            raise ValueError("action.low must be below action.high in every dimension")
        if not all(math.isfinite(v) for v in (*self.action.low, *self.action.high)):
            raise ValueError("action.low and action.high must be finite (the action box is squashed into them)")
        return self

    @property
    def onnx_files(self) -> tuple[str, ...]:
        """The ONNX files this folder must hold."""
        separate = self.sampler.prefix_network == "separate"
        return (*ONNX_FILES, PREFIX_ACTOR_FILE) if separate else ONNX_FILES


def sha256_file(path: Path) -> str:
    """Hex sha256 digest of a file."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def card_fingerprint(folder: Path | str) -> str:
    """sha256 of a folder's ``model.json``, which itself holds the sha256 of each ONNX file."""
    try:
        return hashlib.sha256((Path(folder) / CARD_FILE).read_bytes()).hexdigest()
    except OSError as exc:  # strerror: the reason without the server's path
        raise ModelFolderError(f"{folder}: cannot read {CARD_FILE} ({exc.strerror or type(exc).__name__})") from None


def read_card(folder: Path | str) -> ModelCard:
    """Read and validate ``model.json`` of a model folder (files are not checked)."""
    return _parse_card(Path(folder), _card_bytes(Path(folder)))


def _card_bytes(folder: Path) -> bytes:
    try:
        return (folder / CARD_FILE).read_bytes()
    except FileNotFoundError:
        raise ModelFolderError(f"{folder}: no {CARD_FILE}") from None
    except OSError as exc:  # strerror: the reason without the server's path
        reason = exc.strerror or type(exc).__name__
        raise ModelFolderError(f"{folder}: {CARD_FILE} is not readable ({reason})") from None


def _parse_card(folder: Path, data: bytes) -> ModelCard:
    try:
        raw = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFolderError(f"{folder}: {CARD_FILE} is not readable JSON ({exc})") from None
    try:
        return ModelCard.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "card"
        raise ModelFolderError(f"{folder}: {CARD_FILE} invalid at {where}: {first['msg']}") from None


def load_card(folder: Path | str) -> ModelCard:
    """Read the card and check that every ONNX file exists and matches its sha256."""
    folder = Path(folder)
    card = read_card(folder)
    for name in card.onnx_files:
        expected = card.files.get(name)
        if expected is None:
            raise ModelFolderError(f"{folder}: {CARD_FILE} lists no sha256 for {name}")
        path = folder / name
        if not path.is_file():
            raise ModelFolderError(f"{folder}: {name} is missing")
        if sha256_file(path) != expected:
            raise ModelFolderError(f"{folder}: {name} does not match the sha256 in {CARD_FILE}")
    return card


@dataclass(frozen=True)
class VerifiedFolder:
    """A model folder as read once: the card, its fingerprint, and each ONNX file's bytes."""

    card: ModelCard
    fingerprint: str
    graphs: dict[str, bytes]


def read_verified(folder: Path | str) -> VerifiedFolder:
    """The card and every ONNX file, each read once and checked against its sha256.

    What a runtime loads is then exactly what was checked: a folder rewritten while it is
    read (a new version copied over the old) gives either a refusal or one whole version,
    never the old card with a new graph.
    """
    folder = Path(folder)
    data = _card_bytes(folder)
    card = _parse_card(folder, data)
    graphs: dict[str, bytes] = {}
    for name in card.onnx_files:
        expected = card.files.get(name)
        if expected is None:
            raise ModelFolderError(f"{folder}: {CARD_FILE} lists no sha256 for {name}")
        try:
            graphs[name] = (folder / name).read_bytes()
        except OSError:
            raise ModelFolderError(f"{folder}: {name} is missing") from None
        if hashlib.sha256(graphs[name]).hexdigest() != expected:
            raise ModelFolderError(f"{folder}: {name} does not match the sha256 in {CARD_FILE}")
    return VerifiedFolder(card, hashlib.sha256(data).hexdigest(), graphs)


def write_model_folder(dest: Path | str, card: ModelCard, onnx_bytes: dict[str, bytes]) -> ModelCard:
    """Write a complete model folder atomically and return the card with file hashes.

    Files go to a temporary sibling folder first, which is then renamed onto ``dest``; an
    existing model folder at ``dest`` is replaced only once the new one is complete, so a
    reader never sees a half-written folder. Anything else at ``dest`` (a file, a run
    folder, any folder without a card) is refused with ``FileExistsError``, untouched.
    """
    dest = Path(dest)
    missing = set(card.onnx_files) - set(onnx_bytes)
    if missing:
        raise ValueError(f"missing ONNX files: {sorted(missing)}")
    if (dest.exists() or dest.is_symlink()) and not (dest.is_dir() and (dest / CARD_FILE).is_file()):
        raise FileExistsError(f"{dest} exists and is not a model folder (no {CARD_FILE}); nothing was written")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=dest.parent))
    try:
        hashes = {}
        for name, data in onnx_bytes.items():
            (tmp / name).write_bytes(data)
            hashes[name] = hashlib.sha256(data).hexdigest()
        card = card.model_copy(update={"files": hashes})
        (tmp / CARD_FILE).write_text(card.model_dump_json(indent=2) + "\n")
        os.chmod(tmp, 0o755)
        if dest.exists() and _exchange(tmp, dest):
            shutil.rmtree(tmp, ignore_errors=True)  # now the old folder
        elif dest.exists():  # no atomic exchange here: a short window without dest
            old = dest.with_name(f".{dest.name}.old-{os.getpid()}")
            os.replace(dest, old)
            os.replace(tmp, dest)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return card


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one atomic step (Linux ``renameat2(RENAME_EXCHANGE)``), so a
    reader, or a kill mid-write, always finds a complete folder; False where unsupported."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    return renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


@dataclass(frozen=True)
class Step:
    """One step of the sampler: integrate from ``t0`` to ``t1``."""

    t0: float
    t1: float
    second_order: bool  # Heun (2 evaluations) instead of Euler (1)
    noisy: bool  # add sigma * eps (stochastic tail, Eq. hybrid_transition)
    prefix: bool = True  # starts inside the ODE prefix: the field is v_ode (else v_sde)


def steps_refusal(n_steps: int, sampler: SamplerSpec, stochastic: bool) -> str | None:
    """Why a request's ``n_steps`` has no plan under ``transport_plan``'s rule (None when it
    has one): the message names the step counts this sampler takes."""
    k, tail = sampler.steps, sampler.tail
    if n_steps < 1:
        return f"steps must be at least 1, got {n_steps}"
    if tail == 0 or (n_steps == 1 and not stochastic):
        return None
    if tail == k:  # no ODE prefix: only the trained tail itself
        if n_steps == k:
            return None
        one = "" if stochastic else " or 1"
        return f"this model has no ODE prefix (L = K = {k}): steps must be {k}{one}"
    if n_steps > tail:
        return None
    why = f"its last L={tail} steps are the trained stochastic tail, which follows at least one ODE prefix step"
    if stochastic:
        return f"a stochastic request needs steps >= {tail + 1} with this model: {why} (steps=1 is deterministic only)"
    return f"steps must be 1 (one-step sampling) or at least {tail + 1} with this model: {why}"


def transport_plan(n_steps: int, sampler: SamplerSpec, stochastic: bool) -> list[Step]:
    """The steps a request with ``n_steps`` flow steps takes (format version 2).

    The rule, shared by training, export and serving, with K steps, L tail steps and the
    prefix ``[0, tau]``, ``tau = (K-L)/K``:

    - The tail keeps the grid it was trained on: its L steps run from ``tau + j/K`` to
      ``tau + (j+1)/K`` (Euler, v_sde), adding ``sigma * eps`` when ``stochastic``
      (Eq. hybrid_transition) and without the noise otherwise (Sec. 4.5).
    - ``n_steps`` sets how finely the ODE prefix is integrated (Sec. 4.1: the straightened
      prefix "with fewer steps, potentially reducing to a single step"): ``n_steps - L``
      equal steps over ``[0, tau]``, Heun when the sampler's solver is Heun, by v_ode.
      ``n_steps == K`` is the training sampler.
    - ``n_steps == 1``, deterministic: one-step sampling, a single Euler step from t = 0 to
      1 by the prefix field (tail length 0, the paper's one-step protocol), which flow
      straightening trains to land where the whole sampler does (by v_sde when L = K).
    - ``L = 0``: the whole interval is the prefix, ``n_steps`` steps over ``[0, 1]``.

    So the field is evaluated only where a loss trains it: the prefix field at prefix
    times, the tail at its own grid. Other step counts raise ``ValueError`` with
    ``steps_refusal``'s message.
    """
    refusal = steps_refusal(n_steps, sampler, stochastic)
    if refusal is not None:
        raise ValueError(refusal)
    k, tail = sampler.steps, sampler.tail
    heun = sampler.solver == "heun"
    if tail and n_steps == 1 and not stochastic:
        # The one-step jump is the straightened prefix field's, whose target is the end of
        # the whole (noise-free) sampler; Heun's corrector would query t = 1, outside it.
        return [Step(0.0, 1.0, second_order=False, noisy=False, prefix=tail < k)]
    n_prefix = n_steps - tail
    plan = []
    for i in range(n_prefix):
        # i (K-L) / (n_prefix K), one division of exact integers: bit for bit i / K when
        # n_steps == K, the grid training samples on.
        t0, t1 = i * (k - tail) / (n_prefix * k), (i + 1) * (k - tail) / (n_prefix * k)
        plan.append(Step(t0, t1, second_order=heun, noisy=False, prefix=True))
    for j in range(tail):
        t0, t1 = (k - tail + j) / k, (k - tail + j + 1) / k
        plan.append(Step(t0, t1, second_order=False, noisy=stochastic, prefix=False))
    return plan


def actor_evaluations(plan: list[Step]) -> int:
    """Actor network evaluations (NFE) one sample of ``plan`` costs."""
    return sum(2 if step.second_order else 1 for step in plan)
