"""The Hierarchy: one object read by the inverse, relabel, the agent and the ``ohio`` CLI."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import ohio_opt as oo
from ohio_opt.errors import DatasetError, InputError

A = np.array([[1.0, 0.1], [0.0, 1.0]])
B = 0.1 * np.eye(2)
K = -np.array([[2.0, 0.3], [0.0, 1.5]])
HORIZON = 3


def controller() -> tuple[oo.ExplicitPolicy, oo.Dynamics]:
    """``a = K (s - u) + p``: a tracker with a known per-step offset ``p`` (a param)."""
    s, u, a, p = ca.SX.sym("s", 2), ca.SX.sym("u", 2), ca.SX.sym("a", 2), ca.SX.sym("p", 2)
    policy = oo.ExplicitPolicy(state=s, goal=u, action=K @ (s - u) + p, params=p)
    return policy, oo.Dynamics(state=s, action=a, next_state=A @ s + B @ a)


def state_of(observations: np.ndarray) -> np.ndarray:
    """The controller's state: the first two of four observed numbers (batched or not)."""
    return np.asarray(observations)[..., :2]


def trajectories(episodes: int = 4, steps: int = 12, seed: int = 0) -> oo.Trajectories:
    """Rollouts of the tracker toward goals (and offsets) redrawn every HORIZON steps;
    observations carry two extra numbers, the offset is an extra field."""
    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {k: [] for k in ("obs", "act", "nxt", "off", "goal", "end")}
    for _ in range(episodes):
        s = rng.normal(size=2)
        for t in range(steps):
            if t % HORIZON == 0:  # a goal and an offset per window (params per window)
                goal = rng.uniform(-2, 2, 2)
                off = rng.normal(scale=0.1, size=2)
            a = K @ (s - goal) + off
            nxt = A @ s + B @ a
            extra = rng.normal(size=2)
            rows["obs"].append(np.r_[s, extra])
            rows["nxt"].append(np.r_[nxt, extra])
            rows["act"].append(a)
            rows["off"].append(off)
            rows["goal"].append(goal)
            rows["end"].append(t == steps - 1)
            s = nxt
    n = len(rows["obs"])
    return oo.Trajectories(
        observations=np.array(rows["obs"]), actions=np.array(rows["act"]),
        rewards=-np.linalg.norm(np.array(rows["obs"])[:, :2], axis=1),
        terminals=np.zeros(n, bool), timeouts=np.array(rows["end"]),
        next_observations=np.array(rows["nxt"]), offset=np.array(rows["off"]),
        true_goals=np.array(rows["goal"]), metadata={"policy": "tracker"},
    )


def hierarchy(**kw) -> oo.Hierarchy:
    policy, dyn = controller()
    kw.setdefault("params_fn", lambda obs, info: info["offset"])
    return oo.Hierarchy(policy, dyn, horizon=HORIZON, state_fn=state_of, **kw)


def _same(a: oo.HighLevelDataset, b: oo.HighLevelDataset) -> None:
    assert a.fields == b.fields
    for name in a.fields:
        assert a[name].dtype == b[name].dtype
        np.testing.assert_array_equal(a[name], b[name])
    assert a.metadata == b.metadata


@pytest.mark.parametrize("bounds", [None, (-3.0, 3.0)])
def test_relabel_of_a_hierarchy_equals_relabel_of_its_parts_byte_for_byte(bounds, tmp_path):
    data = trajectories()
    policy, dyn = controller()
    inverse = oo.derive_inverse(policy, dyn, horizon=HORIZON)
    by_hand = oo.relabel(data, inverse, horizon=HORIZON, state_fn=state_of,
                         params_fn=lambda tr, starts: tr["offset"][starts],
                         goal_bounds=bounds, progress=False)
    h = hierarchy(**({} if bounds is None else {"goal_low": bounds[0], "goal_high": bounds[1]}))
    high = oo.relabel(data, h, progress=False)
    _same(high, by_hand)
    assert (high.save(tmp_path / "h").read_bytes()
            == by_hand.save(tmp_path / "b").read_bytes())
    # The goals are the ones the data were collected with.
    np.testing.assert_allclose(high["goals"], data["true_goals"][high["start_index"]],
                               atol=1e-9)
    # Relabel options other than the hierarchy's own pass through.
    _same(oo.relabel(data, h, progress=False, stride=1, chunk_size=5, carry=["offset"]),
          oo.relabel(data, inverse, state_fn=state_of, goal_bounds=bounds, stride=1,
                     params_fn=lambda tr, starts: tr["offset"][starts], chunk_size=5,
                     carry=["offset"], progress=False))


