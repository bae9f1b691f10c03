"""robosuite Lift and Door: environments, experts, collection, the OSC's inverse."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import ohio_opt as oo
from ohio_opt.errors import InputError
from ohio_opt.problems.robosuite import (
    CONTROLLER_SETTINGS,
    SEED_STRIDE,
    SUBSTEPS,
    RobosuiteEnv,
    collect,
    controller_state,
    episode_success,
    make_expert,
    observed_state_goals,
    osc_inverse,
    relabel_osc,
    window_params,
)


@pytest.fixture(scope="module")
def lift():
    env = RobosuiteEnv("Lift", seed=0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def noisy_lift(lift):
    return collect(lift, 1, noise=0.3, seed=1, steps=40)


@pytest.mark.parametrize("task, n_obs", [("Lift", 35), ("Door", 39)])
def test_env_steps(task, n_obs):
    env = RobosuiteEnv(task, horizon=3, seed=0)
    obs, info = env.reset(seed=4)
    again, _ = env.reset(seed=4)
    assert obs.shape == (n_obs,) and np.array_equal(obs, again)
    assert info["initial_joints"].shape == (7,)
    for t in range(3):
        nxt, reward, terminated, truncated, step = env.step(np.zeros(7))
        assert step["substep_states"].shape == (SUBSTEPS, 18)
        assert step["torques"].shape == (SUBSTEPS, 7)
        assert np.isfinite(reward) and not terminated and truncated == (t == 2)
    with pytest.raises(InputError, match="shape"):
        env.step(np.zeros(6))
    env.close()


def test_observation_is_the_next_steps_first_substep(lift):
    obs, _ = lift.reset(seed=2)
    for _ in range(3):
        nxt, _, _, _, step = lift.step(np.full(7, 0.2))
        assert np.array_equal(step["substep_states"][0], controller_state(obs))
        obs = nxt


def test_bad_arguments():
    with pytest.raises(InputError, match="task"):
        RobosuiteEnv("Stack")
    with pytest.raises(InputError, match="noise"):
        make_expert(RobosuiteEnv("Lift", horizon=2), noise=-1.0)


def test_lift_expert_lifts(lift):
    traj = collect(lift, 1, seed=3, steps=200)
    assert episode_success(traj).tolist() == [True]
    assert traj.actions.shape == (200, SUBSTEPS * 7)
    assert traj.substep_states.shape == (200, SUBSTEPS, 18)
    assert traj.metadata["controller"]["kp"] == [150.0] * 6


def test_door_expert_opens_the_door():
    env = RobosuiteEnv("Door", seed=0)
    traj = collect(env, 1, seed=2, steps=380)
    env.close()
    assert episode_success(traj).tolist() == [True]
    hinge = traj.observations[:, 31]  # object-state: the hinge angle after 6 + 1 entries
    assert hinge.max() > 0.29


def test_door_expert_opens_the_door_under_modified_damping():
    # The overdamped OSC moves the hand three times slower per command; the script's
    # standoff, lead, press and pull adapt to the damping ratio. Without the adaptation
    # (zeta taken as 1) the same episode ends with the door shut.
    env = RobosuiteEnv("Door", CONTROLLER_SETTINGS["modified damping"], seed=0)
    opened = []
    for adapt in (True, False):
        obs, _ = env.reset(seed=100 * SEED_STRIDE + 2)
        expert = make_expert(env)
        expert.reset(obs)
        if not adapt:
            expert.zeta = 1.0
        success = False
        for _ in range(500):
            obs, _, _, _, info = env.step(expert.act(obs))
            success = success or info["success"]
        opened.append(success)
    env.close()
    assert opened == [True, False]


def test_relabel_recovers_the_commands(noisy_lift):
    inverse = osc_inverse()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", oo.IdentifiabilityWarning)
        ds = relabel_osc(noisy_lift, inverse, progress=False)
    truth = np.clip(noisy_lift.commands[ds.start_index, :6], -1, 1)
    err = np.abs(ds.goals - truth).max(axis=1)
    # Exact up to robosuite's float32 rotation, except where clipping hides the command.
    assert np.median(err) < 1e-6 and np.mean(err < 1e-6) >= 0.9
    assert np.allclose(ds.actions, ds.goals)
    observed = observed_state_goals(noisy_lift)
    assert observed.shape == (len(noisy_lift), 6)
    assert np.abs(observed - np.clip(noisy_lift.commands[:, :6], -1, 1)).mean() > 0.1


def test_modified_controller_goals_reproduce_the_torques(noisy_lift):
    gains = CONTROLLER_SETTINGS["modified damping"]
    inverse = osc_inverse(gains)
    rows = np.arange(0, 40, 4)
    x = controller_state(noisy_lift.observations[rows])
    params = window_params(noisy_lift, rows)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", oo.IdentifiabilityWarning)
        res = inverse.solve(x, actions=noisy_lift.actions[rows], params=params)
    truth = np.clip(noisy_lift.commands[rows, :6], -1, 1)
    assert np.abs(res.goals - truth).max() > 0.05  # other gains need other commands
    fit = np.linalg.norm(inverse.forward(x, res.goals, params=params)
                         - noisy_lift.actions[rows], axis=1)
    assert np.array_equal(fit < 1e-3, np.asarray(res.residual) < 1e-3)


def test_wider_command_range_recovers_larger_pose_offsets():
    # Data under a controller whose unit command moves twice as far: its inverse recovers
    # the sent commands; the default range cannot reproduce those torques.
    gains = CONTROLLER_SETTINGS["modified damping"]
    env = RobosuiteEnv("Lift", gains, seed=0, horizon=12, output_max=2.0)
    traj = collect(env, 1, noise=0.3, seed=1)
    env.close()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", oo.IdentifiabilityWarning)
        wide = relabel_osc(traj, osc_inverse(gains, output_max=2.0), progress=False)
        narrow = relabel_osc(traj, osc_inverse(gains), progress=False)
    truth = np.clip(traj.commands[wide.start_index, :6], -1, 1)
    err = np.abs(wide.goals - truth).max(axis=1)
    assert np.mean(err < 1e-6) >= 0.9
    assert np.mean(np.asarray(narrow.residual) > 1e-3) >= 0.5


@pytest.mark.parametrize("task", ["Lift", "Door"])
def test_observables_left_out_do_not_change_the_steps(task):
    # The env switches off robosuite's observables it does not read; with all of them on
    # again the observations, rewards and per-substep records are the same, bit for bit.
    lean, full = RobosuiteEnv(task, horizon=8, seed=2), RobosuiteEnv(task, horizon=8, seed=2)
    raw = full.robosuite_env
    off = [name for name, o in raw._observables.items() if not o.is_enabled()]
    assert "robot0_joint_pos_cos" in off and "robot0_eef_pos" not in off
    for name in off:
        raw.modify_observable(name, "enabled", True)
    rng = np.random.default_rng(0)
    for env in (lean, full):
        env.reset(seed=5)
    for _ in range(8):
        a = rng.uniform(-1, 1, lean.action_space.shape)
        (o1, r1, *_, i1), (o2, r2, *_, i2) = lean.step(a), full.step(a)
        assert np.array_equal(o1, o2) and r1 == r2 and i1["success"] == i2["success"]
        for key in ("substep_states", "torques"):
            assert i1[key].shape == (SUBSTEPS, 18 if key == "substep_states" else 7)
            assert np.array_equal(i1[key], i2[key])
    for env in (lean, full):
        env.close()
