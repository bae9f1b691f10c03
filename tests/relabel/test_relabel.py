"""relabel(): the paper's Algorithm 1 on data with known goals."""

from __future__ import annotations

import importlib
import time

import casadi as ca
import numpy as np
import pytest
from systems import saturated_pendulum

import ohio_opt as oo
from ohio_opt.errors import DatasetError, InputError
from ohio_opt.models import goal_conditioned_lqr, riccati_gains
from ohio_opt.problems.linear import SETTINGS, collect, controller
from ohio_opt.relabel import window_starts


def test_window_starts_never_cross_episode_ends():
    ends = np.zeros(23, bool)
    ends[[6, 9, 22]] = True  # episodes of 7, 3 and 13 steps
    starts, uncovered = window_starts(ends, horizon=3, stride=3)
    assert starts.tolist() == [0, 3, 7, 10, 13, 16, 19]
    assert uncovered == 1 + 0 + 1  # row 6 and row 22 are left over
    starts, _ = window_starts(ends, horizon=3, stride=1)
    assert starts.tolist() == [0, 1, 2, 3, 4, 7, *range(10, 21)]


def test_linear_lqr_relabel_recovers_true_goals_with_horizon():
    """Finite-horizon LQR (one gain per step): the 2-step map has full rank -> exact goals."""
    setting = SETTINGS[6]
    data = collect(setting, episodes=6, steps=21, horizon=3, finite_horizon=True)
    pols, dyn = controller(setting, horizon=3)
    inv = oo.derive_inverse(pols, dyn, horizon=3)
    high = oo.relabel(data, inv)
    assert len(high) == 6 * 7 and high.metadata["windows"] == 42
    true = data["true_goals"][high["start_index"]]
    np.testing.assert_allclose(high["goals"], true, atol=1e-8)
    # Rewards are summed over each window, flags taken at its last step.
    r = data.rewards.reshape(6, 7, 3).sum(axis=2).reshape(-1)
    np.testing.assert_allclose(high.rewards, r)
    assert high.timeouts.sum() == 6 and not high.terminals.any()
    np.testing.assert_allclose(high.next_observations,
                               data.next_observations[high["start_index"] + 2])
    # Goals are scaled to [-1, 1] with recorded bounds, and unscale inverts it.
    assert high.actions.min() >= -1 - 1e-12 and high.actions.max() <= 1 + 1e-12
    np.testing.assert_allclose(high.unscale_goals(high.actions), high["goals"], atol=1e-12)
    assert high.metadata["goals_outside_bounds"] == 0
    narrow = oo.relabel(data, inv, goal_bounds=(-0.5, 0.5))
    outside = np.any(np.abs(narrow["goals"]) > 0.5, axis=1).sum()
    assert outside > 0 and narrow.metadata["goals_outside_bounds"] == outside
    assert high.metadata["inverse"]["method"] == "analytic"
    assert high.metadata["source"]["domain"] == "linear"


def test_max_residual_drops_and_counts(rng):
    pol, dyn = saturated_pendulum()
    inv = oo.derive_inverse(pol, dyn, horizon=2)
    n = 40
    S = rng.uniform(-0.5, 0.5, (n, 2))
    acts = rng.uniform(-1, 1, (n, 1))
    nxt = dyn.step(S, acts)
    # Corrupt some next states so that no goal can explain them.
    nxt[::5] += 5.0
    obs = np.zeros((n, 2))
    obs[0::2], obs[1::2] = S[0::2], nxt[0::2]
    nxt_obs = np.zeros((n, 2))
    nxt_obs[0::2] = nxt[0::2]
    nxt_obs[1::2] = dyn.step(obs[1::2], acts[1::2])
    nxt_obs[1::2][::3] += 3.0
    traj = oo.Trajectories(observations=obs, actions=acts, rewards=np.ones(n),
                           terminals=np.zeros(n, bool), timeouts=np.r_[np.zeros(n - 1), 1],
                           next_observations=nxt_obs)
    full = oo.relabel(traj, inv)
    filtered = oo.relabel(traj, inv, max_residual=1e-3)
    bad = int((full["residual"] > 1e-3).sum())
    assert bad > 0
    assert len(filtered) == len(full) - bad
    assert filtered.metadata["dropped_residual"] == bad
    assert (filtered["residual"] <= 1e-3).all()