def test_the_params_function_sees_the_windows_first_rows():
    data = trajectories(episodes=2)
    seen = {}

    def params_fn(observations, info):
        seen["obs"] = observations
        seen["fields"] = sorted(info)
        seen["actions"] = info["actions"]
        return info["offset"]

    high = oo.relabel(data, hierarchy(params_fn=params_fn), progress=False)
    starts = high["start_index"]
    np.testing.assert_array_equal(seen["obs"], data.observations[starts])
    np.testing.assert_array_equal(seen["actions"], data.actions[starts])
    assert seen["fields"] == sorted(f for f in data.fields if f != "observations")


def test_the_inverse_is_derived_once_with_the_hierarchys_options():
    h = hierarchy(method="analytic", inverse_options={"ridge": 1e-3})
    inv = h.inverse()
    assert h.inverse() is inv
    assert inv.method == "analytic" and inv.horizon == HORIZON
    assert inv.settings.ridge == 1e-3


class Policy:
    """A stand-in for a trained high-level learner: outputs in [-1, 1]."""

    def act(self, observation, deterministic=True):
        obs = np.asarray(observation, dtype=np.float64)
        return np.tanh(obs[..., :2] * 0.7 - obs[..., 2:] * 0.2)


def _by_hand(high: oo.HighLevelDataset, batched: bool = False) -> oo.HierarchicalAgent:
    policy, _ = controller()
    return oo.HierarchicalAgent(
        Policy(), policy, HORIZON, state_fn=state_of, goal_low=high.goal_low,
        goal_high=high.goal_high, batched=batched,
        params_fn=lambda obs, info: np.asarray(info["offset"], dtype=np.float64))


def test_the_agent_from_the_hierarchy_acts_as_the_one_built_by_hand():
    data = trajectories()
    h = hierarchy()
    high = oo.relabel(data, h, progress=False)
    agent = oo.HierarchicalAgent.from_hierarchy(h, Policy(), dataset=high)
    hand = _by_hand(high)
    assert agent.horizon == hand.horizon == HORIZON
    for i in range(2 * HORIZON + 1):
        obs, info = data.observations[i], {"offset": data["offset"][i], "step": i}
        np.testing.assert_array_equal(agent.step(obs, info), hand.step(obs, info))
        np.testing.assert_array_equal(agent.goal, hand.goal)
    # Episodes side by side: the batch goes to the hierarchy's functions as it is.
    many = oo.HierarchicalAgent.from_hierarchy(h, Policy(), dataset=high, batched=True)
    hand_many = _by_hand(high, batched=True)
    obs, info = data.observations[:5], {"offset": data["offset"][:5]}
    np.testing.assert_array_equal(many.step(obs, info), hand_many.step(obs, info))
    # The decoded goals are the dataset's: a +-1 output is a bound.
    assert np.all(agent.goal >= high.goal_low) and np.all(agent.goal <= high.goal_high)


def test_the_agent_holds_the_windows_params_as_relabel_reads_them():
    """relabel reads the params at a window's first row; the agent deploys the controller
    with those params for the whole window, whatever params_fn says at later steps."""
    data = trajectories()
    h = hierarchy()
    high = oo.relabel(data, h, progress=False)
    agent = oo.HierarchicalAgent.from_hierarchy(h, Policy(), dataset=high)
    rng = np.random.default_rng(1)
    offsets = rng.normal(size=(2 * HORIZON, 2))  # a new offset at every step
    for i in range(2 * HORIZON):
        obs = data.observations[i]
        action = agent.step(obs, {"offset": offsets[i]})
        held = offsets[i - i % HORIZON]
        np.testing.assert_allclose(action, K @ (obs[:2] - agent.goal) + held, atol=1e-12)


