"""Online SAC experts on robosuite: resumable training whose replay buffer is the dataset."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ohio_opt.errors import InputError
from ohio_opt.problems.robosuite import SUBSTEPS, controller_state
from ohio_opt.problems.robosuite.sac_experts import (
    REPLAY_FIELDS,
    SACExpertConfig,
    _Run,
    export_results,
    load_expert,
    read_curve,
    replay_checksums,
    replay_trajectories,
    sac_config,
    train_sac_expert,
)

HORIZON = 12
TINY = SACExpertConfig(task="Lift", episodes=5, horizon=HORIZON, hidden=16, batch_size=8,
                       warmup_steps=20, eval_every=2, eval_episodes=1)


def _parameters(sac) -> dict[str, torch.Tensor]:
    return {f"{m}.{k}": v for m in ("actor", "critic", "critic_target")
            for k, v in getattr(sac, m).state_dict().items()}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    root = tmp_path_factory.mktemp("whole")
    return train_sac_expert(TINY, root, checkpoint_minutes=0)


def test_paper_settings():
    cfg = SACExpertConfig(task="Door")
    assert cfg.episodes == 1500 and SACExpertConfig().episodes == 2000
    sac = sac_config(cfg)
    assert (sac.actor_learning_rate, sac.critic_learning_rate, sac.discount) == (1e-3, 1e-3, 0.97)
    assert (sac.batch_size, sac.temperature, sac.target_update_rate) == (100, 0.3, 0.005)
    assert sac.network.hidden_dims == (256, 256) and sac.replay_capacity == 1500 * 500
    # tuned from 0.3 toward -dim A by default; the paper's fixed 0.3 on request
    assert sac.autotune_temperature and sac.target_entropy is None
    assert not sac_config(SACExpertConfig(fixed_temperature=True)).autotune_temperature


def test_replay_is_every_transition_with_the_inverse_fields(uninterrupted):
    traj = replay_trajectories(uninterrupted)
    n = TINY.episodes * HORIZON
    assert len(traj.rewards) == n
    assert traj.actions.shape == (n, SUBSTEPS * 7) and traj.commands.shape == (n, 7)
    assert traj.substep_states.shape == (n, SUBSTEPS, 18)
    assert traj.initial_joints.shape == (n, 7)
    # the state the controller read at the first substep is the observation's
    np.testing.assert_array_equal(traj.substep_states[:, 0], controller_state(traj.observations))
    # consecutive steps chain inside an episode; the last one times out
    same = np.diff(traj.episode) == 0
    np.testing.assert_array_equal(traj.next_observations[:-1][same], traj.observations[1:][same])
    assert traj.timeouts.sum() == TINY.episodes and traj.timeouts[HORIZON - 1]
    assert not traj.terminals.any()
    assert np.all(np.abs(traj.commands) <= 1)
    # after the warmup the commands come from the policy, not the uniform draws
    curve = read_curve(uninterrupted)
    assert [r["episode"] for r in curve] == [1, 2, 3, 4, 5]
    assert curve[-1]["updates"] == n - TINY.warmup_steps + 1
    assert np.isfinite(curve[1]["eval_return"]) and np.isnan(curve[0]["eval_return"])
    np.testing.assert_allclose([r["return"] for r in curve],
                               traj.rewards.reshape(-1, HORIZON).sum(1))
    # the temperature is tuned: it moves away from 0.3 once updates run
    assert curve[0]["temperature"] == pytest.approx(0.3) and np.isnan(curve[0]["entropy"])
    assert curve[-1]["temperature"] != pytest.approx(0.3, abs=1e-6)
    assert np.isfinite(curve[-1]["entropy"]) and np.isfinite(curve[-1]["q_mean"])


def test_killed_and_resumed_run_equals_uninterrupted(tmp_path, uninterrupted):
    # killed mid-episode 4 (steps 36-47), after the checkpoint of episode 3
    train_sac_expert(TINY, tmp_path, checkpoint_minutes=0, stop_after_steps=3 * HORIZON + 5)
    part = replay_trajectories(tmp_path / "Lift")
    assert len(part.rewards) == 3 * HORIZON
    train_sac_expert(TINY, tmp_path, checkpoint_minutes=0)
    a, b = replay_trajectories(uninterrupted), replay_trajectories(tmp_path / "Lift")
    for k in REPLAY_FIELDS:
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
    assert replay_checksums(uninterrupted) == replay_checksums(tmp_path / "Lift")
    pa = _parameters(load_expert(uninterrupted / "expert.pt"))
    pb = _parameters(load_expert(tmp_path / "Lift" / "expert.pt"))
    for k in pa:
        torch.testing.assert_close(pa[k], pb[k], rtol=0, atol=0, msg=k)
    ca, cb = read_curve(uninterrupted), read_curve(tmp_path / "Lift")
    for ra, rb in zip(ca, cb, strict=True):
        for k in ("return", "updates", "eval_return", "eval_success", "temperature"):
            assert ra[k] == rb[k] or (np.isnan(ra[k]) and np.isnan(rb[k])), k


def test_a_finished_run_extends_with_more_episodes(tmp_path, uninterrupted):
    short = SACExpertConfig(**{**TINY.__dict__, "episodes": 3})
    train_sac_expert(short, tmp_path, checkpoint_minutes=60)
    train_sac_expert(TINY, tmp_path, checkpoint_minutes=60)
    a, b = replay_trajectories(uninterrupted), replay_trajectories(tmp_path / "Lift")
    np.testing.assert_array_equal(a.observations, b.observations)
    with pytest.raises(InputError, match="already holds 5 episodes"):
        train_sac_expert(short, tmp_path)


def test_export(tmp_path, uninterrupted):
    target = export_results(uninterrupted, tmp_path)
    info = json.loads((target / "run.json").read_text())
    assert info["finished"] and info["transitions"] == TINY.episodes * HORIZON
    assert len(info["sessions"]) == 1 and "commit" in info["sessions"][0]
    sums = json.loads((target / "replay_checksums.json").read_text())
    assert sums == json.loads(json.dumps(replay_checksums(uninterrupted)))
    actor = load_expert(target / "actor.pt")
    full = load_expert(uninterrupted / "expert.pt")
    obs = replay_trajectories(uninterrupted).observations[:4].astype(np.float32)
    np.testing.assert_array_equal(actor.act(obs), full.act(obs))


def test_input_validation(tmp_path):
    with pytest.raises(InputError, match="task"):
        SACExpertConfig(task="Stack")
    with pytest.raises(InputError, match="episodes"):
        SACExpertConfig(episodes=0)
    with pytest.raises(InputError, match="discount"):
        SACExpertConfig(discount=1.5)
    with pytest.raises(InputError, match="checkpoint_minutes"):
        train_sac_expert(TINY, tmp_path, checkpoint_minutes=-1)
    with pytest.raises(InputError, match="no checkpoint"):
        replay_trajectories(tmp_path)
    train_sac_expert(TINY, tmp_path, checkpoint_minutes=0, stop_after_steps=HORIZON)
    other = SACExpertConfig(**{**TINY.__dict__, "hidden": 32})
    with pytest.raises(InputError, match="settings"):
        train_sac_expert(other, tmp_path)


def test_the_osc_inverse_recovers_the_sac_commands_from_the_replay(uninterrupted):
    import warnings

    import ohio_opt as oo
    from ohio_opt.problems.robosuite import osc_inverse, relabel_osc

    traj = replay_trajectories(uninterrupted)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", oo.IdentifiabilityWarning)
        ds = relabel_osc(traj, osc_inverse(), progress=False)
    truth = traj.commands[ds.start_index, :6]
    err = np.abs(ds.goals - truth).max(axis=1)
    # Exact up to robosuite's float32 rotation, except where the torque clipping hides the
    # command: the uniform and early SAC commands drive some torque to its ±80 N·m limit at
    # a substep of every one of these steps, and 72% of them are still recovered exactly.
    assert np.median(err) < 1e-6 and np.mean(err < 1e-6) >= 0.6, np.mean(err < 1e-6)


def test_an_expert_under_a_modified_controller_has_its_own_folder(tmp_path):
    from ohio_opt.problems.robosuite import CONTROLLER_SETTINGS

    cfg = SACExpertConfig(task="Lift", episodes=1, horizon=HORIZON, hidden=16, batch_size=8,
                          warmup_steps=20, eval_every=0, controller="modified damping")
    folder = train_sac_expert(cfg, tmp_path, checkpoint_minutes=0)
    assert folder.name == "Lift-modified-damping"
    assert json.loads((folder / "settings.json").read_text())["controller"] == "modified damping"
    traj = replay_trajectories(folder)
    damping = CONTROLLER_SETTINGS["modified damping"].as_config()["damping_ratio"]
    assert traj.metadata["controller"]["damping_ratio"] == damping
    assert traj.metadata["controller_setting"] == "modified damping"
    assert export_results(folder, tmp_path / "out").name == "Lift-modified-damping"
    # A run under the original OSC keeps the settings of runs from before the option.
    original = SACExpertConfig(task="Lift", episodes=1, horizon=HORIZON)
    assert original.name == "Lift" and "controller" not in original.resumable_settings()
    with pytest.raises(InputError, match="controller must be one of"):
        SACExpertConfig(controller="stiff")


def test_replay_batches_are_the_rows_of_each_field():
    # One gather of packed rows gives each field's rows, as indexing each field would.
    run, other = _Run(TINY, 6, 3), _Run(TINY, 6, 3)
    rng = np.random.default_rng(0)
    for _ in range(20):
        o, n, a = rng.normal(size=6), rng.normal(size=6), rng.uniform(-1, 1, 3)
        run.add(o.astype(np.float32), n, a.astype(np.float32), float(rng.normal()))
    assert run.size == 20 and run.obs.dtype == np.float32
    state = run.rng.bit_generator.state
    batch = run.sample(8, torch.zeros(8))
    other.rng.bit_generator.state = state
    idx = other.rng.integers(0, 20, 8)
    expected = {"observations": run.obs[idx], "actions": run.actions[idx],
                "rewards": run.rewards[idx], "next_observations": run.next_obs[idx]}
    for key, value in expected.items():
        assert batch[key].is_contiguous() and batch[key].dtype == torch.float32
        assert np.array_equal(batch[key].numpy(), value), key
    assert batch["terminals"].shape == (8,) and not batch["terminals"].any()
