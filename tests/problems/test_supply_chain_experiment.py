"""Supply chain's Table 5 on the experiment runner (quick preset: seconds per cell)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ohio_opt.errors import InputError
from ohio_opt.experiments import CellContext, Store, build_table, domain, run_cells
from ohio_opt.problems.supply_chain import experiment as scx


def test_the_domain_is_registered_with_the_papers_grid():
    d = domain("supply_chain")
    assert d is scx.DOMAIN and d.rows == tuple(scx.ROWS) and d.columns == scx.COLUMNS
    cells = d.cells("quick", seeds=2)
    # One behaviour cell per row, then 8 learner columns x 2 seeds.
    assert len(cells) == 5 * (1 + 8 * 2)
    assert {c.column for c in cells} == set(scx.COLUMNS)
    assert set(d.presets) >= {"quick", "reduced", "wide", "paper"}
    # The research code's dataset size, in whole episodes.
    assert d.preset("paper")["transitions"] == 20_000 and scx.dataset_episodes(20_000) == 667
    assert len({scx.DATA_SEED, scx.EVAL_SEED, scx.VALIDATION_SEED}) == 3


def test_an_offline_cell_reports_the_last_and_the_validation_selected_checkpoint(cache):
    d = scx.DOMAIN
    cell = next(c for c in d.cells("quick", rows=["1W3S-MPC"], columns=["OHIO BC"]))
    ctx = CellContext(cell, d.preset("quick"))
    out = d.run_cell(cell, ctx)
    b = d.preset("quick")
    assert len(out.scores) == b["eval_episodes"] and out.reference > 0
    assert out.budget["dataset_transitions"] == scx.dataset_episodes(b["transitions"]) * 30
    curve = out.metrics["validation_curve"]
    # Every ceil(20 / VALIDATION_POINTS) = 3 updates (below validation_every) and at the end.
    assert [u for u, _ in curve] == [3, 6, 9, 12, 15, 18, 20]
    assert out.learner is True and out.validation_curve == curve
    assert out.converged is not None  # seven points: judged
    best = max(curve, key=lambda p: p[1])
    assert out.metrics["selected"]["update"] == best[0]
    assert len(out.metrics["selected"]["scores"]) == len(out.scores)
    # OHIO acts through the LP: no constraint can break.
    assert sum(out.violations) == 0 and sum(out.metrics["selected"]["violations"]) == 0
    # The transfer row reuses the 1W10S-MPC agent: a second cell on the same dataset does
    # not train again (the shared run is loaded, its seconds unchanged).
    cap = next(c for c in d.cells("quick", rows=["1W10S-MPC"], columns=["E2E IQL"]))
    first = d.run_cell(cap, CellContext(cap, d.preset("quick")))
    cap2 = next(c for c in d.cells("quick", rows=["1W10S-MPC -> CAP"], columns=["E2E IQL"]))
    second = d.run_cell(cap2, CellContext(cap2, d.preset("quick")))
    assert second.metrics["train_seconds"] == first.metrics["train_seconds"]
    assert second.metrics["validation_curve"] == first.metrics["validation_curve"]


def test_an_interrupted_training_resumes_from_its_checkpoint(cache):
    d = scx.DOMAIN
    cell = next(c for c in d.cells("quick", rows=["1W3S-Heur"], columns=["OHIO IQL"]))
    ctx = CellContext(cell, d.preset("quick"))
    folder = ctx.cache_dir / "progress"
    d.run_cell(cell, ctx)
    (log,) = folder.glob("*/selection.json")
    state = json.loads(log.read_text())
    # Forget the shared result and the last validation point: the run resumes at the
    # last checkpoint (its checkpoint says 20 updates were done) and validates again, same
    # numbers.
    for f in ctx.cache_dir.glob("offline-*"):
        f.unlink()
    ctx._memo.clear()
    log.write_text(json.dumps({**state, "curve": state["curve"][:-1]}))
    last = log.parent / "last.pt"
    written = last.stat().st_mtime_ns
    again = d.run_cell(cell, CellContext(cell, d.preset("quick")))
    np.testing.assert_allclose(again.metrics["validation_curve"], state["curve"])
    # No update was trained again: the checkpoint was loaded, not rewritten.
    assert last.stat().st_mtime_ns == written


def test_the_runner_stores_the_table_with_the_papers_figures(cache, tmp_path):
    d = scx.DOMAIN
    cells = d.cells("quick", rows=["1W3S-Heur"], columns=["behaviour", "OHIO SAC", "E2E SAC"])
    report = run_cells(cells, store=tmp_path / "results", progress=False)
    assert report.ok, report.failed
    table = build_table(d, Store(tmp_path / "results"), "quick")
    beh = table.get("1W3S-Heur", "behaviour")
    assert beh is not None and abs(beh.mean - 81.7) < 10 and beh.paper.mean == 81.7
    record = json.loads(next((tmp_path / "results" / "supply_chain" / "quick").glob(
        "*ohio-sac*.json")).read_text())
    assert len(record["metrics"]["training_returns"]) == d.preset("quick")["sac_episodes"]
    # SAC's validation curve is in episodes: untrained, then every episode of the two.
    assert [s for s, _ in record["validation_curve"]] == [0, 1, 2]
    assert record["learner"] is True and record["converged"] is None  # 3 points: unknown
    claims = {c.claim: c for c in d.claims(table)}
    assert any(k.startswith("OHIO SAC >= E2E SAC") for k in claims)


def test_unknown_cells_are_refused(cache):
    d = scx.DOMAIN
    cell = d.cell("1W3S-MPC", "OHIO XYZ", "OHIO", "XYZ", 0, "quick")
    with pytest.raises(InputError, match="no cell"):
        d.run_cell(cell, CellContext(cell, d.preset("quick")))


def test_cql_and_sac_clip_their_gradients_as_the_research_code_bc_and_iql_do_not(cache):
    from ohio_opt.problems.supply_chain import agents as sca
    from ohio_opt.rl.networks import NetworkConfig

    d = scx.DOMAIN
    clips = {}
    for column in ("OHIO CQL", "OHIO BC", "E2E SAC"):
        cell = next(c for c in d.cells("quick", rows=["1W3S-Heur"], columns=[column]))
        clips[column] = d.run_cell(cell, CellContext(cell, d.preset("quick"))).budget[
            "grad_clip"]
    assert clips == {"OHIO CQL": 10.0, "OHIO BC": None, "E2E SAC": 10.0}
    net = NetworkConfig(encoder="mpnn", hidden_dims=(8, 8), graph_hidden_dim=8)
    sac = sca.make_sac("1W3S", net, 0, warmup_steps=10, replay_capacity=30, grad_clip_norm=10.0)
    assert sac.config.grad_clip_norm == 10.0


def test_the_research_codes_edge_convolution_is_the_default_the_mpnn_an_option(cache):
    from ohio_opt.experiments import Preset
    from ohio_opt.problems.supply_chain import agents as sca

    d = scx.DOMAIN
    quick = d.preset("quick")
    assert quick["encoder"] == "edgeconv"
    preset = Preset("quick-mpnn", {**quick.budget(), "encoder": "mpnn"}, seeds=(0,))
    cell = d.cell("1W3S-Heur", "OHIO IQL", "OHIO", "IQL", 0, "quick-mpnn")
    out = d.run_cell(cell, CellContext(cell, preset))
    assert out.budget["encoder"] == "mpnn" and len(out.scores) == quick["eval_episodes"]
    default = d.cell("1W3S-Heur", "OHIO IQL", "OHIO", "IQL", 0, "quick")
    assert d.run_cell(default, CellContext(default, quick)).budget["encoder"] == "edgeconv"
    net = sca.offline_network(16)
    assert (net.encoder, net.hidden_dims) == ("edgeconv", (16,))
    assert sca.offline_network(16, "mpnn").hidden_dims == (16, 16)
    with pytest.raises(InputError, match="'edgeconv' or 'mpnn'"):
        sca.offline_network(16, "gcn")


def test_e2e_cells_run_as_the_research_code_with_ours_as_named_options(cache):
    from ohio_opt.experiments import Preset

    d = scx.DOMAIN
    quick = d.preset("quick")
    cell = next(c for c in d.cells("quick", rows=["1W10S-MPC -> CAP"], columns=["E2E BC"]))
    out = d.run_cell(cell, CellContext(cell, quick))
    assert (out.budget["e2e_bounds"], out.budget["e2e_bc_loss"], out.budget["encoder"],
            out.budget["unshippable_penalty"]) == ("warehouse", "nll", "edgeconv", 6.0)
    ours = Preset("quick-ours", {**quick.budget(), "e2e_bounds": "store", "e2e_bc_loss": "mse",
                                 "encoder": "mpnn", "unshippable_penalty": 0.0}, seeds=(0,))
    cell2 = d.cell(cell.dataset, cell.column, cell.family, cell.algorithm, 0, "quick-ours")
    out2 = d.run_cell(cell2, CellContext(cell2, ours))
    assert (out2.budget["e2e_bounds"], out2.budget["e2e_bc_loss"], out2.budget["encoder"],
            out2.budget["unshippable_penalty"]) == ("store", "mse", "mpnn", 0.0)
    assert out2.metrics["validation_curve"] != out.metrics["validation_curve"]
    bad = Preset("quick-bad", {**quick.budget(), "e2e_bounds": "node"}, seeds=(0,))
    cell3 = d.cell(cell.dataset, cell.column, cell.family, cell.algorithm, 0, "quick-bad")
    with pytest.raises(InputError, match="e2e_bounds must be one of"):
        d.run_cell(cell3, CellContext(cell3, bad))


def test_the_stored_table_sits_under_the_preset_that_states_its_choices():
    from pathlib import Path

    ours = domain("supply_chain").preset("wide-ours")
    research = domain("supply_chain").preset("wide")
    choices = ("encoder", "e2e_bounds", "e2e_bc_loss", "e2e_production", "unshippable_penalty")
    assert [ours[k] for k in choices] == ["mpnn", "store", "mse", "round", 0.0]
    assert scx._options(research.sizes) == ("edgeconv", "warehouse", "nll", "floor")
    assert "unshippable_penalty" not in research.sizes  # the environment's 6
    root = Path(__file__).resolve().parents[2] / "results"
    records = Store(root).records("supply_chain", "wide-ours")
    assert records
    for rec in records:
        assert {k: rec.outcome.budget[k] for k in choices} == {k: ours[k] for k in choices}
    # Cells run under `wide` record the research code's choices (penalty: the env's 6).
    for rec in Store(root).records("supply_chain", "wide"):
        assert [rec.outcome.budget[k] for k in choices[:3]] == ["edgeconv", "warehouse", "nll"]
        assert rec.outcome.budget.get("e2e_production", "floor") == "floor"
    with pytest.raises(InputError, match="e2e_production must be one of floor, round; got 'ceil'"):
        scx._options({"e2e_production": "ceil"})
