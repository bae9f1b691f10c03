"""Supply chain: environment, LP controller and its dual_lp inverse, behaviour policies,
datasets and their relabelling."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import networkx as nx
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ohio_opt as oo
from ohio_opt.agent import ActionSupport, HierarchicalAgent
from ohio_opt.envs import SupportActionEnv
from ohio_opt.errors import InputError
from ohio_opt.evaluate import normalised_score
from ohio_opt.problems import supply_chain as sc
from ohio_opt.problems.paper import TABLE5, cell_text
from ohio_opt.problems.supply_chain.env import AVAILABLE, N_BASE_FEATURES

ROOT = Path(__file__).resolve().parents[2]


# ------------------------------------------------------------------------ fixtures

@pytest.fixture(scope="module")
def controllers():
    return {name: sc.LPController(name) for name in ("1W3S", "1W10S")}


@pytest.fixture(scope="module")
def datasets(controllers):
    """Small HEU and MPC datasets of both configurations, relabelled."""
    out = {}
    for name, episodes in (("1W3S", 3), ("1W10S", 2)):
        heu = sc.grid_search_order_up_to(name, episodes=3, seed=5, sweeps=1).policy(name)
        for label, policy, n in (("HEU", heu, 4), ("MPC", sc.MPCPolicy(name), episodes)):
            traj = sc.collect(name, policy, episodes=n, seed=11)
            out[name, label] = (traj, sc.relabel_dataset(traj, controllers[name]))
    return out


def random_states(config, n, rng):
    c = sc.get_config(config)
    return np.c_[rng.uniform(0, c.warehouse_capacity, n),
                 rng.uniform(0, 1, (n, c.n_stores)) * c.store_capacity]


# ------------------------------------------------------------------------ configuration

def test_configs_follow_the_paper_tables():
    a = sc.get_config("1W3S")
    assert a.demand_max == (5, 15, 20) and a.demand_frequency == (2, 4, 6)
    assert a.demand_phase == (1, 3, 6) and a.storage_capacity == (50, 15, 15, 15)
    assert a.storage_cost == (0.1, 0.5, 0.5, 0.5) and a.production_capacity == 25
    # The research code's environment by default: 1W3S backorder cost 1 (the table's 1.5 is
    # the "paper_text" variant's).
    assert (a.price, a.backorder_cost, a.production_cost, a.transport_cost) == (15, 1.0, 5, 0.5)
    assert a.variant == "research_code" and a.integer_actions and a.soft_store_capacity
    assert (a.demand_period, a.demand_step_offset) == (31, 1)
    p = sc.get_config("1W3S", variant="paper_text")
    assert p.backorder_cost == 1.5 and not p.integer_actions and not p.soft_store_capacity
    assert (p.demand_period, p.demand_step_offset) == (30, 0)
    assert sc.get_config("1W10S", variant="paper_text").backorder_cost == 1.5
    assert sc.get_config(a, variant="paper_text").variant == "paper_text"
    b = sc.get_config("1W10S")
    assert b.backorder_cost == 1.5
    assert b.demand_max == (5,) * 4 + (10,) * 3 + (18,) * 3 and b.production_capacity == 60
    assert b.storage_capacity == (80,) + (15,) * 10 and b.storage_cost == (0.005,) + (2,) * 10
    cap = sc.get_config("1W10S-CAP")
    assert cap.storage_capacity == (80,) + (10,) * 10
    # The research code's 6 per unit ordered beyond the warehouse stock; the paper names none.
    assert a.unshippable_penalty == b.unshippable_penalty == cap.unshippable_penalty == 6.0
    assert p.unshippable_penalty == 0.0
    assert cap.demand_max == b.demand_max and cap.episode_length == b.episode_length == 30


def test_config_errors_say_what_to_do():
    with pytest.raises(InputError, match="choose one of"):
        sc.get_config("2W5S")
    with pytest.raises(InputError, match="variant must be one of"):
        sc.get_config("1W3S", variant="paper")
    with pytest.raises(InputError, match="whole number"):
        sc.SupplyChainConfig(name="x", n_stores=1, demand_max=5, demand_frequency=1,
                             demand_phase=0, demand_noise=1.5, storage_capacity=(10, 10),
                             storage_cost=(1, 1), initial_inventory=(0, 0))
    with pytest.raises(InputError, match="travel_time and production_time must be 1"):
        sc.SupplyChainConfig(name="x", n_stores=1, demand_max=5, demand_frequency=1,
                             demand_phase=0, storage_capacity=(10, 10), storage_cost=(1, 1),
                             initial_inventory=(0, 0), travel_time=2)
    with pytest.raises(InputError, match="needs 3 entries"):
        sc.SupplyChainConfig(name="x", n_stores=2, demand_max=5, demand_frequency=1,
                             demand_phase=0, storage_capacity=(10, 10), storage_cost=(1,),
                             initial_inventory=(0,))


def test_demand_is_the_research_codes_seasonal_formula():
    """max(0, round(m + k)), k uniform in {-2..1}, period 31 over steps 1..30."""
    c = sc.get_config("1W3S")
    d = sc.sample_demand(c, np.random.default_rng(3))
    k = np.array([-2.0, -1.0, 0.0, 1.0])[np.random.default_rng(3).integers(0, 4, (30, 3))]
    t = np.arange(1, 31)[:, None]
    dmax, f, r = np.array([5, 15, 20]), np.array([2, 4, 6]), np.array([1, 3, 6])
    mean = dmax / 2 * (1 + np.cos(f * math.pi * (2 * r + t) / 31))
    np.testing.assert_array_equal(d, np.maximum(0, np.round(mean + k)))
    rng = np.random.default_rng(0)
    many = np.stack([sc.sample_demand(c, rng) for _ in range(4000)])
    np.testing.assert_allclose(many.mean(axis=0), sc.expected_demand(c, np.arange(30)),
                               atol=0.06)
    np.testing.assert_array_equal(many.min(axis=0), sc.minimum_demand(c, np.arange(30)))


def test_demand_is_the_papers_seasonal_formula_in_the_paper_text_variant():
    c = sc.get_config("1W3S", variant="paper_text")
    d = sc.sample_demand(c, np.random.default_rng(3))
    noise = np.random.default_rng(3).uniform(0, 2, (30, 3))
    t = np.arange(30)[:, None]
    dmax, f, r = np.array([5, 15, 20]), np.array([2, 4, 6]), np.array([1, 3, 6])
    expected = np.floor(dmax / 2 * (1 + np.cos(f * math.pi * (2 * r + t) / 30)) + noise)
    np.testing.assert_array_equal(d, expected)
    # The forecast is the conditional mean: compare with a Monte-Carlo average.
    rng = np.random.default_rng(0)
    many = np.stack([sc.sample_demand(c, rng) for _ in range(4000)])
    np.testing.assert_allclose(many.mean(axis=0), sc.expected_demand(c, np.arange(30)),
                               atol=0.05)


# ------------------------------------------------------------------------ environment

@pytest.mark.filterwarnings("ignore:.*(Box|symmetric).*:UserWarning")
def test_env_follows_the_gymnasium_api():
    env = sc.SupplyChainEnv("1W3S")
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=4)
    assert obs["nodes"].shape == (4, N_BASE_FEATURES + 10) and obs["edges"].shape == (3, 2)
    assert isinstance(env.graph, nx.DiGraph) and sorted(env.graph.edges) == [(0, 1), (0, 2),
                                                                               (0, 3)]
    steps, truncated = 0, False
    while not truncated:
        obs, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert not terminated
        steps += 1
    assert steps == 30
    with pytest.raises(InputError, match="episode is over"):
        env.step(np.zeros(4))


def test_env_is_deterministic_given_the_seed():
    def run(seed):
        env = sc.SupplyChainEnv("1W10S")
        obs, _ = env.reset(seed=seed)
        rewards = []
        for _ in range(5):
            obs, r, *_ = env.step(np.full(11, 3.0))
            rewards.append(r)
        return obs["nodes"], rewards

    a, b, other = run(7), run(7), run(8)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1] and a[1] != other[1]


def test_one_step_by_hand_research_code():
    """Sales from the stock held; holding and capacity excess charged on the stock after
    sales (kept, soft); arrivals after; actions rounded to integers."""
    c = sc.get_config("1W3S")
    sim = sc.SupplyChainSimulator(c, 1)
    demand = np.zeros((1, 30, 3))
    demand[0, 0] = (4, 12, 3)
    sim.reset(demand=demand)
    sim.inventory = np.array([[20.0, 10.0, 10.0, 19.0]])
    # Produce 30 (cut to 25, a violation); ship 2.4 -> 2, 5, 12 (stock 20 covers 19).
    _, reward, _, info = sim.step(np.array([[30.0, 2.4, 5.0, 12.0]]))
    sold = np.array([4.0, 10.0, 3.0])
    held = np.array([20 - 19, 10 - 4, 10 - 10, 19 - 3])  # store 3: 16 > 15 after sales
    np.testing.assert_array_equal(sim.inventory[0], held + [25, 2, 5, 12])
    np.testing.assert_array_equal(sim.backlog[0], [0, 2, 0])
    assert info["capacity_violation"][0] == 1 and info["production_violation"][0] == 1
    assert info["violations"][0] == 2 and info["rounded"][0] == 1
    expected = (15 * sold.sum() - held @ np.array(c.storage_cost) - 5 * 25 - 0.5 * 19
                - 22.5 * 1 - 1.0 * 2)
    assert reward[0] == pytest.approx(expected)


def test_one_step_by_hand_paper_text():
    """Sales from the stock held, arrivals after, capacity excess discarded and charged."""
    c = sc.get_config("1W3S", variant="paper_text")
    sim = sc.SupplyChainSimulator(c, 1)
    demand = np.zeros((1, 30, 3))
    demand[0, 0] = (4, 12, 3)
    sim.reset(demand=demand)
    sim.inventory = np.array([[20.0, 10.0, 10.0, 10.0]])
    # Produce 30 (clipped to 25); ship 2, 5, 12 (store 3 overflows: 7 + 12 = 19 > 15).
    _, reward, _, info = sim.step(np.array([[30.0, 2.0, 5.0, 12.0]]))
    sold = np.array([4.0, 10.0, 3.0])
    stock = np.array([20 - 19 + 25, 10 - 4 + 2, 10 - 10 + 5, 15.0])
    np.testing.assert_array_equal(sim.inventory[0], stock)
    np.testing.assert_array_equal(sim.backlog[0], [0, 2, 0])
    assert info["capacity_violation"][0] == 4 and info["violations"][0] == 2
    expected = (15 * sold.sum() - stock @ np.array(c.storage_cost) - 5 * 25 - 0.5 * 19
                - 22.5 * 4 - 1.5 * 2)
    assert reward[0] == pytest.approx(expected)


@pytest.mark.parametrize("variant,shipped", [("paper_text", [3.0, 1.5, 1.5]),
                                             ("research_code", [3.0, 2.0, 1.0])])
def test_orders_beyond_the_stock_are_rationed_and_counted(variant, shipped):
    """Proportional rationing; with integer actions, whole units (remainder to the largest
    fractional share, ties to the lower store index)."""
    sim = sc.SupplyChainSimulator(sc.get_config("1W3S", variant=variant), 1)
    sim.reset(seed=0)
    sim.inventory = np.array([[6.0, 0.0, 0.0, 0.0]])
    _, _, _, info = sim.step(np.array([[0.0, 6.0, 3.0, 3.0]]))
    np.testing.assert_allclose(info["shipments"][0], shipped)
    assert info["stock_violation"][0] == pytest.approx(6.0) and info["violations"][0] == 1
    assert sim.inventory[0, 0] == 0.0


def test_ordering_beyond_the_stock_costs_the_research_codes_6_per_unit():
    """Charged on the requested total before rounding, less the warehouse stock (which
    includes the production finished this step); nothing within the stock; 0 in the paper
    text's variant."""
    from dataclasses import replace

    c = sc.get_config("1W3S")
    rewards = {}
    for penalty in (6.0, 0.0):
        sim = sc.SupplyChainSimulator(replace(c, unshippable_penalty=penalty), 1)
        sim.reset(seed=0)
        sim.inventory = np.array([[6.0, 0.0, 0.0, 0.0]])
        _, reward, _, info = sim.step(np.array([[0.0, 6.4, 3.0, 3.0]]))
        rewards[penalty] = reward[0]
        assert info["over_ordered"][0] == pytest.approx(12.4 - 6.0)
        assert info["stock_violation"][0] == pytest.approx(6.0)  # 12 rounded, 6 shipped
        assert info["unshippable_cost"][0] == pytest.approx(penalty * 6.4)
    assert rewards[0.0] - rewards[6.0] == pytest.approx(6 * 6.4)
    # Within the stock: no charge.
    sim = sc.SupplyChainSimulator(c, 1)
    sim.reset(seed=0)
    sim.inventory = np.array([[6.0, 0.0, 0.0, 0.0]])
    _, _, _, info = sim.step(np.array([[0.0, 2.0, 2.0, 2.0]]))
    assert info["over_ordered"][0] == 0 and info["unshippable_cost"][0] == 0
    sim = sc.SupplyChainSimulator(sc.get_config("1W3S", variant="paper_text"), 1)
    sim.reset(seed=0)
    sim.inventory = np.array([[6.0, 0.0, 0.0, 0.0]])
    _, _, _, info = sim.step(np.array([[0.0, 6.0, 3.0, 3.0]]))
    assert info["over_ordered"][0] == 6 and info["unshippable_cost"][0] == 0
    with pytest.raises(InputError, match="unshippable_penalty"):
        replace(c, unshippable_penalty=-1.0)


