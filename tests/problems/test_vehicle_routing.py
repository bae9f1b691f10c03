"""Dynamic vehicle routing: scenarios, simulator, rebalancing LP and its inverse, policies."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import ohio_opt as oo
from ohio_opt.errors import InputError
from ohio_opt.problems.paper import TABLE4
from ohio_opt.problems.vehicle_routing import (
    CITIES,
    DISP,
    DTV,
    N_FEATURES,
    GoalController,
    Oracle,
    RebalancingLP,
    Scenario,
    VehicleRoutingEnv,
    apportion,
    closed_form_goals,
    collect,
    controller_state,
    evaluate_policy,
    goal_fractions,
    idle_from_observations,
    load_scenario,
    make_policy,
    match_requests,
    node_features,
    rebalancing_policy,
    register_city,
    relabel_dataset,
    run_episode,
)
from ohio_opt.problems.vehicle_routing.scenario import CitySettings, scenario_path
from ohio_opt.solvers import LinearProgram, Status

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "problems" / "vehicle_routing" / "data"


@pytest.fixture(scope="module")
def scenarios() -> dict[str, Scenario]:
    return {city: load_scenario(city) for city in CITIES}


@pytest.fixture(scope="module")
def lps(scenarios) -> dict[str, RebalancingLP]:
    return {city: RebalancingLP(sc.n_regions) for city, sc in scenarios.items()}


def tiny_scenario(n: int = 3, steps: int = 40, rate: float = 4.0) -> Scenario:
    """Three stations with trip times alternating 3 and 2 steps: trips departing at
    consecutive steps on one pair arrive at the same step (the research code's defect)."""
    rates = np.full((steps, n, n), rate)
    rates[:, np.arange(n), np.arange(n)] = 0.0
    prices = np.where(rates > 0, 20.0, 0.0)
    trip = np.where(np.arange(steps)[:, None, None] % 2 == 0, 3, 2) * np.ones((1, n, n), int)
    reb = np.where(np.eye(n, dtype=bool), 0, 1)
    settings = CitySettings("tiny", "none", 1.0, 0, step_minutes=3, episode_steps=20)
    return Scenario(settings, rates, prices, trip.astype(np.int64), reb.astype(np.int64),
                    np.full(n, 5, dtype=np.int64), np.zeros((2, 0), dtype=np.int64))


# --------------------------------------------------------------------------- scenarios


def test_packaged_scenarios_ship_with_their_licence():
    assert (DATA / "LICENSE").read_text().startswith("MIT License")
    for city, settings in CITIES.items():
        assert scenario_path(city).name == settings.file
        assert scenario_path(city).is_file()


@pytest.mark.parametrize(("city", "n", "fleet"), [("nyc_brooklyn", 14, 1498),
                                                  ("shenzhen_downtown_west", 17, 1768)])
def test_scenario_aggregation_follows_the_file(scenarios, city, n, fleet):
    sc = scenarios[city]
    st = sc.settings
    assert sc.n_regions == n and int(sc.fleet.sum()) == fleet
    assert st.beta == 0.5 * st.step_minutes and st.episode_steps == 20
    # Recompute one step's rate, price and trip time straight from the records.
    data = json.loads(scenario_path(city).read_text())
    step = 4
    lo, hi = st.hour * 60 + step * st.step_minutes, st.hour * 60 + (step + 1) * st.step_minutes
    recs = [r for r in data["demand"] if lo <= r["time_stamp"] < hi]
    o, d = recs[0]["origin"], recs[0]["destination"]
    pair = [r for r in recs if (r["origin"], r["destination"]) == (o, d)]
    rate = sum(r["demand"] for r in pair)
    price = sum(r["demand"] * r["price"] for r in pair) / rate
    tt = sum(r["demand"] * r["travel_time"] for r in pair) / rate
    assert sc.rates[step, o, d] == pytest.approx(st.demand_ratio * rate)
    assert sc.prices[step, o, d] == pytest.approx(price)
    assert sc.trip_steps[step, o, d] == max(1, round(tt / st.step_minutes))
    reb = [r for r in data["rebTime"] if r["time_stamp"] == st.hour and r["origin"] == o
           and r["destination"] == d][0]["reb_time"]
    assert sc.reb_steps[o, d] == max(1, round(reb / st.step_minutes))
    off = ~np.eye(n, dtype=bool)
    assert sc.reb_steps[off].min() >= 1 and np.all(np.diag(sc.reb_steps) == 0)
    assert sc.topology.shape[0] == 2 and sc.topology.shape[1] == len(data["topology_graph"])
    e = data["topology_graph"][0]
    assert sc.adjacency[e["j"], e["i"]] == 1.0
    assert sc.adjacency.sum() == len({(t["i"], t["j"]) for t in data["topology_graph"]})


def test_unknown_city_and_settings_are_refused():
    with pytest.raises(InputError, match="unknown city"):
        load_scenario("paris")
    with pytest.raises(InputError, match="unknown city settings"):
        load_scenario("nyc_brooklyn", speed=3)
    with pytest.raises(InputError, match="path=FILE"):
        VehicleRoutingEnv("porto")
    with pytest.raises(InputError, match="step_minutes"):
        load_scenario("nyc_brooklyn", step_minutes=0)
    with pytest.raises(InputError, match="beta_per_minute"):
        load_scenario("nyc_brooklyn", beta_per_minute=-1.0)


def test_train_step_minutes_resolves_the_city_as_the_scenario_functions_do():
    from ohio_opt.problems.vehicle_routing.scenario import train_step_minutes

    # Before: an unknown city under "research" gave 3 silently, under "evaluation" a
    # KeyError; CitySettings (accepted in place of a name elsewhere) a KeyError too.
    for choice in ("evaluation", "research"):
        with pytest.raises(InputError, match="unknown city 'paris'"):
            train_step_minutes("paris", {"train_step": choice})
    porto = CitySettings("porto", "scenario_porto.json", 1.0, 8, step_minutes=5)
    assert train_step_minutes(porto, {}) == 5
    assert train_step_minutes(porto, {"train_step": "research"}) == 3
    with pytest.raises(InputError, match="budget must be a mapping"):
        train_step_minutes("nyc_brooklyn", "research")


def test_defaults_are_the_papers_step_and_oracle(scenarios):
    """NYC runs 4-minute steps and Shenzhen 3 (the paper's Table 4 setting); the oracle
    that normalises is the 6-step receding-horizon one; the full-horizon one stays."""
    nyc, shz = scenarios["nyc_brooklyn"].settings, scenarios["shenzhen_downtown_west"].settings
    assert (nyc.step_minutes, shz.step_minutes) == (4, 3)
    assert (nyc.beta, shz.beta) == (2.0, 1.5)
    assert make_policy("oracle", "nyc_brooklyn").horizon == 6 and Oracle().horizon == 6
    assert Oracle(horizon=None).horizon is None
    # The step stays a setting (the research code collects NYC with 3-minute steps).
    assert load_scenario("nyc_brooklyn", step_minutes=3).beta == 1.5
    traj = collect("nyc_brooklyn", "PROP", 1, seed=0, step_minutes=3)
    assert traj.metadata["step_minutes"] == 3 and traj.metadata["settings"]["beta"] == 1.5


# --------------------------------------------------------------------------- matching


def test_matching_solves_the_revenue_lp(rng):
    n = 6
    for _ in range(10):
        idle = rng.integers(0, 12, n)
        req = rng.integers(0, 6, (n, n))
        np.fill_diagonal(req, 0)
        price = np.round(rng.uniform(1, 50, (n, n)), 1)
        x = match_requests(idle, req, price)
        assert np.all(x <= req) and np.all(x.sum(axis=1) <= idle) and np.all(x >= 0)
        A = np.kron(np.eye(n), np.ones((1, n)))
        ref = LinearProgram(-price.ravel(), A_ub=A, b_ub=idle, lb=0.0, ub=req.ravel()).solve()
        assert ref.status is Status.OPTIMAL
        assert float((price * x).sum()) == pytest.approx(-ref.objective, rel=1e-9)


# --------------------------------------------------------------------------- simulator


def test_episode_replays_bit_for_bit():
    def episode(seed):
        env = VehicleRoutingEnv("nyc_brooklyn")
        policy = DISP()
        stats, rec = run_episode(env, policy, seed, record=True)
        return stats, rec

    s1, r1 = episode(7)
    s2, r2 = episode(7)
    s3, _ = episode(8)
    for k in r1:
        assert r1[k].tobytes() == r2[k].tobytes(), k
    assert s1.profit == s2.profit and s1.profit != s3.profit


def test_arrivals_add_and_the_fleet_is_conserved():
    sc = tiny_scenario()
    env = VehicleRoutingEnv(sc)
    _, info0 = env.reset(seed=0)
    fleet = info0["fleet"]
    assert fleet == 15
    # Trips departing at step 0 (3 steps) and step 1 (2 steps) both return at step 4; the
    # research simulator kept only the later flow of each pair.
    _, _, _, _, info1 = env.step(np.zeros(env.n_edges))
    assert info0["served"] > 0 and info1["served"] > 0
    assert env.incoming[4].sum() == info0["served"] + info1["served"]
    due = env.incoming[4].copy()
    for _ in range(2):
        env.step(np.zeros(env.n_edges))
    idle_before = env.idle.copy()
    _, _, _, _, info = env.step(np.zeros(env.n_edges))
    assert env.time == 4
    # Idle at step 4 before matching = idle after step 3 plus everything due at 4.
    np.testing.assert_array_equal(info["idle"] + env.last_served.sum(axis=1), idle_before + due)
    truncated = False
    while not truncated:
        _, _, terminated, truncated, info = env.step(np.zeros(env.n_edges))
        assert not terminated and info["fleet"] == fleet


@pytest.mark.parametrize("policy", ["INF", "DTV", "PROP", "DISP", "oracle"])
def test_real_scenario_fleet_is_conserved(policy):
    stats = evaluate_policy("nyc_brooklyn", policy, 1, seed=3)[0]
    assert stats.fleet_start == stats.fleet_end == 1498
    assert 0 < stats.served <= stats.requests


def test_reward_is_profit_and_features_follow_the_state(scenarios):
    env = VehicleRoutingEnv("shenzhen_downtown_west")
    sc = env.scenario
    obs, info = env.reset(seed=11)
    assert obs.shape == (17, N_FEATURES)
    for _ in range(3):
        t = env.time
        k = np.arange(1, 7)
        np.testing.assert_allclose(obs[:, 0], env.idle * 0.01)
        np.testing.assert_allclose(obs[:, 1:7], (env.idle[None] + env.incoming[t + k]).T * 0.01)
        np.testing.assert_allclose(obs[:, 7:], (sc.rates[t + k] * sc.prices[t + k]).sum(2).T
                                   * 0.01)
        flows = make_policy("PROP", "shenzhen_downtown_west").act(env)
        pax = info["matching_reward"]
        obs, r, _, _, info = env.step(flows)
        assert r == pytest.approx(pax - sc.beta * float(flows @ sc.edge_reb_steps))
    assert pax > 0


def test_actions_are_validated_and_clipped_to_idle_vehicles():
    env = VehicleRoutingEnv("nyc_brooklyn")
    with pytest.raises(InputError, match="call reset"):
        env.step(np.zeros(env.n_edges))
    env.reset(seed=0)
    with pytest.raises(InputError, match="182 edge flows"):
        env.step(np.zeros(5))
    with pytest.raises(InputError, match="non-finite"):
        env.step(np.full(env.n_edges, np.nan))
    idle = env.idle.copy()
    _, _, _, _, info = env.step(np.full(env.n_edges, 1e6))
    out = np.bincount(env.origins, weights=info["rebalancing_flows"], minlength=env.n)
    assert np.all(out <= idle) and out.sum() > 0


# --------------------------------------------------------------------------- controller


def test_rebalancing_lp_goes_to_network_flow_and_matches_highs(scenarios, lps, rng):
    for city, sc in scenarios.items():
        lp = lps[city]
        assert lp.network is not None
        n = sc.n_regions
        q = rng.integers(0, 60, n)
        goal = apportion(rng.dirichlet(np.ones(n)), int(q.sum()))
        f, status = lp.solve(q, goal, sc.edge_reb_steps)
        assert status is Status.OPTIMAL and lp.last_backend == "ortools"
        assert np.array_equal(f, np.rint(f)) and f.min() >= 0
        assert np.all(closed_form_goals(q, f, n)[0] >= goal)
        ref = LinearProgram(sc.edge_reb_steps, A_ub=lp.A_ub,
                            b_ub=np.concatenate([q - goal, q]), lb=0.0).solve()
        assert f @ sc.edge_reb_steps == pytest.approx(ref.objective)
    with pytest.raises(InputError, match="idle"):
        lp.solve(q, goal + 1, sc.edge_reb_steps)


def test_apportion_is_proportional_and_exact():
    g = apportion([1.0, 2.0, 1.0], 10)
    assert g.sum() == 10 and g.tolist() in ([3, 5, 2], [2, 5, 3])
    assert apportion([0, 0, 0], 4).sum() == 4
    with pytest.raises(InputError):
        apportion([-1, 1], 3)


def test_the_declared_lp_inverts_with_dual_lp():
    policy = rebalancing_policy(5)
    assert policy.problem_class == "lp" and policy.n_action == 20
    assert oo.derive_inverse(policy).method == "dual_lp"


@pytest.mark.parametrize("city", list(CITIES))
def test_relabelled_goals_are_the_closed_form_and_make_flows_optimal(city, lps):
    lp = lps[city]
    inv = lp.inverse()
    for name in ("PROP", "DISP", "DTV", "INF"):
        traj = collect(city, name, 2, seed=5)
        hl = relabel_dataset(traj, inv)
        assert len(hl) == len(traj) == 40
        assert hl.metadata["inverse"]["method"] == "dual_lp"
        q = traj["idle"]
        assert np.array_equal(idle_from_observations(traj.observations, lp.n), q)
        closed = closed_form_goals(q, traj.actions, lp.n)
        np.testing.assert_allclose(hl.goals, closed, atol=1e-9)
        c = traj["params"][0]
        # Optimal for the recovered goal: the LP at that goal costs no less than observed.
        best = np.array([lp.solve(q[i], hl.goals[i], c)[0] @ c for i in range(len(hl))])
        observed = traj.actions @ c
        assert np.all(best <= observed + 1e-9)
        optimal = np.isclose(best, observed)
        np.testing.assert_array_equal(hl.converged, optimal)
        np.testing.assert_allclose(hl.residual[optimal], 0.0, atol=1e-6)
        if name in ("PROP", "DISP"):
            # The LP's own flows are always optimal for the goals recovered from them.
            assert hl.converged.all()


@pytest.mark.parametrize("city", list(CITIES))
def test_one_relabel_call_on_graph_observations_gives_the_flattened_paths_goals(city, lps):
    """relabel_dataset is one oo.relabel call on the (N, n, 13) observations (state_fn,
    goal_bounds, carry); its goals are bit for bit those of the former path, which
    flattened the observations at collection, and the closed form."""
    lp = lps[city]
    inv = lp.inverse()
    for name in ("PROP", "DTV"):
        traj = collect(city, name, 2, seed=7)
        assert traj.observations.shape == (40, lp.n, N_FEATURES)
        high = relabel_dataset(traj, inv, chunk_size=16, progress=False)
        rows = len(traj)
        flat = oo.Trajectories(
            **{k: traj[k] for k in traj.fields
               if k not in ("observations", "next_observations")},
            observations=traj.observations.reshape(rows, -1),
            next_observations=traj.next_observations.reshape(rows, -1),
            metadata=traj.metadata)
        fleet = float(np.max(traj["idle"].sum(axis=1)))
        old = oo.relabel(flat, inv, state_fn=lambda x: idle_from_observations(x, lp.n),
                         goal_bounds=(np.zeros(lp.n), np.full(lp.n, fleet)), chunk_size=16,
                         progress=False)
        for field in ("goals", "actions", "residual", "converged", "start_index",
                      "rewards", "timeouts"):
            np.testing.assert_array_equal(high[field], old[field], err_msg=field)
        np.testing.assert_array_equal(high.observations.reshape(len(high), -1),
                                      old.observations)
        starts = high["start_index"]
        closed = closed_form_goals(traj["idle"][starts], traj.actions[starts], lp.n)
        np.testing.assert_allclose(high["goals"], closed, atol=1e-9)
        for field in ("idle", "episode", "step"):
            np.testing.assert_array_equal(high[field], traj[field][starts])
        assert "params" not in high
        assert "episode" not in relabel_dataset(traj, inv, carry=["idle"], progress=False)


# --------------------------------------------------------------------------- policies


def test_oracle_bounds_every_behaviour_policy():
    # The oracle planning to the episode end bounds them; the 6-step one may not.
    profits = {p: evaluate_policy("nyc_brooklyn", p, 1, seed=2)[0].profit
               for p in ("INF", "DTV", "PROP", "DISP")}
    profits["oracle"] = evaluate_policy("nyc_brooklyn", Oracle(horizon=None), 1,
                                        seed=2)[0].profit
    assert all(profits["oracle"] >= v for v in profits.values())
    assert profits["DISP"] < profits["PROP"]


def test_oracle_needs_to_be_the_matcher():
    env = VehicleRoutingEnv("nyc_brooklyn")
    env.reset(seed=0)
    with pytest.raises(InputError, match="matcher=oracle.matcher"):
        Oracle().act(env)


def test_oracle_plans_are_integral_and_feasible():
    oracle = Oracle(horizon=6)
    env = VehicleRoutingEnv("shenzhen_downtown_west", matcher=oracle.matcher)
    env.reset(seed=4)
    env.idle = env.idle + env.scenario.fleet  # any state: plan from the current idle pool
    pax, reb = oracle.plan(env)
    assert np.array_equal(pax, np.rint(pax)) and np.array_equal(reb, np.rint(reb))
    assert np.all(pax <= env.demand[env.time])
    out = pax.sum(axis=1) + np.bincount(env.origins, weights=reb, minlength=env.n)
    assert np.all(out <= env.idle)


def test_trajectories_carry_what_relabelling_needs(tmp_path):
    traj = collect("nyc_brooklyn", "PROP", 1, seed=0)
    assert traj.observations.shape == (20, 14, N_FEATURES)
    assert traj.actions.shape == (20, 182) and traj.timeouts[-1] and not traj.terminals.any()
    assert traj.metadata["policy"] == "PROP" and traj.metadata["nodes"] == 14
    loaded = oo.Trajectories.load(traj.save(tmp_path / "prop.npz"))
    np.testing.assert_array_equal(loaded.actions, traj.actions)
    assert traj.rewards.sum() == pytest.approx(traj.metadata["profit_mean"])


def test_env_passes_the_gymnasium_checker():
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(VehicleRoutingEnv("nyc_brooklyn"), skip_render_check=True)


def test_example_and_benchmark_quick_forms_run():
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "vehicle_routing.py"),
                          "--quick", "--cities", "nyc_brooklyn"],
                         capture_output=True, text=True, timeout=120, check=True).stdout
    assert "| oracle (to episode end) |" in out and "| nyc_brooklyn DISP | 40 |" in out
    # Normalised by the 6-step oracle (100.0 in its own row), both oracles' rows, and the
    # paper's behaviour score beside ours.
    assert "| oracle, 6-step horizon |" in out and "normalised (6-step oracle)" in out
    six = next(line for line in out.splitlines() if line.startswith("| oracle, 6-step"))
    assert six.split(" | ")[2] == "100.0"
    inf = next(line for line in out.splitlines() if line.startswith("| INF |"))
    assert inf.endswith(f"| {TABLE4['nyc_brooklyn INF', 'behaviour']} |")
    assert "4-minute steps" in out
    bench = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "dvr_inference_runtime.py"),
                            "--quick", "--steps", "2"],
                           capture_output=True, text=True, timeout=120, check=True).stdout
    assert "| 380 | 20 |" in bench and "ortools" in bench
    assert "oracle s/step (H=6)" in bench and "oracle s/step (H=12)" in bench


