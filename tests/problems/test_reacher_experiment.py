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
    # Both cells read the same reference: the agent's evaluation on the same resets
    # (the scripted hierarchical expert without noise), beside the one HR dataset's
    # return, collected once.
    assert recs["analytic"].outcome.reference == recs["End-to-End"].outcome.reference
    for rec in recs.values():
        norm = rec.outcome.metrics["normalisers"]
        assert rec.outcome.reference == norm["agent"] == np.mean(
            rec.outcome.metrics["agent"]["returns"])
        assert len(rec.outcome.metrics["agent"]["returns"]) == 2
        assert "without behaviour noise" in rec.outcome.metrics["agent"]["agent"]
        assert norm["dataset"] > 0 and norm["dataset"] != norm["agent"]
        assert rec.outcome.budget["deploy"] == "true"
        assert rec.outcome.budget["policy_input"] == "raw"
    shared = tmp_path / "cache" / "reacher" / "shared"
    keys = [json.loads(p.read_text()) for p in shared.glob("*.key.json")]
    assert [k for k in keys if len(k) == 6] == [["dataset", "HR", "scripted", 2, 0, None]]
    assert [k[6:] for k in keys if k[6:7] == ["agent-return"]] == [["agent-return", 1000, 2]]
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
    records = store.records("reacher", "paper-features")
    table = build_table(DOMAIN, store, "paper-features")
    # Every entry recomputed from its records: per episode 100 × return / the record's
    # reference (the agent's return); the mean over the seeds' means, the std over every
    # episode (the domain's spread) and the std of the seeds' means.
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
    assert all("convergence unknown" in c.reasons for c in checks)
    assert [c.paper_verdict for c in checks] == ["holds"] * 4
    assert (f"HR Observed State {mean['HR', 'Observed State']:.1f} vs {FAILS_BELOW:g}; "
            f"E2E Observed State {mean['E2E', 'Observed State']:.1f} vs {FAILS_BELOW:g}"
            in checks[2].text)


def _agent_returns():
    from ohio_opt.problems.reacher.normalisers import read_agent_returns

    return read_agent_returns(ROOT / "results" / "reacher" / "agent_returns.json")


def test_stored_paper_records_are_normalised_by_the_stored_agent_returns():
    from ohio_opt.problems.reacher.normalisers import (
        AGENT_EPISODES,
        KIND_OF_SOURCE,
        agent_reference,
    )

    data = _agent_returns()
    # The file names the shipped experts by their bytes, and holds 30 deterministic
    # episodes per BC seed's evaluation resets.
    import hashlib

    for kind, e in data["experts"].items():
        shipped = ROOT / "results" / "reacher" / "experts" / kind / "expert.pt"
        assert e["sha256"] == hashlib.sha256(shipped.read_bytes()).hexdigest()
        for seed, ev in e["evaluations"].items():
            assert len(ev["returns"]) == AGENT_EPISODES == data["episodes"]
            assert ev["stream"] == 1000 + int(seed)
            assert ev["mean"] == pytest.approx(np.mean(ev["returns"]), rel=1e-12)
    assert data["deterministic"] is True and data["provenance"]["commit"]
    dataset_returns: dict[str, set[float]] = {}
    for rec in Store(ROOT / "results").records("reacher", "paper-features"):
        source = "HR" if rec.cell.dataset == "HR" else "E2E"
        norm = rec.outcome.metrics["normalisers"]
        assert rec.outcome.reference == norm["agent"] == agent_reference(data, source,
                                                                            rec.cell.seed)
        assert rec.info["renormalised"]["was"] == "dataset"
        assert rec.info["renormalised"]["agent_sha256"] == data["experts"][
            KIND_OF_SOURCE[source]]["sha256"]
        dataset_returns.setdefault(source, set()).add(norm["dataset"])
    # The old normaliser is kept: the mean return of the row's one dataset, so every
    # record on a dataset holds the same one, whatever its seed (the agent's differs by
    # seed: its evaluation resets are the seed's).
    assert sorted(dataset_returns) == ["E2E", "HR"]
    assert all(len(v) == 1 for v in dataset_returns.values())


