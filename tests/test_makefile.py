"""`make test`'s pytest run: the quick run (OHIO_QUICK=1, what CI sets) deselects the tests
marked slow, the full run keeps them (checked on the commands make would run)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _pytest_command(**env: str) -> str:
    base = {k: v for k, v in os.environ.items() if k != "OHIO_QUICK"}
    out = subprocess.run(["make", "-n", "unit"], cwd=ROOT, env={**base, **env},
                         capture_output=True, text=True, timeout=60, check=True).stdout
    lines = [line for line in out.splitlines() if " -m pytest" in line]
    assert len(lines) == 1, out
    return lines[0]


def test_the_quick_run_deselects_slow_tests_and_the_full_run_keeps_them():
    assert _pytest_command(OHIO_QUICK="1").endswith(' -m "not slow"')
    assert " -m " not in _pytest_command().replace(" -m pytest", "")
    assert " -m " not in _pytest_command(OHIO_QUICK="").replace(" -m pytest", "")
