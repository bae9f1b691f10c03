"""The Ray backend on a local 2-CPU cluster this module starts and tears down."""

from __future__ import annotations

import os

import pytest
import ray  # the `ray` extra, which the Makefile installs
import toy_domain
from toy_domain import DOMAIN

from ohio_opt.experiments import Cell, Store, build_table, render_markdown, run_cells


@pytest.fixture(scope="module")
def cluster():
    ray.cloudpickle.register_pickle_by_value(toy_domain)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             configure_logging=False)
    yield
    ray.shutdown()


def _run(cells, tmp_path, **kw):
    return run_cells(cells, backend="ray", store=Store(tmp_path / "results"), progress=False,
                     cache=tmp_path / "cache", domains={"toy": DOMAIN}, **kw)


def test_quick_grid_of_four_cells_then_the_table(cluster, tmp_path):
    cells = DOMAIN.cells("quick", seeds=1)
    assert len(cells) == 4
    report = _run(cells, tmp_path)
    assert report.ok, report.summary()
    assert sorted(c.id for c in report.done) == sorted(c.id for c in cells)
    store = Store(tmp_path / "results")
    recs = store.records("toy", "quick")
    assert len(recs) == 4
    assert all(r.info["machine"]["threads"] == 1 for r in recs)
    # The worker processes ran the cells, not the driver.
    assert {r.outcome.metrics["pid"] for r in recs}.isdisjoint({os.getpid()})
    # Same scores as in-process: the backend does not change a cell's result.
    local = run_cells(cells, store=Store(tmp_path / "local"), progress=False,
                      cache=tmp_path / "cache-local", domains={"toy": DOMAIN})
    assert local.ok
    for cell in cells:
        a, b = store.load(cell), Store(tmp_path / "local").load(cell)
        assert a is not None and b is not None and a.outcome.scores == b.outcome.scores
    md = render_markdown(build_table(DOMAIN, store, "quick"))
    assert "| easy |" in md and "| hard |" in md and "(98.0 ± 2.0)" in md
    assert _run(cells, tmp_path).skipped == cells


def test_a_killed_worker_is_retried_and_resumes_mid_cell(cluster, tmp_path):
    marker = tmp_path / "die-once"
    marker.write_text("")
    cell = Cell("toy", "easy", "OHIO BC", "OHIO", "BC", 0, "quick",
                {"die_at": 1, "marker": str(marker)})
    report = _run([cell], tmp_path)
    assert report.ok, report.summary()
    assert not marker.exists()  # the first attempt did die
    rec = Store(tmp_path / "results").load(cell)
    assert rec is not None and rec.outcome.metrics["resumed_from"] == 1


def test_a_failing_cell_is_reported_while_the_others_finish(cluster, tmp_path):
    good = DOMAIN.cells("quick", rows=["hard"], seeds=1)
    bad = Cell("toy", "easy", "E2E BC", "E2E", "BC", 0, "quick", {"fail": True})
    dies = Cell("toy", "easy", "E2E BC", "E2E", "BC", 1, "quick",
                {"die_at": 0, "marker": str(tmp_path / "always")})
    (tmp_path / "always").write_text("")
    report = _run([bad, *good, dies], tmp_path, max_retries=0)
    assert sorted(c.id for c in report.done) == sorted(c.id for c in good)
    failed = {f.cell: f for f in report.failed}
    assert set(failed) == {bad, dies}
    assert "told to fail" in failed[bad].error and "run_cell" in failed[bad].traceback
    assert "died" in failed[dies].error.lower() or "crash" in failed[dies].error.lower()
    store = Store(tmp_path / "results")
    assert all(store.has(c) for c in good) and not store.has(bad) and not store.has(dies)