def test_a_trained_learner_deploys_from_the_hierarchy_and_its_dataset():
    from ohio_opt.rl import BC, BCConfig

    data = trajectories()
    h = hierarchy()
    high = oo.relabel(data, h, progress=False)
    bc = BC(BCConfig(batch_size=8), high.observations.shape[1:], high.actions.shape[1:])
    bc.fit(high, steps=3)
    agent = oo.HierarchicalAgent.from_hierarchy(h, bc, dataset=high)
    policy, _ = controller()
    hand = oo.HierarchicalAgent(
        bc, policy, HORIZON, state_fn=state_of, goal_low=high.goal_low,
        goal_high=high.goal_high, params_fn=lambda obs, info: np.asarray(info["offset"]))
    result = oo.evaluate(agent, lambda: Tracker(data), 2, seed=0)
    reference = oo.evaluate(hand, lambda: Tracker(data), 2, seed=0)
    np.testing.assert_array_equal(result.returns, reference.returns)
    assert result.lengths.tolist() == [2 * HORIZON + 1] * 2


class Tracker:
    """A gymnasium-style environment of the tracker whose info holds the step's offset."""

    def __init__(self, data: oo.Trajectories) -> None:
        self.data, self.t = data, 0
        self.state = np.zeros(2)

    def reset(self, seed=None, options=None):
        self.t, self.state = 0, np.random.default_rng(seed).normal(size=2)
        return np.r_[self.state, 0.0, 0.0], {"offset": self.data["offset"][0]}

    def step(self, action):
        self.t += 1
        self.state = A @ self.state + B @ np.asarray(action)
        obs = np.r_[self.state, 0.0, 0.0]
        return (obs, -float(np.linalg.norm(self.state)), False, self.t >= 2 * HORIZON + 1,
                {"offset": self.data["offset"][self.t]})


def test_bad_hierarchies_are_refused_when_built():
    policy, dyn = controller()
    with pytest.raises(InputError, match="controller must be an ohio_opt.ExplicitPolicy"):
        oo.Hierarchy("lqr", dyn, horizon=3)
    with pytest.raises(InputError, match="horizon must be a positive integer, got True"):
        oo.Hierarchy(policy, dyn, horizon=True)
    with pytest.raises(InputError, match="horizon must be a positive integer, got 0"):
        oo.Hierarchy(policy, dyn, horizon=0)
    with pytest.raises(InputError, match="controller has 2 policies but horizon=3"):
        oo.Hierarchy([policy, policy], dyn, horizon=3)
    with pytest.raises(InputError, match="dynamics must be an ohio_opt.Dynamics"):
        oo.Hierarchy(policy, "A, B", horizon=3)
    with pytest.raises(InputError, match="both goal_low and goal_high"):
        oo.Hierarchy(policy, dyn, horizon=3, goal_low=-1.0)
    with pytest.raises(InputError, match=r"goal_low has shape \(3,\).*2 component"):
        oo.Hierarchy(policy, dyn, horizon=3, goal_low=np.zeros(3), goal_high=1.0)
    with pytest.raises(InputError, match="finite goal_low <= goal_high"):
        oo.Hierarchy(policy, dyn, horizon=3, goal_low=1.0, goal_high=-1.0)
    with pytest.raises(InputError, match="state_fn must be a function"):
        oo.Hierarchy(policy, dyn, horizon=3, state_fn=np.zeros(2))
    with pytest.raises(InputError, match="action_fn applies to the observed-action case"):
        oo.Hierarchy(policy, dyn, horizon=3, action_fn=lambda o, a: a)
    with pytest.raises(InputError, match=r"inverse_options hold \['horizon'\].*Hierarchy"):
        oo.Hierarchy(policy, dyn, horizon=3, inverse_options={"horizon": 3})
    h = oo.Hierarchy(policy, dyn, horizon=3, goal_low=-1, goal_high=1)
    assert h.goal_low.tolist() == [-1.0, -1.0] and not h.goal_low.flags.writeable
    with pytest.raises(AttributeError):
        h.horizon = 4  # type: ignore[misc]


def test_relabel_refuses_what_the_hierarchy_states_itself():
    data, h = trajectories(episodes=1), hierarchy()
    with pytest.raises(InputError, match="given a Hierarchy and state_fn=.*Drop state_fn="):
        oo.relabel(data, h, state_fn=state_of)
    with pytest.raises(InputError, match="given a Hierarchy and goal_bounds=.*goal_low"):
        oo.relabel(data, h, goal_bounds=(-1, 1))
    with pytest.raises(InputError, match="horizon=2 but the Hierarchy has horizon=3"):
        oo.relabel(data, h, horizon=2)