def test_behaviour_policies_never_order_beyond_the_stock():
    """So the penalty leaves the behaviour column and the datasets' rewards unchanged."""
    for name in ("1W3S", "1W10S"):
        c = sc.get_config(name)
        demand = sc.sample_demands(c, 2, 4)
        for label in ("heuristic", "mpc"):
            res = sc.evaluate(c, sc.behaviour_policy(c, label), demand=demand)
            assert res.info_totals("over_ordered").max() == 0, (name, label)


def test_env_rejects_bad_actions():
    sim = sc.SupplyChainSimulator("1W3S", 2)
    with pytest.raises(InputError, match="call reset"):
        sim.step(np.zeros((2, 4)))
    sim.reset(seed=0)
    with pytest.raises(InputError, match=r"shape \(2, 4\)"):
        sim.step(np.zeros((2, 3)))
    # Negative actions are refused (never clipped silently); solver round-off is not.
    with pytest.raises(InputError, match="non-negative"):
        sim.step(np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]))
    _, _, _, info = sim.step(np.full((2, 4), -1e-9))
    assert info["violations"].sum() == 0
    # Fractional actions are rounded (the research code's integer actions) and counted.
    _, _, _, info = sim.step(np.array([[1.4, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0]]))
    np.testing.assert_array_equal(info["production"], [1.0, 2.0])
    np.testing.assert_array_equal(info["rounded"], [1, 0])
    paper = sc.SupplyChainSimulator(sc.get_config("1W3S", variant="paper_text"), 1)
    paper.reset(seed=0)
    _, _, _, info = paper.step(np.array([[1.4, 0.0, 0.0, 0.0]]))
    assert info["production"][0] == 1.4 and info["rounded"][0] == 0


