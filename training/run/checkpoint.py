"""Run folders: ``config.json`` and the portable checkpoint in ``checkpoint/``.

The checkpoint holds everything ``--resume`` needs, in a form small enough to keep in git
or to sync to object storage, and it grows only by what is new:

    checkpoint/manifest.json                  the commit point: step, versions, and every
                                              file below with its sha256
    checkpoint/state-000123456.pt             networks, target networks, optimizers,
                                              temperature, RNG states (torch's CPU
                                              generator, and a CUDA run's device
                                              generator), counters
                                              (the SAC baseline's: state-000123456.zip,
                                              SB3's model zip, ``SB3_STATE_SUFFIX``)
    checkpoint/actions/000000000-000010000.npz
                                              immutable chunks: the actions sent to
                                              ``env.step`` and where episodes ended

The replay buffer itself is not stored. The MuJoCo envs are deterministic, so
``training.run.replay`` regenerates every transition by replaying the recorded actions from
the run's seeded first reset. Each chunk keeps a sha256 of the transitions as the run
stored them, so a resume says whether it reproduced them bit for bit (another CPU, libm
or MuJoCo build may differ in the last bits; the transitions are still real ones of the
env under the recorded actions).

Writes are ordered so that a crash at any point leaves the previous checkpoint whole:
the chunk and a new state file first, then ``manifest.json`` (atomically), then the old
state file is removed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import io
import json
import platform
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from training.run.config import CONFIG_FILE, TrainConfig, read_json_file
from training.run.files import atomic_write_bytes, atomic_write_text

if TYPE_CHECKING:  # the state file needs torch; the rest of a checkpoint does not
    import torch

CHECKPOINT_DIR = "checkpoint"
MANIFEST_FILE = "manifest.json"
ACTIONS_DIR = "actions"
CHECKPOINT_FORMAT = 2
TRFP_STATE_SUFFIX = ".pt"  # training.train's state file: a torch file of ``Checkpoint``
# The SAC baseline's (training.baselines): SB3's model zip. The manifest and the chunks
# are the same for both trainers; the state file's suffix says which one wrote it.
SB3_STATE_SUFFIX = ".zip"
STATE_WRITERS = {TRFP_STATE_SUFFIX: "training.train", SB3_STATE_SUFFIX: "training.baselines"}
PRECISION_CHANGES = "precision_changes"  # config.json's record of --precision switched on resume
# Packages whose major version must match on resume: another major may step the env differently.
ENV_PACKAGES = ("gymnasium", "mujoco")


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed: missing, corrupt, another format or another env."""


def save_config(run_dir: Path, config: TrainConfig, precision_changes: list[dict] | None = None) -> None:
    """Write ``config.json`` (atomically), with the precision switches of the run if any."""
    data = config.to_dict()
    if precision_changes:
        data[PRECISION_CHANGES] = precision_changes
    atomic_write_text(run_dir / CONFIG_FILE, json.dumps(data, indent=2) + "\n")


def _read_config(run_dir: Path):
    return read_json_file(run_dir / CONFIG_FILE)


def load_config(run_dir: Path) -> TrainConfig:
    """Read ``config.json`` of a run folder; a missing, unreadable or malformed one is a
    ``ValueError`` (naming the file where it cannot be read)."""
    data = _read_config(run_dir)
    if isinstance(data, dict):
        data.pop(PRECISION_CHANGES, None)
    return TrainConfig.from_dict(data)  # its errors name the key; callers name the file


def load_precision_changes(run_dir: Path) -> list[dict]:
    """``[{"step", "from", "to"}]``: where a resume switched the run's precision."""
    return list(_read_config(run_dir).get(PRECISION_CHANGES, []))


def package_versions() -> dict[str, str]:
    """Versions of the packages that step the env or hold the state."""
    versions = {}
    for name in (*ENV_PACKAGES, "numpy", "torch"):
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "absent"
    return versions


def machine_name() -> str:
    """The CPU model (from /proc/cpuinfo where there is one) and architecture."""
    try:
        text = Path("/proc/cpuinfo").read_text()
        found = re.search(r"^model name\s*:\s*(.+)$", text, re.MULTILINE)
        model = found.group(1).strip() if found else platform.processor()
    except OSError:
        model = platform.processor()
    return f"{model or 'unknown CPU'} ({platform.machine()})"


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


