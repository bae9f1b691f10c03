"""The research code's End-to-End baseline on vehicle routing: per-pair vehicle counts."""

from __future__ import annotations

import numpy as np
import pytest

import ohio_opt as oo
from ohio_opt.errors import InputError
from ohio_opt.problems.vehicle_routing import (
    N_FEATURES,
    VehicleRoutingEnv,
    collect,
    controller_state,
    load_scenario,
)
from ohio_opt.problems.vehicle_routing.agents import (
    AgentSettings,
    EdgeCounts,
    agent_returns,
    count_edges,
    counts_to_flows,
    e2e_action_unit,
    e2e_dataset,
    make_agent,
    make_learner,
    make_sac,
    research_rewards,
)


def _first_come(counts, idle, origins, destinations):
    """The research simulator's rule, one pair at a time (an independent reference)."""
    n = len(idle)
    left = np.array(idle, dtype=float)
    flows = np.zeros((n, n))
    for a, i, j in zip(counts, origins, destinations, strict=True):
        if i == j:
            continue
        move = min(left[i], max(0, int(a)))
        flows[i, j] = move
        left[i] -= move
    return flows[~np.eye(n, dtype=bool)]  # row-major i != j, the env's edges


def test_count_edges_list_all_pairs_in_the_research_simulators_order():
    o, d = count_edges(3)
    # The iteration order of the Python set of the listed pairs, not row-major.
    assert list(zip(o.tolist(), d.tolist(), strict=True)) == [
        (0, 1), (1, 2), (2, 1), (0, 0), (1, 1), (2, 0), (0, 2), (2, 2), (1, 0)]
    o, d = count_edges(14)
    assert o.size == 196 and len(set(zip(o.tolist(), d.tolist(), strict=True))) == 196
    assert int((o == d).sum()) == 14
    with pytest.raises(InputError, match="positive integer"):
        count_edges(0)


def test_counts_are_truncated_then_capped_first_come_in_list_order_self_loops_skipped():
    # Station 0 has 5 idle vehicles; pairs listed (0,2), (0,0), (0,1), then station 1's.
    o = np.array([0, 0, 0, 1, 1, 1, 2, 2, 2])
    d = np.array([2, 0, 1, 1, 0, 2, 2, 0, 1])
    idle = np.array([5, 2, 0])
    counts = np.array([3.9, 100.0, 4.0, 7.0, 2.999, -0.5, 1.0, 3.0, 3.0])
    flows = counts_to_flows(counts, idle, o, d)
    # Row-major i != j: (0,1) (0,2) (1,0) (1,2) (2,0) (2,1). The self-loop's 100 takes
    # nothing; (0,2) comes first with int(3.9) = 3, (0,1) gets the 2 left of its 4;
    # int(2.999) = 2 on (1,0); -0.5 -> 0; station 2 has nothing idle.
    np.testing.assert_array_equal(flows, [2, 3, 2, 0, 0, 0])
    # The same counts listed the other way round at station 0: (0,1) first gets its 4.
    o2, d2 = o.copy(), d.copy()
    d2[[0, 2]] = d2[[2, 0]]
    c2 = counts.copy()
    c2[[0, 2]] = c2[[2, 0]]
    np.testing.assert_array_equal(counts_to_flows(c2, idle, o2, d2), [4, 1, 2, 0, 0, 0])
    with pytest.raises(InputError, match="one count per pair"):
        counts_to_flows(counts[:-1], idle, o[:-1], d[:-1])


def test_edge_counts_match_the_pair_by_pair_rule_on_a_city():
    sc = load_scenario("nyc_brooklyn")
    o, d = count_edges(sc.n_regions)
    rng = np.random.default_rng(0)
    low = EdgeCounts(sc.n_regions)
    for _ in range(20):
        idle = rng.integers(0, 60, sc.n_regions)
        counts = rng.normal(4.0, 6.0, sc.n_regions ** 2)
        flows = low(idle, counts)
        np.testing.assert_array_equal(flows, _first_come(counts, idle, o, d))
        env_o, _ = sc.edges
        assert np.all(np.bincount(env_o, weights=flows, minlength=sc.n_regions) <= idle)