def test_runtime_benchmark_prints_the_papers_four_columns_and_both_oracles():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "dvr_inference_runtime", ROOT / "benchmarks" / "dvr_inference_runtime.py")
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    # The paper's column order, each graph of about the paper's edge count.
    assert [e for _, e in bench.SIZES] == [16_000, 10_000, 40_000, 90_000]
    for n, edges in bench.SIZES:
        assert abs(n * (n - 1) - edges) / edges < 0.02
    assert bench._paper("MPC-Oracle (T = 12)", 10_000) == " (45.21 ± 3.5)"
    assert bench._paper("OHIO", 90_000) == " (14.9 ± 0.25)" and bench._paper("E2E", None) == ""


def test_planning_lp_is_a_network_matrix_and_checks_shapes():
    from ohio_opt.problems.vehicle_routing import planning_lp

    rng = np.random.default_rng(3)
    n, H = 5, 4
    oi, dj = np.nonzero(~np.eye(n, dtype=bool))
    E = oi.size
    trip = rng.integers(1, 3, (H, E))
    cost, A, b, ub = planning_lp(rng.integers(0, 9, n), rng.integers(0, 3, (H - 1, n)), trip,
                                 rng.uniform(5, 9, (H, E)), rng.poisson(1.0, (H, E)),
                                 rng.integers(1, 3, E).astype(float), 0.5, oi, dj)
    assert A.shape == (H * n, H * (2 * E + n)) and b.shape == (H * n,)
    dense = A.toarray()
    assert np.all((dense == 1).sum(axis=0) == 1) and np.all((dense == -1).sum(axis=0) <= 1)
    # Passenger columns are capped by the requests, the others are free.
    assert np.isfinite(ub).sum() == H * E
    with pytest.raises(InputError, match="planning_lp needs incoming"):
        planning_lp(np.zeros(n), np.zeros((H, n)), trip, trip, trip, np.ones(E), 0.5, oi, dj)