class TransitionDigest:
    """sha256 over transitions as the replay buffer stores them (float32 obs, reward, flag).

    The trainer feeds every transition it stores; a replay feeds the regenerated ones;
    equal digests mean the replay reproduced the run bit for bit.
    """

    def __init__(self) -> None:
        self._hash = hashlib.sha256()

    def update(self, obs: np.ndarray, reward: float, next_obs: np.ndarray, terminated: bool) -> None:
        """Add one transition."""
        self._hash.update(np.asarray(obs, np.float32).tobytes())
        self._hash.update(np.float32(reward).tobytes())
        self._hash.update(np.asarray(next_obs, np.float32).tobytes())
        self._hash.update(b"\x01" if terminated else b"\x00")

    def hexdigest(self) -> str:
        """The digest so far."""
        return self._hash.hexdigest()


@dataclass
class Chunk:
    """One immutable file of recorded actions: env steps ``[start, end)``."""

    file: str  # relative to checkpoint/
    start: int
    end: int
    sha256: str  # of the file's bytes
    transitions_sha256: str  # TransitionDigest of the transitions the run stored


@dataclass
class ChunkData:
    """A chunk's content: the action of each step and how the step ended."""

    actions: np.ndarray  # [n, act_dim] float32, exactly what env.step got
    terminated: np.ndarray  # [n] bool
    truncated: np.ndarray  # [n] bool


class ActionLog:
    """The steps taken since the last chunk; ``flush`` writes them as a new chunk."""

    def __init__(self, start: int):
        self._begin(start)

    def _begin(self, start: int) -> None:
        self.start = start
        self.actions: list[np.ndarray] = []
        self.terminated: list[bool] = []
        self.truncated: list[bool] = []
        self.digest = TransitionDigest()

    def record(self, obs, action: np.ndarray, reward: float, next_obs, terminated: bool, truncated: bool) -> None:
        """Add one env step (``action`` as sent to ``env.step``)."""
        self.actions.append(action)
        self.terminated.append(bool(terminated))
        self.truncated.append(bool(truncated))
        self.digest.update(obs, reward, next_obs, terminated)

    def flush(self, checkpoint_dir: Path, act_dim: int) -> Chunk | None:
        """Write the pending steps as one chunk file (atomically); None if there are none."""
        if not self.actions:
            return None
        end = self.start + len(self.actions)
        name = f"{ACTIONS_DIR}/{self.start:09d}-{end:09d}.npz"
        buffer = io.BytesIO()
        np.savez_compressed(
            buffer,
            actions=np.asarray(self.actions, np.float32).reshape(-1, act_dim),
            terminated=np.asarray(self.terminated, bool),
            truncated=np.asarray(self.truncated, bool),
        )
        data = buffer.getvalue()
        (checkpoint_dir / ACTIONS_DIR).mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(checkpoint_dir / name, data)
        chunk = Chunk(name, self.start, end, sha256_bytes(data), self.digest.hexdigest())
        self._begin(end)
        return chunk


@dataclass
class Checkpoint:
    """The state file: where the run stands and what continues it (the buffer is replayed)."""

    config: dict  # TrainConfig.to_dict() of the run
    step: int  # env steps taken
    finished: bool  # reached config["steps"]
    wall_time_s: float
    episodes: int
    updates: int
    last_eval: dict  # protocol -> EvalResult fields, of the last evaluation
    best_one_step: dict | None  # {"step", "return_mean"} of the best/ snapshot, if any
    command: str  # the command line that started the run
    obs_dim: int
    action_low: list[float]
    action_high: list[float]
    agent: dict  # TRFPAgent.state_dict()
    torch_rng: torch.Tensor  # torch's CPU generator (torch.get_rng_state)
    action_space_rng: str  # JSON of the action space's numpy bit generator state
    format: int = CHECKPOINT_FORMAT
    # The generator of the run's CUDA device (torch.cuda.get_rng_state), which every draw of
    # a CUDA run uses; None on CPU, and in state files written before it was saved.
    cuda_rng: torch.Tensor | None = None


# Checkpoint fields a state file holds only when set: a CPU run's state file has the same
# records as before cuda_rng existed, and an older state file without it still loads.
OPTIONAL_STATE_FIELDS = frozenset({"cuda_rng"})