def test_bad_demand_and_levels_say_what_is_wrong():
    sim = sc.SupplyChainSimulator("1W3S", 1)
    demand = np.ones((1, 30, 3))
    demand[0, 4, 2] = -2.0
    with pytest.raises(InputError, match="negative, the first at episode 0, step 4, store 2"):
        sim.reset(demand=demand)
    demand[0, 4, 2] = np.nan
    with pytest.raises(InputError, match="finite"):
        sim.reset(demand=demand)
    with pytest.raises(InputError, match=r"shape \(1, 30, 3\)"):
        sim.reset(demand=np.ones((1, 29, 3)))
    with pytest.raises(InputError, match="finite"):
        sc.OrderUpToPolicy("1W3S", [3, float("nan"), 13], 46)
    with pytest.raises(InputError, match="finite"):
        sc.OrderUpToPolicy("1W3S", [3, 9, 13], float("nan"))
    with pytest.raises(InputError, match="non-negative"):
        sc.OrderUpToPolicy("1W3S", [3, -1, 13], 46)


def test_graph_arrays_match_the_rl_convention():
    adj, ef = sc.graph_arrays(sc.get_config("1W3S"))
    # adjacency[j, i] marks the edge i -> j (warehouse 0 ships to the stores).
    assert adj[1:, 0].tolist() == [1, 1, 1] and adj[0].sum() == 0 and adj.sum() == 3
    assert ef[2, 0].tolist() == [1.0, 0.5]


# ------------------------------------------------------------------------ controller

def test_the_controller_is_an_lp_inverted_by_dual_lp(controllers):
    for ctrl in controllers.values():
        assert ctrl.policy.problem_class == "lp"
        assert ctrl.inverse.method == "dual_lp" and ctrl.inverse.case == "action"
        assert ctrl.inverse.n_goal == ctrl.n_stores + 1


@pytest.mark.parametrize("name", ["1W3S", "1W10S"])
def test_weighted_lp_equals_the_lexicographic_two_solve(name, controllers, rng):
    ctrl = controllers[name]
    n = 60
    S = random_states(name, n, rng)
    # Goals that often overfill the stores and overdraw the warehouse.
    U = np.c_[rng.uniform(0, 40, n), rng.uniform(0, 25, (n, ctrl.n_stores))]
    w, lex = ctrl.solve(S, U), ctrl.solve_lexicographic(S, U)
    assert w.ok.all() and lex.ok.all()
    np.testing.assert_allclose(w.excess, lex.excess, atol=1e-7)
    np.testing.assert_allclose(w.deviation, lex.deviation, atol=1e-7)
    # Stores that can take everything are never overfilled.
    assert np.all(w.excess <= 1e-9)
    # The HiGHS LP built from the declaration and CasADi's own solve of it agree.
    casadi = ctrl.inverse.forward(S, U)
    np.testing.assert_allclose(casadi @ ctrl.cost, w.decision @ ctrl.cost, atol=1e-7)


def test_controller_actions_are_feasible(controllers, rng):
    ctrl = controllers["1W10S"]
    c = ctrl.config
    S = random_states("1W10S", 100, rng)
    U = np.c_[rng.uniform(0, 80, 100), rng.uniform(0, 30, (100, 10))]
    A = ctrl.act(S, U)
    # Ties (a short warehouse) are broken the same way whatever was solved before.
    np.testing.assert_array_equal(ctrl.act(S[40:45], U[40:45]), A[40:45])
    assert np.all(A >= 0) and np.all(A[:, 0] <= c.production_capacity + 1e-9)
    assert np.all(A[:, 1:].sum(axis=1) <= S[:, 0] + 1e-9)
    assert np.all(S[:, 1:] + A[:, 1:] <= c.store_capacity + 1e-9)
    assert np.all(S[:, 0] - A[:, 1:].sum(axis=1) + A[:, 0] <= c.warehouse_capacity + 1e-9)


def test_weight_must_dominate():
    with pytest.raises(InputError, match="must exceed 2"):
        sc.LPController("1W3S", weight=1.5)


def test_dual_lp_recovers_goals_that_reproduce_the_lp_actions(controllers, rng):
    ctrl = controllers["1W3S"]
    S = random_states("1W3S", 80, rng)
    A = ctrl.act(S, np.c_[rng.uniform(0, 25, 80), rng.uniform(0, 15, (80, 3))])
    res = ctrl.recover_goals(S, A)
    assert res.method == "dual_lp" and res.converged.all()
    np.testing.assert_allclose(res.goals, ctrl.closed_form_goals(A), atol=1e-6)
    np.testing.assert_allclose(ctrl.act(S, res.goals), A, atol=1e-6)