def test_goal_controller_drives_a_hierarchical_agent_and_replays_relabelled_goals():
    from ohio_opt.agent import HierarchicalAgent

    city = "nyc_brooklyn"
    env = VehicleRoutingEnv(city)
    controller = GoalController(env.n, env.edge_reb_steps)
    # A fixed high-level policy (uniform shares) against DISP-like direct use of the LP.
    agent = HierarchicalAgent(lambda obs: np.full(env.n, 1.0 / env.n), controller, 1,
                              state_fn=controller_state)
    obs, _ = env.reset(seed=9)
    lp = RebalancingLP(env.n)
    for _ in range(3):
        flows = agent.step(obs)
        expected, _ = lp.solve(env.idle, apportion(np.ones(env.n), int(env.idle.sum())),
                               env.edge_reb_steps)
        np.testing.assert_array_equal(flows, expected)
        obs, *_ = env.step(flows)
    # Relabelled goals as shares reproduce flows as cheap as the observed ones.
    traj = collect(city, "PROP", 1, seed=1)
    high = relabel_dataset(traj)
    shares = goal_fractions(high)
    np.testing.assert_allclose(shares.sum(axis=1), 1.0)
    again = controller.evaluate(traj["idle"], shares)
    c = env.edge_reb_steps
    np.testing.assert_allclose(again @ c, traj.actions @ c)
    np.testing.assert_array_equal(closed_form_goals(traj["idle"], again, env.n), high["goals"])