def test_the_agent_refuses_a_dataset_of_another_hierarchy():
    data = trajectories(episodes=2)
    h = hierarchy()
    high = oo.relabel(data, h, progress=False)
    other = hierarchy(goal_low=-5.0, goal_high=5.0)
    with pytest.raises(InputError, match="goal bounds .* differ from the hierarchy's"):
        oo.HierarchicalAgent.from_hierarchy(other, Policy(), dataset=high)
    policy, dyn = controller()
    with pytest.raises(InputError, match="relabelled with horizon 3 but the hierarchy has "
                                         "horizon 1"):
        oo.HierarchicalAgent.from_hierarchy(oo.Hierarchy(policy, dyn, horizon=1), Policy(),
                                            dataset=high)
    with pytest.raises(InputError, match="need the goal bounds.*pass dataset="):
        oo.HierarchicalAgent.from_hierarchy(h, Policy())
    with pytest.raises(InputError, match="evaluate.*list has none"):
        oo.HierarchicalAgent.from_hierarchy(h, Policy(), dataset=high,
                                            low_level_policy=[policy, [], policy])
    with pytest.raises(InputError, match="needs an ohio_opt.Hierarchy"):
        oo.HierarchicalAgent.from_hierarchy(policy, Policy(), dataset=high)
    # With the hierarchy's own bounds no dataset is needed.
    bounded = hierarchy(goal_low=-2.0, goal_high=2.0)
    agent = oo.HierarchicalAgent.from_hierarchy(bounded, Policy())
    agent.step(data.observations[0], {"offset": data["offset"][0]})
    np.testing.assert_allclose(agent.goal, 2.0 * Policy().act(data.observations[0]))


def test_a_hierarchy_of_one_controller_per_step_deploys_each_at_its_step():
    data = trajectories(episodes=2)
    high = oo.relabel(data, hierarchy(), progress=False)
    s, u, p = ca.SX.sym("s", 2), ca.SX.sym("u", 2), ca.SX.sym("p", 2)
    # Step t of a window applies gain (t + 1) K: the actions tell the steps apart.
    steps = [oo.ExplicitPolicy(state=s, goal=u, action=(t + 1) * K @ (s - u) + p, params=p)
             for t in range(HORIZON)]
    _, dyn = controller()
    h = oo.Hierarchy(steps, dyn, horizon=HORIZON, state_fn=state_of,
                     params_fn=lambda obs, info: info["offset"])
    agent = oo.HierarchicalAgent.from_hierarchy(h, Policy(), dataset=high)
    assert agent.hold_params
    obs, off = data.observations[:HORIZON + 1], data["offset"][:HORIZON + 1]
    acts = [agent.step(o, {"offset": f}) for o, f in zip(obs, off, strict=True)]
    goal = high.goal_low + (Policy().act(obs[0]) + 1) / 2 * (high.goal_high - high.goal_low)
    for t in range(HORIZON):  # the first window: one goal, params held from its start
        np.testing.assert_allclose(acts[t], (t + 1) * K @ (state_of(obs[t]) - goal) + off[0],
                                   atol=1e-6)
    goal = high.goal_low + (Policy().act(obs[HORIZON]) + 1) / 2 * (high.goal_high
                                                                    - high.goal_low)
    np.testing.assert_allclose(acts[HORIZON], K @ (state_of(obs[HORIZON]) - goal)
                               + off[HORIZON], atol=1e-6)


def test_the_agent_horizon_refuses_a_boolean():
    policy, _ = controller()
    with pytest.raises(InputError, match="horizon must be a positive integer, got True"):
        oo.HierarchicalAgent(Policy(), policy, True)


def test_the_agents_flags_refuse_what_is_not_a_bool():
    # Before, any truthy value was taken: batched="False" batched the agent.
    policy, _ = controller()
    for name in ("deterministic", "batched", "hold_params"):
        with pytest.raises(InputError, match=f"{name} must be True or False, got 'False'"):
            oo.HierarchicalAgent(Policy(), policy, HORIZON, **{name: "False"})
    with pytest.raises(InputError, match="deterministic must be True or False, got 0"):
        oo.EndToEndAgent(Policy(), deterministic=0)
    assert oo.HierarchicalAgent(Policy(), policy, HORIZON, batched=np.bool_(True)).batched