@dataclass
class Manifest:
    """``manifest.json``: the files of the checkpoint, their hashes, and where it came from."""

    env_id: str
    obs_dim: int
    act_dim: int
    step: int
    state_file: str
    state_sha256: str
    first_reset_seed: int  # the run's only seeded env.reset, at step 0
    chunks: list[Chunk]
    versions: dict[str, str] = field(default_factory=package_versions)
    machine: str = field(default_factory=machine_name)
    resumes: list[dict] = field(default_factory=list)  # one record per resume: step, reproduced, ...
    format: int = CHECKPOINT_FORMAT

    @classmethod
    def fresh(cls, env_id: str, obs_dim: int, act_dim: int, first_reset_seed: int) -> Manifest:
        """The manifest of a run at step 0: no state file and no chunk yet."""
        return cls(env_id, obs_dim, act_dim, step=0, state_file="", state_sha256="",
                   first_reset_seed=first_reset_seed, chunks=[])  # fmt: skip

    def to_json(self) -> str:
        """The file's text."""
        return json.dumps(dataclasses.asdict(self), indent=2) + "\n"

    @classmethod
    def from_json(cls, text: str, where: Path) -> Manifest:
        """Parse and check the fields; ``CheckpointError`` naming ``where`` if unusable."""
        try:
            raw = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CheckpointError(f"{where} is not valid JSON ({exc.msg} at line {exc.lineno})") from None
        if not isinstance(raw, dict):
            raise CheckpointError(f"{where} does not hold a checkpoint manifest")
        if raw.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointError(
                f"{where} has checkpoint format {raw.get('format')!r}; this code reads format {CHECKPOINT_FORMAT}"
            )
        names = {f.name for f in dataclasses.fields(cls)}
        missing = sorted(names - set(raw))
        if missing:
            raise CheckpointError(f"{where} lacks {', '.join(missing)}")
        try:
            raw["chunks"] = [Chunk(**c) for c in raw["chunks"]]
            return cls(**{k: raw[k] for k in names})
        except TypeError as exc:
            raise CheckpointError(f"{where} has a malformed chunk list ({exc})") from None


def checkpoint_dir(run_dir: Path) -> Path:
    """The run folder's ``checkpoint/``."""
    return run_dir / CHECKPOINT_DIR


def has_checkpoint(run_dir: Path) -> bool:
    """Whether the run folder holds a checkpoint to resume (its manifest exists)."""
    return (checkpoint_dir(run_dir) / MANIFEST_FILE).exists()


def save_checkpoint(run_dir: Path, state: Checkpoint, manifest: Manifest) -> Manifest:
    """Write the state file, then the manifest naming it; remove older state files.

    ``manifest`` carries the chunks (already written by ``ActionLog.flush``); its state
    fields are filled in here. Returns the manifest as written.
    """
    import torch

    blob = io.BytesIO()
    records = {f.name: getattr(state, f.name) for f in dataclasses.fields(Checkpoint)}
    records = {k: v for k, v in records.items() if not (k in OPTIONAL_STATE_FIELDS and v is None)}
    torch.save(records, blob)
    return commit_state(run_dir, manifest, state.step, blob.getvalue(), TRFP_STATE_SUFFIX)


def commit_state(run_dir: Path, manifest: Manifest, step: int, data: bytes, suffix: str) -> Manifest:
    """Write ``data`` as the state file ``state-STEP{suffix}``, then the manifest naming it
    (the commit point), then remove the files it no longer names. Returns the manifest."""
    folder = checkpoint_dir(run_dir)
    folder.mkdir(parents=True, exist_ok=True)
    name = f"state-{step:09d}{suffix}"
    atomic_write_bytes(folder / name, data)
    manifest = dataclasses.replace(manifest, step=step, state_file=name, state_sha256=sha256_bytes(data))
    atomic_write_text(folder / MANIFEST_FILE, manifest.to_json())
    remove_unlisted_files(run_dir, manifest)
    return manifest


def remove_unlisted_files(run_dir: Path, manifest: Manifest) -> None:
    """Delete state files and chunks the manifest does not name (left by a crash, or by
    a run that went on past the checkpoint it is resumed from)."""
    folder = checkpoint_dir(run_dir)
    keep = {manifest.state_file, *(c.file for c in manifest.chunks)}
    states = [p for p in folder.glob("state-*") if p.suffix in STATE_WRITERS]
    for path in [*states, *folder.glob(f"{ACTIONS_DIR}/*.npz")]:
        if path.relative_to(folder).as_posix() not in keep:
            path.unlink(missing_ok=True)


