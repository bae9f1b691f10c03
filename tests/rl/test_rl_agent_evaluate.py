"""HierarchicalAgent, EndToEndAgent and evaluate() on the point-mass task."""

from __future__ import annotations

import subprocess
import sys

import casadi as ca
import gymnasium as gym
import numpy as np
import pytest

from ohio_opt.agent import EndToEndAgent, HierarchicalAgent, scale, unscale
from ohio_opt.errors import InputError
from ohio_opt.evaluate import LearningCurve, evaluate, normalised_score
from ohio_opt.rl import BC, BCConfig, NetworkConfig
from ohio_opt.rl import pointmass as pm


def go_to_goal(state: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Low-level controller: head for the goal at full speed."""
    return pm.expert_action((state - goal)[None])[0]


class CountingPolicy:
    def __init__(self, goal):
        self.goal = np.asarray(goal, dtype=np.float32)
        self.calls = 0

    def act(self, observation, deterministic=True):
        self.calls += 1
        return self.goal


class ViolationEnv(gym.Wrapper):
    """Reports a violation whenever the raw action leaves the unit disc."""

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        info = dict(info, constraint_violations=bool(np.linalg.norm(action) > 1.0))
        return obs, r, term, trunc, info


def test_high_level_is_queried_every_horizon_steps():
    high = CountingPolicy([0.0, 0.0])
    agent = HierarchicalAgent(high, go_to_goal, horizon=3)
    agent.reset()
    for _ in range(10):
        agent.step(np.array([0.5, 0.5]))
    assert high.calls == 4  # steps 0, 3, 6, 9
    agent.reset()
    agent.step(np.array([0.5, 0.5]))
    assert high.calls == 5


class StepPolicy:
    """Low-level policy of one step of a window: its action is ``(step, params)``."""

    def __init__(self, step: int) -> None:
        self.step = step

    def evaluate(self, states, goals, params=None):
        return np.stack([np.full(len(states), float(self.step)), np.asarray(params)], axis=1)


def test_one_low_level_policy_per_step_of_a_window_with_params_held_for_it():
    calls: list[float] = []

    def params_fn(observations, info):
        calls.append(float(observations[0, 0]))
        return np.asarray(observations)[:, 0] * 10.0

    agent = HierarchicalAgent(CountingPolicy([0.0, 0.0]), [StepPolicy(t) for t in range(3)],
                              3, params_fn=params_fn, hold_params=True, batched=True)
    agent.reset()
    actions = [agent.step(np.array([[float(i), 0.0]])) for i in range(7)]
    assert [a[0, 0] for a in actions] == [0, 1, 2, 0, 1, 2, 0]
    # The params of a window's first observation (0, 3, 6), held for its steps.
    assert [a[0, 1] for a in actions] == [0, 0, 0, 30, 30, 30, 60]
    assert calls == [0.0, 3.0, 6.0]
    # Without hold_params, params_fn runs at every step.
    every = HierarchicalAgent(CountingPolicy([0.0, 0.0]), [StepPolicy(t) for t in range(3)],
                              3, params_fn=params_fn, batched=True)
    every.reset()
    assert [every.step(np.array([[float(i), 0.0]]))[0, 1] for i in range(4)] == [0, 10, 20, 30]
    with pytest.raises(InputError, match="2 policies but horizon=3"):
        HierarchicalAgent(CountingPolicy([0, 0]), [StepPolicy(0), StepPolicy(1)], 3)
    with pytest.raises(InputError, match="pass params_fn too"):
        HierarchicalAgent(CountingPolicy([0, 0]), go_to_goal, 3, hold_params=True)


def test_a_function_sees_observations_as_given_a_trained_policy_in_float32():
    seen: list[np.dtype] = []

    def goal(obs):
        seen.append(np.asarray(obs).dtype)
        return np.zeros(2)

    high = CountingPolicy([0.0, 0.0])
    high.act = lambda obs, deterministic=True: seen.append(np.asarray(obs).dtype) or high.goal
    HierarchicalAgent(goal, go_to_goal, 1).step(np.array([0.1, 0.2]))
    HierarchicalAgent(high, go_to_goal, 1).step(np.array([0.1, 0.2]))
    EndToEndAgent(goal).step(np.array([0.1, 0.2]))
    assert seen == [np.float64, np.float32, np.float64]


def test_goals_are_unscaled_from_minus_one_one():
    low, high = np.array([-2.0, 0.0]), np.array([2.0, 10.0])
    agent = HierarchicalAgent(CountingPolicy([1.0, -1.0]), go_to_goal, 5,
                              goal_low=low, goal_high=high)
    np.testing.assert_allclose(agent.high_level_goal(np.zeros(2)), [2.0, 0.0])
    np.testing.assert_allclose(scale(unscale(np.array([0.3, -0.2]), low, high), low, high),
                               [0.3, -0.2])
    with pytest.raises(InputError, match="goal_low and goal_high"):
        HierarchicalAgent(CountingPolicy([0, 0]), go_to_goal, 5, goal_low=low)
    with pytest.raises(InputError, match="horizon"):
        HierarchicalAgent(CountingPolicy([0, 0]), go_to_goal, 0)


def test_hierarchical_agent_with_an_explicit_policy_reaches_the_optimum():
    from ohio_opt.declarations import ExplicitPolicy

    s, u = ca.SX.sym("s", 2), ca.SX.sym("u", 2)
    # Head for the goal, at most a unit-length action: with goal 0 this is the optimal
    # straight-line policy, so the score against the closed-form optimum is 100.
    v = (u - s) / pm.STEP
    policy = ExplicitPolicy(state=s, goal=u, action=v / ca.fmax(1.0, ca.norm_2(v)))
    agent = HierarchicalAgent(lambda obs: np.zeros(2), policy, horizon=5,
                              state_fn=lambda obs: obs[:2])
    episodes = 5
    result = evaluate(agent, pm.PointMassEnv, episodes, seed=10)
    # The env's reset info carries each episode's optimal return.
    optimum = []
    env = pm.PointMassEnv()
    for i in range(episodes):
        optimum.append(env.reset(seed=10 + i)[1]["optimal_return"])
    reference = float(np.mean(optimum))
    scored = evaluate(agent, pm.PointMassEnv, episodes, seed=10, reference=reference)
    assert scored.normalised_score == pytest.approx(100.0, abs=1e-3)
    np.testing.assert_array_equal(result.returns, scored.returns)  # seeded: identical
    assert result.violations is None and result.reference is None


def test_constraint_violations_are_counted():
    class Wild:
        def act(self, observation):
            return np.array([2.0, 2.0]) if observation[0] > 0 else np.array([0.1, 0.0])

    result = evaluate(Wild(), lambda: ViolationEnv(pm.PointMassEnv()), 4, seed=0)
    assert result.violations is not None and result.violations.shape == (4,)
    assert result.total_violations > 0
    assert np.all(result.lengths == pm.HORIZON)
    assert "constraint violations" in result.summary()


def test_end_to_end_agent_with_a_trained_policy_and_bounds():
    data = pm.collect(pm.expert_action, 50, seed=1)
    bc = BC(BCConfig(network=NetworkConfig(hidden_dims=(32, 32))), (2,), (2,))
    bc.fit(data, 300, progress=False)
    agent = EndToEndAgent(bc)
    result = evaluate(agent, pm.PointMassEnv, 5, seed=0)
    assert result.returns.shape == (5,) and np.isfinite(result.mean)
    bounded = EndToEndAgent(lambda obs: np.array([1.0, -1.0]), action_low=[0, 0],
                            action_high=[0.5, 0.5])
    np.testing.assert_allclose(bounded.act(np.zeros(2)), [0.5, 0.0])


def test_learning_curve_png_and_csv(tmp_path):
    curve = LearningCurve("expert")
    for step in (0, 100, 200):
        result = evaluate(lambda obs: pm.expert_action(obs[None])[0], pm.PointMassEnv, 2,
                          seed=step, reference=-3.0)
        curve.add(step, result)
    png = curve.plot(tmp_path / "curve.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = curve.to_csv(tmp_path / "curve.csv").read_text().splitlines()
    assert rows[0].startswith("step,mean,std") and len(rows) == 4
    with pytest.raises(InputError, match="empty"):
        LearningCurve().plot(tmp_path / "x.png")


def test_evaluate_rejects_bad_arguments():
    with pytest.raises(InputError, match="episodes"):
        evaluate(lambda o: o, pm.PointMassEnv, 0, seed=0)
    with pytest.raises(InputError, match="no step"):
        evaluate(object(), pm.PointMassEnv, 1, seed=0)


def test_agent_and_evaluate_do_not_import_torch():
    code = "import sys, ohio_opt.agent, ohio_opt.evaluate; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


def test_normalised_score_against_an_oracle_and_d4rl_style():
    assert normalised_score([40.0, 60.0], [100.0, 100.0]) == pytest.approx(50.0)
    assert normalised_score(np.array([-5.0]), 10.0) == pytest.approx(-50.0)
    assert normalised_score([-4.0], -4.0) == pytest.approx(100.0)  # costs: 100 at the reference
    # D4RL: 0 at the random policy's mean, 100 at the reference's.
    assert normalised_score([-10.0], [-2.0], random=[-10.0]) == pytest.approx(0.0)
    assert normalised_score([-6.0], [-2.0], random=[-10.0, -10.0]) == pytest.approx(50.0)


@pytest.mark.parametrize(("kwargs", "fragment"), [
    ({"returns": [1.0], "reference": 0.0}, "must differ from 0"),
    ({"returns": [1.0], "reference": [1.0, -1.0]}, "must differ from 0"),
    ({"returns": [1.0], "reference": [2.0], "random": [2.0]}, "random policy's"),
    ({"returns": [], "reference": 1.0}, "non-empty array of finite returns"),
    ({"returns": [np.nan], "reference": 1.0}, "non-empty array of finite returns"),
    ({"returns": "abc", "reference": 1.0}, "must be a number or an array of returns"),
])
def test_normalised_score_refuses_what_has_no_direction(kwargs, fragment):
    with pytest.raises(InputError, match=fragment):
        normalised_score(**kwargs)