def test_the_dataset_view_is_the_first_table_one():
    from ohio_opt.problems.reacher.experiment import renormalised_table

    store = Store(ROOT / "results")
    table = build_table(DOMAIN, store, "paper-features")
    old = renormalised_table(table, "dataset")
    same = renormalised_table(table, "agent")
    for key, entry in table.entries.items():
        recs = entry.records
        dataset = [100 * np.asarray(r.outcome.scores) / r.outcome.metrics["normalisers"][
            "dataset"] for r in recs]
        assert old.get(*key).mean == pytest.approx(np.mean([d.mean() for d in dataset]),
                                                   rel=1e-12)
        assert old.get(*key).std == pytest.approx(np.concatenate(dataset).std(), rel=1e-12)
        assert same.get(*key).mean == pytest.approx(entry.mean, rel=1e-12)
        agent = [100 * np.asarray(r.outcome.scores) / r.outcome.metrics["normalisers"][
            "agent"] for r in recs]
        assert entry.mean == pytest.approx(np.mean([a.mean() for a in agent]), rel=1e-12)
    assert "dataset return" in render_markdown(old)
    assert "online SAC agent" in render_markdown(table)
    for md in (render_markdown(old), render_markdown(table)):
        assert "the research code has no implementation of it" in md.split("\n\n")[0]
    assert DOMAIN.view("dataset")(table) == render_markdown(old)


def test_agent_references_are_applied_once_and_keep_the_old_one(tmp_path):
    from ohio_opt.problems.reacher.normalisers import apply_agent_references

    src = ROOT / "results" / "reacher" / "paper-features"
    dst = tmp_path / "results" / "reacher" / "paper-features"
    dst.mkdir(parents=True)
    rec = next(iter(sorted(src.glob("hr__numerical__*s1*.json"))))
    data = json.loads(rec.read_text())
    # As it was before the agent normaliser: the dataset's return as reference.
    dataset_return = data["metrics"].pop("normalisers")["dataset"]
    data["reference"] = dataset_return
    data.pop("renormalised")
    (dst / rec.name).write_text(json.dumps(data))
    agent = tmp_path / "agent.json"
    stored = _agent_returns()
    stored["experts"]["hierarchical"]["evaluations"]["1"]["mean"] = 900.0
    agent.write_text(json.dumps(stored))
    changed = apply_agent_references(tmp_path / "results", agent, preset="paper-features",
                                     command="test")
    assert [p.name for p in changed] == [rec.name]
    out = Store(tmp_path / "results").records("reacher", "paper-features")[0]
    assert out.outcome.reference == 900.0
    assert out.outcome.metrics["normalisers"] == {"agent": 900.0, "dataset": dataset_return}
    assert out.outcome.scores == data["scores"]
    assert out.info["renormalised"]["command"] == "test"
    assert out.info["migrated"] == data["migrated"]
    # Applied already: nothing more changes.
    assert apply_agent_references(tmp_path / "results", agent) == []


def test_the_agent_returns_reproduce(one_thread):
    from ohio_opt.problems.reacher.normalisers import agent_returns

    data = _agent_returns()
    for kind, e in data["experts"].items():
        shipped = ROOT / "results" / "reacher" / "experts" / kind / "expert.pt"
        got = agent_returns(shipped, kind, 1000, episodes=2)
        assert got["returns"] == e["evaluations"]["0"]["returns"][:2]


def test_deployment_and_bc_inputs_follow_the_options(tmp_path, monkeypatch):
    from ohio_opt.experiments import Preset
    from ohio_opt.models.reacher_lqr import ReacherLQR
    from ohio_opt.problems.reacher import experiment
    from ohio_opt.problems.reacher.experiment import PRESETS

    quick = PRESETS["quick"]

    class Domain(ReacherDomain):
        presets = {**PRESETS, "quick-row": Preset(
            "quick-row", {**quick.sizes, "deploy": "row", "policy_input": "features"},
            seeds=(0,))}

    made: list[tuple[ReacherLQR, object]] = []
    inputs: list[str] = []

    agent_of = experiment.lqr_agent

    def recording_agent(high_level, lqr=None, **kwargs):
        made.append((lqr, kwargs.get("model")))
        return agent_of(high_level, lqr, **kwargs)

    train = experiment.train_bc

    def recording_bc(*args, features, **kwargs):
        inputs.append(features.__name__)
        return train(*args, features=features, **kwargs)

    monkeypatch.setattr(experiment, "lqr_agent", recording_agent)
    monkeypatch.setattr(experiment, "train_bc", recording_bc)
    dom = Domain()
    for preset in ("quick", "quick-row"):
        made.clear()
        inputs.clear()
        cells = dom.cells(preset, rows=["E2E-10C"], columns=["analytic (learned)"])
        report = run_cells(cells, store=tmp_path / "results", progress=False,
                           cache=tmp_path / "cache", domains={"reacher": dom})
        assert report.ok, report.summary()
        assert made and inputs
        if preset == "quick":  # the research code: the paper's LQR, the true model's gains
            assert all(lqr == ReacherLQR() and model is None for lqr, model in made)
            assert set(inputs) == {"raw_observations"}
        else:  # the row's controller (control cost × 10) with the learned model's gains
            assert all(lqr == ReacherLQR().scaled(control=10) and model is not None
                       for lqr, model in made)
            assert set(inputs) == {"policy_features"}