def _zero_rows(traj: oo.Trajectories, rows: np.ndarray) -> oo.Trajectories:
    """The dataset with the actions and stays of ``rows`` set to zero."""
    actions, stays = traj.actions.copy(), traj["stays"].copy()
    actions[rows], stays[rows] = 0, 0
    extra = {k: traj[k] for k in ("idle", "params", "episode", "step", "rebalancing_cost",
                                  "next_matching_reward")}
    return oo.Trajectories(observations=traj.observations, actions=actions,
                           rewards=traj.rewards, terminals=traj["terminals"],
                           timeouts=traj["timeouts"],
                           next_observations=traj.next_observations,
                           metadata=traj.metadata, stays=stays, **extra)


@pytest.mark.parametrize("policy", ["INF", "DTV", "PROP"])
def test_the_e2e_dataset_holds_counts_on_all_pairs_with_the_research_reward(policy):
    sc = load_scenario("nyc_brooklyn")
    n = sc.n_regions
    traj = collect(sc, policy, 2, seed=4)
    data = e2e_dataset(traj, sc, drop_last_steps=False)
    o, d = count_edges(n)
    assert data["actions"].shape == (40, n * n)
    assert data["observations"].shape == (40, n, N_FEATURES)
    # Off the diagonal: the applied flows; on it: the assignment's stays (none for PROP).
    matrix = np.zeros((40, n, n))
    matrix[:, o, d] = data["actions"]
    off = ~np.eye(n, dtype=bool)
    np.testing.assert_array_equal(matrix[:, off], traj.actions)
    stays = matrix[:, np.arange(n), np.arange(n)]
    np.testing.assert_array_equal(stays, traj["stays"])
    out = traj.actions.reshape(40, n, n - 1).sum(axis=2)
    if policy == "INF":  # every idle vehicle is assigned: those not moved stay
        np.testing.assert_array_equal(stays, traj["idle"] - out)
    elif policy == "DTV":  # vehicles matched to requests at their own station
        assert stays.sum() > 0 and np.all(stays + out <= traj["idle"])
    else:
        assert stays.sum() == 0
    # Reward pax(t+1) - reb(t); the step's reward is pax(t) - reb(t), so within an
    # episode next_matching_reward[t] is reward[t+1] + rebalancing_cost[t+1].
    np.testing.assert_allclose(data["rewards"], traj["next_matching_reward"]
                               - traj["rebalancing_cost"])
    same = traj["episode"][1:] == traj["episode"][:-1]
    np.testing.assert_allclose(traj["next_matching_reward"][:-1][same],
                               (traj.rewards + traj["rebalancing_cost"])[1:][same])
    np.testing.assert_allclose(e2e_dataset(traj, sc, reward="step",
                                           drop_last_steps=False)["rewards"], traj.rewards)
    # By default each episode's last step (reading a matching past its end) is dropped.
    last = e2e_dataset(traj, sc)
    assert len(last["actions"]) == 38 and not last["timeouts"].any()
    keep = ~traj["timeouts"]
    np.testing.assert_array_equal(last["actions"], data["actions"][keep])
    np.testing.assert_allclose(last["rewards"], data["rewards"][keep])