def test_goal_bounds_are_fields_of_the_dataset(tmp_path):
    data = trajectories(episodes=2)
    high = oo.relabel(data, hierarchy(), progress=False)
    core = {k: high[k] for k in ("observations", "actions", "rewards", "terminals",
                                 "timeouts", "next_observations")}
    built = oo.HighLevelDataset(**core, goal_low=high.goal_low, goal_high=high.goal_high)
    np.testing.assert_array_equal(built.goal_low, high.goal_low)
    loaded = oo.HighLevelDataset.load(built.save(tmp_path / "b"))
    np.testing.assert_array_equal(loaded.goal_high, high.goal_high)
    # A file written before the bounds were fields (they are in its metadata) loads.
    old = oo.HighLevelDataset(**core, metadata={"goal_low": high.goal_low.tolist(),
                                                "goal_high": high.goal_high.tolist()})
    again = oo.HighLevelDataset.load(old.save(tmp_path / "old"))
    np.testing.assert_array_equal(again.goal_low, high.goal_low)
    with pytest.raises(DatasetError, match="goal_low=.*differs from the metadata's"):
        oo.HighLevelDataset(**core, goal_low=high.goal_low - 1, goal_high=high.goal_high,
                            metadata={"goal_low": high.goal_low.tolist()})
    with pytest.raises(DatasetError, match="both goal_low and goal_high"):
        oo.HighLevelDataset(**core, goal_low=high.goal_low)
    with pytest.raises(DatasetError, match="pass goal_low="):
        oo.HighLevelDataset(**core)


CONTROLLER = '''
import numpy as np
import ohio_opt as oo
from test_hierarchy import controller, state_of

def parts():
    policy, dyn = controller()
    return {{"policy": policy, "dynamics": dyn, "horizon": 3, "state_fn": state_of,
             "params_fn": lambda tr, starts: tr["offset"][starts], "goal_bounds": (-3, 3)}}

def hierarchy():
    policy, dyn = controller()
    return oo.Hierarchy(policy, dyn, horizon=3, state_fn=state_of, goal_low=-3, goal_high=3,
                        params_fn=lambda obs, info: info["offset"]{method})
'''


def _ohio(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    # The controller module imports this test module's controller.
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent)}
    return subprocess.run([sys.executable, "-m", "ohio_opt.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=120, env=env)


def test_a_controller_module_may_return_a_hierarchy(tmp_path):
    trajectories(episodes=3).save(tmp_path / "low.npz")
    (tmp_path / "ctl.py").write_text(textwrap.dedent(CONTROLLER.format(method="")))
    base = ["relabel", "low.npz", "--quiet", "--chunk-size", "8"]
    out = _ohio(*base, "--controller", "ctl:hierarchy", "--out", "h.npz", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    out = _ohio(*base, "--controller", "ctl:parts", "--out", "p.npz", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    h, p = (oo.HighLevelDataset.load(tmp_path / f) for f in ("h.npz", "p.npz"))
    assert (h.metadata.pop("controller"), p.metadata.pop("controller")) == (
        "ctl:hierarchy", "ctl:parts")
    _same(h, p)
    out = _ohio(*base, "--controller", "ctl:hierarchy", "--out", "m.npz", "--method",
                "regularised_analytic", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "regularised_analytic" in out.stdout
    out = _ohio(*base, "--controller", "ctl:hierarchy", "--out", "x.npz", "--horizon", "2",
                cwd=tmp_path)
    assert out.returncode == 2 and "--horizon 2 but the controller states horizon 3" in out.stderr
    (tmp_path / "ctl2.py").write_text(textwrap.dedent(
        CONTROLLER.format(method=', method="analytic"')))
    out = _ohio(*base, "--controller", "ctl2:hierarchy", "--out", "y.npz", "--method",
                "regularised_analytic", cwd=tmp_path)
    assert out.returncode == 2 and "Hierarchy states method 'analytic'" in out.stderr