def test_observed_action_relabel_with_reward_fn_and_state_fn(rng):
    """Teacher-forced goals from observed states and actions; observations hold more than the
    controller's state, and rewards are recomputed."""
    A, B = np.array([[1.0, 0.5], [0.0, 1.0]]), np.array([[0.125], [0.5]])
    gains = riccati_gains(A, B, np.eye(2), [[0.1]], 2)
    pols = goal_conditioned_lqr(gains)
    inv = oo.derive_inverse(pols, horizon=2)
    n = 20
    ctrl = rng.standard_normal((n, 2))
    goals = np.repeat(rng.standard_normal((n // 2, 2)), 2, axis=0)
    acts = np.vstack([(ctrl[i] - goals[i]) @ gains[i % 2].T for i in range(n)])
    obs = np.hstack([ctrl, rng.standard_normal((n, 1))])  # an extra observed feature
    traj = oo.Trajectories(observations=obs, actions=acts, rewards=None,
                           terminals=np.zeros(n, bool), timeouts=np.zeros(n, bool),
                           next_observations=np.roll(obs, -1, axis=0))
    with pytest.raises(DatasetError, match="reward_fn"):
        oo.relabel(traj, inv, state_fn=lambda o: o[:, :2])
    high = oo.relabel(traj, inv, state_fn=lambda o: o[:, :2],
                      reward_fn=lambda o, a: -np.abs(a[:, 0]))
    np.testing.assert_allclose(high["goals"], goals[::2], atol=1e-10)
    np.testing.assert_allclose(high.rewards, -np.abs(acts[:, 0]).reshape(-1, 2).sum(axis=1))
    assert high.observations.shape == (10, 3)


def test_params_field_is_read_at_window_starts(rng):
    s, u, k = ca.SX.sym("s", 1), ca.SX.sym("u", 1), ca.SX.sym("k", 1)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=k * (s - u), params=k)
    inv = oo.derive_inverse(pol)
    n = 8
    S, K, G = rng.standard_normal((n, 1)), rng.uniform(1, 2, (n, 1)), rng.standard_normal((n, 1))
    traj = oo.Trajectories(observations=S, actions=K * (S - G), rewards=np.zeros(n),
                           terminals=np.zeros(n, bool), timeouts=np.zeros(n, bool),
                           next_observations=S, params=K)
    high = oo.relabel(traj, inv)
    np.testing.assert_allclose(high["goals"], G, atol=1e-12)


def test_relabel_refuses_bad_arguments():
    setting = SETTINGS[0]
    data = collect(setting, episodes=2, steps=4)
    pols, dyn = controller(setting)
    inv = oo.derive_inverse(pols[0], dyn)
    with pytest.raises(InputError, match="horizon=2 but the inverse"):
        oo.relabel(data, inv, horizon=2)
    with pytest.raises(InputError, match="action_fn applies to the observed-action case"):
        oo.relabel(data, inv, action_fn=lambda o, a: a)
    with pytest.raises(InputError, match="stride"):
        oo.relabel(data, inv, stride=0)
    with pytest.raises(InputError, match="max_residual"):
        oo.relabel(data, inv, max_residual=-1.0)
    with pytest.raises(DatasetError, match="Trajectories"):
        oo.relabel({"observations": 1}, inv)
    inv5 = oo.derive_inverse(pols * 5, dyn, horizon=5)
    with pytest.raises(DatasetError, match="no window of 5 steps"):
        oo.relabel(data, inv5)


def test_chunked_relabel_matches_one_shot():
    setting = SETTINGS[2]
    data = collect(setting, episodes=30, steps=10)
    pols, dyn = controller(setting)
    inv = oo.derive_inverse(pols[0], dyn)
    whole = oo.relabel(data, inv)
    chunked = oo.relabel(data, inv, chunk_size=37, progress=False)
    np.testing.assert_array_equal(whole["goals"], chunked["goals"])
    np.testing.assert_array_equal(whole.actions, chunked.actions)


def test_state_fn_receives_whole_graph_observations(rng):
    """Node-feature observations (N, nodes, features) reach state_fn with their shape."""
    s, u = ca.SX.sym("s", 3), ca.SX.sym("u", 3)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=u - s)
    inv = oo.derive_inverse(pol)
    n = 6
    obs = rng.standard_normal((n, 3, 2))
    goals = rng.standard_normal((n, 3))
    traj = oo.Trajectories(observations=obs, actions=goals - obs[:, :, 0], rewards=np.zeros(n),
                           terminals=np.zeros(n, bool), timeouts=np.zeros(n, bool),
                           next_observations=obs)
    shapes = []

    def state_fn(o):
        shapes.append(o.shape[1:])
        return o[:, :, 0]

    high = oo.relabel(traj, inv, state_fn=state_fn)
    assert shapes and all(sh == (3, 2) for sh in shapes)
    np.testing.assert_allclose(high["goals"], goals, atol=1e-12)
    assert high.observations.shape == (n, 3, 2)


def test_action_fn_lifts_logged_actions_to_the_controllers_decision(rng):
    """The log holds (a0, a1); the controller's action also carries their sum."""
    s, u = ca.SX.sym("s", 2), ca.SX.sym("u", 2)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=ca.vertcat(u - s, ca.sum1(u - s)))
    inv = oo.derive_inverse(pol)
    n = 5
    S, G = rng.standard_normal((n, 2)), rng.standard_normal((n, 2))
    traj = oo.Trajectories(observations=S, actions=G - S, rewards=np.zeros(n),
                           terminals=np.zeros(n, bool), timeouts=np.zeros(n, bool),
                           next_observations=S)
    with pytest.raises(InputError, match="width 2 but the declaration expects 3"):
        oo.relabel(traj, inv)
    high = oo.relabel(traj, inv, action_fn=lambda o, a: np.hstack([a, a.sum(1, keepdims=True)]))
    np.testing.assert_allclose(high["goals"], G, atol=1e-12)
    with pytest.raises(InputError, match="action_fn must map"):
        oo.relabel(traj, inv, action_fn=lambda o, a: a[:2])


