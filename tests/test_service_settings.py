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