def test_rows_without_any_vehicle_count_are_dropped():
    sc = load_scenario("nyc_brooklyn")
    traj = _zero_rows(collect(sc, "PROP", 1, seed=1), np.array([0, 5, 18]))
    assert np.all(np.any(traj.actions[[1, 19]] != 0, axis=1))
    data = e2e_dataset(traj, sc, drop_last_steps=False)
    assert len(data["actions"]) == 17 and np.all(np.any(data["actions"] != 0, axis=1))
    keep = np.setdiff1d(np.arange(20), [0, 5, 18])
    np.testing.assert_array_equal(data["observations"], traj.observations[keep])
    np.testing.assert_allclose(data["rewards"], research_rewards(traj)[keep])
    assert data["timeouts"].sum() == 1  # the last step moved vehicles: kept here
    assert len(e2e_dataset(traj, sc, drop_idle_rows=False,
                           drop_last_steps=False)["actions"]) == 20
    # Both rules at once (the default): 16 rows, none at the episode's end.
    both = e2e_dataset(traj, sc)
    np.testing.assert_array_equal(both["observations"], traj.observations[keep[:-1]])
    assert both["timeouts"].sum() == 0
    # A shares learner's support is refused: those targets are shares_dataset's.
    with pytest.raises(InputError, match="shares_dataset"):
        e2e_dataset(traj, sc, make_learner("E2E (shares)", "BC", sc, 0,
                                           AgentSettings(hidden=8)))


def test_the_e2e_learners_are_the_research_codes(one_thread):
    import torch
    from torch import nn

    from ohio_opt.rl.policies import SoftplusGaussianHead

    sc = load_scenario("nyc_brooklyn")
    settings = AgentSettings(hidden=16)
    bc = make_learner("E2E", "BC", sc, 0, settings)
    cfg = bc.config
    assert (cfg.loss, cfg.learning_rate, cfg.cosine_period) == ("nll", 1e-4, 10_000)
    assert cfg.normalize_observations is False  # raw features x 0.01
    iql = make_learner("E2E", "IQL", sc, 0, settings)
    for learner in (bc, iql):
        actor = learner.actor
        assert isinstance(actor.head, SoftplusGaussianHead)
        assert learner.action_support.kind == "real" and learner.action_shape == (196,)
        assert isinstance(actor.edge_act, nn.LeakyReLU)
        assert isinstance(actor.encoder.layers[0].act, nn.ReLU)  # GCN ReLU + residual
        obs = torch.rand(3, 14, N_FEATURES)
        raw = actor.raw(obs)
        assert raw.shape == (3, 196, 2)
        assert torch.all(actor(obs) >= 0)
        o, d = count_edges(14)
        np.testing.assert_array_equal(actor.origins.numpy(), o)
        np.testing.assert_array_equal(actor.destinations.numpy(), d)


def test_the_e2e_cql_and_sac_carry_the_research_codes_settings(one_thread):
    import math

    import torch
    from torch import nn

    from ohio_opt.rl import CQL, SAC
    from ohio_opt.rl.policies import SoftplusScaleGaussianHead

    sc = load_scenario("nyc_brooklyn")
    settings = AgentSettings(hidden=16)
    cql = make_learner("E2E", "CQL", sc, 0, settings)
    sac = make_sac(sc, 0, settings=settings, kind="E2E")
    assert isinstance(cql, CQL) and isinstance(sac, SAC)
    c = cql.config
    # CQL_e2e.py / main_CQL_e2e.py: discount 0.97, rewards x 0.1, lr 1e-4 / 3e-4, min-Q
    # weight 5, 10 random actions, no Lagrange, alpha 0.3 fixed, deterministic backup,
    # polyak 0.995, critics clipped at 200, batch 100, the logsumexp rows of its tiled
    # batch (_get_action_and_values: data_list * num_actions, outputs viewed (batch, 10)).
    assert (c.discount, c.reward_scale, c.actor_learning_rate, c.critic_learning_rate) == (
        0.97, 0.1, 1e-4, 3e-4)
    assert c.sample_layout == "tiled"
    assert (c.conservative_weight, c.num_sampled_actions, c.lagrange) == (5.0, 10, False)
    assert (c.initial_temperature, c.autotune_temperature, c.backup_entropy) == (
        0.3, False, False)
    assert (c.target_update_rate, c.grad_clip_norm, c.actor_grad_clip_norm) == (
        0.005, 200.0, math.inf)
    assert c.batch_size == 100 and c.normalize_observations is False
    # Random counts on [0, fleet / 10] (units of ten vehicles), weighted by the research
    # code's constant fleet / 10 * log(1/2), not the box's density.
    fleet = float(sc.fleet.sum())
    assert (c.random_action_low, c.random_action_high) == (0.0, fleet / 10)
    assert c.random_log_density == pytest.approx(fleet / 10 * math.log(0.5))
    s = sac.config
    # sac_e2e.py / main_SAC_e2e.py: discount 0.99, rewards x 0.1, lr 1e-4 / 4e-3, alpha
    # 0.3 fixed, polyak 0.995, clips 500 (critics) / 10 (actor), batch 100, the policy
    # acting from the first step.
    assert (s.discount, s.reward_scale, s.actor_learning_rate, s.critic_learning_rate) == (
        0.99, 0.1, 1e-4, 4e-3)
    assert (s.temperature, s.autotune_temperature, s.target_update_rate) == (0.3, False, 0.005)
    assert (s.grad_clip_norm, s.actor_grad_clip_norm, s.warmup_actions) == (500.0, 10.0,
                                                                              "policy")
    assert s.replay_actions == "env"  # the decoded counts, as main_SAC_e2e.py stores them
    assert s.batch_size == 100 and s.normalize_observations is False
    for learner in (cql, sac):
        actor = learner.actor
        assert isinstance(actor.head, SoftplusScaleGaussianHead)
        assert learner.action_support.kind == "real" and learner.action_shape == (196,)
        assert isinstance(actor.edge_act, nn.LeakyReLU)
        assert isinstance(actor.encoder.layers[0].act, nn.ReLU)
        np.testing.assert_array_equal(actor.origins.numpy(), count_edges(14)[0])
        assert torch.all(actor(torch.rand(3, 14, N_FEATURES)) >= 0)
    assert e2e_action_unit(cql) == 10.0 and e2e_action_unit(sac) == 1.0
    assert e2e_action_unit(make_learner("E2E", "IQL", sc, 0, settings)) == 1.0


