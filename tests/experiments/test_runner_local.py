"""The local backend: skip stored cells, resume from checkpoints, report failures."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from toy_domain import BUILDS_FILE, DOMAIN

from ohio_opt.errors import InputError
from ohio_opt.experiments import Cell, CellContext, Store, run_cells


def _run(cells, tmp_path, **kw):
    return run_cells(cells, store=Store(tmp_path / "results"), progress=False,
                     cache=tmp_path / "cache", domains={"toy": DOMAIN}, **kw)


def test_grid_runs_stores_and_skips_what_is_stored(tmp_path):
    cells = DOMAIN.cells("quick")
    first = _run(cells, tmp_path)
    assert first.ok and len(first.done) == len(cells) and not first.skipped
    # Datasets are shared: built once per row however many cells use them.
    assert sorted((tmp_path / "cache" / "toy" / "shared" / BUILDS_FILE).read_text().split()) == [
        "easy", "hard"]
    # Checkpoints of finished cells are gone.
    assert not any((tmp_path / "cache" / "toy" / "quick").glob("*/progress.json"))
    again = _run(cells, tmp_path)
    assert again.done == [] and len(again.skipped) == len(cells)


def test_a_failing_cell_is_reported_and_the_others_are_stored(tmp_path):
    good = DOMAIN.cells("quick", rows=["easy"])
    bad = Cell("toy", "easy", "OHIO BC", "OHIO", "BC", 9, "quick", {"fail": True})
    report = _run([good[0], bad, *good[1:]], tmp_path)
    assert not report.ok and [f.cell for f in report.failed] == [bad]
    assert "RuntimeError: cell" in report.failed[0].error
    assert "told to fail" in report.failed[0].traceback and "run_cell" in report.failed[0].traceback
    assert report.done == good
    store = Store(tmp_path / "results")
    assert all(store.has(c) for c in good) and not store.has(bad)
    assert "Failed cells:" in report.summary() and bad.id in report.summary()


def test_an_interrupted_cell_resumes_from_its_checkpoint(tmp_path):
    cell = Cell("toy", "easy", "OHIO BC", "OHIO", "BC", 0, "quick",
                {"die_at": 2, "marker": str(tmp_path / "die-once"), "sleep": 0.3})
    (tmp_path / "die-once").write_text("")
    # The first run's process ends mid-cell (as a killed job would), after two steps of
    # 0.3 s whose time its clock has written down every 0.05 s ...
    code = (f"import sys; sys.path.insert(0, {str(tmp_path.parent)!r}); "
            f"sys.path.insert(0, {__file__.rsplit('/', 1)[0]!r}); "
            "import ohio_opt.experiments.runner as r; r.HEARTBEAT_SECONDS = 0.05; "
            "from toy_domain import DOMAIN; from ohio_opt.experiments import *; "
            f"run_cells([Cell.from_dict({cell.to_dict()!r})], store={str(tmp_path / 'results')!r},"
            f" cache={str(tmp_path / 'cache')!r}, progress=False, domains={{'toy': DOMAIN}})")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 3, proc.stderr
    ctx = CellContext(cell, DOMAIN.preset("quick"), root=tmp_path / "cache")
    assert json.loads((ctx.checkpoint_dir / "progress.json").read_text()) == {"step": 2}
    # ... and the same command again resumes there.
    report = _run([cell], tmp_path)
    assert report.ok
    rec = Store(tmp_path / "results").load(cell)
    assert rec is not None and rec.outcome.metrics["resumed_from"] == 2
    assert rec.outcome.budget["updates"] == 3
    # ... and the record's wall time is both attempts', each listed.
    first, last = rec.provenance["attempts"]
    assert first["code"] == last["code"] == rec.provenance["code"]
    assert first["seconds"] >= 0.3 and last["seconds"] >= 0.3
    assert rec.wall_seconds == pytest.approx(first["seconds"] + last["seconds"], abs=1e-6)


def test_the_wall_time_counts_only_the_attempts_with_the_cells_code(tmp_path):
    from ohio_opt.experiments.runner import _AttemptClock

    (tmp_path / "attempts.json").write_text(json.dumps([
        {"code": "old", "commit": "a", "started": "x", "seconds": 100.0},
        {"code": "new", "commit": "b", "started": "y", "seconds": 2.0}]))
    with _AttemptClock(tmp_path, "new", "c", heartbeat=0.05) as clock:
        pass
    assert len(clock.attempts) == 3
    assert 2.0 <= clock.total < 3.0  # the old code's attempt trained something else
    assert len(json.loads((tmp_path / "attempts.json").read_text())) == 3
    # An unreadable file is not an error: the attempt counts alone.
    (tmp_path / "attempts.json").write_text("{not json")
    with _AttemptClock(tmp_path, "new", "c") as clock:
        pass
    assert len(clock.attempts) == 1


def test_bad_arguments_are_refused_before_any_work(tmp_path):
    cells = DOMAIN.cells("quick")[:1]
    with pytest.raises(InputError, match="backend must be one of"):
        _run(cells, tmp_path, backend="dask")
    with pytest.raises(InputError, match="device must be"):
        _run(cells, tmp_path, device="tpu")
    with pytest.raises(InputError, match="backend='ray'"):
        _run(cells, tmp_path, address="ray://head:10001")
    with pytest.raises(InputError, match="no preset 'huge'"):
        _run([Cell("toy", "easy", "OHIO BC", "OHIO", "BC", 0, "huge")], tmp_path)
    assert not (tmp_path / "results").exists()


def test_import_ohio_opt_experiments_imports_neither_ray_nor_torch():
    code = ("import sys, ohio_opt, ohio_opt.experiments, ohio_opt.cli; "
            "print('ray' in sys.modules, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == "False False"


def test_every_cell_runs_on_its_own_threads_whatever_omp_num_threads_says(tmp_path,
                                                                           monkeypatch):
    import torch

    from ohio_opt._batch import default_threads

    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    before = torch.get_num_threads()
    cell = Cell("toy", "easy", "OHIO BC", "OHIO", "BC", 0, "quick", {"report_threads": True})
    report = _run([cell], tmp_path, cpus_per_cell=2)
    assert report.ok, report.summary()
    metrics = Store(tmp_path / "results").load(cell).outcome.metrics
    assert metrics["torch_threads"] == 2
    assert metrics["casadi_threads"] == 2 and metrics["omp_num_threads"] == "2"
    # This process's settings are its own again once the cell is done.
    assert torch.get_num_threads() == before and default_threads() == 1
    import os

    assert os.environ["OMP_NUM_THREADS"] == "1"


def test_a_cell_importing_torch_itself_gets_the_cells_threads(tmp_path):
    # torch is not loaded when the cell starts and OMP_NUM_THREADS says 1.
    cell = Cell("toy", "easy", "OHIO BC", "OHIO", "BC", 0, "quick", {"report_threads": True})
    code = (f"import sys; sys.path.insert(0, {__file__.rsplit('/', 1)[0]!r}); "
            "from toy_domain import DOMAIN; from ohio_opt.experiments import *; "
            f"r = run_cells([Cell.from_dict({cell.to_dict()!r})], cpus_per_cell=3, "
            f"store={str(tmp_path / 'results')!r}, cache={str(tmp_path / 'cache')!r}, "
            "progress=False, domains={'toy': DOMAIN}); assert r.ok, r.summary()")
    env = {**__import__("os").environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr
    metrics = Store(tmp_path / "results").load(cell).outcome.metrics
    assert metrics["torch_threads"] == 3 and metrics["casadi_threads"] == 3


def test_checkpoints_are_kept_until_the_result_is_stored(tmp_path, monkeypatch):
    cell = DOMAIN.cells("quick")[0]
    ctx = CellContext(cell, DOMAIN.preset("quick"), root=tmp_path / "cache")
    real_save = Store.save

    def interrupted(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(Store, "save", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _run([cell], tmp_path)
    # The cell finished but its result was not stored: its checkpoint is still there ...
    assert json.loads((ctx.checkpoint_dir / "progress.json").read_text()) == {"step": 3}
    monkeypatch.setattr(Store, "save", real_save)
    report = _run([cell], tmp_path)
    # ... so the next run resumes at the end of training instead of starting over.
    assert report.ok and Store(tmp_path / "results").load(cell).outcome.metrics[
        "resumed_from"] == 3
    assert not ctx.checkpoint_dir.exists()
