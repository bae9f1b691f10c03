"""robosuite Table 3's HRL baselines: torque env, hindsight goals, learned low level, cells."""

from __future__ import annotations

import numpy as np
import pytest

from ohio_opt.errors import InputError
from ohio_opt.experiments import Store, build_table, run_cells
from ohio_opt.problems.paper import TABLE3
from ohio_opt.problems.robosuite import RobosuiteEnv, collect, hrl
from ohio_opt.problems.robosuite import experiment as ex
from ohio_opt.problems.robosuite.collect import SEED_STRIDE


@pytest.fixture(scope="module")
def lift_episode():
    env = RobosuiteEnv("Lift", seed=0, horizon=40)
    traj = collect(env, 1, noise=0.3, seed=5)
    env.close()
    return traj


def test_torque_env_replays_the_logged_torques(lift_episode):
    # robosuite's JOINT_TORQUE controller with the logged OSC torques at every substep
    # retraces the logged episode exactly: the torques reach MuJoCo unchanged, substep by
    # substep, without robosuite's gravity compensation added.
    env = hrl.TorqueEnv("Lift", seed=0, horizon=40)
    obs, _ = env.reset(seed=5 * SEED_STRIDE)
    assert np.array_equal(obs, lift_episode.observations[0])
    for t in range(10):
        action = np.concatenate([lift_episode.actions[t], lift_episode.commands[t, 6:]])
        obs, reward, _, _, info = env.step(action)
        assert np.array_equal(info["torques"].ravel(), lift_episode.actions[t])
        assert np.array_equal(info["substep_states"], lift_episode.substep_states[t])
        assert np.array_equal(obs, lift_episode.next_observations[t])
        assert reward == lift_episode.rewards[t]
    with pytest.raises(InputError, match="36"):
        env.step(np.zeros(8))
    env.close()


def test_hindsight_goals_and_targets(lift_episode):
    joint = hrl.hindsight_goals(lift_episode, "joint")
    assert np.allclose(joint, lift_episode.next_observations[:, :7]
                       - lift_episode.observations[:, :7])
    reduced = hrl.hindsight_goals(lift_episode, "reduced")
    assert reduced.shape == (40, 6)
    assert np.allclose(reduced[:, :3], lift_episode.next_observations[:, 18:21]
                       - lift_episode.observations[:, 18:21])
    # The reduced goal of a transition to itself is zero.
    same = hrl._goals_between(lift_episode.observations[:3], lift_episode.observations[:3],
                              "reduced")
    assert np.abs(same).max() < 1e-12
    data, scale = hrl.hrl_targets(lift_episode, "joint")
    assert data["actions"].shape == (40, 8)
    assert np.abs(data["actions"]).max() <= 1.0
    assert np.allclose(data["actions"][:, :7] * scale, joint)
    assert np.array_equal(data["actions"][:, 7], lift_episode.commands[:, 6])
    with pytest.raises(InputError, match="goal kind"):
        hrl.hindsight_goals(lift_episode, "pose")


def test_low_level_learns_the_torques(lift_episode):
    low, fit = hrl.train_low_level(lift_episode, "joint", 0, 300, hidden=64, holdout=0.0)
    # Fitted on the batch, it reproduces the logged torques far better than predicting zero.
    assert fit["ratio"] < 0.3, fit
    goals = hrl.hindsight_goals(lift_episode, "joint")
    again = hrl.low_level_fit(low, lift_episode.observations, goals, lift_episode.actions)
    assert again == pytest.approx(fit)
    action = low.evaluate(lift_episode.observations[:2],
                          np.hstack([goals[:2], [[0.5], [-2.0]]]))
    assert action.shape == (2, 36)
    assert action[:, 35].tolist() == [0.5, -1.0]
    assert np.all(np.abs(action[:, :35]) <= np.tile([80.0] * 5 + [12.0] * 2, 5))
    with pytest.raises(InputError, match="shape"):
        low.evaluate(lift_episode.observations[:2], goals[:2])
    with pytest.raises(InputError, match="steps"):
        hrl.train_low_level(lift_episode, "joint", 0, 0)