def load_manifest(run_dir: Path) -> Manifest:
    """Read ``checkpoint/manifest.json``."""
    path = checkpoint_dir(run_dir) / MANIFEST_FILE
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise CheckpointError(f"{run_dir} has no checkpoint ({CHECKPOINT_DIR}/{MANIFEST_FILE})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path} is not readable ({type(exc).__name__})") from None
    return Manifest.from_json(text, path)


def _read_checked(path: Path, sha256: str, what: str) -> bytes:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{path} is missing ({what} named by the manifest)") from None
    if sha256_bytes(data) != sha256:
        raise CheckpointError(f"{path} is corrupt or truncated (its sha256 differs from the manifest's)")
    return data


def read_state(run_dir: Path, suffix: str) -> tuple[bytes, Manifest]:
    """The bytes of the state file (sha256 checked) and the manifest; ``CheckpointError``
    if the state file is not of the trainer whose suffix is ``suffix``."""
    manifest = load_manifest(run_dir)
    path = checkpoint_dir(run_dir) / manifest.state_file
    if path.suffix != suffix:
        writer = STATE_WRITERS.get(path.suffix)
        if writer is None:
            raise CheckpointError(f"{path} is not a state file this code reads (its name ends in {path.suffix!r})")
        raise CheckpointError(
            f"{run_dir} holds a checkpoint of python -m {writer} ({path.name}); resume it with that command"
        )
    return _read_checked(path, manifest.state_sha256, "the state file"), manifest


def load_checkpoint(run_dir: Path, map_location: str | torch.device = "cpu") -> tuple[Checkpoint, Manifest]:
    """The state file and manifest of a run folder, hashes checked (chunks are checked as
    ``load_chunk`` reads them)."""
    import torch

    data, manifest = read_state(run_dir, TRFP_STATE_SUFFIX)
    path = checkpoint_dir(run_dir) / manifest.state_file
    try:
        raw = torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except Exception as exc:  # not a torch file
        raise CheckpointError(f"{path} is not readable ({type(exc).__name__}: {exc})") from None
    if not isinstance(raw, dict) or raw.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} does not hold a format-{CHECKPOINT_FORMAT} state record")
    names = {f.name for f in dataclasses.fields(Checkpoint)}
    missing = sorted(names - OPTIONAL_STATE_FIELDS - set(raw))
    if missing:
        raise CheckpointError(f"{path} lacks {', '.join(missing)}")
    return Checkpoint(**{k: raw[k] for k in names if k in raw}), manifest


def load_chunk(run_dir: Path, chunk: Chunk, act_dim: int) -> ChunkData:
    """One chunk's actions and episode ends, its hash and shapes checked."""
    path = checkpoint_dir(run_dir) / chunk.file
    data = _read_checked(path, chunk.sha256, "a chunk of recorded actions")
    try:
        with np.load(io.BytesIO(data)) as npz:
            content = ChunkData(npz["actions"], npz["terminated"], npz["truncated"])
    except Exception as exc:
        raise CheckpointError(f"{path} is not a chunk of recorded actions ({type(exc).__name__})") from None
    n = chunk.end - chunk.start
    if content.actions.shape != (n, act_dim) or content.terminated.shape != (n,) or content.truncated.shape != (n,):
        raise CheckpointError(f"{path} holds {content.actions.shape} actions, not ({n}, {act_dim})")
    return content


def compatibility_problems(manifest: Manifest, env_id: str, obs_dim: int, act_dim: int) -> list[str]:
    """Why this checkpoint cannot continue in this env with these packages (empty: it can)."""
    problems = []
    if manifest.env_id != env_id:
        problems.append(f"it was written by a {manifest.env_id} run, this run is {env_id}")
    if (manifest.obs_dim, manifest.act_dim) != (obs_dim, act_dim):
        problems.append(
            f"its observations/actions have {manifest.obs_dim}/{manifest.act_dim} dims, the env's {obs_dim}/{act_dim}"
        )
    here = package_versions()
    for name in ENV_PACKAGES:
        then, now = manifest.versions.get(name, "absent"), here[name]
        if then.split(".")[0] != now.split(".")[0]:
            problems.append(f"it was written with {name} {then}, this install has {now} (another major version)")
    return problems
