"""Table 1 on the experiment runner: the grid, a quick cell end to end, the claims."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ohio_opt.experiments import Store, build_table, domain, render_markdown, run_cells
from ohio_opt.experiments.claims import NEAR_POINTS
from ohio_opt.problems.paper import TABLE1
from ohio_opt.problems.reacher.experiment import (
    COLUMNS,
    DOMAIN,
    FAILS_BELOW,
    MATCHES_AT,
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
    store = Store(ROOT / "results")
    records = store.records("reacher", "paper")
    table = build_table(DOMAIN, store, "paper")
    # Every entry recomputed from its records: per episode 100 × return / the row's dataset
    # return; the mean over the seeds' means, the std over every episode (the domain's
    # spread) and the std of the seeds' means.
    per_seed: dict[tuple[str, str], list[np.ndarray]] = {}
    for rec in records:
        per_seed.setdefault(rec.cell.entry, []).append(
            100 * np.asarray(rec.outcome.scores) / rec.outcome.reference)
    assert set(per_seed) == set(table.entries) == set(TABLE1)
    mean = {}
    for key, scores in per_seed.items():
        entry = table.get(*key)
        mean[key] = float(np.mean([s.mean() for s in scores]))
        assert entry is not None and entry.mean == pytest.approx(mean[key], rel=1e-12)
        assert entry.std == pytest.approx(np.concatenate(scores).std(), rel=1e-12)
        assert entry.std_seeds == pytest.approx(np.std([s.mean() for s in scores]), rel=1e-12)
    # The records were converted from the earlier run files: the table says how many.
    migrated = sum(1 for r in records if r.info.get("migrated"))
    assert migrated == len(records)
    assert f"{migrated} of the cells were migrated" in render_markdown(table)
    checks = reacher_claims(table)
    # No record says its learner converged: every verdict is undetermined, leaning the way
    # the recomputed means go; each holds on the paper's own numbers.
    assert [c.lean for c in checks] == [
        all(mean["HR", c] >= MATCHES_AT for c in ("numerical", "analytic",
                                                   "regularised analytic")),
        abs(mean["E2E", "numerical (learned)"] - mean["E2E", "End-to-End"]) <= NEAR_POINTS,
        all(mean[r, "Observed State"] < FAILS_BELOW for r in ("HR", "E2E")),
        all(mean[r, "numerical (learned)"] > mean[r, "analytic (learned)"]
            for r in ("E2E-10C", "E2E-10S"))]
    assert {c.verdict for c in checks} == {"undetermined"}
    assert all("convergence not recorded" in c.reasons for c in checks)
    assert [c.paper_verdict for c in checks] == ["holds"] * 4
    assert (f"HR Observed State {mean['HR', 'Observed State']:.1f} vs {FAILS_BELOW:g}; "
            f"E2E Observed State {mean['E2E', 'Observed State']:.1f} vs {FAILS_BELOW:g}"
            in checks[2].text)
