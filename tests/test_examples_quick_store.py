"""The examples' quick runs store their cells under the cache root, not in results/."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

import ohio_opt.experiments as experiments

ROOT = Path(__file__).resolve().parents[1]


class _Stop(Exception):
    pass


def _load(name):
    spec = importlib.util.spec_from_file_location(f"_example_{name}",
                                                  ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _stores(monkeypatch, module, argv):
    """The store each run_cells call of the example's main() gets (no cell runs)."""
    seen = []

    def run_cells(cells, *args, store=None, **kwargs):
        seen.append(store.root if isinstance(store, experiments.Store) else Path(store))
        raise _Stop

    monkeypatch.setattr(experiments, "run_cells", run_cells)
    if hasattr(module, "run_cells"):
        monkeypatch.setattr(module, "run_cells", run_cells)
    monkeypatch.setattr(sys, "argv", [f"{module.__name__}.py", *argv])
    with pytest.raises(_Stop):
        module.main(*([] if "argv" not in module.main.__code__.co_varnames else [argv]))
    return seen


@pytest.mark.parametrize("name, quick, full", [
    ("reacher", ["--quick"], []),
    ("robosuite", ["--quick"], []),
    ("vehicle_routing", ["--quick", "--agents", "--cities", "nyc_brooklyn"],
     ["--agents", "--cities", "nyc_brooklyn", "--episodes", "1", "--dataset-episodes", "1"]),
])
def test_quick_runs_use_the_cache_store_unless_results_is_given(tmp_path, monkeypatch, name,
                                                                quick, full):
    monkeypatch.setenv("OHIO_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    module = _load(name)
    out = ["--out", str(tmp_path / "out")]
    assert _stores(monkeypatch, module, [*quick, *out]) == [tmp_path / "cache" / "quick-results"]
    assert _stores(monkeypatch, module, [*quick, *out, "--results", "mine"]) == [Path("mine")]
    assert _stores(monkeypatch, module, [*full, *out]) == [Path("results")]
