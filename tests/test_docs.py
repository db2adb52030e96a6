"""The commands the README and the docs show exist, and the parts of them that can run offline do.

Every ``python -m MODULE``, ``trfp-*`` console command and ``python clients/eval.py`` in a
```bash block answers ``--help`` with exit code 0 (console commands through their
``[project.scripts]`` entry point, so they need not be installed); every ``make TARGET``
dry-runs; every script and sweep file named exists; every ``curl`` to the service gets
the status the page shows; and the model-format page's Python reproduces ``policy.onnx``.
"""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import tomllib
from pathlib import Path

import numpy as np

from tests.conftest import PYTHON, REPO

PAGES = [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]
FENCE = re.compile(r"^(\s*)```(\w*)\s*$")
START = r"(?:^|(?<=[\s;&|(]))"  # a command starts a line or follows a separator
MODULE = re.compile(START + r"(?:\S*/)?python3?\s+-m\s+([A-Za-z_][\w.]*)")
SCRIPT = re.compile(START + r"(?:\S*/)?python3?\s+((?:clients|tools|training)/[\w/]+\.py)")
CONSOLE = re.compile(START + r"(trfp-[a-z-]+)(?=\s|$)")
MAKE = re.compile(START + r"make\s+([a-z][\w-]*)")
FILE = re.compile(r"(?<![\w/.-])((?:clients|docker|sweeps|tools)/[\w/.-]+\.(?:sh|mjs|py|toml|queue))")
HTTP_STATUS = re.compile(r"^#\s*(\d{3})\b")


def code_blocks(path: Path, language: str) -> list[list[str]]:
    """The lines of each fenced block of ``language`` in a markdown page (indented fences too)."""
    blocks, current, indent, lang = [], None, "", ""
    for line in path.read_text().splitlines():
        fence = FENCE.match(line)
        if current is None:
            if fence:
                current, indent, lang = [], fence.group(1), fence.group(2)
        elif fence and not fence.group(2):
            if lang == language:
                blocks.append(current)
            current = None
        else:
            current.append(line.removeprefix(indent))
    return blocks


def shell_lines(block: list[str]) -> list[tuple[str, str]]:
    """(command, the comment line after it) for each logical line of a bash block:
    continuations joined, trailing comments dropped."""
    lines, pending = [], ""
    for raw in block:
        if pending == "" and raw.lstrip().startswith("#"):
            if lines:
                lines[-1] = (lines[-1][0], lines[-1][1] or raw.strip())
            continue
        pending += raw.rstrip()
        if pending.endswith("\\"):
            pending = pending[:-1] + " "
            continue
        if pending.endswith("|"):  # a pipe continued on the next line
            pending += " "
            continue
        lines.append((pending.split("  #")[0].split(" # ")[0].strip(), ""))
        pending = ""
    return [(cmd, note) for cmd, note in lines if cmd]


def documented_commands() -> list[tuple[str, str]]:
    """(page, command line) of every bash block of every page."""
    return [
        (str(page.relative_to(REPO)), line)
        for page in PAGES
        for block in code_blocks(page, "bash")
        for line, _ in shell_lines(block)
    ]


COMMANDS = documented_commands()
MODULES = sorted({m for _, line in COMMANDS for m in MODULE.findall(line)})
SCRIPTS = sorted({s for _, line in COMMANDS for s in SCRIPT.findall(line)})
CONSOLES = sorted({c for _, line in COMMANDS for c in CONSOLE.findall(line)})
TARGETS = sorted({t for _, line in COMMANDS for t in MAKE.findall(line)})


ENTRY_POINTS: dict[str, str] = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


# Runs each ``--help`` as the command would (``-m``: the module as ``__main__``; a script by
# its path; a console command through its entry point), all in one interpreter so that
# torch is imported once; prints one JSON line per command: exit code and output.
HELP_DRIVER = """
import contextlib, importlib, io, json, runpy, sys
for kind, name, target in json.loads(sys.argv[1]):
    out, err, code = io.StringIO(), io.StringIO(), 0
    sys.argv = [name, "--help"]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            if kind == "module":
                runpy.run_module(name, run_name="__main__", alter_sys=True)
            elif kind == "script":
                runpy.run_path(name, run_name="__main__")
            else:
                module, func = target.split(":")
                sys.exit(getattr(importlib.import_module(module), func)())
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException as exc:
        code, err = 1, io.StringIO(f"{type(exc).__name__}: {exc}")
    print(json.dumps({"kind": kind, "name": name, "code": code, "out": out.getvalue(), "err": err.getvalue()[-1500:]}))
"""


def test_the_pages_show_the_commands_this_test_checks():
    # A parser that found nothing would pass everything below.
    assert {"training.train", "training.export", "training.evaluate", "training.sweep", "tools.serve_bench"} <= set(
        MODULES
    ), MODULES
    assert "clients/eval.py" in SCRIPTS and {"trfp-serve", "trfp-train"} <= set(CONSOLES)
    assert {"serve", "test", "docs"} <= set(TARGETS)


