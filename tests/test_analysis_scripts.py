"""The analysis scripts of examples/analysis/: results/ holds data only, and each script runs
from its own place whatever the working directory (its outputs go to results/<domain>/)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted((ROOT / "examples" / "analysis").glob("*/*.py"))


def test_results_holds_no_code():
    assert sorted(p.relative_to(ROOT) for p in (ROOT / "results").rglob("*.py")) == []


def test_every_domain_folder_names_a_results_folder():
    assert SCRIPTS, "no analysis scripts found"
    for script in SCRIPTS:
        assert (ROOT / "results" / script.parent.name).is_dir(), script


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_script_parses_its_arguments_from_another_directory(script, tmp_path):
    out = subprocess.run([sys.executable, str(script), "--help"], capture_output=True,
                         text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    first = script.read_text().split('"""')[1].splitlines()[0]
    assert out.stdout.startswith("usage: ")
    assert " ".join(first.split()) in " ".join(out.stdout.split())
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("script", [s for s in SCRIPTS if "RESULTS =" in s.read_text()],
                         ids=lambda p: f"{p.parent.name}/{p.name}")
def test_outputs_go_to_the_domains_results_folder(script):
    spec = importlib.util.spec_from_file_location(f"_analysis_{script.stem}", script)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.RESULTS == ROOT / "results" / script.parent.name