def test_dual_lp_flags_actions_the_lp_would_never_take(controllers):
    ctrl = controllers["1W3S"]
    S = np.array([[10.0, 12.0, 0.0, 0.0], [10.0, 0.0, 0.0, 0.0]])
    A = np.array([[0.0, 5.0, 0.0, 0.0],    # overfills store 1 (12 + 5 > 15): not optimal
                  [0.0, 8.0, 8.0, 0.0]])   # ships 16 from a stock of 10: infeasible
    res = ctrl.recover_goals(S, A)
    assert not res.converged.any()
    # Residual = constraint violation + duality gap relative to 1 + |c^T a|: the first
    # action is feasible but far from optimal, the second ships 6 units it does not have.
    assert res.residual[0] > 0.1
    assert res.residual[1] >= 6.0 - 1e-9


# ------------------------------------------------------------------------ policies

def test_grid_search_is_deterministic_and_beats_its_start():
    a = sc.grid_search_order_up_to("1W3S", episodes=3, seed=2, sweeps=1)
    b = sc.grid_search_order_up_to("1W3S", episodes=3, seed=2, sweeps=1)
    np.testing.assert_array_equal(a.store_levels, b.store_levels)
    assert a.warehouse_level == b.warehouse_level and a.evaluated > 800
    demand = sc.sample_demands(sc.get_config("1W3S"), 3, 2)
    empty = sc.evaluate("1W3S", sc.OrderUpToPolicy("1W3S", [5, 5, 5], 10), demand=demand)
    best = sc.evaluate("1W3S", a.policy("1W3S"), demand=demand)
    assert best.mean == pytest.approx(a.mean_return) and best.mean > empty.mean


def test_order_up_to_rations_the_stock_before_this_steps_production_research_code():
    """The research code's S-type rule: orders ``S - (x - d - b)`` are rationed from the
    warehouse stock without the production finishing this step, each share rounded down;
    production tops the full stock up to the warehouse level."""
    c = sc.get_config("1W3S")
    sim = sc.SupplyChainSimulator(c, 1)
    demand = np.zeros((1, 30, 3))
    demand[0, 0] = 2.0
    sim.reset(demand=demand)
    np.testing.assert_array_equal(sim.arriving_production, [0.0])
    sim.inventory = np.array([[20.0, 1.0, 1.0, 1.0]])
    sim.arriving_production = np.array([12.0])
    policy = sc.OrderUpToPolicy(c, [3, 9, 13], 46)
    # Orders 4, 10, 14 (28) against 20 - 12 = 8 units: floor(8 x share) = 1, 2, 4.
    # Production: 46 - (20 - 7) = 33, cut to the production capacity 25.
    np.testing.assert_array_equal(policy.act(sim), [[25.0, 1.0, 2.0, 4.0]])
    _, _, _, info = sim.step(policy.act(sim))
    np.testing.assert_array_equal(sim.arriving_production, info["production"])
    # The paper-text rule rations the full stock (whole units, remainder to the largest
    # fractional share): orders 3, 9, 13 (25) against 20.
    paper = sc.get_config("1W3S", variant="paper_text")
    sim = sc.SupplyChainSimulator(paper, 1)
    sim.reset(demand=demand)
    sim.inventory = np.array([[20.0, 1.0, 1.0, 1.0]])
    sim.arriving_production = np.array([12.0])
    np.testing.assert_allclose(sc.OrderUpToPolicy(paper, [3, 9, 13], 46).act(sim),
                               [[25.0, 2.4, 7.2, 10.4]])


@pytest.mark.parametrize("name,row", [("1W3S", "1W3S-Heur"), ("1W10S", "1W10S-Heur")])
def test_paper_heuristic_levels_give_the_papers_behaviour_scores(name, row):
    """The paper's Heur levels under the research code's rule score within 3 points of the
    paper's Beh. column against MPC-Oracle (81.7 and 15.3; rationing the full warehouse
    stock instead gave 87.5 and 80.7)."""
    c = sc.get_config(name)
    demand = sc.sample_demands(c, 6, 200)
    heu = sc.evaluate(c, sc.behaviour_policy(c, "heuristic"), demand=demand)
    oracle = sc.evaluate(c, sc.behaviour_policy(c, "mpc_oracle"), demand=demand)
    score = normalised_score(heu.returns, oracle.returns)
    assert abs(score - TABLE5[row, "behaviour"].mean) <= 3.0, score
    assert heu.violations.sum() == 0


def test_behaviour_policies_rank_as_expected_without_violations():
    c = sc.get_config("1W3S")
    demand = sc.sample_demands(c, 3, 21)
    heu = sc.evaluate(c, sc.grid_search_order_up_to(c, episodes=3, seed=0).policy(c),
                      demand=demand)
    mpc = sc.evaluate(c, sc.MPCPolicy(c), demand=demand)
    oracle = sc.evaluate(c, sc.MPCPolicy(c, forecast="oracle"), demand=demand)
    assert oracle.mean >= mpc.mean > heu.mean
    for r in (heu, mpc, oracle):
        assert r.violations.sum() == 0 and r.info_totals("capacity_violation").sum() == 0
    assert 80 < normalised_score(heu.returns, oracle.returns) < 100


def test_mpc_milp_and_its_relaxation_agree_with_perfect_foresight():
    """With integral demand the oracle's LP relaxation is integral: the MILP adds nothing."""
    c = sc.get_config("1W3S")
    demand = sc.sample_demands(c, 1, 3)
    milp = sc.evaluate(c, sc.MPCPolicy(c, forecast="oracle"), demand=demand)
    lp = sc.evaluate(c, sc.MPCPolicy(c, forecast="oracle", integer=False), demand=demand)
    assert milp.mean == pytest.approx(lp.mean, rel=1e-6)


def test_mpc_rejects_bad_settings():
    with pytest.raises(InputError, match="forecast must be"):
        sc.MPCPolicy("1W3S", forecast="noisy")
    with pytest.raises(InputError, match="unknown behaviour policy"):
        sc.behaviour_policy("1W3S", "random")


# ------------------------------------------------------------------------ datasets

@pytest.mark.parametrize("name", ["1W3S", "1W10S"])
@pytest.mark.parametrize("label", ["HEU", "MPC"])
def test_dual_lp_goals_equal_the_closed_form_on_every_transition(name, label, datasets,
                                                                 controllers):
    traj, hl = datasets[name, label]
    ctrl = controllers[name]
    assert len(hl) == len(traj) and hl.metadata["inverse"]["method"] == "dual_lp"
    assert hl.converged.all() and hl.metadata["dropped_nonfinite"] == 0
    np.testing.assert_allclose(hl.goals, ctrl.closed_form_goals(traj.actions), atol=1e-6)
    assert np.all(hl.residual <= 1e-6)
    # Driving the LP with the recovered goals reproduces the behaviour policy's actions.
    np.testing.assert_allclose(ctrl.act(traj.controller_states, hl.goals), traj.actions,
                               atol=1e-6)


