"""The layers: service, training and clients are three consumers of one contract.

Each package's imports, read from its source: a new import across the layers fails here.
"""

from __future__ import annotations

import ast
import subprocess
import sys

import pytest

from tests.conftest import REPO

# package -> top-level modules it must never import
FORBIDDEN = {
    "model_format": {"torch", "fastapi", "training", "service", "clients", "envs", "gymnasium"},
    "protocol": {"torch", "fastapi", "onnxruntime", "training", "service", "clients", "envs", "model_format", "grpc"},
    "envs": {"torch", "onnxruntime", "training", "service", "clients", "model_format"},
    "service": {"torch", "gymnasium", "training", "clients", "envs", "tools"},
    "training": {"service", "clients", "tools"},
    # A run's machinery reads and writes run folders without the algorithm (torch only inside
    # the functions that read or write a checkpoint's state file).
    "training/run": {"torch", "service", "clients", "tools", "training.algo"},
    "clients": {"torch", "onnxruntime", "training", "service", "tools"},
}
LAZY = {"training/run"}  # checked for imports at import time: a function may import torch


def _imports(nodes, module_level: bool):
    """Import statements among ``nodes``: all of them, or those that run at import time
    (not inside functions, nor under ``if TYPE_CHECKING``)."""
    for node in nodes:
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        elif not module_level:
            yield from _imports(ast.iter_child_nodes(node), module_level)
        elif isinstance(node, ast.If) and not (isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"):
            yield from _imports([*node.body, *node.orelse], module_level)
        elif isinstance(node, ast.Try):
            yield from _imports([*node.body, *node.orelse, *node.finalbody], module_level)


def imported_modules(package: str) -> dict[str, set[str]]:
    """Modules imported by each file of ``package``, by their first one and two name parts
    (``training``, ``training.algo``). A package of the lazy rule (``LAZY``) is read for
    what runs at import time only."""
    found = {}
    for path in sorted((REPO / package).rglob("*.py")):
        modules = []
        for node in _imports(ast.parse(path.read_text()).body, module_level=package in LAZY):
            if isinstance(node, ast.Import):
                modules += [alias.name for alias in node.names]
            elif node.level == 0 and node.module:
                modules.append(node.module)
        parts = [m.split(".") for m in modules]
        found[str(path.relative_to(REPO))] = {p[0] for p in parts} | {".".join(p[:2]) for p in parts}
    return found


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_no_import_crosses_the_layers(package):
    crossings = {
        path: sorted(names & FORBIDDEN[package])
        for path, names in imported_modules(package).items()
        if names & FORBIDDEN[package]
    }
    assert not crossings, crossings


def test_evaluation_plotting_sweeps_and_run_folders_import_no_torch():
    script = (
        "import sys; sys.modules['torch'] = None\n"
        "import training.plot, training.evaluate, training.sweep\n"
        "import training.run.config, training.run.checkpoint, training.run.replay, training.run.metrics\n"
        "import training.run.files, training.run.eval_protocols\n"
        "print('ok')"
    )
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip() == "ok", proc.stderr


def test_usage_errors_and_the_commands_that_only_raise_them_import_no_gymnasium():
    # export and sweep raise envs.UsageError; the envs package makes gymnasium a first-use import.
    script = (
        "import sys; sys.modules['gymnasium'] = None\n"
        "import training.export, training.sweep\n"
        "from envs import UsageError, summarize\n"
        "from envs.errors import UsageError as same\n"
        "assert UsageError is same and issubclass(UsageError, Exception)\n"
        "print('ok')"
    )
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip() == "ok", proc.stderr
