"""Vehicle routing's Table 4 on the experiment runner (quick preset: seconds per cell)."""

from __future__ import annotations

import numpy as np
import pytest

from ohio_opt.errors import InputError
from ohio_opt.experiments import CellContext, Preset, Store, build_table, domain, run_cells
from ohio_opt.problems.paper import TABLE4
from ohio_opt.problems.vehicle_routing import evaluate_policy
from ohio_opt.problems.vehicle_routing import experiment as vrx


def test_the_domain_is_registered_with_the_papers_grid():
    d = domain("vehicle_routing")
    assert d is vrx.DOMAIN and d.columns == vrx.COLUMNS
    assert d.rows == tuple(TABLE4_rows())
    cells = d.cells("quick", seeds=2)
    assert len(cells) == 8 * (1 + 12 * 2)
    # The paper's columns hold the research code's E2E (all four); E2E (shares) is ours.
    assert all((c.dataset, c.column) in TABLE4 for c in cells
               if not c.column.startswith("E2E (shares)"))
    assert {c.column for c in cells if c.family == "E2E (shares)"} == {
        f"E2E (shares) {a}" for a in ("SAC", "BC", "IQL", "CQL")}
    assert {c.column for c in cells if c.family == "E2E"} == {
        f"E2E {a}" for a in ("SAC", "BC", "IQL", "CQL")}
    assert d.preset("paper")["e2e_sac_warmup"] == 120  # the research E2E SAC's 6 episodes
    assert set(d.presets) >= {"quick", "reduced", "paper"}
    paper = d.preset("paper")
    assert (paper["width"], paper["iql_updates"], paper["dataset_episodes"]) == (256, 200_000,
                                                                                 500)
    assert vrx.DATA_SEED != vrx.EVAL_SEED
    with pytest.raises(InputError, match="has no row"):
        d.cells("quick", rows=["porto INF"])


def TABLE4_rows() -> list[str]:
    return list(dict.fromkeys(r for r, _ in TABLE4))


def test_cells_run_through_the_store_into_table4_with_the_claims(cache, tmp_path, one_thread):
    d = vrx.DOMAIN
    cols = ["behaviour", "E2E BC", "OHIO BC", "E2E (shares) SAC", "OHIO SAC"]
    cells = d.cells("quick", rows=["nyc_brooklyn INF", "nyc_brooklyn DISP"], columns=cols)
    report = run_cells(cells, store=tmp_path / "results", progress=False,
                       domains={"vehicle_routing": d})
    assert not report.failed
    store = Store(tmp_path / "results")
    records = store.records("vehicle_routing", "quick")
    assert len(records) == len(cells) == 10
    b = d.preset("quick")
    # The behaviour cell is the policy's profit on the evaluation episodes, normalised by
    # the 6-step oracle on the same episodes.
    beh = next(r for r in records if r.cell.column == "behaviour"
               and r.cell.dataset == "nyc_brooklyn INF")
    expected = [s.profit for s in evaluate_policy("nyc_brooklyn", "INF", b["eval_episodes"],
                                                  vrx.EVAL_SEED)]
    np.testing.assert_allclose(beh.outcome.scores, expected)
    oracle = [s.profit for s in evaluate_policy("nyc_brooklyn", "oracle", b["eval_episodes"],
                                                vrx.EVAL_SEED)]
    assert beh.outcome.reference == pytest.approx(np.mean(oracle))
    # SAC is trained once per city, family and seed: both rows hold the same scores.
    sac = [r for r in records if r.cell.column == "OHIO SAC"]
    assert len(sac) == 2 and sac[0].outcome.scores == sac[1].outcome.scores
    assert len(sac[0].outcome.metrics["training_returns"]) == b["sac_episodes"]
    bc = next(r for r in records if r.cell.column == "OHIO BC")
    assert bc.outcome.budget["updates"] == b["bc_updates"]
    assert bc.outcome.budget["width"] == b["width"]
    assert bc.outcome.budget["dataset_episodes"] == b["dataset_episodes"]
    table = build_table(d, store, "quick")
    assert table.get("nyc_brooklyn INF", "OHIO BC") is not None
    claims = {c.claim.split(" (")[0]: c for c in d.claims(table)}
    count = claims["OHIO >= E2E with the same algorithm in at least 29 of 32 cells"]
    assert count.verdict == "undetermined" and count.paper_verdict == "holds"
    # E2E SAC is not among these columns: the claim that reads it stays open.
    sac_claim = claims["E2E SAC collapses while OHIO SAC keeps the behaviour policy's level"]
    assert sac_claim.verdict == "undetermined" and "nyc_brooklyn E2E SAC " not in sac_claim.text
    shares_sac = next(r for r in records if r.cell.column == "E2E (shares) SAC")
    assert shares_sac.cell.family == "E2E (shares)" and shares_sac.cell.algorithm == "SAC"
    # A second run finds every cell stored and runs none.
    again = run_cells(cells, store=tmp_path / "results", progress=False,
                      domains={"vehicle_routing": d})
    assert not again.done and len(again.skipped) == len(cells)


