"""The service's settings: every one an environment variable, a bad value one line at startup."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import REPO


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


def test_every_setting_is_documented_with_its_default():
    # docs/deployment.md's table is what operators read: a setting missing there, or with
    # another default than the code's, is a setting nobody can use right.
    import re

    from service.settings import Settings

    rows = {}
    for line in (REPO / "docs" / "deployment.md").read_text().splitlines():
        match = re.match(r"^\| `(TRFP_[A-Z_]+)` \| ([^|]+) \|", line)
        if match:
            rows.setdefault(match[1], match[2].strip())
    for name, field in Settings.model_fields.items():
        variable = f"TRFP_{name.upper()}"
        assert variable in rows, f"{variable} is not in docs/deployment.md"
        default, shown = field.default, rows[variable]
        if isinstance(default, bool):
            assert shown == f"`{str(default).lower()}`", (variable, shown)
        elif isinstance(default, int | float):
            assert shown == f"`{default:g}`", (variable, shown)
        elif default is None:
            assert not shown.startswith("`"), (variable, shown)  # "unset", or what it means
