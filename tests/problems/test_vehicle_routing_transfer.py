"""The NYC OHIO CQL -> Shenzhen SAC fine-tuning on the experiment runner (quick preset)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ohio_opt.errors import InputError
from ohio_opt.experiments import CellContext, Store, build_table, domain, run_cells
from ohio_opt.problems.vehicle_routing import POLICIES
from ohio_opt.problems.vehicle_routing import transfer as vrt

ROOT = Path(__file__).resolve().parents[2]


def test_the_domain_is_registered_with_its_grid_and_presets():
    d = domain("vehicle_routing_transfer")
    assert d is vrt.DOMAIN and d.rows == tuple(POLICIES) and d.columns == vrt.COLUMNS
    cells = d.cells("quick", seeds=2)
    # One behaviour cell per row, zero-shot and fine-tuned per seed.
    assert len(cells) == len(POLICIES) * (1 + 2 * 2)
    assert [c.seed for c in cells if c.column == "behaviour"] == [0] * len(POLICIES)
    paper, reduced = d.preset("paper"), d.preset("reduced")
    assert (paper["online_episodes"], paper["critic_episodes"], paper["num_envs"]) == (
        3_000, 200, 1)
    assert (reduced["online_episodes"], reduced["critic_episodes"], reduced["width"],
            reduced["cql_updates"], reduced["dataset_episodes"]) == (30, 6, 64, 200, 500)
    with pytest.raises(InputError, match="has no row"):
        d.cells("quick", rows=["porto INF"])


def test_overrides_become_options_of_the_agent_cells_and_are_checked(tmp_path):
    d = vrt.DOMAIN
    plain = d.transfer_cells("quick", rows=["INF"])
    assert plain == d.cells("quick", rows=["INF"])
    cells = d.transfer_cells("quick", rows=["INF"], online_episodes=4, eval_every=None)
    assert [dict(c.options) for c in cells] == [{}, {"online_episodes": 4},
                                                {"online_episodes": 4}]
    # Stored apart from the preset's own cells.
    assert {c.id for c in cells[1:]}.isdisjoint(c.id for c in plain)
    with pytest.raises(InputError, match="cannot override"):
        d.transfer_cells("quick", warmup=3)
    odd = d.transfer_cells("quick", rows=["INF"], online_episodes=3, num_envs=2)[2]
    with pytest.raises(InputError, match="multiple of num_envs"):
        d.run_cell(odd, CellContext(odd, d.preset("quick"), root=tmp_path))
    neg = d.transfer_cells("quick", rows=["INF"], critic_episodes=-1)[1]
    with pytest.raises(InputError, match="critic_episodes must be non-negative"):
        d.run_cell(neg, CellContext(neg, d.preset("quick"), root=tmp_path))


def test_quick_cells_run_through_the_store_with_the_learning_curve(tmp_path, one_thread):
    d = vrt.DOMAIN
    cells = d.transfer_cells("quick", rows=["INF"], online_episodes=2, num_envs=2)
    cache = tmp_path / "cache"
    report = run_cells(cells, store=tmp_path / "results", cache=cache, progress=False,
                       domains={d.name: d})
    assert not report.failed
    records = {r.cell.column: r for r in Store(tmp_path / "results").records(d.name, "quick")}
    assert set(records) == set(vrt.COLUMNS)
    episodes = d.preset("quick")["eval_episodes"]
    scores = {c: d.normalise(np.asarray(r.outcome.scores), r.outcome.reference)
              for c, r in records.items()}
    assert all(s.shape == (episodes,) and np.all(np.isfinite(s)) for s in scores.values())
    # Every cell is normalised by the same Shenzhen oracle.
    assert len({r.outcome.reference for r in records.values()}) == 1
    m = records["fine-tuned"].outcome.metrics
    assert m["eval_episodes_done"] == [0, 1, 2]
    assert len(m["training_scores"]) == 2 and len(m["eval_scores"]) == 3
    # The curve starts at the zero-shot cell's score, ends at the cell's own scores, and
    # the behaviour line is the behaviour cell's.
    assert m["zero_shot"] == pytest.approx(scores["zero-shot"].mean())
    assert m["eval_scores"][0] == pytest.approx(m["zero_shot"])
    assert m["eval_scores"][-1] == pytest.approx(scores["fine-tuned"].mean())
    assert m["behaviour"] == pytest.approx(scores["behaviour"].mean())
    assert records["fine-tuned"].outcome.budget["num_envs"] == 2
    # The CQL pretraining is one artefact of the seed, checkpointed in the shared cache.
    assert len(list(cache.rglob("last.pt"))) == 1 and list(cache.rglob("progress.pt"))
    table = build_table(d, Store(tmp_path / "results"), "quick")
    assert table.get("INF", "fine-tuned") is not None
    tuned = scores["fine-tuned"].mean()
    # One seed, one of the rows: undetermined, and not borne out by the point estimates
    # while rows are missing; the paper prints a figure, not numbers.
    checks = d.claims(table)
    missing = f"{len(d.rows) - 1} of the {len(d.rows)} parts missing"
    assert [c.verdict for c in checks] == ["undetermined"] * 2
    assert [c.paper_verdict for c in checks] == ["not checked"] * 2
    assert [c.lean for c in checks] == [False, False]
    assert all(missing in c.reasons for c in checks)
    # On the row that ran, the texts compare the whole curve and the zero-shot score.
    assert f"INF: lowest of 3 points {min(m['eval_scores']):.1f}" in checks[1].text
    assert np.isfinite(tuned)
    again = run_cells(cells, store=tmp_path / "results", cache=cache, progress=False,
                      domains={d.name: d})
    assert again.ok and not again.done and len(again.skipped) == len(cells)


def test_example_transfer_quick_form_runs_the_cells_and_plots(tmp_path):
    env = {**os.environ, "OHIO_CACHE": str(tmp_path / "cache"), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, str(ROOT / "examples" / "vehicle_routing.py"), "--quick",
           "--transfer", "--transfer-episodes", "2", "--transfer-eval-every", "1",
           "--out", str(tmp_path / "out"), "--results", str(tmp_path / "results")]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True,
                         env=env).stdout
    assert "| after fine-tuning |" in out and "| zero-shot (before fine-tuning) |" in out
    assert "normalised: 0: " in out and "evaluations above the behaviour policy: " in out
    assert "episodes above the behaviour policy:" in out and "of 2" in out
    assert (tmp_path / "out" / "dvr_transfer.png").is_file()
    stored = sorted(p.name for p in (tmp_path / "results" / "vehicle_routing_transfer"
                                     / "quick").glob("*.json"))
    assert len(stored) == 3


@pytest.mark.parametrize("flags", [["--transfer-episodes", "0"],
                                   ["--transfer-critic-episodes", "-1"],
                                   ["--transfer-eval-every", "0"]])
def test_example_transfer_refuses_bad_sizes_before_running(tmp_path, flags):
    bad = subprocess.run([sys.executable, str(ROOT / "examples" / "vehicle_routing.py"),
                          "--quick", "--transfer", *flags, "--results", str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and flags[0] in bad.stderr
    assert not any(tmp_path.iterdir())


def test_example_prints_the_stored_reduced_transfer_without_rerunning_a_cell(tmp_path):
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        import vehicle_routing as example
    finally:
        sys.path.remove(str(ROOT / "examples"))
    folder = ROOT / "results" / "vehicle_routing_transfer" / "reduced"
    before = {f: f.stat().st_mtime_ns for f in folder.glob("*.json")}
    assert len(before) >= 3 * len(POLICIES)
    overrides = dict.fromkeys(("online_episodes", "critic_episodes", "eval_every",
                               "dataset_episodes"))
    text, ok = example.transfer("reduced", "INF", None, overrides, ROOT / "results",
                                "local", "cpu", tmp_path, progress=False)
    assert ok and {f: f.stat().st_mtime_ns for f in folder.glob("*.json")} == before
    assert "30 episodes (actor frozen for 6" in text and "0: " in text and "30: " in text
    assert (tmp_path / "dvr_transfer.png").is_file()


def test_the_pretrained_ohio_cql_is_the_presets_choice(tmp_path, one_thread):
    from ohio_opt.experiments import Preset

    d = vrt.DOMAIN
    assert {p: d.preset(p)["ohio_cql"] for p in d.presets} == {
        "quick": "ours", "reduced": "ours", "reduced-research": "research",
        "paper": "research"}
    quick = d.preset("quick")
    heads = {}
    for choice in ("research", "ours"):
        preset = Preset(f"tiny-{choice}", {**quick.sizes, "ohio_cql": choice}, seeds=(0,))
        cells = [c for c in d.grid(preset, (0,)) if c.dataset == "INF"]
        ctx = {c.column: CellContext(c, preset, root=tmp_path / choice) for c in cells}
        cell = next(c for c in cells if c.column == "fine-tuned")
        out = d.run_cell(cell, ctx["fine-tuned"])
        assert out.budget["ohio_cql"] == choice
        assert np.all(np.isfinite(out.scores)) and len(out.metrics["eval_scores"]) == 3
        cql, _ = d._pretrained(cell, ctx["fine-tuned"], vrt._budget(cell, ctx["fine-tuned"]))
        heads[choice] = cql.config.head
    # The research code's OHIO CQL is a Dirichlet over stations (fine-tuned by a SAC with
    # the same head); ours a tanh-Gaussian.
    assert heads == {"research": "dirichlet", "ours": "tanh_gaussian"}