def test_the_e2e_cql_trains_on_counts_in_tens_and_deploys_ten_times_its_actions(one_thread):
    from ohio_opt.problems.vehicle_routing.agents import family_dataset

    sc = load_scenario("nyc_brooklyn")
    traj = _zero_rows(collect(sc, "PROP", 1, seed=1), np.array([0, 5]))
    settings = AgentSettings(hidden=16)
    cql = make_learner("E2E", "CQL", sc, 0, settings)
    data = family_dataset("E2E", traj, None, sc, cql)
    counts = e2e_dataset(traj, sc, drop_idle_rows=False)
    # The research CQL keeps the all-zero rows (its IQL drops them) and divides by 10.
    assert len(data["actions"]) == 19 == len(counts["actions"])
    np.testing.assert_allclose(data["actions"], counts["actions"] / 10)
    iql = family_dataset("E2E", traj, None, sc, make_learner("E2E", "IQL", sc, 0, settings))
    assert len(iql["actions"]) == 17
    cql.fit(data, 3, progress=False)
    # The head diagnostics' error is in vehicles: ten times the learner's units.
    import torch

    from ohio_opt.problems.vehicle_routing.agents import head_diagnostics

    with torch.no_grad():
        mode = cql.actor(torch.as_tensor(data["observations"], dtype=torch.float32)).numpy()
    diag = head_diagnostics(cql, data, max_transitions=len(data["actions"]))
    assert diag["mode_abs_error"] == pytest.approx(
        10 * np.mean(np.abs(mode - data["actions"])), rel=1e-4)
    env = VehicleRoutingEnv(sc)
    obs, _ = env.reset(seed=3)
    agent = make_agent("E2E", cql, env)
    assert agent.low_level_policy.unit == 10.0
    idle = controller_state(obs)
    counts = np.linspace(0.0, 3.0, 196)
    np.testing.assert_array_equal(EdgeCounts(14, 10.0)(idle, counts),
                                  EdgeCounts(14)(idle, counts * 10))
    profits = agent_returns("E2E", cql, sc, 1, 7)
    assert profits.shape == (1,) and np.isfinite(profits[0])
    with pytest.raises(InputError, match="unit"):
        EdgeCounts(14, 0.0)
    with pytest.raises(InputError, match="action_unit"):
        e2e_dataset(traj, sc, action_unit=-1.0)


