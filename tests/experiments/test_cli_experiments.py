"""``ohio run`` / ``ohio results table|readme|domains`` on the toy domain."""

from __future__ import annotations

import json

import pytest
from toy_domain import DOMAIN

from ohio_opt.cli import main
from ohio_opt.experiments import Cell, Store, register


@pytest.fixture(autouse=True)
def _toy():
    register(DOMAIN)


def test_run_then_table_markdown_and_json(tmp_path, capsys):
    res = str(tmp_path / "results")
    assert main(["run", "toy", "--preset", "quick", "--rows", "easy", "--seeds", "1",
                 "--results", res, "--quiet"]) == 0
    assert "2 cell(s) run, 0 already stored, 0 failed" in capsys.readouterr().out
    store = Store(res)
    recs = store.records("toy", "quick")
    assert len(recs) == 2 and {r.cell.seed for r in recs} == {0}
    assert recs[0].info["command"] == ("ohio run toy --preset quick --rows easy --seeds 1 "
                                       f"--results {res} --quiet")
    assert main(["run", "toy", "--preset", "quick", "--rows", "easy", "--seeds", "1",
                 "--results", res, "--quiet"]) == 0
    assert "0 cell(s) run, 2 already stored" in capsys.readouterr().out
    assert main(["results", "table", "toy", "--results", res]) == 0
    out = capsys.readouterr().out
    assert "| easy |" in out and "(98.0 ± 2.0)" in out and "Budget `quick`" in out
    assert main(["results", "table", "toy", "--results", res, "--format", "json"]) == 0
    js = json.loads(capsys.readouterr().out)
    assert js["preset"] == "quick" and len(js["entries"]) == 2


def test_run_exits_1_when_a_cell_fails_and_keeps_the_others(tmp_path, capsys, monkeypatch):
    res = str(tmp_path / "results")
    real = DOMAIN.grid

    def grid(preset, seeds):
        return [*real(preset, seeds)[:1],
                Cell("toy", "easy", "OHIO BC", "OHIO", "BC", 9, preset.name, {"fail": True})]

    monkeypatch.setattr(DOMAIN, "grid", grid)
    assert main(["run", "toy", "--preset", "quick", "--results", res, "--quiet"]) == 1
    captured = capsys.readouterr()
    assert "1 failed" in captured.out and "told to fail" in captured.err
    assert len(Store(res).records("toy", "quick")) == 1


def test_run_without_quiet_lists_the_failures_on_stderr(tmp_path, capsys, monkeypatch):
    def grid(preset, seeds):  # the toy grid replaced by one failing cell
        return [Cell("toy", "easy", "OHIO BC", "OHIO", "BC", 9, preset.name, {"fail": True})]

    monkeypatch.setattr(DOMAIN, "grid", grid)
    res = str(tmp_path / "results")
    assert main(["run", "toy", "--preset", "quick", "--results", res]) == 1
    captured = capsys.readouterr()
    assert "told to fail" in captured.err and "failures listed on stderr" in captured.out


def test_bad_domain_preset_and_rows_are_one_line_errors(tmp_path, capsys):
    assert main(["run", "nope", "--preset", "quick"]) == 2
    assert "unknown domain 'nope'; known domains:" in capsys.readouterr().err
    assert main(["run", "toy", "--preset", "huge", "--results", str(tmp_path)]) == 2
    assert "no preset 'huge'" in capsys.readouterr().err
    assert main(["run", "toy", "--preset", "quick", "--rows", "x"]) == 2
    assert "no row ['x']" in capsys.readouterr().err
    assert main(["results", "table", "toy", "--results", str(tmp_path)]) == 2
    assert "choose one with --preset" in capsys.readouterr().err


def test_readme_blocks_regenerate_and_check(tmp_path, capsys):
    res = str(tmp_path / "results")
    assert main(["run", "toy", "--preset", "quick", "--results", res, "--quiet"]) == 0
    readme = tmp_path / "README.md"
    readme.write_text("# Title\n\n<!-- results:toy:quick begin -->\nstale body\n"
                      "<!-- results:toy:quick end -->\n\nafter\n")
    assert main(["results", "readme", "--check", "--file", str(readme), "--results", res]) == 1
    assert "results:toy:quick block differs" in capsys.readouterr().err
    assert main(["results", "readme", "--file", str(readme), "--results", res]) == 0
    text = readme.read_text()
    assert "stale body" not in text and "| easy |" in text and text.endswith("\nafter\n")
    assert main(["results", "readme", "--check", "--file", str(readme), "--results", res]) == 0
    # A new result makes the block stale again.
    assert main(["run", "toy", "--preset", "quick", "--seeds", "3", "--results", res,
                 "--quiet"]) == 0
    assert main(["results", "readme", "--check", "--file", str(readme), "--results", res]) == 1
    readme.write_text("<!-- results:toy:quick begin -->\nno end\n")
    assert main(["results", "readme", "--file", str(readme), "--results", res]) == 2
    assert "matching" in capsys.readouterr().err