def test_hrl_agent_drives_the_torque_env(lift_episode):
    low, _ = hrl.train_low_level(lift_episode, "reduced", 1, 20, hidden=32)
    goal = np.array([0.3, -0.2, 0.1, 0.0, 0.5, -0.5, 1.0])
    result = hrl.deploy_hrl(lambda obs: goal, low, "Lift", 1, seed=3, horizon=6)
    assert result.lengths.tolist() == [6]
    # The same goal decoded and sent through the low level by hand gives the same return.
    env = hrl.TorqueEnv("Lift", seed=3, horizon=6)
    obs, _ = env.reset(seed=3)
    total = 0.0
    natural = np.concatenate([goal[:6] * low.scale, goal[6:]])
    for _ in range(6):
        obs, reward, *_ = env.step(low.evaluate(obs[None], natural[None])[0])
        total += reward
    env.close()
    assert result.returns[0] == pytest.approx(total, rel=1e-9)
    retrace = hrl.track_episode(low, lift_episode, 0, env_seed=0, reset_seed=5 * SEED_STRIDE)
    assert set(retrace) == {"return", "success", "max_joint_gap", "logged_return",
                            "logged_success"}
    assert retrace["logged_return"] == pytest.approx(lift_episode.rewards.sum())


def test_reduced_dataset_keeps_every_level():
    env = RobosuiteEnv("Lift", seed=0, horizon=5)
    parts = [collect(env, 3, noise=n, seed=i) for i, n in enumerate((0.0, 0.5))]
    env.close()
    full = ex.concatenate(parts, {"episodes_per_level": 3, "domain": "robosuite/Lift"})
    cut = ex.reduced_dataset(full, 2)
    assert len(cut) == 20
    assert cut.episode.tolist() == np.repeat(np.arange(4), 5).tolist()
    kept = np.isin(full.episode, [0, 1, 3, 4])
    assert np.array_equal(cut.actions, full.actions[kept])
    assert cut.metadata["episodes_per_level"] == 2
    with pytest.raises(InputError, match="keep"):
        ex.reduced_dataset(full, 4)


def test_table3_cells_on_the_runner(tmp_path):
    cells = ex.DOMAIN.cells("quick", rows=["original"],
                            columns=["Lift HRL-joint", "Lift HRL-reduced"])
    assert len(cells) == 2
    store = Store(tmp_path / "results")
    report = run_cells(cells, store=store, cache=tmp_path / "cache", progress=False,
                       domains={"robosuite": ex.DOMAIN})
    assert report.ok, report.summary()
    table = build_table(ex.DOMAIN, store, "quick")
    entry = table.get("original", "Lift HRL-joint")
    assert entry is not None and np.isfinite(entry.mean)
    record = next(r for r in store.records("robosuite", "quick")
                  if r.cell.column == "Lift HRL-joint")
    assert record.outcome.metrics["low_level_holdout"]["rmse"] > 0
    assert "low_level_retrace" in record.outcome.metrics
    text = ex.table3_markdown(table)
    lift = next(line for line in text.splitlines() if line.startswith("| Lift |"))
    assert f"{entry.text()} ({TABLE3[('Lift', 'HRL joint goal')]})" in lift
    assert "– (0.1 ± 0.0)" in lift  # Observed State: not run here, the paper's beside it
    cut = next(line for line in text.splitlines() if line.startswith("| Door reduced data |"))
    assert cut.count("–") == 4  # no OHIO / HRL-joint here; no Observed State / reduced goal
    assert ex.PAPER_TABLE[("original", "Lift HRL-joint")] == TABLE3[("Lift", "HRL joint goal")]
    assert ex.PAPER_TABLE[(ex.REDUCED_DATA, "Door HRL-joint")] == TABLE3[
        ("Door reduced data", "HRL joint goal")]