@pytest.mark.parametrize("name", ["1W3S", "1W10S"])
@pytest.mark.parametrize("label", ["HEU", "MPC"])
def test_one_relabel_call_on_graph_observations_gives_the_flattened_paths_goals(
        name, label, datasets, controllers):
    """relabel_dataset is one oo.relabel call on the graph observations (state_fn,
    action_fn, carry); it gives bit for bit the goals of the former path, which flattened
    the observations, lifted the actions outside relabel and re-attached the extra fields,
    and those goals are the closed form."""
    traj, _ = datasets[name, label]
    ctrl = controllers[name]
    hl = sc.relabel_dataset(traj, ctrl, chunk_size=32, progress=False)
    n_rows, n_nodes, n_feat = traj.observations.shape
    cols = np.arange(n_nodes) * n_feat + AVAILABLE
    flat = oo.Trajectories(
        observations=traj.observations.reshape(n_rows, -1),
        actions=ctrl.lift(traj.observations[:, :, AVAILABLE], traj.actions),
        rewards=traj.rewards, terminals=traj.terminals, timeouts=traj.timeouts,
        next_observations=traj.next_observations.reshape(n_rows, -1), metadata=traj.metadata)
    old = oo.relabel(flat, ctrl.inverse, state_fn=lambda x: x[:, cols],
                     goal_bounds=(ctrl.goal_low, ctrl.goal_high), chunk_size=32,
                     progress=False)
    for field in ("goals", "actions", "residual", "converged", "start_index", "rewards",
                  "terminals", "timeouts"):
        np.testing.assert_array_equal(hl[field], old[field], err_msg=field)
    np.testing.assert_array_equal(hl.observations.reshape(len(hl), -1), old.observations)
    np.testing.assert_array_equal(hl.observations, traj.observations[hl.start_index])
    np.testing.assert_array_equal(hl.next_observations, traj.next_observations[hl.start_index])
    np.testing.assert_allclose(hl.goals, ctrl.closed_form_goals(traj.actions), atol=1e-6)
    assert set(hl.extras) == {"goals", "residual", "converged", "start_index",
                              "controller_states", "episode", "step"}
    for field in ("controller_states", "episode", "step"):
        np.testing.assert_array_equal(hl[field], traj[field][hl.start_index])
    assert hl.metadata["relabel_seconds"] > 0 and hl.metadata["controller"]["lexicographic"]
    for key in ("goal_low", "goal_high", "source", "windows", "kept", "converged_rate"):
        assert hl.metadata[key] == old.metadata[key], key


def test_datasets_have_the_documented_layout(datasets):
    traj, hl = datasets["1W3S", "HEU"]
    E, T = 4, 30
    assert traj.observations.shape == (E * T, 4, N_BASE_FEATURES + 10)
    assert traj.actions.shape == (E * T, 4) and not traj.terminals.any()
    assert traj.timeouts.sum() == E and traj.timeouts[T - 1]
    np.testing.assert_array_equal(traj.controller_states, traj.observations[:, :, AVAILABLE])
    # Next observations continue the episode.
    np.testing.assert_array_equal(traj.next_observations[:-1][~traj.timeouts[:-1]],
                                  traj.observations[1:][~traj.timeouts[:-1]])
    returns = traj.rewards.reshape(E, T).sum(axis=1)
    assert np.mean(returns) == pytest.approx(traj.metadata["mean_return"])
    assert hl.observations.shape == traj.observations.shape
    assert np.all(np.abs(hl.actions) <= 1 + 1e-9)
    np.testing.assert_allclose(hl.unscale_goals(hl.actions), hl.goals, atol=1e-9)
    assert traj.metadata["config"] == "1W3S" and len(traj.metadata["adjacency"]) == 4


def test_dataset_collection_is_deterministic_and_saves(tmp_path):
    pol = sc.OrderUpToPolicy("1W10S", [5] * 4 + [10] * 3 + [15] * 3, 60)
    a, b = (sc.collect("1W10S", pol, episodes=2, seed=9) for _ in range(2))
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.rewards, b.rewards)
    loaded = oo.Trajectories.load(a.save(tmp_path / "heu.npz"))
    np.testing.assert_array_equal(loaded.actions, a.actions)


def test_replaying_the_recovered_goals_through_the_lp_reproduces_the_behaviour(datasets,
                                                                               controllers):
    """OHIO with a perfect imitation of the relabelled goals is the behaviour policy."""
    traj, hl = datasets["1W3S", "HEU"]
    ctrl = controllers["1W3S"]
    goals = hl.goals.reshape(4, 30, 4)
    sim_t = {"t": 0}

    def goal_fn(obs):
        return goals[:, sim_t["t"]]

    policy = HierarchicalAgent(goal_fn, ctrl, 1, state_fn=sc.controller_state,
                                  batched=True)
    demand = sc.sample_demands(ctrl.config, 4, 11)
    sim = sc.SupplyChainSimulator(ctrl.config, 4)
    obs = sim.reset(demand=demand)
    total = np.zeros(4)
    while not sim.done:
        sim_t["t"] = sim.t
        obs, r, _, info = sim.step(policy.step(obs))
        total += r
        assert info["violations"].sum() == 0
    np.testing.assert_allclose(total, traj.rewards.reshape(4, 30).sum(axis=1), atol=1e-6)
    # The same agent through the core evaluator over the batched environment.
    sim_t["t"] = 0

    class Clocked(HierarchicalAgent):
        def step(self, observation, info=None):
            sim_t["t"] = self.steps
            return super().step(observation, info)

    clocked = Clocked(goal_fn, ctrl, 1, state_fn=sc.controller_state, batched=True)
    res = sc.evaluate(ctrl.config, clocked, demand=demand)
    np.testing.assert_allclose(res.returns, total, atol=1e-9)
    assert res.violations.sum() == 0 and np.all(res.lengths == 30)


@pytest.mark.filterwarnings("ignore:.*(Box|symmetric|unwrapped).*:UserWarning")
def test_goal_conditioned_env_runs_the_lp(controllers):
    from ohio_opt.envs import GoalConditionedEnv

    ctrl = controllers["1W3S"]
    env = GoalConditionedEnv(sc.SupplyChainEnv("1W3S"), ctrl, ctrl.goal_low, ctrl.goal_high,
                             state_fn=lambda obs: sc.controller_state(obs["nodes"]))
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    stock = obs["nodes"][:, AVAILABLE]
    # Goals beyond the natural bounds are clipped by the LP's evaluate.
    _, _, _, _, info = env.step(np.array([250.0, 15.0, 15.0, 15.0]))
    low = info["low_level_action"]
    assert low[0] <= ctrl.config.production_capacity
    assert low[1:].sum() <= stock[0] + 1e-9
    assert np.all(stock[1:] + low[1:] <= 15 + 1e-9) and info["violations"] == 0
    with pytest.raises(InputError, match="no per-step parameters"):
        ctrl.evaluate(stock[None], ctrl.goal_high[None], params=np.ones(1))
    # A (2, 2) goal is refused, not flattened; so are wrong goal lengths.
    for bad in (np.ones((2, 2)), np.ones(3), np.ones(5)):
        with pytest.raises(InputError, match=r"goal space's shape \(4,\)"):
            env.step(bad)


