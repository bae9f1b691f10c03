"""Table 1 on the experiment runner: the grid, a quick cell end to end, the claims."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ohio_opt.experiments import Store, build_table, domain, render_markdown, run_cells
from ohio_opt.problems.paper import TABLE1
from ohio_opt.problems.reacher.experiment import (
    COLUMNS,
    DOMAIN,
    ROWS,
    ReacherDomain,
    reacher_claims,
    train_bc,
)

ROOT = Path(__file__).resolve().parents[2]


def test_the_entry_point_is_this_domain_and_its_grids():
    assert domain("reacher") is DOMAIN
    paper = DOMAIN.cells("paper")
    assert {c.entry for c in paper} == set(TABLE1) and len(paper) == 3 * len(TABLE1)
    quick = DOMAIN.cells("quick")
    assert len(quick) == len(ROWS) * len(COLUMNS) and {c.seed for c in quick} == {0}
    fam = {c.column: c.family for c in quick}
    assert fam["numerical (learned)"] == "OHIO" and fam["End-to-End"] == "E2E"
    assert fam["Observed State"] == "Observed State"
    assert all(c.algorithm == "BC" for c in quick)


def test_two_quick_cells_run_share_their_dataset_and_are_stored(tmp_path):
    cells = DOMAIN.cells("quick", rows=["HR"], columns=["analytic", "End-to-End"])
    store = Store(tmp_path / "results")
    report = run_cells(cells, store=store, progress=False, cache=tmp_path / "cache",
                       domains={"reacher": ReacherDomain()})
    assert report.ok, report.summary()
    recs = {r.cell.column: r for r in store.records("reacher", "quick")}
    assert set(recs) == {"analytic", "End-to-End"}
    for rec in recs.values():
        assert len(rec.outcome.scores) == 2 and rec.outcome.reference > 0
        assert rec.outcome.budget["episodes"] == 2 and rec.outcome.budget["bc_steps"] == 100
    # Both cells read the same reference: the one HR dataset, collected once.
    assert recs["analytic"].outcome.reference == recs["End-to-End"].outcome.reference
    shared = tmp_path / "cache" / "reacher" / "shared"
    keys = [json.loads(p.read_text()) for p in shared.glob("*.key.json")]
    assert [k for k in keys if len(k) == 6] == [["dataset", "HR", "scripted", 2, 0, None]]
    assert recs["analytic"].outcome.metrics["relabel"]["windows"] == 2 * 200
    md = render_markdown(build_table(DOMAIN, store, "quick"))
    assert "| HR |" in md and "(98.2 ± 3.2)" in md and "OHIO analytic" in md


def test_bc_resumed_from_its_checkpoint_equals_an_uninterrupted_run(tmp_path):
    rng = np.random.default_rng(0)
    obs, act = rng.standard_normal((64, 6)), np.tanh(rng.standard_normal((64, 2)))
    whole = train_bc(obs, act, steps=40, seed=1, batch_size=16)
    ck = tmp_path / "bc.pt"
    train_bc(obs, act, steps=20, seed=1, batch_size=16, checkpoint=ck)  # "interrupted"
    resumed = train_bc(obs, act, steps=40, seed=1, batch_size=16, checkpoint=ck)
    feats = rng.standard_normal((5, 6))
    from ohio_opt.problems.reacher.experiment import policy_features

    np.testing.assert_array_equal(whole.act(policy_features(feats)),
                                  resumed.act(policy_features(feats)))
    assert resumed.total_updates == 40


def test_claims_on_the_stored_paper_table():
    table = build_table(DOMAIN, Store(ROOT / "results"), "paper")
    assert table.migrated == 3 * len(TABLE1)
    checks = reacher_claims(table)
    # Three seeds, but no record says its learner converged: every verdict is undetermined,
    # leaning the way the means go; each holds on the paper's own numbers.
    assert [c.lean for c in checks] == [True, True, False, False]
    assert {c.verdict for c in checks} == {"undetermined"}
    assert all("convergence not recorded" in c.reasons for c in checks)
    assert [c.paper_verdict for c in checks] == ["holds"] * 4
    assert "HR Observed State 99.8 vs 10; E2E Observed State 93.4 vs 10" in checks[2].text
    hr = table.get("HR", "numerical")
    assert hr is not None and hr.mean == pytest.approx(105.627, abs=1e-3)
    assert hr.std == pytest.approx(26.133, abs=1e-3) and hr.std_seeds == pytest.approx(1.272,
                                                                                      abs=1e-3)