def test_every_documented_command_and_console_script_answers_help():
    unknown = [c for c in CONSOLES if c not in ENTRY_POINTS]
    assert not unknown, f"documented but not in [project.scripts]: {unknown}"
    jobs = [("module", m, None) for m in MODULES] + [("script", s, None) for s in SCRIPTS]
    jobs += [("console", name, target) for name, target in sorted(ENTRY_POINTS.items())]  # documented or not
    proc = subprocess.run(
        [PYTHON, "-c", HELP_DRIVER, json.dumps(jobs)], cwd=REPO, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert [(r["kind"], r["name"]) for r in results] == [(kind, name) for kind, name, _ in jobs]
    failed = [
        f"{r['kind']} {r['name']} --help: exit {r['code']}\n{r['err']}"
        for r in results
        if r["code"] != 0 or "usage" not in r["out"].lower()
    ]
    assert not failed, "\n".join(failed)


def test_every_script_and_sweep_file_named_exists():
    named = {(page, path) for page, line in COMMANDS for path in FILE.findall(line)}
    assert any(path == "sweeps/entropy.toml" for _, path in named), named
    missing = sorted(f"{page}: {path}" for page, path in named if not (REPO / path).exists())
    assert not missing, missing


def test_the_quickstart_is_the_two_make_commands_and_they_dry_run():
    first = shell_lines(code_blocks(REPO / "README.md", "bash")[0])
    assert [cmd for cmd, _ in first] == ["make serve", "make test"]
    dry = {t: subprocess.run(["make", "-n", t], cwd=REPO, capture_output=True, text=True, timeout=60) for t in TARGETS}
    for target, proc in dry.items():
        assert proc.returncode == 0, f"make -n {target}: {proc.stderr}"
    assert "uvicorn service.app:app" in dry["serve"].stdout
    assert "mkdocs build --strict" in dry["test"].stdout and "pytest" in dry["test"].stdout
    assert "mkdocs serve" in dry["docs"].stdout


def documented_requests() -> list[tuple[str, str, str, dict | None, int]]:
    """(page, method, path, JSON body, expected status) of every curl to the local service;
    the expected status is the one a ``# NNN`` comment after it shows, else 200."""
    found = []
    for page in PAGES:
        for block in code_blocks(page, "bash"):
            for line, note in shell_lines(block):
                if not line.startswith("curl ") or "--data-binary" in line:
                    continue
                words = shlex.split(line)
                url = next((w for w in words if re.match(r"^(http://)?(localhost|127\.0\.0\.1):8000/", w)), None)
                if url is None:
                    continue
                data = next((words[i + 1] for i, w in enumerate(words[:-1]) if w in ("-d", "--data")), None)
                status = HTTP_STATUS.match(note)
                path = "/" + url.split(":8000/", 1)[1]
                body = None if data is None else json.loads(data)
                method = "GET" if body is None else "POST"
                found.append((str(page.relative_to(REPO)), method, path, body, int(status.group(1)) if status else 200))
    return found


def test_every_curl_to_the_service_gets_the_status_shown():
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import SHIPPED_MODELS, Settings
    from tests.conftest import default_float_mode

    requests = documented_requests()
    assert len(requests) >= 4, requests
    checked = 0
    try:
        with TestClient(create_app(Settings(model_dir=SHIPPED_MODELS, access_log=False))) as client:
            loaded = {card["name"] for card in client.get("/models").json()["models"]}
            for page, method, path, body, status in requests:
                model = (body or {}).get("model") or (path.split("/")[3] if path.startswith("/v2/models/") else None)
                if model is not None and model not in loaded:
                    continue  # a model of the page's own example (a custom env), not shipped
                reply = client.request(method, path, json=body)
                where = f"{page}: {method} {path} {body}"
                assert reply.status_code == status, f"{where} -> {reply.status_code} {reply.text}"
                checked += 1
    finally:
        default_float_mode()
    assert checked >= 4


def test_the_model_format_pages_python_reproduces_policy_onnx(monkeypatch):
    from model_format.runtime import OnnxPolicy

    monkeypatch.chdir(REPO)
    snippet, driver = code_blocks(REPO / "docs" / "model-format.md", "python")
    scope: dict = {}
    exec("\n".join(snippet), scope)  # noqa: S102 - the page's own example
    assert scope["action"].shape == (1, 6) and np.all(np.abs(scope["action"]) <= 1)
    exec("\n".join(driver), scope)  # noqa: S102

    class Drawn:
        """Hands the driver the noise given, as ``rng.standard_normal`` would draw it."""

        def __init__(self, noise):
            self.noise = noise

        def standard_normal(self, shape, dtype):
            return self.noise.reshape(shape).astype(dtype)

    policy = OnnxPolicy(REPO / "models" / "Walker2d-v5")
    obs = np.random.default_rng(1).standard_normal((3, 17)).astype(np.float32)
    noise = np.random.default_rng(2).standard_normal((3, 4, 6)).astype(np.float32)
    for steps in (1, 2, 3, 4, 8):
        expected = policy.act_with_noise(obs, noise, np.zeros((0, 3, 4, 6), np.float32), steps, True).actions
        got = scope["act"](obs, n_steps=steps, candidates=4, rng=Drawn(noise))
        np.testing.assert_allclose(got, expected, atol=1e-5)
