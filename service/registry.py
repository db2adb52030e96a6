"""The models being served: every model folder under the model dir, loaded once."""

from __future__ import annotations

import logging
from pathlib import Path

from model_format import CARD_FILE, ModelFolderError, card_fingerprint
from model_format.runtime import OnnxPolicy

log = logging.getLogger("trfp.service")


class ModelRegistry:
    """Loaded policies by name, and the folders refused with the reason why."""

    def __init__(self, model_dir: Path, threads: int, preferred_default: str, wide_threads: int | None = None):
        self.model_dir, self.threads, self.wide_threads = Path(model_dir), threads, wide_threads
        self.preferred_default = preferred_default
        self.models: dict[str, OnnxPolicy] = {}
        self.refused: dict[str, str] = {}

    @property
    def default(self) -> str | None:
        """The configured default model if loaded, else the first by name."""
        if self.preferred_default in self.models:
            return self.preferred_default
        return min(self.models) if self.models else None

    def load_all(self) -> None:
        """(Re)load every folder holding a model card, keeping what has not changed.

        A folder that fails to load is recorded in ``refused`` with the reason; if an
        earlier version of it was loaded, that version keeps serving. Folders that are
        gone are dropped. The new state replaces the old in one assignment.
        """
        models: dict[str, OnnxPolicy] = {}
        refused: dict[str, str] = {}
        if not self.model_dir.is_dir():
            log.error("model dir %s does not exist; serving no models", self.model_dir)
            folders = []
        else:
            folders = sorted(p for p in self.model_dir.iterdir() if p.is_dir() and not p.name.startswith("."))
        for folder in folders:
            if not (folder / CARD_FILE).exists():
                continue
            old = self.models.get(folder.name)
            try:
                fingerprint = card_fingerprint(folder)
                if old is not None and old.fingerprint == fingerprint:
                    models[folder.name] = old  # unchanged: no reload
                    continue
                models[folder.name] = OnnxPolicy(folder, self.threads, self.wide_threads)
            except ModelFolderError as exc:
                refused[folder.name] = str(exc)
            except Exception as exc:  # ONNX Runtime refusing a corrupt graph, say
                refused[folder.name] = f"{folder}: cannot load ({type(exc).__name__}: {exc})"
            if folder.name in refused:
                log.error("refused model folder %s: %s", folder.name, refused[folder.name])
                if old is not None:
                    models[folder.name] = old
                    log.warning("model %s keeps serving its previous version", folder.name)
        self.models, self.refused = models, refused
        if self.models and self.preferred_default not in self.models:
            log.warning("default model %r is not loaded; using %r", self.preferred_default, self.default)
        log.info("serving %d model(s) from %s: %s", len(models), self.model_dir, ", ".join(sorted(models)) or "none")
