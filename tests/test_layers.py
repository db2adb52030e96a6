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
    "clients": {"torch", "onnxruntime", "training", "service", "tools"},
}


def test_the_protocol_descriptor_set_is_compiled_from_the_proto(tmp_path):
    protoc = pytest.importorskip("grpc_tools.protoc")
    from protocol import DESCRIPTOR_SET, PROTO

    out = tmp_path / "set.binpb"
    rel = PROTO.relative_to(REPO)
    assert protoc.main(["protoc", f"-I{REPO}", f"--descriptor_set_out={out}", str(rel)]) == 0
    assert out.read_bytes() == DESCRIPTOR_SET.read_bytes(), "protocol/ is stale: run make proto"


def imported_modules(package: str) -> dict[str, set[str]]:
    """Top-level module names imported by each file of ``package``."""
    found = {}
    for path in sorted((REPO / package).rglob("*.py")):
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
        found[str(path.relative_to(REPO))] = names
    return found


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_no_import_crosses_the_layers(package):
    crossings = {
        path: sorted(names & FORBIDDEN[package])
        for path, names in imported_modules(package).items()
        if names & FORBIDDEN[package]
    }
    assert not crossings, crossings


def test_a_bad_setting_is_one_line_and_startup_stops():
    proc = subprocess.run(
        [sys.executable, "-m", "uvicorn", "service.app:app", "--port", "0"],
        cwd=REPO,
        env={"PATH": "/usr/bin:/bin", "TRFP_ORT_THREADS": "0"},
        capture_output=True,
        text=True,
        timeout=60,
    )
    output = proc.stdout + proc.stderr
    assert proc.returncode != 0 and "TRFP_ORT_THREADS" in output and "Traceback" not in output, output


def test_evaluation_and_plotting_import_no_torch():
    script = (
        "import sys; sys.modules['torch'] = None\n"
        "import training.plot, training.evaluate, training.metrics, training.protocols\n"
        "print('ok')"
    )
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip() == "ok", proc.stderr