def test_wrong_goal_widths_are_refused_by_the_controller(controllers):
    ctrl = controllers["1W3S"]
    states = np.zeros((2, 4))
    for bad in (np.ones((2, 3)), np.ones(5)):
        with pytest.raises(InputError, match=r"goals must have shape \(N, 4\)"):
            ctrl.evaluate(states, bad)
    # A goal_fn of the wrong width, through HierarchicalAgent.
    agent = HierarchicalAgent(lambda obs: np.ones((obs.shape[0], 3)), ctrl, 1,
                              state_fn=sc.controller_state, batched=True)
    obs = sc.SupplyChainSimulator("1W3S", 2).reset(seed=0)
    with pytest.raises(InputError, match="must return 4 goal entries"):
        agent.step(obs)


# ------------------------------------------------------------------------ learning agents

def _tiny_transitions(name, episodes=2, seed=3):
    heu = sc.grid_search_order_up_to(name, episodes=2, seed=5, sweeps=1).policy(name)
    return sc.collect(name, heu, episodes=episodes, seed=seed)


def test_e2e_beta_heads_stay_within_the_node_capacities():
    from ohio_opt.problems.supply_chain import agents as sca
    from ohio_opt.rl import IQL, IQLConfig, NetworkConfig

    # Ours ("store"): store capacity is soft, a shipment is bounded by capacity + peak demand.
    assert np.all(sca.action_high("1W10S", "store") == [60] + [22] * 4 + [27] * 3 + [35] * 3)
    name = sc.get_config("1W10S", variant="paper_text")
    high = sca.action_high(name, "store")
    assert high[0] == 60 and np.all(high[1:] == 15)
    traj = _tiny_transitions(name)
    net = NetworkConfig(encoder="mpnn", hidden_dims=(8, 8), graph_hidden_dim=8)
    agent = IQL(IQLConfig(network=net, head="beta", batch_size=16), traj.observations.shape[1:],
                (11,), graph=sca.rl_graph(name), capacity=high)
    assert agent.action_support.kind == "box"
    data = sca.e2e_dataset(traj, agent, bounds="store")
    np.testing.assert_allclose(data["actions"], np.clip(traj.actions, 0, high))
    agent.fit(data, 5, progress=False)
    mode = agent.act(traj.observations)
    assert mode.shape == (60, 11) and np.all(mode > 0) and np.all(mode < high)
    sample = agent.act(traj.observations, deterministic=False)
    assert np.all(sample >= 0) and np.all(sample <= high)
    # Per-node capacities: the production entry (capacity 60) reaches above any store's
    # bound (15) under the same head; 600 seeded draws of a barely trained Beta.
    import torch

    torch.manual_seed(0)
    draws = np.stack([agent.act(traj.observations, deterministic=False) for _ in range(10)])
    assert draws[..., 0].max() > 15 and draws[..., 1:].max() <= 15


def test_e2e_bounds_are_the_research_codes_warehouse_capacity_unchanged_at_cap():
    from ohio_opt.problems.supply_chain import agents as sca

    for name in ("1W10S", "1W10S-CAP"):
        assert np.all(sca.action_high(name) == [60] + [80] * 10)
    assert np.all(sca.action_high("1W3S") == [25, 50, 50, 50])
    # The "store" option is the LP's goal bounds.
    np.testing.assert_array_equal(sca.action_high("1W10S", "store"),
                                  sc.LPController("1W10S").goal_high)
    with pytest.raises(InputError, match="bounds must be one of"):
        sca.action_high("1W10S", "stores")
    with pytest.raises(InputError, match="production must be"):
        sca.e2e_agent(_ConstantAgent(0.5, 11), "1W10S", production="ceil")


def test_e2e_deployment_is_the_beta_mean_times_the_bound_production_rounded_down():
    """The research code deploys ``mean x bound``, ``max(0, .)``, production cast to int."""
    from ohio_opt.problems.supply_chain import agents as sca
    from ohio_opt.rl import BC, BCConfig
    from ohio_opt.rl.policies import MIN_CONCENTRATION

    traj = _tiny_transitions("1W10S")
    high = sca.action_high("1W10S")
    agent = BC(BCConfig(network=sca.offline_network(8), head="beta", loss="nll",
                        batch_size=16), traj.observations.shape[1:], (11,),
               graph=sca.rl_graph("1W10S"), capacity=high)
    agent.fit(sca.e2e_dataset(traj, agent), 3, progress=False)
    obs = traj.observations[:7]
    mode = agent.act(obs)
    deployed = sca.e2e_agent(agent, "1W10S").act(obs)
    np.testing.assert_allclose(deployed[:, 0], np.floor(mode[:, 0]))
    np.testing.assert_allclose(deployed[:, 1:], mode[:, 1:], rtol=1e-6)
    assert np.all(deployed >= 0) and np.all(deployed <= high)
    assert np.any(mode[:, 0] != np.floor(mode[:, 0]))  # the floor did something
    np.testing.assert_allclose(sca.e2e_agent(agent, "1W10S", production="round").act(obs),
                               mode, rtol=1e-6)
    # A single observation keeps its shape.
    assert sca.e2e_agent(agent, "1W10S").act(obs[0]).shape == (11,)
    # The Beta mean: softplus concentrations, alpha / (alpha + beta) x the bound.
    import torch

    with torch.no_grad():
        raw = agent.actor.raw(agent.normalizer(torch_tensor(obs)))
        conc = torch.nn.functional.softplus(raw) + MIN_CONCENTRATION
    mean = (conc[..., 0] / (conc[..., 0] + conc[..., 1])).numpy() * high
    np.testing.assert_allclose(mode, mean, rtol=1e-4)


