"""robosuite Door expert-data table: the grid, the datasets, quick cells, the claims."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ohio_opt.errors import InputError
from ohio_opt.experiments import CellOutcome, Store, build_table, domain, render_markdown, run_cells
from ohio_opt.problems.paper import TABLE_DOOR_EXPERT
from ohio_opt.problems.robosuite import expert_data as xd


@pytest.fixture(scope="module")
def combined():
    cfg = xd.ExpertDataConfig(expert_episodes=1, episodes_per_controller=1, horizon=8)
    return xd.combined_dataset(cfg)


def test_grid_is_the_paper_table():
    assert domain("robosuite_door_expert") is xd.DOMAIN
    cells = xd.DOMAIN.cells("reduced")
    keys = {(c.dataset, c.column) for c in cells}
    expected = set(TABLE_DOOR_EXPERT)
    assert keys == expected
    assert len(cells) == 3 * len(expected)
    assert len({c.id for c in cells}) == len(cells)
    assert {(c.family, c.algorithm) for c in cells if c.column == "OHIO-IQL"} == {("OHIO", "IQL")}
    assert {c.algorithm for c in cells if c.column in ("HIL", "OHIO-IL")} == {"BC"}
    paper = xd.DOMAIN.preset("paper")
    assert (paper["expert_episodes"], paper["episodes_per_controller"]) == (250, 200)


def test_combined_dataset_carries_each_episodes_controller(combined):
    assert len(combined) == 24
    assert combined.controller.tolist() == [0] * 8 + [1] * 8 + [2] * 8
    assert combined.episode.tolist() == [0] * 8 + [1] * 8 + [2] * 8
    assert combined.metadata["controllers"] == list(xd.COMBINED_SETTINGS)
    assert len(combined.metadata["success_per_controller"]) == 3
    # Under the original OSC the recovered goals are the damped expert's commands nowhere:
    # the same torques need other goals there (the point of relabelling the combined data).
    targets = xd.learner_targets(combined, "OHIO-IL")
    same = np.all(np.abs(targets["actions"][:, :6] - np.clip(combined.commands[:, :6], -1, 1))
                  < 1e-4, axis=1)
    assert same[:8].any() and not same[16:].any()
    raw = xd.learner_targets(combined, "HIL")
    assert np.array_equal(raw["actions"], np.clip(combined.commands, -1, 1))
    with pytest.raises(InputError, match="column"):
        xd.learner_targets(combined, "HRL")


def test_expert_dataset_shares_the_combined_original_block():
    calls = []

    def block(setting, episodes, stream, horizon):
        calls.append((setting, episodes, stream))
        return xd.collect_block(setting, episodes, stream, horizon)

    cfg = xd.ExpertDataConfig(expert_episodes=1, episodes_per_controller=1, horizon=3)
    expert = xd.expert_dataset(cfg, block)
    assert expert.controller.tolist() == [0, 0, 0]
    assert expert.metadata["controllers"] == ["original"]
    xd.combined_dataset(cfg, block)
    # Same size, same seed stream: the domain's cache hands the expert block on.
    assert calls[0] == calls[1] and len(set(calls)) == 3


def test_config_and_settings_refuse_bad_values():
    with pytest.raises(InputError, match="bc_steps"):
        xd.ExpertDataConfig(bc_steps=0)
    with pytest.raises(InputError, match="horizon"):
        xd.ExpertDataConfig(horizon=501)
    with pytest.raises(InputError, match="setting"):
        xd.collect_block("stiff", 1, 0, 3)


def test_quick_cells_on_the_runner(tmp_path):
    store = Store(tmp_path / "results")
    cells = xd.DOMAIN.cells("quick")
    report = run_cells(cells, store=store, cache=tmp_path / "cache", progress=False,
                       domains={xd.DOMAIN.name: xd.DOMAIN})
    assert report.ok, report.summary()
    assert len(report.done) == len(cells) == 6
    table = build_table(xd.DOMAIN, store, "quick")
    assert np.isfinite(table.get("combined", "OHIO-IQL").mean)
    record = next(r for r in store.records(xd.DOMAIN.name, "quick")
                  if r.cell.entry == ("combined", "OHIO-IL"))
    assert record.outcome.metrics["transitions"] == 3 * 20
    assert 0 <= record.outcome.metrics["share_goal_equals_command"] < 1
    text = render_markdown(table)
    assert str(TABLE_DOOR_EXPERT[("combined", "OHIO-IQL")]) in text


def test_claims_read_the_table(tmp_path):
    store = Store(tmp_path)
    scores = {("expert", "HIL"): 60.0, ("expert", "OHIO-IL"): 60.0,
              ("combined", "HIL"): 30.0, ("combined", "OHIO-IL"): 80.0,
              ("combined", "OHIO-IQL"): 70.0}
    for cell in xd.DOMAIN.cells("quick"):
        value = scores.get(cell.entry, 50.0)
        store.save(cell, CellOutcome(scores=[value], reference=100.0), 1.0)
    checks = xd.expert_data_claims(build_table(xd.DOMAIN, store, "quick"))
    assert {c.verdict for c in checks} == {"undetermined"}  # one score per seed, no record
    assert {c.paper_verdict for c in checks} == {"holds"}   # of convergence
    claims = {c.claim.split(" (")[0]: c.lean for c in checks}
    assert claims["OHIO-IL > HIL on the combined data"] is True
    assert claims["OHIO-IQL ≥ OHIO-IL on the combined data"] is False
    assert claims["HIL ≥ OHIO-IL on the expert data"] is True
    # HRL at 50 is below a working level (60): beating it is not the paper's claim.
    assert claims["OHIO-IL > a working HRL on the combined data"] is False
    assert claims["OHIO-IQL > a working HRL on the combined data"] is False


@pytest.mark.slow
def test_example_prints_the_expert_data_table(tmp_path):
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, str(root / "examples" / "robosuite.py"), "--quick", "--tables",
         xd.DOMAIN.name, "--results", str(tmp_path / "results"), "--cache",
         str(tmp_path / "cache"), "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=600, cwd=root)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "| combined |" in out.stdout
    assert str(TABLE_DOOR_EXPERT[("expert", "HIL")]) in out.stdout
    assert (tmp_path / f"{xd.DOMAIN.name}_quick.md").exists()
    assert not (tmp_path / "results" / "robosuite").exists()


def test_sac_experts_give_the_datasets_and_the_reference(tmp_path, monkeypatch):
    from ohio_opt.experiments import Preset
    from ohio_opt.problems.robosuite.experiment import deploy, eval_seed
    from ohio_opt.problems.robosuite.sac_experts import (
        SACExpertConfig,
        default_directory,
        load_expert,
        train_sac_expert,
    )

    monkeypatch.setenv("OHIO_CACHE", str(tmp_path / "cache"))
    sizes = {"data": "sac", "iql": "research", "relabel_starts": "single",
             "expert_episodes": 1, "episodes_per_controller": 1, "horizon": 10,
             "bc_steps": 4, "iql_steps": 4, "low_level_steps": 4, "eval_episodes": 1,
             "hidden": 16, "validation_episodes": 1, "validation_points": 2}
    monkeypatch.setitem(xd.DOMAIN.presets, "sactiny", Preset("sactiny", sizes, seeds=(0,)))
    cells = [c for c in xd.DOMAIN.cells("sactiny") if c.column in ("HIL", "OHIO-IL")]
    store = Store(tmp_path / "results")
    report = run_cells(cells[:1], store=store, cache=tmp_path / "runs", progress=False,
                       domains={xd.DOMAIN.name: xd.DOMAIN})
    assert not report.ok and "--controller 'original'" in report.summary()
    for setting in xd.COMBINED_SETTINGS:
        train_sac_expert(SACExpertConfig(task="Door", episodes=1, horizon=10, hidden=16,
                                         batch_size=8, warmup_steps=5, eval_every=0,
                                         controller=setting),
                         default_directory(), checkpoint_minutes=0)
    report = run_cells(cells, store=store, cache=tmp_path / "runs", progress=False,
                       domains={xd.DOMAIN.name: xd.DOMAIN})
    assert report.ok, report.summary()
    table = build_table(xd.DOMAIN, store, "sactiny")
    assert "SAC agent's deterministic" in table.normalisation
    original = load_expert(default_directory() / "Door" / "expert.pt")
    reference = deploy(original, "Door", "original", 1, eval_seed(0), 10).returns.mean()
    rec = next(r for r in store.records(xd.DOMAIN.name, "sactiny")
               if r.cell.entry == ("combined", "HIL"))
    assert rec.outcome.reference == pytest.approx(float(reference))
    assert rec.outcome.metrics["transitions"] == 30
    # HIL clones the SAC experts' own deterministic commands, block by block.
    combined = xd.DOMAIN.dataset("combined", _context(tmp_path, "sactiny", cells[0]))
    first = original.act(combined.observations[:1].astype(np.float32), deterministic=True)
    np.testing.assert_allclose(combined.commands[0], np.asarray(first).ravel(), atol=1e-6)


def _context(tmp_path, preset, cell):
    from ohio_opt.experiments import CellContext

    return CellContext(cell, xd.DOMAIN.preset(preset), root=tmp_path / "runs")
