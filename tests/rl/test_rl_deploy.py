"""Action supports, the core env wrappers, batched evaluation and the algorithms' seams."""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import pytest
import torch

import ohio_opt.agent as agent_module
import ohio_opt.datasets as datasets_module
from ohio_opt.agent import ActionSupport, EndToEndAgent, HierarchicalAgent, scale, unscale
from ohio_opt.envs import GoalConditionedEnv, SupportActionEnv
from ohio_opt.errors import DatasetError, InputError
from ohio_opt.evaluate import evaluate
from ohio_opt.rl import BC, CQL, IQL, SAC, BCConfig, IQLConfig, SACConfig
from ohio_opt.rl import pointmass as pm
from ohio_opt.rl.utils import TransitionBuffer


def test_one_scale_with_a_zero_width_guard():
    assert agent_module.scale is datasets_module.scale
    assert agent_module.unscale is datasets_module.unscale
    low, high = np.array([0.0, 2.0]), np.array([4.0, 2.0])  # second bound has zero width
    x = np.array([[1.0, 2.0], [4.0, 2.5]])
    y = scale(x, low, high)
    assert np.all(np.isfinite(y))  # the agent's old copy divided by zero here
    np.testing.assert_array_equal(unscale(y, low, high), x)
    np.testing.assert_allclose(scale([0.0, 4.0], 0.0, 4.0), [-1.0, 1.0])  # lists accepted


@pytest.mark.parametrize(("make", "kind"), [
    (lambda: CQL(None, (3,), (2,)), "interval"),
    (lambda: SAC(None, (3,), (2,)), "interval"),
    (lambda: BC(BCConfig(head="deterministic"), (3,), (2,)), "interval"),
    (lambda: IQL(IQLConfig(head="gaussian"), (3,), (2,)), "interval"),
    (lambda: IQL(IQLConfig(head="dirichlet"), (3,), (2,)), "simplex"),
    (lambda: BC(BCConfig(head="beta"), (3,), (2,), capacity=[2.0, 5.0]), "box"),
])
def test_every_learner_declares_its_action_support(make, kind):
    learner = make()
    support = learner.action_support
    assert support.kind == kind
    obs = np.random.default_rng(0).normal(size=(64, 3)).astype(np.float32)
    # Samples of the Gaussian head may leave [-1, 1] (its targets and mean do not).
    actions = learner.act(obs, deterministic=kind == "interval")
    low, high = support.bounds
    assert np.all(actions >= low - 1e-6) and np.all(actions <= high + 1e-6)
    if kind == "box":
        np.testing.assert_array_equal(high, [2.0, 5.0])
    if kind == "simplex":
        np.testing.assert_allclose(actions.sum(-1), 1.0, rtol=1e-5)


def test_supports_encode_and_decode_natural_values():
    low, high = np.zeros(2), np.array([10.0, 4.0])
    interval = ActionSupport("interval")
    x = np.array([[2.5, 4.0], [10.0, 0.0]])
    np.testing.assert_allclose(interval.encode(x, low, high), [[-0.5, 1.0], [1.0, -1.0]])
    np.testing.assert_allclose(interval.decode([[3.0, -1.0]], low, high), [[10.0, 0.0]])
    for kind in ("simplex", "real"):
        np.testing.assert_array_equal(ActionSupport(kind).encode(x, low, high), x)
        np.testing.assert_array_equal(ActionSupport(kind).decode(x, low, high), x)
    np.testing.assert_array_equal(ActionSupport("box", high).decode(x), x)
    with pytest.raises(InputError, match="pass low and high"):
        interval.encode(x)
    with pytest.raises(InputError, match="upper bound"):
        ActionSupport("box")
    with pytest.raises(InputError, match="unknown support"):
        ActionSupport("cube")  # type: ignore[arg-type]


class Fixed:
    """A policy returning one output, declaring a support."""

    def __init__(self, out, support):
        self.out, self.action_support = np.asarray(out, dtype=np.float32), support

    def act(self, observation, deterministic=True):
        obs = np.asarray(observation)
        return np.broadcast_to(self.out, (*obs.shape[:-1], self.out.size)).copy()


