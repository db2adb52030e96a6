"""Hyperparameters of a TRFP run: one documented dataclass, defaults from the paper.

Every field is a command-line flag (``--hidden-sizes``, ``--flow-steps``, ...); the
appendix table's values are the defaults unless noted otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

CONFIG_FILE = "config.json"  # a run folder's config, written by training.train
MAX_SEED = 2**32 - 1  # numpy's and the envs' seed range; torch takes it too
MAX_WIDTH = 1 << 16  # widest hidden layer accepted (a typo of extra digits is refused, not allocated)


def read_json_file(path: Path):
    """The JSON value in ``path``; a file that cannot be read or is not JSON is a
    ``ValueError`` naming it."""
    try:
        return json.loads(path.read_text())
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror or exc}") from None
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
        raise ValueError(f"{path} is not valid JSON ({exc})") from None


def read_config_json(run_dir: Path) -> dict:
    """A run folder's ``config.json`` as a JSON object (any trainer's: TRFP or the SAC
    baseline), ``{}`` where there is none; unreadable, not JSON, or not an object is a
    ``ValueError`` naming the file."""
    path = run_dir / CONFIG_FILE
    if not path.exists():
        return {}
    data = read_json_file(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path} is not a JSON object of fields")
    return data


def _opt(default, help: str, **kw):  # noqa: A002 - mirrors argparse's name
    return field(default=default, metadata={"help": help, **kw})


def check_flags(checks: list[tuple[bool, str]], error: type[Exception] = ValueError) -> None:
    """Raise ``error`` with the message of the first ``(ok, message)`` check that failed."""
    for ok, message in checks:
        if not ok:
            raise error(message)


@dataclass
class TrainConfig:
    """Everything that defines a run. Saved as ``config.json`` in the run folder."""

    env: str = _opt("Hopper-v5", "Gymnasium env id with a Box action space")
    steps: int = _opt(1_000_000, "total env steps")
    seed: int = _opt(0, "seed of torch, numpy, the env and the action space")
    hidden_sizes: tuple[int, ...] = _opt((256, 256, 256), "hidden layer widths of the actor (appendix: 3x256 Mish)")
    critic_hidden_sizes: tuple[int, ...] | None = _opt(
        None, "hidden layer widths of each critic (appendix: 3x256 Mish; default: as --hidden-sizes)"
    )
    batch_size: int = _opt(256, "minibatch size (appendix: 256)")
    buffer_size: int = _opt(1_000_000, "replay buffer capacity (appendix: 1e6)")
    gamma: float = _opt(0.99, "discount factor (appendix: 0.99)")
    actor_lr: float = _opt(3e-4, "actor learning rate (appendix: 3e-4)")
    critic_lr: float = _opt(3e-4, "critic learning rate (appendix: 3e-4)")
    alpha_lr: float = _opt(3e-4, "temperature learning rate (appendix: 3e-4)")
    tau: float = _opt(0.005, "Polyak rate of the target critics (SAC's 0.005; not in the table)")
    flow_steps: int = _opt(4, "K, flow steps of the hybrid sampler (appendix: 4)")
    tail_steps: int = _opt(
        1, "L, stochastic tail steps, the last L of K (appendix: 1); 0 = tail off (needs --surrogate-u0)"
    )
    solver: str = _opt("heun", "ODE solver of the deterministic prefix", choices=("heun", "euler"))
    prefix_network: str = _opt(
        "shared",
        "'shared': one network is v_ode and v_sde; 'separate': v_ode is its own network trained by "
        "straightening alone, v_sde by the RL loss alone (Sec. 4.3's decoupling)",
        choices=("shared", "separate"),
    )
    fm_weight: float = _opt(0.1, "lambda_fm, weight of the flow straightening loss (appendix: 0.1)")
    straightening: bool = _opt(True, "flow straightening regularization (ablation: --no-straightening)")
    target_entropy: float | None = _opt(None, "alpha's entropy target (default -dim(A))")
    surrogate_u0: bool = _opt(
        False,
        "count log N(u0) in the surrogate log-likelihood, as the paper does (Eq. surrogate_logp); off by "
        "default: the critic target, actor and alpha losses use the tail term alone, a lower bound of the "
        "entropy (docs/results/entropy-decision.md); --tail-steps 0 needs it on",
    )
    init_alpha: float = _opt(1.0, "initial temperature alpha (SAC's 1.0; not in the table)")
    learning_starts: int = _opt(5000, "uniform random actions before learning starts")
    updates_per_step: int = _opt(1, "gradient updates per env step")
    eval_every: int = _opt(5000, "env steps between evaluations")
    eval_episodes: int = _opt(10, "episodes per evaluation protocol")
    eval_candidates: int = _opt(4, "N, candidates of Q-guided selection at evaluation; 1 = off")
    checkpoint_every: int = _opt(10000, "env steps between checkpoints (also at each exit)")
    device: str = _opt("auto", "torch device", choices=("auto", "cpu", "cuda"))
    precision: str = _opt(
        "auto",
        "update compute: fp32, or bf16 (forward and backward in bf16 on copies of fp32 master weights with "
        "fp32 Adam state; targets, log-densities, losses and alpha in fp32); auto: bf16 on a CPU that "
        "multiplies bf16 in hardware (AMX or AVX512-BF16), else fp32 (CUDA included: not measured there), "
        "and on --resume the run's own precision (the run's config.json records the choice)",
        choices=("auto", "fp32", "bf16"),
    )
    threads: int = _opt(0, "torch intra-op threads (0 = torch's default)")

    def validate(self) -> None:
        """Raise ``ValueError`` naming the flag to change when a value is out of range."""
        positive = lambda value: math.isfinite(value) and value > 0  # noqa: E731 - NaN fails every comparison
        widths = lambda sizes: len(sizes) >= 1 and all(1 <= w <= MAX_WIDTH for w in sizes)  # noqa: E731
        checks = [
            (0 <= self.seed <= MAX_SEED, f"--seed must be an integer from 0 to {MAX_SEED}"),
            (
                re.fullmatch(r"auto|cpu|mps|cuda(:\d+)?", self.device) is not None,
                f"--device must be auto, cpu, cuda, cuda:N or mps, got {self.device[:64]!r}",
            ),
            (self.steps >= 1, "--steps must be at least 1"),
            (self.flow_steps >= 1, "--flow-steps (K) must be at least 1"),
            (self.tail_steps >= 0, "--tail-steps (L) must be 0 or more"),
            (
                self.tail_steps <= self.flow_steps,
                f"--tail-steps (L={self.tail_steps}) must not exceed --flow-steps (K={self.flow_steps})",
            ),
            (
                self.prefix_network == "shared" or self.tail_steps >= 1,
                "--prefix-network separate needs a stochastic tail (--tail-steps 1 or more): with L = 0 the "
                "RL loss would train no network",
            ),
            (
                self.prefix_network == "shared" or (self.straightening and self.fm_weight > 0),
                "--prefix-network separate needs flow straightening (--straightening and --fm-weight above 0): "
                "L_fm is the only loss that trains v_ode, which runs every prefix step and one-step sampling",
            ),
            (
                self.tail_steps >= 1 or self.surrogate_u0,
                "--tail-steps 0 needs --surrogate-u0 (the paper's accounting, which counts log N(u0)): without "
                "a stochastic tail the tail-only log-likelihood is the squash's log-det alone, which bounds no "
                "entropy, and alpha would penalise the action's magnitude instead",
            ),
            (widths(self.hidden_sizes), f"--hidden-sizes must be positive widths, at most {MAX_WIDTH}"),
            (
                self.critic_hidden_sizes is None or widths(self.critic_hidden_sizes),
                f"--critic-hidden-sizes must be positive widths, at most {MAX_WIDTH}",
            ),
            (self.batch_size >= 1, "--batch-size must be at least 1"),
            (self.buffer_size >= 1, "--buffer-size must be at least 1"),
            (0.0 <= self.gamma <= 1.0, "--gamma must lie in [0, 1]"),
            (0.0 < self.tau <= 1.0, "--tau must lie in (0, 1]"),
            (
                all(positive(lr) for lr in (self.actor_lr, self.critic_lr, self.alpha_lr)),
                "learning rates (--actor-lr, --critic-lr, --alpha-lr) must be positive finite numbers",
            ),
            (math.isfinite(self.fm_weight) and self.fm_weight >= 0, "--fm-weight must be a finite number, 0 or more"),
            (positive(self.init_alpha), "--init-alpha must be a positive finite number"),
            (
                self.target_entropy is None or math.isfinite(self.target_entropy),
                "--target-entropy must be a finite number",
            ),
            (self.learning_starts >= 0, "--learning-starts must be 0 or more"),
            (self.updates_per_step >= 1, "--updates-per-step must be at least 1"),
            (self.eval_every >= 1, "--eval-every must be at least 1"),
            (self.eval_episodes >= 1, "--eval-episodes must be at least 1"),
            (self.eval_candidates >= 1, "--eval-candidates must be at least 1"),
            (self.checkpoint_every >= 1, "--checkpoint-every must be at least 1"),
            (self.threads >= 0, "--threads must be 0 or more"),
        ]
        check_flags(checks)

    def to_dict(self) -> dict:
        """JSON-ready dict (tuples become lists)."""
        out = dataclasses.asdict(self)
        out["hidden_sizes"] = list(self.hidden_sizes)
        out["critic_hidden_sizes"] = None if self.critic_hidden_sizes is None else list(self.critic_hidden_sizes)
        return out

    @property
    def critic_sizes(self) -> tuple[int, ...]:
        """The critics' hidden widths (the actor's unless set)."""
        return tuple(self.critic_hidden_sizes or self.hidden_sizes)

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        """Inverse of ``to_dict``; unknown keys, and values of the wrong JSON type (a
        string for a number, a number for a list), are a ``ValueError`` naming the key.
        A missing key takes its default, except ``surrogate_u0``: a config written before
        that field existed counted log N(u0), so it reads as ``True``."""
        if not isinstance(data, dict):
            raise ValueError(f"a config is a mapping of fields, got {type(data).__name__}")
        hints = typing.get_type_hints(cls)
        unknown = set(data) - set(hints)
        if unknown:
            raise ValueError(f"unknown config keys: {sorted(unknown)}")
        data = dict(data)
        # A config without surrogate_u0 predates the field (before --no-surrogate-u0 existed),
        # when log N(u0) was always counted: the paper's accounting, not today's default.
        data.setdefault("surrogate_u0", True)
        for key, value in data.items():
            if not _json_type_fits(value, hints[key]):
                raise ValueError(f"config key {key!r} must be {_type_name(hints[key])}, got {value!r:.60}")
        for key in ("hidden_sizes", "critic_hidden_sizes"):
            if data.get(key) is not None:
                data[key] = tuple(data[key])
        return cls(**data)


def _json_type_fits(value, hint) -> bool:
    """Whether a JSON/TOML value can be a field of type ``hint`` (int, float, str, bool,
    ``tuple[int, ...]``, or one of those ``| None``); a bool is not a number here."""
    options = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    for option in options:
        if option is type(None) and value is None:
            return True
        if option is bool and isinstance(value, bool):
            return True
        if isinstance(value, bool):
            continue
        if option is int and isinstance(value, int) or option is float and isinstance(value, int | float):
            return True
        if option is str and isinstance(value, str):
            return True
        if typing.get_origin(option) is tuple and isinstance(value, list | tuple):
            return all(isinstance(v, int) and not isinstance(v, bool) for v in value)
    return False


def _type_name(hint) -> str:
    """How an error names a field's type."""
    names = {int: "an integer", float: "a number", str: "a string", bool: "true or false", type(None): "null"}
    options = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    return " or ".join(names.get(o, "a list of integers") for o in options)