def test_the_e2e_sac_trains_online_on_counts(one_thread, monkeypatch):
    from rl.rl_helpers import kept_replay_actions

    from ohio_opt.problems.vehicle_routing import node_features
    from ohio_opt.problems.vehicle_routing.agents import make_env, train_sac

    kept = kept_replay_actions(monkeypatch)

    sc = load_scenario("nyc_brooklyn")
    traj = collect(sc, "INF", 1, seed=0)
    features = node_features(traj.observations, sc.n_regions)
    env = make_env("E2E", sc, make_sac(sc, 0, settings=AgentSettings(hidden=8), kind="E2E"))
    assert env.action_space.shape == (196,) and np.all(np.isinf(env.action_space.high))
    sac, returns = train_sac("E2E", sc, features, 2, 0, AgentSettings(hidden=8),
                             warmup_steps=20)
    assert returns.shape == (2,) and np.all(np.isfinite(returns))
    assert sac.total_updates == 21 and sac.config.batch_size == 20
    # The replay keeps the counts decoded, max(0, int(a)): whole, non-negative vehicles.
    counts = np.concatenate(kept)
    assert counts.shape == (40, 196) and counts.min() >= 0
    np.testing.assert_array_equal(counts, np.floor(counts))
    assert counts.max() > 0
    profits = agent_returns("E2E", sac, sc, 1, 0)
    assert profits.shape == (1,) and np.isfinite(profits[0])


def test_the_deployed_e2e_agent_samples_counts_reproducibly(one_thread):
    sc = load_scenario("nyc_brooklyn")
    traj = collect(sc, "INF", 2, seed=0)
    settings = AgentSettings(hidden=16)
    bc = make_learner("E2E", "BC", sc, 0, settings)
    bc.fit(e2e_dataset(traj, sc), 30, progress=False)
    env = VehicleRoutingEnv(sc)
    obs, _ = env.reset(seed=3)
    import torch

    torch.manual_seed(0)
    agent = make_agent("E2E", bc, env)
    first = agent.step(obs)
    second = make_agent("E2E", bc, env).step(obs)
    assert not np.array_equal(first, second)  # sampled, not the mean
    for flows in (first, second):
        assert flows.shape == (182,) and np.array_equal(flows, np.floor(flows))
        out = np.bincount(env.origins, weights=flows, minlength=env.n)
        assert np.all(out <= controller_state(obs)) and flows.min() >= 0
    a = agent_returns("E2E", bc, sc, 1, 7)
    state = torch.get_rng_state()
    np.testing.assert_array_equal(agent_returns("E2E", bc, sc, 1, 7), a)
    assert torch.equal(torch.get_rng_state(), state)  # the global stream is left alone


def test_one_e2e_cell_runs_through_the_experiment_runner(cache, tmp_path, one_thread,
                                                         monkeypatch):
    from ohio_opt.experiments import Store, run_cells
    from ohio_opt.problems.vehicle_routing import experiment as vrx

    def no_relabel(*args, **kwargs):
        raise AssertionError("an E2E cell reads the raw dataset: nothing to relabel")

    # Only OHIO reads the relabelled dataset: an E2E cell does not run the inverse.
    monkeypatch.setattr(vrx, "relabel_dataset", no_relabel)
    d = vrx.DOMAIN
    cells = d.cells("quick", rows=["nyc_brooklyn INF"],
                    columns=["E2E IQL", "E2E CQL", "E2E SAC"])
    report = run_cells(cells, store=tmp_path / "results", progress=False,
                       domains={"vehicle_routing": d})
    assert not report.failed
    records = {r.cell.column: r
               for r in Store(tmp_path / "results").records("vehicle_routing", "quick")}
    assert set(records) == {"E2E IQL", "E2E CQL", "E2E SAC"}
    b = d.preset("quick")
    for algo, rec in ((c.rsplit(" ", 1)[1], r) for c, r in records.items()):
        assert rec.cell.family == "E2E" and rec.cell.algorithm == algo
        assert len(rec.outcome.scores) == b["eval_episodes"]
        assert np.all(np.isfinite(rec.outcome.scores))
    iql, cql, sac = records["E2E IQL"], records["E2E CQL"], records["E2E SAC"]
    assert iql.outcome.budget["updates"] == b["iql_updates"]
    assert cql.outcome.budget["updates"] == b["cql_updates"]
    assert 0 < iql.outcome.budget["dataset_transitions"] <= 20 * b["dataset_episodes"]
    # CQL keeps the all-zero rows that IQL drops (INF moves vehicles at every step here).
    assert iql.outcome.budget["dataset_transitions"] <= cql.outcome.budget[
        "dataset_transitions"] == 19 * b["dataset_episodes"]
    assert sac.outcome.budget["sac_warmup"] == b["e2e_sac_warmup"]
    assert len(sac.outcome.metrics["training_returns"]) == b["sac_episodes"]