def test_agents_decode_goals_by_the_learners_support():
    low, high = np.zeros(2), np.ones(2)
    shares = Fixed([0.25, 0.75], ActionSupport("simplex"))
    signed = Fixed([-0.5, 0.5], ActionSupport("interval"))

    def ident(state, goal):
        return goal

    # Shares are goals as they are; a tanh output is mapped from [-1, 1].
    np.testing.assert_array_equal(
        HierarchicalAgent(shares, ident, 1, goal_low=low, goal_high=high).step(np.zeros(2)),
        [0.25, 0.75])
    np.testing.assert_array_equal(
        HierarchicalAgent(signed, ident, 1, goal_low=low, goal_high=high).step(np.zeros(2)),
        [0.25, 0.75])
    box = Fixed([3.0, 1.0], ActionSupport("box", np.array([4.0, 4.0])))
    np.testing.assert_array_equal(
        EndToEndAgent(box, action_low=np.zeros(2), action_high=np.full(2, 4.0))
        .step(np.zeros(2)), [3.0, 1.0])
    with pytest.raises(InputError, match="ActionSupport"):
        HierarchicalAgent(Fixed([0, 0], "interval"), ident, 1)


class Doubler:
    """A batched low-level policy: action = 2 goal - state."""

    def __init__(self):
        self.shapes = []

    def evaluate(self, states, goals, params=None):
        self.shapes.append(np.shape(states))
        return 2.0 * np.asarray(goals) - np.asarray(states)


def test_batched_hierarchical_agent_passes_the_batch_through():
    low_level = Doubler()
    agent = HierarchicalAgent(Fixed([0.5, 0.5], ActionSupport("interval")), low_level, 2,
                              goal_low=np.zeros(2), goal_high=np.full(2, 2.0), batched=True)
    obs = np.arange(6.0).reshape(3, 2)
    np.testing.assert_allclose(agent.step(obs), 2.0 * 1.5 - obs)
    assert low_level.shapes == [(3, 2)]
    with pytest.raises(InputError, match="batched=True"):
        HierarchicalAgent(lambda o: o, lambda s, g: g, 1, batched=True)


@pytest.mark.filterwarnings("ignore:.*(Box|symmetric|unwrapped|precision).*:UserWarning")
def test_goal_conditioned_env_and_support_env_follow_the_agents_path():
    low_level = Doubler()
    base = pm.PointMassEnv()
    env = GoalConditionedEnv(base, low_level, -np.ones(2), np.ones(2))
    with pytest.raises(InputError, match="call reset"):
        env.step(np.zeros(2))
    obs, _ = env.reset(seed=3)
    # The goal is clipped to its bounds before the controller sees it.
    _, _, _, _, info = env.step(np.array([5.0, 0.0]))
    np.testing.assert_allclose(info["low_level_action"], np.array([2.0, 0.0]) - obs)
    signed = SupportActionEnv(env, ActionSupport("interval"), np.zeros(2), np.ones(2))
    assert signed.action_space.low.min() == -1 and signed.action_space.high.max() == 1
    obs, _ = signed.reset(seed=3)
    _, _, _, _, info = signed.step(np.array([1.0, -1.0]))
    np.testing.assert_allclose(info["low_level_action"], np.array([2.0, 0.0]) - obs)
    # A simplex learner's outputs pass unchanged (its space stays the goal's).
    plain = SupportActionEnv(env, ActionSupport("simplex"))
    assert plain.action_space == env.action_space
    with pytest.raises(InputError, match="ActionSupport"):
        SupportActionEnv(env, object())
    with pytest.raises(InputError, match="evaluate"):
        GoalConditionedEnv(base, object(), -np.ones(2), np.ones(2))


class BatchedPointMass:
    """``num_envs`` point-mass episodes side by side (batched reset/step)."""

    def __init__(self, num_envs):
        self.num_envs = num_envs
        self.envs = [pm.PointMassEnv() for _ in range(num_envs)]
        self.seeds = []

    def reset(self, *, seed=None, options=None):
        self.seeds.append(seed)
        out = [e.reset(seed=seed * 100 + k) for k, e in enumerate(self.envs)]
        return np.stack([o for o, _ in out]), {"start": np.arange(self.num_envs)}

    def step(self, actions):
        out = [e.step(a) for e, a in zip(self.envs, actions, strict=True)]
        obs, rew, term, trunc, _ = (np.asarray(x) for x in zip(*out, strict=True))
        return obs, rew, term, trunc, {"constraint_violations": np.ones(self.num_envs, int),
                                       "speed": np.linalg.norm(actions, axis=1)}