def _lqr_data(episodes=30, steps=10):
    setting = SETTINGS[2]
    data = collect(setting, episodes=episodes, steps=steps)
    pols, dyn = controller(setting)
    return data, oo.derive_inverse(pols[0], dyn)


def test_relabel_names_expected_widths_and_lengths(rng):
    data, inv = _lqr_data(episodes=2, steps=4)
    n_goal, n_state = inv.n_goal, inv.n_state
    with pytest.raises(InputError, match=f"goal_bounds low has shape \\(7,\\) but the goal has "
                                         f"{n_goal}"):
        oo.relabel(data, inv, goal_bounds=(np.zeros(7), np.ones(n_goal)))
    with pytest.raises(InputError, match="goal_bounds must be a pair"):
        oo.relabel(data, inv, goal_bounds=(0.0, 1.0, 2.0))
    with pytest.raises(InputError, match=f"state_fn returned states of width 1 but the "
                                         f"controller's state has width {n_state}"):
        oo.relabel(data, inv, state_fn=lambda o: o[:, :1])
    wide = oo.Trajectories(**{k: data[k] for k in ("actions", "rewards", "terminals",
                                                    "timeouts")},
                           observations=np.hstack([data.observations, data.observations]),
                           next_observations=np.hstack([data.next_observations] * 2))
    with pytest.raises(InputError, match=f"flatten to width {2 * n_state} .* pass state_fn"):
        oo.relabel(wide, inv)


def test_params_message_and_params_by_field_name(rng):
    s, u, k = ca.SX.sym("s", 1), ca.SX.sym("u", 1), ca.SX.sym("k", 1)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=k * (s - u), params=k)
    inv = oo.derive_inverse(pol)
    n = 8
    S, K, G = rng.standard_normal((n, 1)), rng.uniform(1, 2, (n, 1)), rng.standard_normal((n, 1))
    base = dict(observations=S, actions=K * (S - G), rewards=np.zeros(n),
                terminals=np.zeros(n, bool), timeouts=np.zeros(n, bool), next_observations=S)
    with pytest.raises(DatasetError, match="no field 'params' and no field\\(s\\) \\['k'\\].*"
                                           "params_fn"):
        oo.relabel(oo.Trajectories(**base), inv)
    high = oo.relabel(oo.Trajectories(**base, k=K), inv)  # one field per param, by name
    np.testing.assert_allclose(high["goals"], G, atol=1e-12)


def test_chunk_sizes_follow_the_measured_rate():
    from ohio_opt.relabel import _MAX_CHUNK, _next_chunk_size

    assert _next_chunk_size(1e-3, 64) == 256  # 0.5 s / 1 ms = 500 -> power of two below
    assert _next_chunk_size(1e-2, 64) == 32
    assert _next_chunk_size(1.0, 64) == 16  # never below 16
    assert _next_chunk_size(1e-9, 64) == 512  # at most 8x the previous chunk
    assert _next_chunk_size(1e-9, 2**15) == _MAX_CHUNK
    assert _next_chunk_size(0.0, 64) == 512


