"""robosuite Tables 2 and 3: targets, training, deployment through the core, resuming."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from ohio_opt.errors import InputError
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
    with pytest.raises(InputError, match="tasks"):
        ex.TableConfig(tasks=("Stack",))
    with pytest.raises(InputError, match="iql_steps"):
        ex.TableConfig(iql_steps=0)
    with pytest.raises(InputError, match="horizon"):
        ex.TableConfig(horizon=501)


def test_quick_run_resumes_and_prints_the_paper(tmp_path, monkeypatch):
    cfg = replace(ex.QUICK, tasks=("Lift",), settings=("original", "modified damping"),
                  columns=("IQL", "OHIO"), horizon=15)
    run = ex.run_task("Lift", cfg, tmp_path)
    assert set(run["cells"]) == {"IQL_original_seed0", "IQL_modified_damping_seed0",
                                 "OHIO_original_seed0", "OHIO_modified_damping_seed0"}
    summary = ex.summarise(run)
    assert summary[("original", "expert")][0] == pytest.approx(100.0)
    assert all(np.isfinite(v[0]) for v in summary.values())

    def no_training(*args, **kwargs):
        raise AssertionError("a finished cell was trained again")

    monkeypatch.setattr(ex, "train_iql", no_training)
    again = ex.run_task("Lift", cfg, tmp_path)
    assert {k: v["score"] for k, v in again["cells"].items()} == {
        k: v["score"] for k, v in run["cells"].items()}
    table = ex.markdown_tables({"Lift": again})
    assert str(TABLE2[("modified damping", "Lift OHIO")]) in table
    assert "Lift" in table and "expert" in table