def test_evaluate_runs_batched_environments_and_records_infos():
    def expert(obs):
        return pm.expert_action(obs)

    env = BatchedPointMass(2)
    batched = evaluate(expert, lambda: env, 4, seed=7, record_infos=True)
    assert env.seeds == [7, 9]
    # The same episodes one at a time.
    singles = []
    for s in (7, 9):
        for k in range(2):
            e = pm.PointMassEnv()
            obs, _ = e.reset(seed=s * 100 + k)
            total, done = 0.0, False
            while not done:
                obs, r, term, trunc, _ = e.step(pm.expert_action(obs[None])[0])
                total += r
                done = term or trunc
            singles.append(total)
    np.testing.assert_allclose(batched.returns, singles)
    assert np.all(batched.lengths == pm.PointMassEnv().horizon)
    np.testing.assert_array_equal(batched.violations, batched.lengths)
    assert len(batched.episode_infos) == 4 and batched.episode_infos[1][0]["start"] == 1
    assert len(batched.episode_infos[0]) == batched.lengths[0] + 1  # reset first
    assert batched.info_totals("speed").shape == (4,)
    with pytest.raises(InputError, match="multiple"):
        evaluate(expert, lambda: BatchedPointMass(3), 4, seed=0)
    with pytest.raises(InputError, match="record_infos"):
        evaluate(expert, lambda: BatchedPointMass(2), 2, seed=0).info_totals("speed")


def test_evaluate_passes_the_episode_seed_to_agents_that_take_one():
    seen = []

    class Seeded:
        def reset(self, seed=None):
            seen.append(seed)
            time.sleep(0.02)

        def step(self, obs, info):
            return np.zeros(2)

    t0 = time.perf_counter()
    result = evaluate(Seeded(), pm.PointMassEnv, 3, seed=5, name="still")
    outside = time.perf_counter() - t0
    assert seen == [5, 6, 7] and result.name == "still"
    # The evaluation's own wall time: at least the three resets' sleeps, at most the call's.
    assert 3 * 0.02 <= result.seconds <= outside


def test_algorithms_install_optimisers_through_the_public_seam():
    iql = IQL(IQLConfig(critic_learning_rate=1e-3, actor_learning_rate=2e-4), (3,), (2,))
    lrs = [g["lr"] for g in iql.optimizer.param_groups]
    assert lrs == [1e-3, 2e-4]
    n_value = sum(1 for _ in iql.value.parameters())
    assert len(iql.optimizer.param_groups[0]["params"]) == (
        sum(1 for _ in iql.critic.parameters()) + n_value)
    sac = SAC(SACConfig(reward_scale=0.5, target_update_rate=0.1), (3,), (2,))
    assert sac._reward_scale == 0.5 and sac._target_rate == 0.1
    bc = BC(None, (3,), (2,))
    assert bc._reward_scale == 1.0 and bc._target_params == []
    with pytest.raises(InputError, match="not a TDConfig"):
        bc.build_actor_critic("tanh_gaussian")
    # One more per-transition field on a buffer, validated.
    data = {"observations": np.zeros((4, 3)), "actions": np.zeros((4, 2)),
            "rewards": np.zeros(4), "next_observations": np.zeros((4, 3)),
            "terminals": np.zeros(4, bool), "timeouts": np.zeros(4, bool)}
    buffer = TransitionBuffer(data, (3,), (2,), "cpu")
    buffer.add_field("mc_returns", np.arange(4.0))
    assert "mc_returns" in buffer.sample(2, torch.Generator().manual_seed(0))
    with pytest.raises(DatasetError, match="rows"):
        buffer.add_field("bad", np.zeros(3))


def test_sac_trains_online_in_the_core_wrappers():
    sac = SAC(SACConfig(batch_size=8, warmup_steps=8, replay_capacity=100,
                        network={"hidden_dims": (8, 8)}), (2,), (2,))
    env = SupportActionEnv(GoalConditionedEnv(pm.PointMassEnv(), Doubler(), -np.ones(2),
                                              np.ones(2)), sac)
    returns = sac.train_online(env, 2, seed=0, progress=False)
    assert len(returns) == 2 and sac.total_updates > 0


def test_gym_is_the_env_base():
    assert issubclass(GoalConditionedEnv, gym.Wrapper) and issubclass(SupportActionEnv,
                                                                       gym.Wrapper)


def test_the_env_wrappers_do_not_import_torch():
    import subprocess
    import sys

    code = "import sys, ohio_opt.envs, ohio_opt.agent; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"