def test_progress_bar_updates_per_chunk_for_a_slow_inverse(monkeypatch, capsys):
    rl = importlib.import_module("ohio_opt.relabel")  # the package's ``relabel`` is the function
    data, inv = _lqr_data()
    solve = inv.solve
    sizes = []

    def slow(**kw):
        sizes.append(len(kw["states"]))
        time.sleep(2e-4 * len(kw["states"]))  # 0.2 ms per window
        return solve(**kw)

    monkeypatch.setattr(inv, "solve", slow)
    monkeypatch.setattr(rl, "_PROGRESS_DELAY_S", 0.0)
    high = oo.relabel(data, inv, chunk_size=50)
    err = capsys.readouterr().err
    assert sizes == [50] * 6 and len(high) == 300
    assert "relabel (analytic)" in err and "300/300" in err
    # Without chunk_size: the first chunk is small, the next ones are sized from the rate.
    sizes.clear()
    oo.relabel(data, inv, progress=False)
    assert sizes[0] == 64 and sum(sizes) == 300 and len(sizes) >= 2
    assert capsys.readouterr().err == ""
    # With the default delay a short run stays quiet.
    monkeypatch.undo()
    oo.relabel(data, inv)
    assert "relabel (" not in capsys.readouterr().err


def test_threads_come_from_the_argument_or_omp_num_threads(monkeypatch):
    from ohio_opt._batch import BatchedFunction, default_threads

    f = ca.Function("f", [ca.SX.sym("x")], [ca.SX.sym("x") * 0])
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert BatchedFunction(f).threads == 3 and BatchedFunction(f, 2).threads == 2
    monkeypatch.setenv("OMP_NUM_THREADS", "")
    assert default_threads() >= 1
    data, inv = _lqr_data(episodes=2, steps=4)
    seen = []
    solve = inv.solve
    monkeypatch.setattr(inv, "solve", lambda **kw: (seen.append(default_threads()),
                                                    solve(**kw))[1])
    monkeypatch.setenv("OMP_NUM_THREADS", "5")
    oo.relabel(data, inv, progress=False)
    oo.relabel(data, inv, progress=False, threads=2)
    assert seen == [5, 2]
    with pytest.raises(InputError, match="threads must be a positive integer"):
        oo.relabel(data, inv, threads=0)


def test_checkpoint_resumes_an_interrupted_run(monkeypatch, tmp_path):
    data, inv = _lqr_data()
    whole = oo.relabel(data, inv, chunk_size=40, progress=False)
    solve = inv.solve
    calls = []
    stop_at = [4]

    def interrupted(**kw):
        calls.append(len(kw["states"]))
        if len(calls) == stop_at[0]:
            raise KeyboardInterrupt
        return solve(**kw)

    monkeypatch.setattr(inv, "solve", interrupted)
    ckpt = tmp_path / "ckpt"
    with pytest.raises(KeyboardInterrupt):
        oo.relabel(data, inv, chunk_size=40, progress=False, checkpoint=ckpt)
    assert len(list(ckpt.glob("chunk-*.npz"))) == 3 and not list(ckpt.glob(".*.tmp"))
    calls.clear()
    stop_at[0] = 0
    resumed = oo.relabel(data, inv, chunk_size=40, progress=False, checkpoint=ckpt)
    assert calls == [40, 40, 40, 40, 20]  # windows 120..300 only
    for name in whole.fields:
        np.testing.assert_array_equal(resumed[name], whole[name])
    assert resumed.metadata == whole.metadata
    # A checkpoint of other inputs is refused, never mixed in.
    with pytest.raises(DatasetError, match="different run .*chunk_size"):
        oo.relabel(data, inv, chunk_size=30, progress=False, checkpoint=ckpt)
    other = oo.Trajectories(**{k: data[k] for k in data.fields if k != "observations"},
                            observations=data.observations + 1.0)
    with pytest.raises(DatasetError, match="different run .*inputs"):
        oo.relabel(other, inv, chunk_size=40, progress=False, checkpoint=ckpt)
    pols, dyn = controller(SETTINGS[2])
    inv_ridge = oo.derive_inverse(pols[0], dyn, ridge=1e-3)
    with pytest.raises(DatasetError, match="different run .*inverse"):
        oo.relabel(data, inv_ridge, chunk_size=40, progress=False, checkpoint=ckpt)