def test_e2e_bc_is_the_beta_negative_log_likelihood():
    from ohio_opt.problems.supply_chain import agents as sca
    from ohio_opt.problems.supply_chain.experiment import _make_offline
    from ohio_opt.rl.policies import MIN_CONCENTRATION

    traj = _tiny_transitions("1W10S")
    bc = _make_offline("BC", "E2E", "1W10S", "research_code", 0, 8, None, None, traj)
    assert (bc.config.loss, bc.config.head, bc.config.network.encoder) == (
        "nll", "beta", "edgeconv")
    np.testing.assert_array_equal(bc.action_support.high, sca.action_high("1W10S"))
    data = sca.e2e_dataset(traj, bc)
    bc.fit(data, 1, progress=False)  # fits the normaliser
    import torch

    batch = {k: torch_tensor(data[k][:32]) for k in ("observations", "actions")}
    batch["observations"] = bc.normalizer(batch["observations"])
    loss, _ = bc._losses(batch)
    with torch.no_grad():
        raw = bc.actor.raw(batch["observations"])
        conc = torch.nn.functional.softplus(raw) + MIN_CONCENTRATION
        cap = torch_tensor(sca.action_high("1W10S"))
        x = (batch["actions"] / cap).clamp(1e-6, 1 - 1e-6)
        lp = torch.distributions.Beta(conc[..., 0], conc[..., 1]).log_prob(x) - cap.log()
    assert float(loss.detach()) == pytest.approx(float(-lp.sum(-1).mean()), rel=1e-3)
    mse = _make_offline("BC", "E2E", "1W10S", "research_code", 0, 8, None, None, traj,
                        encoder="mpnn", bc_loss="mse")
    assert (mse.config.loss, mse.config.network.encoder) == ("mse", "mpnn")
    ohio = _make_offline("BC", "OHIO", "1W10S", "research_code", 0, 8, None, None, traj)
    assert (ohio.config.loss, ohio.config.head) == ("mse", "deterministic")
    with pytest.raises(InputError, match="bc_loss must be"):
        _make_offline("BC", "E2E", "1W10S", "research_code", 0, 8, None, None, traj,
                      bc_loss="l1")


def test_constant_features_get_a_finite_scale_for_transfer():
    """A capacity constant in training is scaled, not centred (1 on the data), and the
    1W10S-CAP capacity reaches the network as its ratio to the training value (not zero,
    not multiplied by 1e6)."""
    from ohio_opt.problems.supply_chain import agents as sca
    from ohio_opt.rl import BC, BCConfig, NetworkConfig

    traj = _tiny_transitions("1W10S")
    net = NetworkConfig(encoder="mpnn", hidden_dims=(8, 8), graph_hidden_dim=8)
    agent = BC(BCConfig(network=net, batch_size=16), traj.observations.shape[1:], (11,),
               graph=sca.rl_graph("1W10S"))
    agent.fit(sca.e2e_dataset(traj, agent), 2, progress=False)
    obs = traj.observations[:1].copy()
    capacity = sc.FEATURES.index("capacity")
    np.testing.assert_allclose(agent.normalizer(torch_tensor(obs))[:, 1:, capacity], 1.0)
    obs[:, 1:, capacity] = 10.0  # as on 1W10S-CAP
    normalised = agent.normalizer(torch_tensor(obs))
    np.testing.assert_allclose(normalised[:, 1:, capacity], 10 / 15, rtol=1e-6)
    assert float(normalised.abs().max()) < 100


def torch_tensor(x):
    import torch

    return torch.as_tensor(x, dtype=torch.float32)


def test_e2e_dataset_clips_and_scales_the_realised_actions():
    from ohio_opt.problems.supply_chain import agents as sca

    traj = _tiny_transitions("1W3S")
    raw = sca.e2e_dataset(traj, ActionSupport("box", sca.action_high("1W3S")))
    scaled = sca.e2e_dataset(traj, ActionSupport("interval"))
    high = sca.action_high("1W3S")
    np.testing.assert_allclose(raw["actions"], np.clip(traj.actions, 0, high))
    np.testing.assert_allclose((scaled["actions"] + 1) / 2 * high, raw["actions"])
    assert scaled["actions"].min() >= -1 and scaled["actions"].max() <= 1
    assert raw["observations"] is traj.observations
    with pytest.raises(InputError, match="actions must have shape"):
        sca.e2e_dataset(traj, ActionSupport("simplex"), high=np.ones(3))
    with pytest.raises(InputError, match="action_support"):
        sca.e2e_dataset(traj, object())


class _ConstantAgent:
    def __init__(self, value, n):
        self.value, self.n = value, n

    def act(self, obs):
        return np.full((obs.shape[0], self.n), self.value)


def test_e2e_deployment_counts_the_violations_the_lp_prevents(controllers):
    from ohio_opt.problems.supply_chain import agents as sca

    name = "1W3S"
    high = sca.action_high(name)
    demand = sc.sample_demands(sc.get_config(name), 3, 9)
    # Full production and full shipments every step: stores overflow, the warehouse runs dry.
    greedy = sca.e2e_agent(_ConstantAgent(1.0, 4), name)
    sim = sc.SupplyChainSimulator(name, 2)
    assert np.allclose(greedy.step(sim.reset(seed=0)), high)
    res = sc.evaluate(name, greedy, demand=demand)
    capacity = res.info_totals("capacity_violation")
    assert res.violations.min() > 0 and capacity.min() > 0 and capacity.shape == (3,)
    # The same wishes as LP goals (in [-1, 1], decoded to the bounds) break nothing.
    through_lp = sca.ohio_agent(_ConstantAgent(1.0, 4), name, np.zeros(4), high)
    res_lp = sc.evaluate(name, through_lp, demand=demand)
    assert res_lp.violations.sum() == 0 and res_lp.mean > res.mean
    # Doing nothing breaks nothing either (a Beta head's raw units, no scaling).
    boxed = _ConstantAgent(0.0, 4)
    boxed.action_support = ActionSupport("box", high)
    idle = sc.evaluate(name, sca.e2e_agent(boxed, name), demand=demand)
    assert idle.violations.sum() == 0


@pytest.mark.filterwarnings("ignore:.*(Box|symmetric|unwrapped).*:UserWarning")
def test_sac_envs_map_unit_actions_to_the_bounds(controllers):
    from ohio_opt.problems.supply_chain import agents as sca

    interval = _ConstantAgent(0.0, 4)
    interval.action_support = ActionSupport("interval")
    e2e = sca.online_env("1W3S", interval, hierarchical=False)
    ohio = sca.online_env("1W3S", interval, hierarchical=True)
    for env in (e2e, ohio):
        check_env(env, skip_render_check=True)
        obs, _ = env.reset(seed=2)
        assert obs.shape == (4, N_BASE_FEATURES + 10)
    e2e.reset(seed=2)
    _, _, _, _, info = e2e.step(np.ones(4))
    np.testing.assert_allclose(info["production"], 25.0)
    ohio.reset(seed=2)
    _, _, _, _, info = ohio.step(np.ones(4))
    assert info["violations"] == 0 and math.isclose(info["low_level_action"][0], 25.0)
    with pytest.raises(InputError, match="action shape"):
        SupportActionEnv(sc.SupplyChainEnv("1W3S"), ActionSupport("interval"), np.zeros(3),
                         np.ones(3))