# The TrainConfig fields the SAC baseline (training.baselines) takes as flags, each
# ``--field-name``; every other field keeps its default there. A sweep's SAC trial passes
# these (threads pinned to 1 like every trial).
SAC_FLAGS = (
    "env",
    "steps",
    "seed",
    "hidden_sizes",
    "batch_size",
    "learning_starts",
    "buffer_size",
    "eval_every",
    "eval_episodes",
    "device",
    "threads",
)

# Fields that may change when a run is resumed; any other difference is refused. The one
# rule for both trainers: training.train and the SAC baseline (training.baselines).
RESUMABLE_FIELDS = frozenset({"steps", "device", "threads", "precision"})


def fixed_field_changes(saved: dict, asked: dict) -> list[str]:
    """The ``TrainConfig`` fields, in ``saved``'s order, that both configs (``config.json``
    dicts, other keys ignored) hold with different values although a resume may not change
    them (not in ``RESUMABLE_FIELDS``)."""
    fixed = {f.name for f in dataclasses.fields(TrainConfig)} - RESUMABLE_FIELDS
    return [k for k in saved if k in fixed and k in asked and saved[k] != asked[k]]


def config_differences(saved: TrainConfig, asked: TrainConfig) -> list[str]:
    """Names and values of fields that differ and may not differ on resume."""
    a, b = saved.to_dict(), asked.to_dict()
    return [f"--{k.replace('_', '-')} (run has {a[k]!r}, asked {b[k]!r})" for k in fixed_field_changes(a, b)]


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """Add one flag per ``TrainConfig`` field, with its help and default."""
    hints = typing.get_type_hints(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        hint, help_text = hints[f.name], f.metadata["help"]
        shown = "" if f.default is None else f" (default: {f.default})"
        kwargs: dict = {"default": f.default, "help": help_text + shown}
        if "choices" in f.metadata:
            kwargs["choices"] = f.metadata["choices"]
        if hint is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
            kwargs["help"] = help_text
        elif hint in (tuple[int, ...], tuple[int, ...] | None):
            kwargs.update(type=int, nargs="+")
        elif hint == float | None:
            kwargs["type"] = float
        else:
            kwargs["type"] = hint
        parser.add_argument(flag, **kwargs)


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """Build a ``TrainConfig`` from parsed flags."""
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)}
    for key in ("hidden_sizes", "critic_hidden_sizes"):
        if values[key] is not None:
            values[key] = tuple(values[key])
    return TrainConfig(**values)
