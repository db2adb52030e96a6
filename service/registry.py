"""The models being served: every model folder under the model dir, loaded and checked once."""

from __future__ import annotations

import logging
import math
import threading
from pathlib import Path

import numpy as np

from model_format import CARD_FILE, ModelFolderError, card_fingerprint
from model_format.runtime import OnnxPolicy

log = logging.getLogger("trfp.service")


def check_policy(policy: OnnxPolicy, max_steps: int) -> None:
    """Refuse at load what would fail per request: infinite bounds, a default above the
    service's limits, a graph that disagrees with its card, non-finite outputs."""
    card = policy.card
    if not all(math.isfinite(v) for v in (*card.action.low, *card.action.high)):
        raise ModelFolderError("action bounds must be finite")
    if card.sampler.steps > max_steps:
        raise ModelFolderError(f"its default steps K={card.sampler.steps} exceed TRFP_MAX_STEPS={max_steps}")
    obs = np.zeros((2, card.obs_dim), np.float32)
    for deterministic in (True, False):  # policy.onnx, and actor.onnx + critic.onnx step by step
        try:
            result = policy.act(obs, card.sampler.steps, card.sampler.default_candidates, deterministic, seed=0)
        except Exception as exc:  # ONNX Runtime: shapes of the graph and the card disagree
            raise ModelFolderError(f"a test inference with the card's shapes fails ({type(exc).__name__})") from None
        if result.actions.shape != (2, card.act_dim) or result.q_values.shape != (2,):
            raise ModelFolderError(f"a test inference gives actions of shape {result.actions.shape}, not (2, act_dim)")
        if not (np.isfinite(result.actions).all() and np.isfinite(result.q_values).all()):
            raise ModelFolderError("a test inference gives non-finite actions")


class ModelRegistry:
    """Loaded policies by name, and the folders refused with the reason why.

    Reloads run one at a time. A model that was serving keeps serving until a valid
    replacement loads or its folder is really gone: a folder caught without its card
    (mid-copy) or a model dir that vanished for a moment drops nothing.
    """

    def __init__(
        self,
        model_dir: Path,
        threads: int,
        preferred_default: str,
        wide_threads: int | None = None,
        max_steps: int = 32,
    ):
        self.model_dir, self.threads, self.wide_threads = Path(model_dir), threads, wide_threads
        self.preferred_default, self.max_steps = preferred_default, max_steps
        self.models: dict[str, OnnxPolicy] = {}
        self.refused: dict[str, str] = {}
        self._reload = threading.Lock()

    @property
    def default(self) -> str | None:
        """The configured default model if loaded, else the first by name."""
        if self.preferred_default in self.models:
            return self.preferred_default
        return min(self.models) if self.models else None

    def _folders(self) -> list[Path] | None:
        if not self.model_dir.is_dir():
            return None
        return sorted(p for p in self.model_dir.iterdir() if p.is_dir() and not p.name.startswith("."))

    def _refusal(self, folder: Path) -> str | None:
        """Why a folder may not be served at all, before reading it."""
        if not folder.name.isascii() or not folder.name.isprintable():
            return "the folder name must be printable ASCII (it is the model's name in URLs and headers)"
        root = self.model_dir.resolve()
        for path in (folder, *folder.iterdir()):
            if not path.resolve().is_relative_to(root):
                return f"{path.name} is a symlink out of the model dir"
        return None

    def load_all(self) -> None:
        """(Re)load every folder holding a model card, keeping what has not changed.

        A folder that fails to load is recorded in ``refused`` with the reason (naming no
        server path); if an earlier version of it was loaded, that version keeps serving.
        The new state replaces the old in one assignment.
        """
        with self._reload:
            self._load_all()

    def _load_all(self) -> None:
        folders = self._folders()
        if folders is None:
            log.error(
                "model dir %s does not exist; the %d loaded model(s) keep serving", self.model_dir, len(self.models)
            )
            return
        models: dict[str, OnnxPolicy] = {}
        refused: dict[str, str] = {}
        for folder in folders:
            name, old = folder.name, self.models.get(folder.name)
            if not (folder / CARD_FILE).exists():
                if old is not None:  # caught mid-copy: the loaded version keeps serving
                    models[name] = old
                continue
            try:
                reason = self._refusal(folder)
            except (OSError, RuntimeError) as exc:  # a symlink loop, a folder gone or unreadable
                reason = f"cannot inspect the folder ({type(exc).__name__})"
            if reason is None:
                try:
                    fingerprint = card_fingerprint(folder)
                    if old is not None and old.fingerprint == fingerprint:
                        models[name] = old  # unchanged: no reload
                        continue
                    policy = OnnxPolicy(folder, self.threads, self.wide_threads)
                    check_policy(policy, self.max_steps)
                    models[name] = policy
                except ModelFolderError as exc:
                    reason = str(exc).replace(f"{folder}: ", "")  # no server path in what clients see
                except Exception as exc:  # ONNX Runtime refusing a corrupt graph, say
                    reason = f"cannot load ({type(exc).__name__})"
            if reason is not None:
                refused[name] = reason
                log.error("refused model folder %s: %s", name, reason)
                if old is not None:
                    models[name] = old
                    log.warning("model %s keeps serving its previous version", name)
        self.models, self.refused = models, refused
        if self.models and self.preferred_default not in self.models:
            log.warning("default model %r is not loaded; using %r", self.preferred_default, self.default)
        log.info("serving %d model(s) from %s: %s", len(models), self.model_dir, ", ".join(sorted(models)) or "none")