def test_online_sac_trains_for_both_families():
    from ohio_opt.problems.supply_chain import agents as sca
    from ohio_opt.rl import NetworkConfig

    net = NetworkConfig(encoder="mpnn", hidden_dims=(8, 8), graph_hidden_dim=8)
    for hierarchical in (False, True):
        agent, returns = sca.train_sac("1W3S", hierarchical, 2, 0, net, warmup_steps=40,
                                       batch_size=16)
        assert len(returns) == 2 and np.all(np.isfinite(returns))
        assert agent.total_updates == 60 - 40 + 1
        # The normaliser was fitted on random rollouts, not left at identity.
        assert float(agent.normalizer.std.max()) > 1.0
        a = agent.act(np.zeros((4, N_BASE_FEATURES + 10)))
        assert a.shape == (4,) and np.all(np.abs(a) <= 1)
    with pytest.raises(InputError, match="positive integer"):
        sca.train_sac("1W3S", False, 0, 0, net)


def test_online_sac_refuses_episodes_that_are_not_a_positive_integer(monkeypatch):
    from ohio_opt.problems.supply_chain import agents as sca
    from ohio_opt.rl import NetworkConfig

    def no_work(*args, **kwargs):
        raise AssertionError("a learner was built before episodes was checked")

    # Refused before the agent (whose replay is sized from episodes) is built.
    monkeypatch.setattr(sca, "make_sac", no_work)
    net = NetworkConfig(encoder="mpnn", hidden_dims=(8, 8), graph_hidden_dim=8)
    for bad in (True, 2.5, "2", 0):
        with pytest.raises(InputError, match="episodes must be a positive integer"):
            sca.train_sac("1W3S", False, bad, 0, net, warmup_steps=40, batch_size=16)


def test_online_sac_trains_in_vectorised_envs():
    from ohio_opt.problems.supply_chain import agents as sca
    from ohio_opt.rl import NetworkConfig

    net = NetworkConfig(encoder="mpnn", hidden_dims=(8, 8), graph_hidden_dim=8)
    agent = sca.make_sac("1W3S", net, 0, warmup_steps=10, replay_capacity=100)
    envs = sca.online_vector_env("1W3S", agent, True, 2)
    obs, _ = envs.reset(seed=3)
    single, _ = sca.online_env("1W3S", agent, True).reset(seed=4)
    np.testing.assert_array_equal(obs[1], single)  # sub-environment i gets seed + i
    for hierarchical in (False, True):
        agent, returns = sca.train_sac("1W3S", hierarchical, 4, 0, net, warmup_steps=40,
                                       batch_size=16, num_envs=2)
        assert len(returns) == 4 and np.all(np.isfinite(returns))
        # 2 rounds of 30 vector steps, 2 transitions each: learning from the 20th (40
        # warm-up transitions), one update per transition.
        assert agent.total_updates == 2 * (60 - 20 + 1)
    with pytest.raises(InputError, match="num_envs"):
        sca.online_vector_env("1W3S", agent, False, 0)


def _table(stdout, title):
    """The markdown table that follows ``title`` in ``stdout`` as {row: {column: cell}}."""
    lines = stdout[stdout.index(title):].splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| row |"))
    header = [h.strip() for h in lines[start].strip("|").split("|")]
    rows = {}
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = dict(zip(header[1:], cells[1:], strict=True))
    return header, rows


def test_example_prints_table5(tmp_path):
    """The example's quick form with agents (about a minute): behaviour rows, relabelled
    datasets, and Table 5 through the runner with every column, its violations, the
    validation-selected checkpoints, the claims and the plot."""
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "supply_chain.py"),
                          "--quick", "--agents", "--out", str(tmp_path),
                          "--cache", str(tmp_path / "cache")], capture_output=True,
                         text=True, timeout=400, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    for row in ("1W3S", "1W10S", "1W10S-CAP", "1W3S-HEU", "1W3S-MPC", "1W10S-HEU",
                "1W10S-MPC"):
        assert f"| {row} |" in out.stdout
    # Every dataset row reports full convergence of the inverse.
    assert out.stdout.count("| 1.0000 |") == 4
    columns = ["behaviour", "E2E SAC", "E2E BC", "E2E IQL", "E2E CQL", "OHIO SAC", "OHIO BC",
               "OHIO IQL", "OHIO CQL"]
    rows = ["1W3S-Heur", "1W3S-MPC", "1W10S-Heur", "1W10S-MPC", "1W10S-MPC -> CAP"]
    header, scores = _table(out.stdout, "## Table 5")
    assert header == ["row", *columns] and list(scores) == rows
    for row in rows:
        for column in columns:
            assert math.isfinite(float(scores[row][column].split()[0]))
            assert scores[row][column].endswith(f"({cell_text(TABLE5, row, column)})")
    _, violations = _table(out.stdout, "Constraint violations")
    assert list(violations) == rows
    for row in rows:
        # Through the LP no constraint can break; the end-to-end agents' counts are shown.
        assert all(int(violations[row][c]) == 0 for c in columns if c.startswith("OHIO"))
        # Acting on the simulator directly, the end-to-end agents do break them (the quick
        # agents by 90-170 counts per cell).
        assert sum(int(violations[row][c]) for c in columns if c.startswith("E2E")) > 0
    assert "- OHIO constraint violations: 0" in out.stdout
    for claim in ("OHIO >= E2E with the same algorithm on 1W3S", "E2E CQL collapses on 1W10S",
                  "transfer:",
                  "zero constraint violations for OHIO", "OHIO SAC >= E2E SAC"):
        assert f"- {claim}" in out.stdout
    _, selection = _table(out.stdout, "Checkpoint selection")
    assert "1W3S-Heur" in selection
    # The cells landed in the store the example reads back.
    assert len(list((tmp_path / "results" / "supply_chain" / "quick").glob("*.json"))) == 45
    assert (tmp_path / "supply_chain_tables.md").exists()
    assert (tmp_path / "supply_chain_returns.png").stat().st_size > 0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["1W3S", "1W10S"])
def test_closed_form_holds_on_larger_datasets(name):
    """The key check at dataset scale: 100 HEU and 20 MPC episodes (quick form above)."""
    ctrl = sc.LPController(name)
    quick = os.environ.get("OHIO_QUICK") == "1"
    for policy, episodes in ((sc.behaviour_policy(name, "heuristic"), 20 if quick else 100),
                             (sc.MPCPolicy(name), 3 if quick else 20)):
        traj = sc.collect(name, policy, episodes=episodes, seed=31)
        hl = sc.relabel_dataset(traj, ctrl)
        assert hl.converged.all() and len(hl) == episodes * 30
        np.testing.assert_allclose(hl.goals, ctrl.closed_form_goals(traj.actions), atol=1e-6)
        np.testing.assert_allclose(ctrl.act(traj.controller_states, hl.goals), traj.actions,
                                   atol=1e-6)