def test_a_domains_view_prints_and_fills_its_readme_block(tmp_path, capsys):
    res = str(tmp_path / "results")
    assert main(["run", "toy", "--preset", "quick", "--results", res, "--quiet"]) == 0
    capsys.readouterr()
    assert main(["results", "table", "toy", "--results", res, "--view", "gap"]) == 0
    view = capsys.readouterr().out
    assert view.startswith("| dataset | OHIO − E2E |") and "| easy | " in view
    assert main(["results", "table", "toy", "--results", res, "--view", "nope"]) == 2
    assert "has no view 'nope'; choose from ['gap']" in capsys.readouterr().err
    readme = tmp_path / "README.md"
    readme.write_text("<!-- results:toy:quick begin -->\nSTALE\n<!-- results:toy:quick end -->\n"
                      "<!-- results:toy:quick:gap begin -->\nSTALE\n"
                      "<!-- results:toy:quick:gap end -->\n")
    assert main(["results", "readme", "--check", "--file", str(readme), "--results", res]) == 1
    assert "results:toy:quick:gap block differs" in capsys.readouterr().err
    assert main(["results", "readme", "--file", str(readme), "--results", res]) == 0
    text = readme.read_text()
    assert "STALE" not in text and "| easy |" in text
    assert "<!-- results:toy:quick:gap begin -->\n" + view in text
    assert main(["results", "readme", "--check", "--file", str(readme), "--results", res]) == 0
    readme.write_text("<!-- results:toy:quick:gap begin -->\nx\n<!-- results:toy:quick end -->\n")
    assert main(["results", "readme", "--file", str(readme), "--results", res]) == 2


def test_domains_lists_the_entry_points(capsys):
    assert main(["results", "domains"]) == 0
    names = capsys.readouterr().out.split()
    assert "reacher" in names and "toy" in names


def test_an_interrupted_run_says_how_to_continue_and_keeps_what_finished(tmp_path, capsys,
                                                                          monkeypatch):
    res = str(tmp_path / "results")
    real = DOMAIN.run_cell

    def run_cell(cell, context):
        if cell.dataset == "hard":
            raise KeyboardInterrupt
        return real(cell, context)

    monkeypatch.setattr(DOMAIN, "run_cell", run_cell)
    assert main(["run", "toy", "--preset", "quick", "--seeds", "1", "--results", res,
                 "--quiet"]) == 130
    err = capsys.readouterr().err
    assert f"interrupted; the finished cells are stored in {res}" in err
    assert "rerun the same command" in err
    assert len(Store(res).records("toy", "quick")) == 2  # the easy row's cells
    assert main(["run", "toy", "--preset", "quick", "--address", "ray://head:10001",
                 "--results", res]) == 2
    assert "pass --backend ray with it" in capsys.readouterr().err


def test_the_summary_block_is_checked_counted_and_regenerated(tmp_path, capsys):
    res = tmp_path / "results"
    assert main(["run", "toy", "--preset", "quick", "--results", str(res), "--quiet"]) == 0
    (res / "toy").mkdir(exist_ok=True)
    (res / "toy" / "README.md").write_text("<!-- results:toy:quick begin -->\nx\n"
                                           "<!-- results:toy:quick end -->\n")
    assert main(["results", "readme", "--file", str(res / "toy" / "README.md"),
                 "--results", str(res)]) == 0
    readme = tmp_path / "README.md"
    readme.write_text("<!-- results:summary begin -->\nSTALE\n<!-- results:summary end -->\n")
    capsys.readouterr()
    assert main(["results", "readme", "--check", "--file", str(readme),
                 "--results", str(res)]) == 1
    assert "results:summary block differs" in capsys.readouterr().err
    assert main(["results", "readme", "--file", str(readme), "--results", str(res)]) == 0
    assert "1 result block(s) regenerated" in capsys.readouterr().out
    text = readme.read_text()
    assert "STALE" not in text and "| toy | `quick` |" in text
    assert "(results/toy/README.md)" in text
    assert main(["results", "readme", "--check", "--file", str(readme),
                 "--results", str(res)]) == 0
    assert "1 result block(s) agree" in capsys.readouterr().out


def test_a_quick_run_without_results_stores_under_the_cache_not_in_the_repository(
        tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("OHIO_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    assert main(["run", "toy", "--preset", "quick", "--rows", "easy", "--seeds", "1",
                 "--quiet"]) == 0
    assert not (tmp_path / "results").exists()
    assert len(Store(tmp_path / "cache" / "quick-results").records("toy", "quick")) == 2
    capsys.readouterr()
    # The table at the quick preset reads the same store; another preset reads results/.
    assert main(["results", "table", "toy", "--preset", "quick"]) == 0
    assert "| easy |" in capsys.readouterr().out
    assert main(["results", "audit", "toy", "--preset", "quick"]) == 0
    assert "of 2 record(s)" in capsys.readouterr().out