def test_ohio_datasets_take_the_research_reward_as_the_e2e_ones():
    from ohio_opt.problems.vehicle_routing.agents import family_dataset, ohio_dataset
    from ohio_opt.problems.vehicle_routing.collect import relabel_dataset

    sc = load_scenario("nyc_brooklyn")
    traj = collect(sc, "PROP", 2, seed=4)
    high = relabel_dataset(traj, progress=False)
    step = ohio_dataset(high, sc.n_regions)
    np.testing.assert_allclose(step["rewards"], high["rewards"])
    research = ohio_dataset(high, sc.n_regions, reward="research")
    keep = ~np.asarray(high["timeouts"], dtype=bool)
    assert len(research["rewards"]) == int(keep.sum()) == 38
    np.testing.assert_allclose(research["rewards"], research_rewards(high)[keep])
    np.testing.assert_array_equal(research["actions"], step["actions"][keep])
    via = family_dataset("OHIO", traj, high, sc, None, ohio_reward="research")
    np.testing.assert_allclose(via["rewards"], research["rewards"])
    with pytest.raises(InputError, match="reward must be one of"):
        ohio_dataset(high, sc.n_regions, reward="pax")


def _ended_by_terminal(data, row):
    """``data`` with the episode ending at ``row`` ended by a terminal, not a timeout."""
    fields = data.as_dict()
    terminals, timeouts = fields["terminals"].copy(), fields["timeouts"].copy()
    assert timeouts[row] and not terminals[row]
    terminals[row], timeouts[row] = True, False
    return type(data)(**{**fields, "terminals": terminals, "timeouts": timeouts},
                      metadata=data.metadata)


def test_each_episodes_last_step_is_dropped_whether_it_ends_by_timeout_or_terminal():
    from ohio_opt.problems.vehicle_routing.agents import ohio_dataset
    from ohio_opt.problems.vehicle_routing.collect import relabel_dataset

    sc = load_scenario("nyc_brooklyn")
    traj = collect(sc, "PROP", 2, seed=4)
    high = _ended_by_terminal(relabel_dataset(traj, progress=False), 19)
    research = ohio_dataset(high, sc.n_regions, reward="research")
    keep = np.setdiff1d(np.arange(40), [19, 39])
    assert len(research["rewards"]) == 38 and not research["terminals"].any()
    np.testing.assert_allclose(research["rewards"], research_rewards(high)[keep])
    # The step reward keeps every row; so do the E2E counts without drop_last_steps.
    assert len(ohio_dataset(high, sc.n_regions)["rewards"]) == 40
    ended = _ended_by_terminal(traj, 19)
    e2e = e2e_dataset(ended, sc, drop_idle_rows=False)
    assert len(e2e["rewards"]) == 38 and not e2e["terminals"].any()
    np.testing.assert_allclose(e2e["rewards"], research_rewards(ended)[keep])
    assert len(e2e_dataset(ended, sc, drop_idle_rows=False, drop_last_steps=False)[
        "rewards"]) == 40
