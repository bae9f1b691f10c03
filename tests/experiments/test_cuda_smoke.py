"""benchmarks/cuda_smoke.py: the cells it picks, and its CPU side on vehicle routing."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "cuda_smoke.py"


def _script():
    spec = importlib.util.spec_from_file_location("cuda_smoke", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_dry_run_picks_an_ohio_learner_cell_of_every_domain(capsys):
    mod = _script()
    assert mod.main(["--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    from ohio_opt.experiments import domains

    assert [line.split(":")[0] for line in lines] == domains()
    assert all("(OHIO " in line and "seed 0" in line for line in lines)
    assert any("(OHIO BC, seed 0)" in line for line in lines if line.startswith("reacher"))


def test_the_cpu_side_runs_and_says_when_cuda_is_missing(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPT), "--domains", "vehicle_routing"],
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1",
                               "OHIO_CACHE": str(tmp_path)})
    assert proc.returncode == 0, proc.stderr[-2000:]
    (row,) = [line for line in proc.stdout.splitlines() if line.startswith("| vehicle_routing")]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "nyc_brooklyn INF / OHIO BC (OHIO BC)"
    score, _, wall = cells[2].split()[:3]
    assert float(score) > 0 and float(wall) > 0
    import torch

    if torch.cuda.is_available():
        assert cells[5] in ("yes", "no (trains on the CPU)")
    else:
        assert "cuda not available: the CPU side only" in proc.stdout
        assert cells[3:] == ["-", "-", "-"]