def _with_fields(data, **extra):
    return oo.Trajectories(**{k: data[k] for k in data.fields}, metadata=data.metadata,
                           **extra)


def test_carry_copies_extra_fields_at_each_kept_windows_first_row(rng, tmp_path):
    """Horizon 2, stride 1, windows dropped by max_residual: carried rows follow
    start_index (the window's first row), skipping the dropped windows."""
    pol, dyn = saturated_pendulum()
    inv = oo.derive_inverse(pol, dyn, horizon=2)
    n = 30
    obs = rng.uniform(-0.5, 0.5, (n, 2))
    acts = rng.uniform(-1, 1, (n, 1))
    nxt = dyn.step(obs, acts)
    nxt[::4] += 5.0  # no goal explains these windows' ends
    rows = np.arange(n)
    episode = np.repeat(np.arange(3), 10)
    ends = np.zeros(n, bool)
    ends[9::10] = True
    data = oo.Trajectories(observations=obs, actions=acts, rewards=np.ones(n),
                           terminals=np.zeros(n, bool), timeouts=ends, next_observations=nxt,
                           row=rows, episode=episode, tag=np.stack([rows, -rows], axis=1),
                           other=rng.standard_normal(n))
    kw = dict(stride=1, max_residual=1e-3, progress=False, chunk_size=16)
    plain = oo.relabel(data, inv, **kw)
    high = oo.relabel(data, inv, carry=["row", "episode", "tag", "row"], **kw)
    starts = high["start_index"]
    assert high.metadata["dropped_residual"] > 0 and len(high) < high.metadata["windows"]
    np.testing.assert_array_equal(high["row"], starts)
    np.testing.assert_array_equal(high["episode"], episode[starts])
    np.testing.assert_array_equal(high["tag"], np.stack([starts, -starts], axis=1))
    assert high["tag"].dtype == data["tag"].dtype
    # Carrying adds the named fields and changes nothing else.
    assert set(high.fields) - set(plain.fields) == {"row", "episode", "tag"}
    for name in plain.fields:
        np.testing.assert_array_equal(high[name], plain[name])
    assert high.metadata == plain.metadata
    # Nothing is carried unasked, and a carried field survives save and load.
    assert "other" not in high
    loaded = oo.HighLevelDataset.load(high.save(tmp_path / "high.npz"))
    np.testing.assert_array_equal(loaded["tag"], high["tag"])


def test_carry_refuses_unknown_and_colliding_names():
    data, inv = _lqr_data(episodes=2, steps=4)
    data = _with_fields(data, episode=np.repeat([0, 1], 4), goals=np.zeros((8, 2)))
    with pytest.raises(DatasetError, match=r"carry names \['epsiode'\], which the "
                                           r"trajectories do not have; their extra fields "
                                           r"are \['episode', 'goals', 'true_goals'\]"):
        oo.relabel(data, inv, carry=["episode", "epsiode"], progress=False)
    for name in ("goals", "actions", "observations", "residual", "converged",
                 "start_index", "rewards"):
        with pytest.raises(InputError, match=rf"carry names \['{name}'\], which the "
                                             r"high-level dataset has itself.*carry only "
                                             r"extra fields of the trajectories"):
            oo.relabel(data, inv, carry=[name], progress=False)
    with pytest.raises(InputError, match="carry must be a list of field names"):
        oo.relabel(data, inv, carry="episode", progress=False)
    with pytest.raises(InputError, match="carry must hold field names"):
        oo.relabel(data, inv, carry=["episode", 3], progress=False)
    # The refusal comes before any inverse solve.
    calls = []
    solve = inv.solve
    inv.solve = lambda **kw: (calls.append(1), solve(**kw))[1]
    with pytest.raises(DatasetError):
        oo.relabel(data, inv, carry=["nope"], progress=False)
    assert calls == []


def test_checkpoint_resumes_with_a_different_carry(tmp_path):
    data, inv = _lqr_data()
    data = _with_fields(data, episode=np.repeat(np.arange(30), 10))
    ckpt = tmp_path / "ckpt"
    first = oo.relabel(data, inv, chunk_size=64, progress=False, checkpoint=ckpt)
    again = oo.relabel(data, inv, chunk_size=64, progress=False, checkpoint=ckpt,
                       carry=["episode"])
    np.testing.assert_array_equal(again["goals"], first["goals"])
    np.testing.assert_array_equal(again["episode"], data["episode"][again["start_index"]])