def test_an_offline_cell_resumes_from_its_checkpoint(cache, one_thread):
    d = vrx.DOMAIN
    cell = next(iter(d.cells("quick", rows=["shenzhen_downtown_west PROP"],
                             columns=["OHIO IQL"])))
    ctx = CellContext(cell, d.preset("quick"))
    first = d.run_cell(cell, ctx)
    (ckpt,) = ctx.checkpoint_dir.glob("*.pt")
    written = ckpt.stat().st_mtime_ns
    # The checkpoint holds every update: a rerun loads it, trains nothing, scores alike.
    again = d.run_cell(cell, CellContext(cell, d.preset("quick")))
    assert ckpt.stat().st_mtime_ns == written
    np.testing.assert_allclose(again.scores, first.scores)
    with pytest.raises(InputError, match="has no cell"):
        d.run_cell(type(cell)("vehicle_routing", "porto INF", "OHIO IQL", "OHIO", "IQL", 0,
                              "quick"), ctx)


def test_the_example_runs_its_table_through_the_runner(cache, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    example = Path(__file__).resolve().parents[2] / "examples" / "vehicle_routing.py"
    cmd = [sys.executable, str(example), "--quick", "--agents", "--cities", "nyc_brooklyn",
           "--columns", "behaviour", "OHIO BC", "--results", str(tmp_path / "res")]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=True).stdout
    assert "| nyc_brooklyn DISP | " in out and "(45.8 ± 0.7)" in out
    assert "shenzhen_downtown_west" not in out.split("Budget")[0]
    assert len(Store(tmp_path / "res").records("vehicle_routing", "quick")) == 8
    assert "Claims (three-valued" in out and "the best OHIO agent >= the behaviour policy" in out
    bad = subprocess.run([*cmd[:4], "--cities", "porto"], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode != 0 and "no scenario for ['porto']" in bad.stderr


def test_train_step_research_collects_nyc_at_three_minutes_and_evaluates_at_four(cache,
                                                                                 one_thread):
    from ohio_opt.problems.vehicle_routing.scenario import train_step_minutes

    assert train_step_minutes("nyc_brooklyn", {}) == 4
    assert train_step_minutes("nyc_brooklyn", {"train_step": "research"}) == 3
    assert train_step_minutes("shenzhen_downtown_west", {"train_step": "research"}) == 3
    with pytest.raises(InputError, match="train_step must be one of evaluation, research"):
        train_step_minutes("nyc_brooklyn", {"train_step": "3"})
    d = vrx.DOMAIN
    assert d.preset("paper")["train_step"] == "research"
    assert "train_step" not in d.preset("reduced").sizes  # as its records were made
    preset = Preset("tiny", {**d.preset("quick").sizes, "train_step": "research"}, seeds=(0,))
    cell = next(c for c in d.grid(preset, (0,))
                if c.dataset == "nyc_brooklyn INF" and c.column == "OHIO BC")
    out = d.run_cell(cell, CellContext(cell, preset))
    assert out.budget["train_step_minutes"] == 3
    # Evaluated at NYC's 4 minutes: the oracle reference is the same as the default's.
    quick = d.preset("quick")
    ref = d.run_cell(cell, CellContext(cell, quick))
    assert ref.budget["train_step_minutes"] == 4 and ref.reference == out.reference


def test_the_ohio_cql_cell_runs_either_choice_and_its_record_names_it(cache, one_thread):
    from ohio_opt.problems.vehicle_routing import load_scenario
    from ohio_opt.problems.vehicle_routing.agents import make_learner
    from ohio_opt.rl.policies import DirichletHead, TanhGaussianHead

    d = vrx.DOMAIN
    # The stored quick and reduced records were made with ours; the research presets take
    # the research code's OHIO CQL.
    assert {p: d.preset(p)["ohio_cql"] for p in d.presets} == {
        "quick": "ours", "reduced": "ours", "reduced-research": "research",
        "curves": "research", "curves-cql": "research", "paper": "research"}
    quick = d.preset("quick")
    heads = {"ours": TanhGaussianHead, "research": DirichletHead}
    for choice, head in heads.items():
        preset = Preset(f"tiny-{choice}", {**quick.sizes, "ohio_cql": choice}, seeds=(0,))
        cell = next(c for c in d.grid(preset, (0,))
                    if c.dataset == "nyc_brooklyn INF" and c.column == "OHIO CQL")
        ctx = CellContext(cell, preset)
        settings = d._settings(ctx, "CQL")
        assert settings.ohio_cql == choice
        out = d.run_cell(cell, ctx)
        assert out.budget["ohio_cql"] == choice and out.budget["updates"] == quick[
            "cql_updates"]
        assert len(out.scores) == quick["eval_episodes"] and np.all(np.isfinite(out.scores))
        built = make_learner("OHIO", "CQL", load_scenario("nyc_brooklyn"), 0, settings)
        assert isinstance(built.actor.head, head)
    bad = Preset("bad", {**quick.sizes, "ohio_cql": "paper"}, seeds=(0,))
    cell = next(c for c in d.grid(quick, (0,)) if c.column == "OHIO CQL")
    with pytest.raises(InputError, match="ohio_cql must be one of research, ours"):
        d.run_cell(cell, CellContext(cell, bad))


@pytest.mark.parametrize(("key", "valid"), [
    ("ohio_reward", "step, research"), ("train_step", "evaluation, research"),
    ("ohio_cql", "research, ours")])
def test_a_bad_choice_is_refused_in_every_cell_before_any_work(key, valid, monkeypatch):
    d = vrx.DOMAIN
    bad = Preset("bad", {**d.preset("quick").sizes, key: "paper"}, seeds=(0,))
    message = f"{key} must be one of {valid}; got 'paper'"
    monkeypatch.setitem(d.presets, "bad", bad)
    with pytest.raises(InputError, match=message):
        d.cells("bad")
    # Nothing is collected, relabelled or evaluated first, whichever the cell's family.
    def no_work(*args, **kwargs):
        raise AssertionError("work done before the budget was checked")

    for name in ("collect", "relabel_dataset", "evaluate_policy", "load_scenario"):
        monkeypatch.setattr(vrx, name, no_work)
    columns = ["behaviour", "E2E BC", "E2E CQL", "E2E SAC", "E2E (shares) IQL", "OHIO BC",
               "OHIO CQL", "OHIO SAC"]
    cells = d.cells("quick", rows=["nyc_brooklyn INF"], columns=columns)
    assert len(cells) == len(columns)
    for cell in cells:
        with pytest.raises(InputError, match=message):
            d.run_cell(cell, CellContext(cell, bad))
