"""robosuite Tables 2 and 3: targets, training, deployment through the core, resuming."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ohio_opt.errors import InputError
from ohio_opt.experiments import CellOutcome, Store, build_table, render_markdown, run_cells
from ohio_opt.problems.paper import TABLE2
from ohio_opt.problems.robosuite import RobosuiteEnv, collect, episode_success
from ohio_opt.problems.robosuite import experiment as ex


@pytest.fixture(scope="module")
def lift_data():
    env = RobosuiteEnv("Lift", seed=0, horizon=20)
    parts = [collect(env, 1, noise=n, seed=i) for i, n in enumerate((0.0, 0.3))]
    env.close()
    return ex.concatenate(parts, {"domain": "robosuite/Lift"})


def test_concatenate_renumbers_episodes(lift_data):
    assert len(lift_data) == 40
    assert lift_data.episode.tolist() == [0] * 20 + [1] * 20
    assert len(episode_success(lift_data)) == 2
    with pytest.raises(InputError, match="same fields"):
        ex.concatenate([lift_data, ex.Trajectories(
            lift_data.observations, lift_data.actions, lift_data.rewards,
            lift_data.terminals, lift_data.timeouts, lift_data.next_observations)], {})


def test_training_targets(lift_data):
    raw = ex.training_targets(lift_data, "IQL")
    assert np.array_equal(raw["actions"], np.clip(lift_data.commands, -1, 1))
    ohio = ex.training_targets(lift_data, "OHIO")
    assert ohio["actions"].shape == (40, 7)
    assert np.array_equal(ohio["actions"][:, 6], lift_data.commands[:, 6])
    # Under the data's own controller the recovered goals are the sent commands (where the
    # inverse converged); under the modified damping they are not.
    ok = ohio["residual"] < 1e-6
    assert ok.mean() > 0.8
    assert np.abs(ohio["actions"][ok, :6] - raw["actions"][ok, :6]).max() < 1e-5
    damped = ex.training_targets(lift_data, "OHIO", ex.CONTROLLER_SETTINGS["modified damping"])
    assert np.abs(damped["actions"][:, :6] - raw["actions"][:, :6]).max() > 0.05
    observed = ex.training_targets(lift_data, "Observed State")
    assert observed["actions"].shape == (40, 7)
    assert np.all(np.abs(observed["actions"]) <= 1)
    with pytest.raises(InputError, match="column"):
        ex.training_targets(lift_data, "HRL")


def test_deploy_sends_the_goal_to_the_env_osc():
    goal = np.array([0.2, -0.3, 1.0, 0.1, 0.0, -0.2, -1.0])
    result = ex.deploy(lambda obs: goal, "Lift", "modified damping", 1, seed=3, horizon=10)
    assert result.lengths.tolist() == [10]
    # The same commands sent straight to robosuite give the same return: the agent's goal
    # reached the env's OSC unchanged, under the row's gains.
    env = RobosuiteEnv("Lift", ex.CONTROLLER_SETTINGS["modified damping"], horizon=10, seed=3)
    env.reset(seed=3)
    total = sum(env.step(goal)[1] for _ in range(10))
    env.close()
    assert result.returns[0] == pytest.approx(total, rel=1e-12)
    assert ex.EnvOSC()(np.zeros(18), np.full(7, 3.0)).tolist() == [1.0] * 7


def test_config_refuses_bad_values():
    with pytest.raises(InputError, match="iql_steps"):
        ex.TableConfig(iql_steps=0)
    with pytest.raises(InputError, match="horizon"):
        ex.TableConfig(horizon=501)
    with pytest.raises(InputError, match="noise_levels"):
        ex.TableConfig(noise_levels=(-0.1,))


def test_grid_matches_the_paper_tables():
    cells = ex.DOMAIN.cells("reduced")
    keys = {(c.dataset, c.column) for c in cells}
    assert set(ex.PAPER_TABLE) <= keys
    assert ("modified damping", "Lift Observed State") not in keys
    # seeds x (rows x IQL/OHIO/expert + Observed State and HRL under the original
    # controller + the reduced-data row's Door OHIO and HRL-joint)
    assert len(cells) == 3 * (3 * 6 + 2 + 4 + 2)
    assert ("modified stiffness", "Door HRL-joint") not in keys
    assert {c.column for c in cells if c.dataset == ex.REDUCED_DATA} == {
        "Door OHIO", "Door HRL-joint"}
    assert ("original", "Lift HRL-reduced") in keys
    assert len({c.id for c in cells}) == len(cells)


def test_quick_cells_on_the_runner(tmp_path, monkeypatch):
    trained = []
    real = ex.train_iql

    def counting(*args, **kwargs):
        trained.append(args[1])
        return real(*args, **kwargs)

    monkeypatch.setattr(ex, "train_iql", counting)
    store = Store(tmp_path / "results")
    cells = ex.DOMAIN.cells("quick", rows=["original", "modified damping"],
                            columns=["Lift IQL", "Lift OHIO"])
    report = run_cells(cells, store=store, cache=tmp_path / "cache", progress=False,
                       domains={"robosuite": ex.DOMAIN})
    assert report.ok, report.summary()
    assert len(report.done) == 4
    # One IQL policy on the raw commands serves both rows; OHIO trains one per controller.
    assert len(trained) == 3
    table = build_table(ex.DOMAIN, store, "quick")
    assert np.isfinite(table.get("modified damping", "Lift OHIO").mean)
    text = render_markdown(table)
    assert str(TABLE2[("modified damping", "Lift OHIO")]) in text
    again = run_cells(cells, store=store, cache=tmp_path / "cache", progress=False,
                      domains={"robosuite": ex.DOMAIN})
    assert len(again.skipped) == 4 and len(trained) == 3


@pytest.mark.slow
def test_example_prints_the_table(tmp_path):
    # The script is named like the package: it must still import the installed robosuite.
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, str(root / "examples" / "robosuite.py"), "--quick", "--rows",
         "original", "--columns", "Lift IQL", "Lift OHIO", "--results",
         str(tmp_path / "results"), "--cache", str(tmp_path / "cache"), "--out",
         str(tmp_path)], capture_output=True, text=True, timeout=600, cwd=root)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "| original |" in out.stdout and str(TABLE2[("original", "Lift OHIO")]) in out.stdout
    assert len(list((tmp_path / "results" / "robosuite" / "quick").glob("*.json"))) == 2


def test_claims_read_the_table(tmp_path):
    store = Store(tmp_path)
    scores = {"Lift IQL": 80.0, "Door IQL": 90.0, "Lift OHIO": 85.0, "Door OHIO": 50.0,
              "Lift Observed State": 3.0, "Door Observed State": 30.0,
              "Lift HRL-reduced": 1.0, "Door HRL-reduced": 2.0, "Lift HRL-joint": 70.0,
              "Door HRL-joint": 60.0}
    for cell in ex.DOMAIN.cells("quick"):
        value = scores.get(cell.column, 100.0)
        if cell.dataset == "modified damping" and cell.column.endswith("IQL"):
            value = 20.0
        if cell.dataset == ex.REDUCED_DATA:
            value = {"Door OHIO": 67.0, "Door HRL-joint": 62.0}[cell.column]
        store.save(cell, CellOutcome(scores=[value, value], reference=100.0), 1.0)
    checks = ex.robosuite_claims(build_table(ex.DOMAIN, store, "quick"))
    # The quick preset's seeds and no convergence verdict: every verdict is undetermined;
    # the point estimates lean as below, and every claim holds on the paper's numbers.
    assert {c.verdict for c in checks} == {"undetermined"}
    assert {c.paper_verdict for c in checks} == {"holds"}
    claims = {c.claim.split(" (")[0]: c.lean for c in checks}
    assert claims["Lift: OHIO ≈ IQL under the original controller"] is True  # 85 vs 80
    assert claims["Door: OHIO ≈ IQL under the original controller"] is False  # 50 vs 90
    # Lift: OHIO keeps 85 and stays above IQL's 80; Door: IQL keeps its 90 (no collapse).
    assert claims["Lift: under the modified stiffness OHIO keeps its level and stays above "
                  "IQL"] is True
    assert claims["Door: under the modified stiffness OHIO keeps its level while IQL "
                  "collapses"] is False
    assert claims["Lift: under the modified damping OHIO keeps its level while IQL "
                  "collapses"] is True  # OHIO 85 -> 85, IQL 80 -> 20
    assert claims["Observed State and the reduced-goal HRL fail"] is False
    assert claims["Lift: OHIO beats a working joint-goal HRL"] is True
    assert claims["Door: OHIO beats a working joint-goal HRL"] is False
    # Door's gap: -10 on the full data, +5 on the reduced data (HRL-joint working at 62).
    assert claims["Door: OHIO beats a working joint-goal HRL by more on reduced data"] is True


def _sac_preset(**sizes):
    from ohio_opt.experiments import Preset

    base = {"data": "sac", "iql": "research", "relabel_starts": "single",
            "episodes_per_level": 2, "horizon": 12, "iql_steps": 4, "eval_episodes": 1,
            "hidden": 16, "low_level_steps": 5, "reduced_episodes_per_level": 1,
            "validation_episodes": 1, "validation_points": 2}
    return Preset("sactiny", {**base, **sizes}, seeds=(0,))


def test_sac_data_cells_read_the_replay_and_normalise_by_the_sac_agent(tmp_path, monkeypatch):
    from ohio_opt.problems.robosuite.sac_experts import (
        SACExpertConfig,
        default_directory,
        load_expert,
        replay_trajectories,
        train_sac_expert,
    )

    monkeypatch.setenv("OHIO_CACHE", str(tmp_path / "cache"))
    monkeypatch.setitem(ex.DOMAIN.presets, "sactiny", _sac_preset())
    cells = ex.DOMAIN.cells("sactiny", rows=["original", "modified stiffness"],
                            columns=["Lift OHIO", "Lift expert"])
    store = Store(tmp_path / "results")
    # Before the SAC expert exists the cells fail with the command that trains it.
    report = run_cells(cells[:1], store=store, cache=tmp_path / "runs", progress=False,
                       domains={"robosuite": ex.DOMAIN})
    assert not report.ok and "sac_experts --task Lift" in report.summary()
    cfg = SACExpertConfig(task="Lift", episodes=3, horizon=12, hidden=16, batch_size=8,
                          warmup_steps=20, eval_every=0)
    folder = train_sac_expert(cfg, default_directory(), checkpoint_minutes=0)
    report = run_cells(cells, store=store, cache=tmp_path / "runs", progress=False,
                       domains={"robosuite": ex.DOMAIN})
    assert report.ok, report.summary()
    table = build_table(ex.DOMAIN, store, "sactiny")
    assert "online SAC agent's deterministic" in table.normalisation
    # The reference is the SAC agent's own deterministic return under the original OSC.
    sac_return = ex.deploy(load_expert(folder / "expert.pt"), "Lift", "original", 1,
                           ex.eval_seed(0), 12).returns
    rec = next(r for r in store.records("robosuite", "sactiny")
               if r.cell.column == "Lift expert" and r.cell.dataset == "original")
    assert rec.outcome.reference == pytest.approx(float(sac_return.mean()))
    assert table.get("original", "Lift expert").mean == pytest.approx(100.0)
    ohio = next(r for r in store.records("robosuite", "sactiny")
                if r.cell.column == "Lift OHIO" and r.cell.dataset == "original")
    assert ohio.outcome.metrics["transitions"] == len(replay_trajectories(folder)) == 36
    assert len(ohio.outcome.metrics["dataset"]["replay_sha256"]) == 64
    # The relabellings of the replay kept their chunks (a long one resumes there).
    assert len(list((tmp_path / "runs").rglob("progress/*/manifest.json"))) == 2


def test_sac_data_choices_are_validated():
    with pytest.raises(InputError, match="data must be one of sac, scripted"):
        ex.TableConfig(data="replay")
    with pytest.raises(InputError, match="iql must be one of"):
        ex.TableConfig(iql="tuned")
    with pytest.raises(InputError, match="relabel_starts"):
        ex.TableConfig(relabel_starts="many")
    cfg = ex.config_of(ex.PRESETS["sac"])
    assert (cfg.data, cfg.iql, cfg.relabel_starts) == ("sac", "research", "single")
    assert ex.IQL_CHOICES["research"]["Door"]["temperature"] == 0.1
    assert ex.IQL_CHOICES["paper"]["Door"]["temperature"] == 1.0
    agent = ex.train_iql({"observations": np.zeros((8, 3)), "actions": np.zeros((8, 7)),
                          "rewards": np.zeros(8), "next_observations": np.zeros((8, 3)),
                          "terminals": np.zeros(8), "timeouts": np.zeros(8)},
                         "Door", 0, 1, {"network": {"hidden_dims": (8, 8)}},
                         settings="research")
    assert (agent.config.discount, agent.config.temperature) == (0.99, 0.1)
    assert (agent.config.batch_size, agent.config.value_target) == (256, "state")
    # The research code's loop: batches of 100, V and advantages from Q̄(s', a).
    loop = ex.train_iql({"observations": np.zeros((8, 3)), "actions": np.zeros((8, 7)),
                         "rewards": np.zeros(8), "next_observations": np.zeros((8, 3)),
                         "terminals": np.zeros(8), "timeouts": np.zeros(8)},
                        "Door", 0, 1, {"network": {"hidden_dims": (8, 8)}},
                        settings="research-loop")
    assert (loop.config.batch_size, loop.config.value_target) == (100, "next_state")
    assert loop.config.temperature == 0.1
    assert ex.config_of(ex.PRESETS["sac-loop"]).iql == "research-loop"
    with pytest.raises(InputError, match="settings"):
        ex.train_iql({}, "Door", 0, 1, settings="mine")


def test_reduced_sac_data_keeps_every_stage_of_training(lift_data):
    sac_like = ex.Trajectories(**{k: np.concatenate([lift_data[k]] * 3) for k in
                                  lift_data.fields if k != "episode"},
                               episode=np.repeat(np.arange(6), 20), metadata={})
    cut = ex.reduced_dataset(sac_like, 1, block=3)
    assert cut.episode.tolist() == [0] * 20 + [1] * 20
    assert np.array_equal(cut.observations[20:], sac_like.observations[60:80])
    assert cut.metadata["block"] == 3 and cut.metadata["kept_per_block"] == 1


def test_reduced_dataset_refuses_a_bad_block_before_cutting():
    # Before: block=0 read "keep must be an integer in [1, 0]", a float block cut by a
    # fractional modulus, and data without episodes_per_level raised a KeyError.
    zeros = np.zeros((6, 1))
    traj = ex.Trajectories(observations=zeros, actions=zeros, rewards=np.zeros(6),
                           next_observations=zeros, terminals=np.zeros(6, bool),
                           timeouts=np.tile([False, True], 3),
                           episode=np.repeat(np.arange(3), 2), metadata={})
    for block in (0, 2.5, True):
        with pytest.raises(InputError, match=r"block must be a positive integer \(episodes"):
            ex.reduced_dataset(traj, 1, block=block)
    with pytest.raises(InputError, match="pass block="):
        ex.reduced_dataset(traj, 1)
    with pytest.raises(InputError, match=r"keep must be a positive integer, got 0"):
        ex.reduced_dataset(traj, 0, block=3)
    with pytest.raises(InputError, match=r"keep must be an integer in \[1, 3\], got 4"):
        ex.reduced_dataset(traj, 4, block=3)


def test_deploy_refuses_an_unknown_setting_or_task_before_building_an_environment():
    # Before: a KeyError('stiff') from inside evaluate's environment factory.
    def still(observation):
        return np.zeros(7)

    with pytest.raises(InputError, match="setting must be one of 'original'.*got 'stiff'"):
        ex.deploy(still, "Lift", "stiff", 1, 0)
    with pytest.raises(InputError, match="setting must be one of"):
        ex.expert_reference("Lift", "stiff", 1, 0)
    with pytest.raises(InputError, match="task must be one of Lift, Door; got 'Can'"):
        ex.deploy(still, "Can", "original", 1, 0)
