"""Atomic file writes (torch-free): a reader, or a crash mid-write, never sees half a file."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO


@contextlib.contextmanager
def atomic_open(path: Path) -> Iterator[BinaryIO]:
    """A binary file to write ``path``'s new content into: a temporary file in the same
    folder, flushed to disk and renamed over ``path`` when the block ends, removed if it
    raises. For writers that stream (an SB3 model, a replay buffer) rather than hand over
    bytes."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, then rename over ``path``."""
    with atomic_open(path) as handle:
        handle.write(data)


def atomic_write_text(path: Path, text: str) -> None:
    """``atomic_write_bytes`` of UTF-8 text."""
    atomic_write_bytes(path, text.encode())


def check_run_folder(out: Path) -> None:
    """Raise ``UsageError`` in one line if ``out`` cannot be a run folder: a file, or a
    model folder given as the run."""
    from envs import UsageError
    from model_format import CARD_FILE

    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file, not a run folder")
    if (out / CARD_FILE).is_file():
        raise UsageError(f"--out {out} is a model folder (it holds {CARD_FILE}), not a run folder")


def make_run_folder(out: Path) -> None:
    """Create the run folder ``out`` (parents too) after ``check_run_folder``, or raise
    ``UsageError`` in one line where no folder can be made."""
    from envs import UsageError

    check_run_folder(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create the run folder {out}: {exc.strerror or exc}") from None