# The quick form (CI): one NYC episode; the full one (slow): five episodes of each city.
@pytest.mark.parametrize("city, episodes", [
    ("nyc_brooklyn", 1), *(pytest.param(c, 5, marks=pytest.mark.slow) for c in CITIES)])
def test_oracle_bounds_every_policy_episode_by_episode(city, episodes):
    profits = {p: np.array([s.profit for s in evaluate_policy(city, p, episodes, seed=21)])
               for p in ("INF", "DTV", "PROP", "DISP")}
    profits["oracle"] = np.array([s.profit for s in evaluate_policy(
        city, Oracle(horizon=None), episodes, seed=21)])
    for name, v in profits.items():
        assert np.all(profits["oracle"] >= v - 1e-9), name
    assert profits["DISP"].mean() < min(profits[p].mean() for p in ("INF", "DTV", "PROP"))


def _table4(out: str) -> list[list[str]]:
    """The cells of every row of the example's Table 4."""
    header = "| dataset | " + " | ".join(["behaviour", *TABLE4_COLUMNS]) + " |"
    table = out[out.index(header):].split("\n\n")[0].splitlines()
    assert table[1] == "|---|" + "---|" * (1 + len(TABLE4_COLUMNS))
    return [row.strip("| ").split(" | ") for row in table[2:]]


# The research code's E2E, our E2E (shares), OHIO.
TABLE4_COLUMNS = [f"{k} {a}" for k in ("E2E", "E2E (shares)", "OHIO")
                  for a in ("SAC", "BC", "IQL", "CQL")]


@pytest.mark.slow  # 90-105 s on the shared 2-core machine (OHIO_QUICK=1 and not)
def test_example_agents_quick_form_prints_table4_from_the_runners_store(tmp_path):
    env = {**os.environ, "OHIO_CACHE": str(tmp_path / "cache"), "OMP_NUM_THREADS": "1"}
    results = tmp_path / "results"
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "vehicle_routing.py"),
                          "--quick", "--agents", "--cities", "nyc_brooklyn", "--diagnostics",
                          "--results", str(results)],
                         capture_output=True, text=True, timeout=180, check=True, env=env).stdout
    # The table's cells are the runner's: one stored record per cell of the quick preset.
    from ohio_opt.experiments import Store

    records = Store(results).records("vehicle_routing", "quick")
    assert len(records) == 4 * (1 + len(TABLE4_COLUMNS))
    assert {r.cell.dataset for r in records} == {f"nyc_brooklyn {p}"
                                                 for p in ("INF", "DTV", "PROP", "DISP")}
    rows = _table4(out)
    assert [r[0] for r in rows] == [f"nyc_brooklyn {p}" for p in ("INF", "DTV", "PROP", "DISP")]
    # Each printed entry, recomputed from its records: 100 × profit / the oracle's, the mean
    # over the seeds of each seed's mean, and the std of those seed means.
    seed_means: dict[tuple[str, str], list[float]] = {}
    for rec in records:
        low = rec.outcome.random or 0.0
        score = 100 * (np.asarray(rec.outcome.scores) - low) / (rec.outcome.reference - low)
        seed_means.setdefault((rec.cell.dataset, rec.cell.column), []).append(score.mean())
    for row in rows:
        assert len(row) == 2 + len(TABLE4_COLUMNS)
        # Every cell is a score (SAC included) with the paper's figure in parentheses; the
        # E2E (shares) columns have none.
        for column, cell in zip(["behaviour", *TABLE4_COLUMNS], row[1:], strict=True):
            if (row[0], column) in TABLE4:
                ours, paper = cell[:-1].rsplit(" (", 1)
                assert paper == str(TABLE4[row[0], column]), (row[0], column)
            else:
                assert column.startswith("E2E (shares)"), column
                ours = cell
            # One seed prints as "mean (1 seed)", more as "mean ± std"; "†" marks a cell
            # whose learner did not converge.
            ours = ours.removesuffix(" †")
            means = seed_means[row[0], column]
            if "(1 seed)" in ours:
                assert len(means) == 1, (row[0], column)
                assert ours == f"{means[0]:.1f} (1 seed)", (row[0], column)
            else:
                assert ours == f"{np.mean(means):.1f} ± {np.std(means):.1f}", (row[0], column)
    # SAC is trained per city: the same cells in the city's four rows (row: dataset, behaviour,
    # then the columns).
    sac = [2 + TABLE4_COLUMNS.index(c) for c in ("E2E SAC", "E2E (shares) SAC", "OHIO SAC")]
    assert len({tuple(r[i] for i in sac) for r in rows}) == 1
    assert "Budget `quick`" in out and "bc_updates 20" in out
    claims = out[out.index("Claims (three-valued"):]
    assert "OHIO >= E2E with the same algorithm in at least 29 of 32 cells" in claims
    # NYC only: Shenzhen's 16 cells are missing, which leaves the count undetermined.
    assert " of 32 by the point estimates" in claims and "16 missing" in claims
    # The research code's E2E SAC is built: the SAC claim reads it beside OHIO's.
    assert "nyc_brooklyn E2E SAC " in claims and "nyc_brooklyn OHIO SAC " in claims
    # The online SAC agents' training profits, read from the stored records.
    assert "- nyc_brooklyn OHIO SAC (1 seed(s)): " in out
    # Diagnostics (a separate mode, not table cells) at 0 and every fifth of the updates.
    assert "nyc_brooklyn INF OHIO IQL @ 0: log_prob_per_entry " in out
    assert "nyc_brooklyn DISP OHIO BC @ 20: " in out and "concentration_sum" in out
    assert "nyc_brooklyn PROP E2E IQL @ 20: " in out and "std_mean" in out
    # Run again: every cell is read back from the store, none retrained.
    mtimes = sorted(f.stat().st_mtime_ns for f in results.rglob("*.json"))
    again = subprocess.run([sys.executable, str(ROOT / "examples" / "vehicle_routing.py"),
                            "--quick", "--agents", "--cities", "nyc_brooklyn", "--columns",
                            "behaviour", "--results", str(results)],
                           capture_output=True, text=True, timeout=120, check=True, env=env)
    assert sorted(f.stat().st_mtime_ns for f in results.rglob("*.json")) == mtimes
    assert _table4(again.stdout) == rows


def test_example_has_one_table_path():
    """The old flags of the example's own training loop are gone; --preset is the runner's."""
    for flags in (["--runner", "quick"], ["--algos", "BC"], ["--steps", "5"],
                  ["--preset", "wide"]):
        bad = subprocess.run([sys.executable, str(ROOT / "examples" / "vehicle_routing.py"),
                              "--quick", "--agents", *flags],
                             capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2, flags


# --------------------------------------------------------------------------- agents


def test_edge_shares_round_trip_the_behaviour_flows():
    from ohio_opt.problems.vehicle_routing.agents import edge_shares, shares_to_flows

    traj = collect("nyc_brooklyn", "DTV", 1, seed=2)
    origins, _ = load_scenario("nyc_brooklyn").edges
    shares = edge_shares(traj["idle"], traj.actions, origins)
    assert shares.min() >= 0 and shares.max() <= 1 and traj.actions.sum() > 0
    again = np.stack([shares_to_flows(p, q, origins) for p, q in zip(shares, traj["idle"],
                                                                     strict=True)])
    np.testing.assert_array_equal(again, traj.actions)
    # Shares asking for more than a station has are scaled down to its idle vehicles.
    idle = np.array([3, 0, 7])
    flows = shares_to_flows(np.full(6, 0.9), idle, np.array([0, 0, 1, 1, 2, 2]))
    np.testing.assert_array_equal(flows, [1, 1, 0, 0, 3, 3])


def test_learners_standardise_feature_columns_pooled_over_stations(one_thread):
    import torch

    from ohio_opt.problems.vehicle_routing.agents import AgentSettings, make_learner, ohio_dataset

    sc = load_scenario("nyc_brooklyn")
    high = relabel_dataset(collect("nyc_brooklyn", "PROP", 1, seed=0))
    data = ohio_dataset(high, sc.n_regions)
    x = data["observations"]
    x[:, 3, 0] = 0.0  # a station that is never idle: a constant entry
    bc = make_learner("OHIO", "BC", sc, 0, AgentSettings(hidden=8))
    bc.fit(data, 1, progress=False)
    assert bc.normalizer.mean.shape == (N_FEATURES,)
    z = bc.normalizer(torch.as_tensor(x, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(z.mean(axis=(0, 1)), 0.0, atol=1e-5)
    np.testing.assert_allclose(z.std(axis=(0, 1), ddof=1), 1.0, rtol=1e-4)
    # A state unseen in the data stays of order one (per-entry statistics would give 1e4).
    y = x.copy()
    y[:, 3, 0] = 0.05
    assert np.abs(bc.normalizer(torch.as_tensor(y, dtype=torch.float32)).numpy()).max() < 10


@pytest.mark.parametrize("algo", ["BC", "IQL", "CQL"])
def test_e2e_and_ohio_learners_act_feasibly(algo, one_thread):
    from ohio_opt.problems.vehicle_routing.agents import (
        AgentSettings,
        make_agent,
        make_learner,
        ohio_dataset,
        shares_dataset,
    )

    sc = load_scenario("nyc_brooklyn")
    traj = collect("nyc_brooklyn", "DISP", 1, seed=3)
    high = relabel_dataset(traj)
    settings = AgentSettings(steps=5, hidden=8)
    env = VehicleRoutingEnv("nyc_brooklyn")
    obs, _ = env.reset(seed=0)
    e2e = make_learner("E2E (shares)", algo, sc, 0, settings)
    assert e2e.action_support.kind == "interval"  # Gaussian (tanh mean) or tanh-Gaussian
    data = shares_dataset(traj, sc, e2e)
    assert data["observations"].shape == (20, 14, N_FEATURES)
    assert data["actions"].shape == (20, 182)
    assert data["actions"].min() >= -1 and data["actions"].max() <= 1
    e2e.fit(data, settings.steps_for(algo), progress=False)
    flows = make_agent("E2E (shares)", e2e, env).step(obs)
    out = np.bincount(env.origins, weights=flows, minlength=env.n)
    assert flows.shape == (182,) and np.array_equal(flows, np.floor(flows))
    assert np.all(out <= env.idle) and flows.min() >= 0
    # The support decides the targets: shares for a Dirichlet (BC, IQL and the research
    # OHIO CQL), 2 s - 1 for our CQL's tanh-Gaussian.
    choices = [("research", "simplex"), ("ours", "interval")] if algo == "CQL" else [
        ("research", "simplex")]
    for choice, kind in choices:
        ohio = make_learner("OHIO", algo, sc, 0, replace(settings, ohio_cql=choice))
        assert ohio.action_support.kind == kind
        data = ohio_dataset(high, sc.n_regions, ohio)
        shares = goal_fractions(high)
        np.testing.assert_array_equal(
            data["actions"], 2.0 * shares - 1.0 if kind == "interval" else shares)
        ohio.fit(data, settings.steps_for(algo), progress=False)
        shares = make_agent("OHIO", ohio, env).high_level_goal(obs)
        assert shares.shape == (14,) and shares.min() >= 0 and shares.sum() > 0
        raw = ohio.act(obs, deterministic=True)
        if kind == "interval":  # tanh-Gaussian goals 2 s - 1 come back as shares
            np.testing.assert_allclose(shares, (raw + 1.0) / 2.0, rtol=1e-6)
        else:  # the Dirichlet mean, as it is
            np.testing.assert_allclose(shares, raw, rtol=1e-6)


def test_the_ohio_cql_is_the_research_codes_by_default_and_ours_by_name(one_thread):
    import math

    from ohio_opt.problems.vehicle_routing.agents import (
        OHIO_CQL_OVERRIDES,
        AgentSettings,
        make_learner,
        make_sac,
    )
    from ohio_opt.rl import CQL
    from ohio_opt.rl.policies import DirichletHead, TanhGaussianHead

    sc = load_scenario("nyc_brooklyn")
    assert AgentSettings().ohio_cql == "research"
    cql = make_learner("OHIO", "CQL", sc, 0, AgentSettings(hidden=8))
    assert isinstance(cql, CQL) and isinstance(cql.actor.head, DirichletHead)
    c = cql.config
    # CQL.py run by main_CQL.py's defaults: Dirichlet over stations, discount 0.97,
    # rewards x 0.1, lr 1e-4 / 3e-4, min-Q weight 1, 10 random actions, no Lagrange,
    # alpha 0.3 fixed, deterministic backup, polyak 0.995, critics clipped at 200 (the
    # actor not), batch 100, width 256, the tiled batch's logsumexp rows.
    assert c.head == "dirichlet" and cql.action_support.kind == "simplex"
    assert (c.discount, c.reward_scale, c.actor_learning_rate, c.critic_learning_rate) == (
        0.97, 0.1, 1e-4, 3e-4)
    assert (c.conservative_weight, c.num_sampled_actions, c.lagrange) == (1.0, 10, False)
    assert (c.initial_temperature, c.autotune_temperature, c.backup_entropy) == (
        0.3, False, False)
    assert (c.target_update_rate, c.grad_clip_norm, c.actor_grad_clip_norm) == (
        0.005, 200.0, math.inf)
    assert c.sample_layout == "tiled" and c.batch_size == 100
    # Its inputs are the env's features as they are (the raw features x 0.01).
    assert c.normalize_observations is False and not cql.normalizer.enabled
    assert AgentSettings().hidden == 256 and AgentSettings().batch_size == 100
    # Random actions uniform on the 14-station simplex (the research code's Dirichlet of
    # ones), weighted by their density log Γ(14).
    assert (c.random_action_low, c.random_action_high, c.random_log_density) == (
        None, None, None)
    assert cql._random_log_density == pytest.approx(math.lgamma(14))
    assert OHIO_CQL_OVERRIDES["head"] == "dirichlet"
    # Ours, by name: tanh-Gaussian, min-Q weight 0.3, rewards x 0.01, the temperature tuned.
    ours = make_learner("OHIO", "CQL", sc, 0, AgentSettings(hidden=8, ohio_cql="ours"))
    o = ours.config
    assert isinstance(ours.actor.head, TanhGaussianHead) and o.head == "tanh_gaussian"
    assert (o.conservative_weight, o.reward_scale, o.autotune_temperature) == (0.3, 0.01, True)
    assert (o.initial_temperature, o.grad_clip_norm, o.sample_layout) == (1.0, None,
                                                                          "per_state")
    # E2E (shares) CQL keeps ours whatever the choice.
    shares = make_learner("E2E (shares)", "CQL", sc, 0, AgentSettings(hidden=8))
    assert shares.config.conservative_weight == 0.3 and shares.config.head == "tanh_gaussian"
    with pytest.raises(InputError, match="ohio_cql must be one of research, ours"):
        AgentSettings(ohio_cql="paper")
    # A SAC fine-tuned from the research OHIO CQL takes its Dirichlet head.
    sac = make_sac(sc, 0, settings=AgentSettings(hidden=8), head="dirichlet")
    assert isinstance(sac.actor.head, DirichletHead)
    sac.initialize_from(cql)
    # ... and sees the raw inputs the CQL saw: the same deterministic goals.
    obs = np.random.default_rng(0).uniform(0, 3, (4, sc.n_regions, 13))
    np.testing.assert_allclose(sac.act(obs), cql.act(obs), rtol=1e-6, atol=1e-7)
    with pytest.raises(InputError, match="softplus-scale head"):
        make_sac(sc, 0, settings=AgentSettings(hidden=8), kind="E2E", head="dirichlet")


def test_a_saved_agent_redeploys_with_its_feature_statistics(tmp_path, one_thread):
    """The checkpoint carries everything a deployed agent needs but the graph."""
    from ohio_opt.problems.vehicle_routing.agents import (
        AgentSettings,
        make_agent,
        make_learner,
        ohio_dataset,
    )
    from ohio_opt.rl import IQL, Graph

    sc = load_scenario("shenzhen_downtown_west")
    high = relabel_dataset(collect("shenzhen_downtown_west", "DISP", 1, seed=6))
    iql = make_learner("OHIO", "IQL", sc, 0, AgentSettings(hidden=8))
    iql.fit(ohio_dataset(high, sc.n_regions), 5, progress=False)
    iql.save(tmp_path / "iql.pt")
    clone = IQL.from_checkpoint(tmp_path / "iql.pt", graph=Graph(sc.adjacency))
    env = VehicleRoutingEnv("shenzhen_downtown_west")
    obs, _ = env.reset(seed=1)
    np.testing.assert_array_equal(make_agent("OHIO", clone, env).high_level_goal(obs),
                                  make_agent("OHIO", iql, env).high_level_goal(obs))
    assert clone.config.observation_statistics == "feature"
    np.testing.assert_array_equal(clone.normalizer.std.numpy(), iql.normalizer.std.numpy())
    assert not np.allclose(iql.normalizer.std.numpy(), 1.0)


def test_gcn_residual_lets_bc_fit_a_time_only_goal(one_thread):
    """PROP's goal depends only on the step; without the GCN's residual (embedding width
    != 13) BC's share error stays about 20x higher (measured: 0.029 against 0.0012 after
    400 updates; 0.005 against 1e-4 after 3,000 at width 128)."""
    from ohio_opt.problems.vehicle_routing.agents import AgentSettings, make_learner, ohio_dataset

    sc = load_scenario("nyc_brooklyn")
    high = relabel_dataset(collect("nyc_brooklyn", "PROP", 2, seed=4))
    data = ohio_dataset(high, sc.n_regions)
    errors = {}
    for width in (N_FEATURES, None):
        bc = make_learner("OHIO", "BC", sc, 0, AgentSettings(steps=400, hidden=32,
                                                             graph_width=width))
        bc.fit(data, 400, progress=False)
        errors[width] = float(((bc.act(data["observations"]) - data["actions"]) ** 2)
                              .sum(axis=1).mean())
    assert errors[N_FEATURES] < 0.3 * errors[None], errors


def test_head_diagnostics_follow_the_fit_of_the_dataset_actions(one_thread):
    """Log-probabilities of the dataset goals rise and the deployed goal nears them while
    a Dirichlet IQL trains; the concentrations and the E2E Gaussian scale are reported."""
    from ohio_opt.problems.vehicle_routing.agents import (
        AgentSettings,
        e2e_dataset,
        fit_with_diagnostics,
        head_diagnostics,
        make_learner,
        ohio_dataset,
        shares_dataset,
    )

    sc = load_scenario("nyc_brooklyn")
    traj = collect(sc, "PROP", 2, seed=0)
    high = relabel_dataset(traj, progress=False)
    settings = AgentSettings(hidden=16)
    iql = make_learner("OHIO", "IQL", sc, 0, settings)
    data = ohio_dataset(high, sc.n_regions, iql)
    rows = fit_with_diagnostics(iql, data, 60, 30, goal_shares=True)
    assert [r["updates"] for r in rows] == [0, 30, 60]
    assert rows[-1]["log_prob"] > rows[0]["log_prob"]
    assert rows[-1]["mode_abs_error"] < rows[0]["mode_abs_error"]
    assert iql.total_updates == 60
    for key in ("concentration_sum", "concentration_min", "concentration_median",
                "below_one", "at_floor"):
        assert np.isfinite(rows[-1][key])
    assert 0 <= rows[-1]["below_one"] <= 1
    assert rows[-1]["log_prob_per_entry"] == pytest.approx(rows[-1]["log_prob"] / sc.n_regions)
    # The deployed Dirichlet mean against the goal shares, by hand.
    import torch

    with torch.no_grad():
        mean = iql.actor(iql.normalizer(torch.as_tensor(data["observations"],
                                                         dtype=torch.float32))).numpy()
    full = head_diagnostics(iql, data, max_transitions=len(data["actions"]))
    assert full["mode_abs_error"] == pytest.approx(
        np.mean(np.abs(mean - data["actions"])), rel=1e-4)
    e2e = make_learner("E2E (shares)", "IQL", sc, 0, settings)
    diag = head_diagnostics(e2e, shares_dataset(traj, sc, e2e))
    assert diag["std_mean"] == pytest.approx(1.0) and "concentration_sum" not in diag
    # The research code's E2E: a state-dependent scale, errors in vehicles.
    counts = make_learner("E2E", "IQL", sc, 0, settings)
    diag = head_diagnostics(counts, e2e_dataset(traj, sc, counts))
    assert diag["std_min"] > 0 and diag["mode_abs_error"] > 0
    ours = make_learner("OHIO", "CQL", sc, 0, replace(settings, ohio_cql="ours"))
    assert "std_mean" in head_diagnostics(ours, ohio_dataset(high, sc.n_regions, ours))
    cql = make_learner("OHIO", "CQL", sc, 0, settings)  # the research code's: a Dirichlet
    assert "concentration_sum" in head_diagnostics(cql, ohio_dataset(high, sc.n_regions, cql))
    with pytest.raises(InputError, match="positive"):
        fit_with_diagnostics(iql, data, 10, 0)


def test_agent_settings_carry_the_device_to_every_learner(one_thread):
    import torch

    from ohio_opt.problems.vehicle_routing.agents import AgentSettings, make_learner, make_sac

    sc = load_scenario("shenzhen_downtown_west")
    settings = AgentSettings(hidden=8, device="cpu")
    assert make_learner("E2E", "IQL", sc, 0, settings).config.device == "cpu"
    assert make_sac(sc, 0, settings=settings).config.device == "cpu"
    if torch.cuda.is_available():
        learner = make_learner("OHIO", "BC", sc, 0, AgentSettings(hidden=8, device="cuda"))
        assert next(learner.actor.parameters()).is_cuda
    else:
        with pytest.raises(InputError, match="no CUDA GPU"):
            AgentSettings(device="cuda")
    with pytest.raises(InputError, match="torch device name"):
        AgentSettings(device="")


def test_example_sizes_come_from_the_runners_presets():
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        import vehicle_routing as example
    finally:
        sys.path.remove(str(ROOT / "examples"))
    paper = example.agent_settings("paper", "cpu", "BC")
    assert (paper.hidden, paper.steps) == (256, 200_000)
    quick = example.agent_settings("quick", "cpu", "CQL")
    assert (quick.hidden, quick.steps, quick.ohio_cql) == (16, 5, "ours")
    assert paper.ohio_cql == "research"
    online = {p: example.TRANSFER.preset(p)["online_episodes"]
              for p in example.TRANSFER.presets}
    assert online == {"quick": 2, "reduced": 30, "reduced-research": 30, "paper": 3_000}
    # The transfer runs at Table 4's presets, except the learning-curve ones.
    assert set(example.TRANSFER.presets) == set(example.DOMAIN.presets) - {"curves", "curves-cql"}


def test_example_prints_the_stored_reduced_table_without_rerunning_a_cell():
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        import vehicle_routing as example
    finally:
        sys.path.remove(str(ROOT / "examples"))
    store = ROOT / "results"
    folder = store / "vehicle_routing" / "reduced"
    before = {f: f.stat().st_mtime_ns for f in folder.glob("*.json")}
    assert len(before) >= 72
    # The behaviour and OHIO columns: the stored reduced E2E records predate the research
    # code's E2E and E2E (shares) has none yet (rerunning them is hours of CPU).
    columns = ["behaviour", *(f"OHIO {a}" for a in ("SAC", "BC", "IQL", "CQL"))]
    text, ok = example.table4("reduced", list(example.DOMAIN.rows), columns, None, store,
                              "local", "cpu", progress=False)
    assert ok and {f: f.stat().st_mtime_ns for f in folder.glob("*.json")} == before
    table = text[text.index("| dataset | behaviour |"):].split("\n\n")[0].splitlines()
    assert [r.strip("| ").split(" | ")[0] for r in table[2:]] == list(example.DOMAIN.rows)
    assert "Budget `reduced`" in text and "Claims (three-valued" in text
    assert "- shenzhen_downtown_west OHIO SAC (1 seed(s)): " in text


def test_agent_settings_and_learners_refuse_bad_input():
    from ohio_opt.problems.vehicle_routing.agents import (
        AgentSettings,
        count_edges,
        make_learner,
        make_sac,
        train_sac,
    )

    s = AgentSettings(steps=10, cql_steps=3)
    assert (s.steps_for("BC"), s.steps_for("IQL"), s.steps_for("CQL")) == (10, 10, 3)
    with pytest.raises(InputError, match="positive"):
        AgentSettings(steps=0)
    with pytest.raises(InputError, match="sac_temperature must be a finite number > 0"):
        AgentSettings(sac_temperature=0.0)
    with pytest.raises(InputError, match="bc_learning_rate must be a finite number"):
        AgentSettings(bc_learning_rate="1e-3")
    # Counts are integers: a fraction, a string or a bool is refused with the name.
    for bad in (2.5, "3", True):
        with pytest.raises(InputError, match="hidden must be a positive integer"):
            AgentSettings(hidden=bad)
        with pytest.raises(InputError, match="cql_steps must be a positive integer"):
            AgentSettings(cql_steps=bad)
        with pytest.raises(InputError, match="warmup_steps must be a positive integer"):
            make_sac(load_scenario("nyc_brooklyn"), 0, warmup_steps=bad)
        with pytest.raises(InputError, match="episodes must be a positive integer"):
            train_sac("OHIO", load_scenario("nyc_brooklyn"), None, bad, 0)
        with pytest.raises(InputError, match="warmup_steps must be a positive integer"):
            train_sac("OHIO", load_scenario("nyc_brooklyn"), None, 1, 0, warmup_steps=bad)
        with pytest.raises(InputError, match="n must be a positive integer"):
            count_edges(bad)
    assert AgentSettings(graph_width=None).graph_width is None
    cool = make_sac(load_scenario("nyc_brooklyn"), 0,
                    settings=AgentSettings(hidden=8, sac_temperature=0.05))
    assert cool.config.temperature == 0.05
    sc = load_scenario("nyc_brooklyn")
    with pytest.raises(InputError, match="agent kind"):
        make_learner("FLAT", "BC", sc, 0)
    with pytest.raises(InputError, match="algorithm"):
        make_learner("OHIO", "TD3", sc, 0)
    with pytest.raises(InputError, match="make_sac"):
        make_learner("OHIO", "SAC", sc, 0)


def test_sac_trains_online_from_scratch_for_both_kinds(one_thread):
    from ohio_opt.problems.vehicle_routing.agents import (
        AgentSettings,
        agent_returns,
        make_env,
        make_sac,
        shares_to_flows,
        train_sac,
    )

    sc = load_scenario("nyc_brooklyn")
    traj = collect("nyc_brooklyn", "PROP", 1, seed=5)
    features = node_features(traj.observations, sc.n_regions)
    # The E2E (shares) env applies edge shares as capped flows, as its deployed agent does.
    env = make_env("E2E (shares)", sc, make_sac(sc, 0, settings=AgentSettings(hidden=8),
                                                kind="E2E (shares)"))
    assert env.action_space.shape == (182,)
    assert env.action_space.low.min() == -1 and env.action_space.high.max() == 1
    with pytest.raises(InputError, match="call reset"):
        env.step(np.zeros(182))
    raw = VehicleRoutingEnv("nyc_brooklyn")
    obs, _ = raw.reset(seed=0)
    z, _ = env.reset(seed=0)
    np.testing.assert_array_equal(z, obs)
    action = np.random.default_rng(0).uniform(-1, 1, 182)
    flows = shares_to_flows((action + 1) / 2, controller_state(obs), raw.origins)
    assert np.all(np.bincount(raw.origins, weights=flows, minlength=raw.n) <= raw.idle)
    obs, reward, *_ = raw.step(flows)
    z, r, *_ = env.step(action)
    np.testing.assert_array_equal(z, obs)
    assert r == reward
    settings = AgentSettings(hidden=8)
    for kind, width in (("OHIO", 14), ("E2E (shares)", 182)):
        # 2 episodes, 20 warm-up steps: the second episode learns (batch 20).
        sac, returns = train_sac(kind, sc, features, 2, 0, settings, warmup_steps=20)
        assert sac.action_shape == (width,) and sac.config.batch_size == 20
        np.testing.assert_allclose(sac.normalizer.mean.numpy(),
                                   features.reshape(-1, N_FEATURES).mean(0), rtol=1e-5)
        assert returns.shape == (2,) and np.all(np.isfinite(returns))
        assert sac.total_updates == 21  # one per step from the 20th of 40
        profits = agent_returns(kind, sac, "nyc_brooklyn", 1, 0)
        assert profits.shape == (1,) and np.isfinite(profits[0])
    with pytest.raises(InputError, match="warmup_steps"):
        make_sac(sc, 0, warmup_steps=0)
    with pytest.raises(InputError, match="agent kind"):
        make_sac(sc, 0, kind="FLAT")
    # The research code's E2E SAC is built (tests/problems/test_vehicle_routing_e2e.py):
    # its env takes unbounded per-pair counts.
    e2e = make_sac(sc, 0, settings=settings, kind="E2E")
    assert e2e.action_shape == (196,) and e2e.config.warmup_actions == "policy"
    assert make_env("E2E", sc, e2e).action_space.shape == (196,)
    with pytest.raises(InputError, match="episodes"):
        train_sac("OHIO", sc, features, 0, 0)
    with pytest.raises(InputError, match="warmup_steps"):
        train_sac("OHIO", sc, features, 1, 0, warmup_steps=0)


def test_sac_trains_online_in_vectorised_envs(one_thread):
    from ohio_opt.problems.vehicle_routing.agents import (
        AgentSettings,
        make_env,
        make_sac,
        make_vector_env,
        train_sac,
    )

    sc = load_scenario("nyc_brooklyn")
    sac = make_sac(sc, 0, settings=AgentSettings(hidden=8))
    envs = make_vector_env("OHIO", sc, sac, 3)
    # Sub-environment i is make_env's environment reset with seed + i.
    obs, _ = envs.reset(seed=7)
    for i in range(3):
        np.testing.assert_array_equal(obs[i], make_env("OHIO", sc, sac).reset(seed=7 + i)[0])
    assert envs.single_action_space.shape == (14,)
    features = node_features(collect("nyc_brooklyn", "PROP", 1, seed=5).observations,
                             sc.n_regions)
    sac, returns = train_sac("OHIO", sc, features, 4, 0, AgentSettings(hidden=8),
                             warmup_steps=20, num_envs=2)
    # 2 rounds of 2 episodes x 20 steps; the warm-up's 20 transitions end at the 10th
    # vector step, then 2 updates (one per transition) per vector step: 31 steps.
    assert returns.shape == (4,) and np.all(np.isfinite(returns))
    assert sac.total_updates == 2 * 31 and len(set(returns.tolist())) == 4
    with pytest.raises(InputError, match="num_envs"):
        make_vector_env("OHIO", sc, sac, 0)
    with pytest.raises(InputError, match="multiple of the vectorised env's num_envs"):
        train_sac("OHIO", sc, features, 3, 0, AgentSettings(hidden=8), num_envs=2)


# --------------------------------------------------------------------------- DTV


@pytest.mark.parametrize("reading", ["unserved", "forecast"])
def test_dtv_assigns_min_of_idle_and_open_at_least_pickup_time(reading):
    """DTV is the assignment of the appendix: exactly min(|V_idle|, |R_open|) vehicles
    assigned, at the least total pickup time (checked against HiGHS on the same LP)."""
    env = VehicleRoutingEnv("shenzhen_downtown_west")
    policy = DTV(reading)
    cost = env.scenario.pickup_minutes
    checked = 0
    for seed in (0, 1):
        env.reset(seed=seed)
        for _ in range(6):
            open_ = policy.open_requests(env)
            flows = policy.act(env)
            stay = np.minimum(env.idle, open_)  # free pickups at the vehicle's own station
            moved = np.zeros((env.n, env.n))
            moved[env.origins, env.destinations] = flows
            assigned = moved.sum() + np.minimum(env.idle - moved.sum(axis=1), open_).sum()
            assert assigned == min(env.idle.sum(), open_.sum())
            assert np.all(moved.sum(axis=1) <= env.idle)
            # The LP: min sum c y, sum_j y_ij <= idle_i, sum_i y_ij <= open_j, sum y = k.
            n = env.n
            a_ub = np.vstack([np.kron(np.eye(n), np.ones(n)), np.kron(np.ones(n), np.eye(n))])
            k = min(env.idle.sum(), open_.sum())
            ref = LinearProgram(cost.ravel(), A_ub=a_ub, b_ub=np.concatenate([env.idle, open_]),
                                A_eq=np.ones((1, n * n)), b_eq=[k], lb=0.0).solve()
            total = float((moved * cost).sum())
            assert total == pytest.approx(ref.objective, abs=0.05 * max(1, moved.sum()))
            checked += int(stay.sum() + moved.sum() > 0)
            env.step(flows)
    assert checked > 0
    with pytest.raises(InputError, match="requests must be one of"):
        DTV("next")
    with pytest.raises(InputError, match="steps must be a positive integer"):
        DTV(steps=0)
    with pytest.raises(InputError, match="window_minutes must be a positive"):
        DTV(window_minutes=-3)


@pytest.mark.parametrize(("city", "steps"), [("nyc_brooklyn", 4), ("shenzhen_downtown_west", 5)])
def test_dtv_forecast_counts_the_requests_of_the_next_15_minutes(city, steps):
    """The forecast reading's open requests: expected requests over t+1 .. t+k, k the
    steps in 15 minutes (4 at NYC's 4-minute steps, 5 at Shenzhen's 3); steps= sets k."""
    env = VehicleRoutingEnv(city)
    env.reset(seed=3)
    env.step(np.zeros(env.n_edges))
    rates = env.scenario.rates
    policy = DTV()
    assert policy.forecast_steps(env) == steps
    expected = np.rint(rates[env.time + 1 : env.time + steps + 1].sum(axis=(0, 2)))
    np.testing.assert_array_equal(policy.open_requests(env), expected)
    np.testing.assert_array_equal(DTV(steps=1).open_requests(env),
                                  np.rint(rates[env.time + 1].sum(axis=1)))
    minutes = env.scenario.settings.step_minutes
    assert DTV(window_minutes=60).forecast_steps(env) == round(60 / minutes)


@pytest.mark.parametrize(("city", "paper"), [("nyc_brooklyn", 89.4),
                                             ("shenzhen_downtown_west", 92.8)])
def test_dtv_scores_near_the_papers_behaviour_score(city, paper):
    """Normalised by the 6-step oracle, DTV's default lands within 2 points of the paper's
    Beh. column (next step's forecast alone sat 4.6 / 6.5 below it)."""
    oracle = np.mean([s.profit for s in evaluate_policy(city, "oracle", 6, seed=100)])
    dtv = np.mean([s.profit for s in evaluate_policy(city, "DTV", 6, seed=100)])
    assert abs(100 * dtv / oracle - paper) < 2.0


# --------------------------------------------------------------------------- any city


def _write_city(path: Path, n_lat: int = 1, n_lon: int = 3, minutes: int = 60) -> Path:
    """A small scenario file in the packaged files' format (not shipped)."""
    n = n_lat * n_lon
    rng = np.random.default_rng(0)
    demand = [{"time_stamp": 7 * 60 + m, "origin": o, "destination": d,
               "demand": float(rng.uniform(0.2, 1.0)), "travel_time": float(4 + 3 * abs(o - d)),
               "price": float(10 + 5 * abs(o - d))}
              for m in range(minutes) for o in range(n) for d in range(n) if o != d]
    reb = [{"time_stamp": h, "origin": o, "destination": d, "reb_time": 3.5 * abs(o - d)}
           for h in (7, 8) for o in range(n) for d in range(n)]
    data = {"nlat": n_lat, "nlon": n_lon, "demand": demand, "rebTime": reb,
            "totalAcc": [{"hour": 7, "acc": 30}, {"hour": 8, "acc": 30}],
            "topology_graph": [{"i": i, "j": j} for i in range(n) for j in range(n) if i != j]}
    path.write_text(json.dumps(data))
    return path


def test_any_city_by_path_runs_collect_relabel_train_and_evaluate(tmp_path, one_thread):
    from ohio_opt.problems.vehicle_routing.agents import (
        AgentSettings,
        agent_returns,
        make_learner,
        ohio_dataset,
    )

    file = _write_city(tmp_path / "scenario_tinyville.json")
    sc = load_scenario(path=file, name="tinyville", demand_ratio=2.0, hour=7, step_minutes=2,
                       beta_per_minute=0.1)
    assert sc.n_regions == 3 and int(sc.fleet.sum()) == 30
    assert sc.beta == pytest.approx(0.2) and sc.settings.name == "tinyville"
    assert sc.reb_steps[0, 2] == 4  # round(7 / 2)
    traj = collect(sc, "PROP", 2, seed=1)
    meta = traj.metadata
    assert meta["city"] == "tinyville" and meta["step_minutes"] == 2
    assert meta["scenario_file"] == str(file.resolve())
    assert meta["scenario_sha256"] == __import__("hashlib").sha256(file.read_bytes()).hexdigest()
    assert meta["settings"]["beta_per_minute"] == 0.1
    json.dumps(meta)  # JSON-safe, so the dataset saves
    loaded = oo.Trajectories.load(traj.save(tmp_path / "tiny.npz"))
    assert loaded.metadata["scenario_sha256"] == meta["scenario_sha256"]
    high = relabel_dataset(traj)
    assert len(high) == 40 and high.converged.all()
    learner = make_learner("OHIO", "BC", sc, 0, AgentSettings(hidden=8, batch_size=16))
    learner.fit(ohio_dataset(high, sc.n_regions, learner), 1, progress=False)
    profits = agent_returns("OHIO", learner, sc, 1, seed=3)
    behaviour = evaluate_policy(sc, "INF", 1, seed=3)[0]
    assert np.isfinite(profits).all() and behaviour.fleet_end == 30
    # The same settings given directly, or registered once and used by name.
    assert load_scenario(sc.settings).meta["sha256"] == meta["scenario_sha256"]
    settings = CitySettings("tinyville_reg", str(file), 2.0, 7, step_minutes=2,
                                  beta_per_minute=0.1)
    try:
        register_city(settings)
        assert VehicleRoutingEnv("tinyville_reg").beta == pytest.approx(0.2)
        with pytest.raises(InputError, match="already registered"):
            register_city(settings)
    finally:
        CITIES.pop("tinyville_reg", None)
    with pytest.raises(InputError, match="hour="):
        load_scenario(path=file, name="tinyville")
    with pytest.raises(InputError, match="already registered"):
        register_city(CitySettings("nyc_brooklyn", str(file), 1.0, 7))
