"""The reacher domain: batched LQR, environment, experts, inverses, learned model, Table 1."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

import ohio_opt as oo
from ohio_opt.errors import DeclarationError, InputError
from ohio_opt.models import reacher_xml_path, riccati_gains
from ohio_opt.models.reacher_lqr import (
    ReacherLQR,
    batched_riccati_gains,
    gain_params,
    linear_dynamics,
    lqr_policies,
)
from ohio_opt.problems.reacher.collect import (
    collect,
    deploy,
    episode_returns,
    episode_seeds,
    rollout,
)
from ohio_opt.problems.reacher.env import ReacherEnv, controller_state, fingertip, target_position
from ohio_opt.problems.reacher.experts import (
    WRIST_LIMIT,
    expert_goals,
    flat_expert,
    hierarchical_expert,
    inverse_kinematics,
    lqr_agent,
)
from ohio_opt.problems.reacher.inverses import (
    MAX_RESIDUAL,
    observed_state_dataset,
    reacher_inverse,
    relabel_reacher,
)

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def hr_data():
    # 2 full episodes of the hierarchical expert (true goals recorded).
    return collect(hierarchical_expert(), episodes=2, seed=0)


@pytest.fixture(scope="module")
def e2e_data():
    return collect(flat_expert(), episodes=2, seed=1)


# ------------------------------------------------------------------------ LQR


def test_batched_riccati_matches_the_per_system_recursion(rng):
    A = np.eye(4) + 0.05 * rng.standard_normal((6, 4, 4))
    B = 0.1 * rng.standard_normal((6, 4, 2))
    Q, R = np.diag([10.0, 10.0, 1.0, 1.0]), 0.1 * np.eye(2)
    K = batched_riccati_gains(A, B, Q, R, 5)
    assert K.shape == (6, 5, 2, 4)
    for i in range(6):
        for t, Kt in enumerate(riccati_gains(A[i], B[i], Q, R, 5)):
            np.testing.assert_allclose(K[i, t], Kt, rtol=1e-12, atol=1e-12)


def test_linearisation_matches_mujoco_finite_differences(rng):
    model = mujoco.MjModel.from_xml_path(str(reacher_xml_path()))
    data = mujoco.MjData(model)
    x = np.column_stack([rng.uniform(-3, 3, 5), rng.uniform(-2.5, 2.5, 5),
                         rng.uniform(-2, 2, (5, 2))])
    A, B = ReacherLQR().linearise(x)
    for i in range(5):
        data.qpos[:], data.qvel[:], data.ctrl[:] = x[i, :2], x[i, 2:], 0.0
        A_fd, B_fd = np.zeros((4, 4)), np.zeros((4, 2))
        mujoco.mjd_transitionFD(model, data, 1e-6, 1, A_fd, B_fd, None, None)
        np.testing.assert_allclose(A[i], A_fd, atol=1e-8)
        np.testing.assert_allclose(B[i], B_fd, atol=1e-8)


def test_numeric_controller_matches_its_declaration(rng):
    x, z = rng.standard_normal((7, 4)), 3 * rng.standard_normal((7, 4))
    lqr = ReacherLQR()
    K = lqr.gains_at(x)
    for t, pol in enumerate(lqr_policies(clip=True)):
        a = pol.evaluate(x, z, params={f"K{t}": K[:, t]})
        np.testing.assert_allclose(a, lqr.act(x, z, K[:, t]), atol=1e-14)
        assert np.all(np.abs(a) <= 1.0)


def test_misspecified_costs_change_the_gains():
    x = np.zeros((1, 4))
    base = ReacherLQR().gains_at(x)
    assert ReacherLQR().scaled(control=10).R == (1.0, 1.0)
    assert ReacherLQR().scaled(state=10).Q == (100.0, 100.0, 10.0, 10.0)
    # A dearer control gives smaller gains; a dearer state error larger ones.
    assert np.abs(ReacherLQR().scaled(control=10).gains_at(x)).sum() < np.abs(base).sum()
    assert np.abs(ReacherLQR().scaled(state=10).gains_at(x)).sum() > np.abs(base).sum()


def test_bad_shapes_are_refused():
    with pytest.raises(InputError, match=r"A must have shape"):
        batched_riccati_gains(np.zeros(4), np.zeros((1, 4, 2)), np.eye(4), np.eye(2), 5)
    with pytest.raises(InputError, match=r"states must have shape \(N, 4\)"):
        ReacherLQR().linearise(np.zeros((3, 6)))
    with pytest.raises(InputError, match="method must be one of"):
        reacher_inverse("adam")


def test_bad_costs_and_horizons_are_refused_when_the_controller_is_built():
    # Before, these surfaced (if at all) inside gains(): a singular Riccati step for R = 0,
    # a (4, 4) shape error for three weights, silently wrong gains for negative ones.
    for bad in ({"R": (0.0, 0.1)}, {"R": (0.1, -1.0)}, {"R": (0.1,)}, {"R": 0.1}):
        with pytest.raises(InputError, match="R must be 2 finite positive weights"):
            ReacherLQR(**bad)
    for bad in ({"Q": (1.0, 1.0, 1.0)}, {"Q": (1.0, 1.0, np.nan, 1.0)},
                {"Q": (-1.0, 1.0, 1.0, 1.0)}):
        with pytest.raises(InputError, match="Q must be 4 finite non-negative weights"):
            ReacherLQR(**bad)
    with pytest.raises(InputError, match="ReacherLQR horizon must be a positive integer"):
        ReacherLQR(horizon=0)
    with pytest.raises(InputError, match="control must be a positive finite factor"):
        ReacherLQR().scaled(control=-10)
    with pytest.raises(InputError, match="state must be a positive finite factor"):
        ReacherLQR().scaled(state=0)
    with pytest.raises(DeclarationError, match="horizon must be a positive integer"):
        lqr_policies(0)
    # A zero state weight is a valid LQR; weights given as a list are stored as a tuple.
    lqr = ReacherLQR(Q=[0.0, 10, 1, 1], R=[0.1, 0.1])
    assert lqr.Q == (0.0, 10.0, 1.0, 1.0) and lqr.R == (0.1, 0.1) and hash(lqr)


# ------------------------------------------------------------------------ env and experts


def test_observation_layout_and_kinematics():
    env = ReacherEnv()
    obs, _ = env.reset(seed=3)
    named = env.physics.named
    np.testing.assert_allclose(fingertip(obs[:2]), named.data.geom_xpos["finger", :2], atol=1e-12)
    np.testing.assert_allclose(target_position(obs), named.model.geom_pos["target", :2],
                               atol=1e-12)
    np.testing.assert_array_equal(controller_state(obs), obs[[0, 1, 4, 5]])
    obs2, r, term, trunc, _ = env.step(np.zeros(2))
    assert obs2.shape == (6,) and r in (0.0, 1.0) and not term and not trunc


def test_inverse_kinematics_reaches_reachable_targets(rng):
    radius = rng.uniform(0.05, 0.2, 200)
    angle = rng.uniform(0, 2 * np.pi, 200)
    target = np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])
    q_now = rng.uniform(-3, 3, (200, 2))
    q = inverse_kinematics(target, q_now)
    np.testing.assert_allclose(fingertip(q), target, atol=1e-10)
    assert np.all(np.abs(q[:, 1]) <= WRIST_LIMIT)
    assert np.all(np.abs(q[:, 0] - q_now[:, 0]) <= np.pi + 1e-12)  # unwrapped toward q_now


def test_collection_is_deterministic_and_replays_in_the_env(hr_data):
    again = collect(hierarchical_expert(), episodes=2, seed=0)
    np.testing.assert_array_equal(again.observations, hr_data.observations)
    assert len(hr_data) == 2000 and hr_data.timeouts.sum() == 2
    env = ReacherEnv()
    env.reset(seed=0)
    for t in range(20):
        obs, r, *_ = env.step(hr_data.actions[t])
        np.testing.assert_allclose(obs, hr_data.next_observations[t], atol=1e-12)
        assert r == hr_data.rewards[t]


def test_experts_solve_the_task(hr_data, e2e_data):
    assert episode_returns(hr_data).min() > 900
    assert episode_returns(e2e_data).min() > 900
    # A goal at rest is tracked too slowly by the 5-step LQR: the lead matters.
    from ohio_opt.problems.reacher.experts import ik_goals

    plain = rollout(lqr_agent(ik_goals), [0, 1])["rewards"].sum(axis=1)
    assert plain.mean() < episode_returns(hr_data).mean()


# ------------------------------------------------------------------------ inverses


def test_windows_rewards_and_observed_state(hr_data):
    ds = relabel_reacher(hr_data, reacher_inverse("analytic"))
    # Stride 5 over 1000 steps: 200 windows per episode (the last ends at the final state).
    assert ds.metadata["windows"] == 400 and ds.metadata["stride"] == 5
    np.testing.assert_allclose(ds.rewards[:3], hr_data.rewards[:15].reshape(3, 5).sum(axis=1))
    obs_ds = observed_state_dataset(hr_data)
    np.testing.assert_array_equal(obs_ds.goals, controller_state(hr_data.next_observations[4::5]))


def test_numerical_inverse_recovers_the_experts_goals(hr_data):
    inv = reacher_inverse("gauss_newton")
    ds = relabel_reacher(hr_data, inv)
    true = hr_data["true_goals"][ds.start_index]
    # The wrist's joint limit is outside the symbolic model: judge windows clear of it.
    q2 = hr_data.observations[ds.start_index, 1]
    clear = np.abs(q2) < WRIST_LIMIT - 0.2
    assert clear.mean() > 0.9
    assert np.median(ds.residual) < 1e-8
    # Goals are identifiable where the controller does not saturate for the whole window.
    err = np.linalg.norm(ds.goals - true, axis=1)
    assert np.quantile(err[clear], 0.9) < 1e-5


def test_analytic_inverses_solve_their_linear_model(hr_data, e2e_data):
    for data in (hr_data, e2e_data):
        inv = reacher_inverse("analytic")
        ds = relabel_reacher(data, inv)
        assert inv.inverse.method == "analytic" and ds.residual.max() < 1e-8
        # The recovered goals drive the linear model to the observed end state.
        x0 = controller_state(data.observations[ds.start_index])
        xT = controller_state(data.next_observations[ds.start_index + 4])
        pred = inv.inverse.forward(x0, ds.goals, params=inv.params(x0))
        np.testing.assert_allclose(pred, xT, atol=1e-8)
    reg = relabel_reacher(e2e_data, reacher_inverse("regularised_analytic"))
    assert reg.metadata["max_residual"] == pytest.approx(MAX_RESIDUAL)
    assert np.all(reg.residual <= MAX_RESIDUAL)


def test_linear_dynamics_and_gain_params_are_consistent(rng):
    dyn = linear_dynamics(offset=False)
    A, B = np.eye(4) + 0.01 * rng.standard_normal((3, 4, 4)), rng.standard_normal((3, 4, 2))
    x, a = rng.standard_normal((3, 4)), rng.standard_normal((3, 2))
    np.testing.assert_allclose(dyn.step(x, a, params={"A": A, "B": B}),
                               np.einsum("nij,nj->ni", A, x) + np.einsum("nij,nj->ni", B, a))
    # The expansion with its offset reproduces the nonlinear step exactly at (x0, a).
    lqr = ReacherLQR()
    A, B, c = lqr.linearise_affine(x)
    a = np.clip(a, -1, 1)  # the reacher is affine in the control inside the actuator range
    np.testing.assert_allclose(linear_dynamics().step(x, a, params={"A": A, "B": B, "c": c}),
                               lqr.dynamics.step(x, a), atol=1e-12)
    assert sorted(gain_params(np.zeros((3, 5, 2, 4)))) == [f"K{t}" for t in range(5)]


def test_inverses_with_a_learned_model(e2e_data):
    from ohio_opt.problems.reacher.learned_model import LearnedModelConfig, fit_learned_model

    model = fit_learned_model(e2e_data, LearnedModelConfig(epochs=1, max_transitions=600))
    assert model.metrics["validation_episodes"] == 1
    assert model.metrics["train_transitions"] == 600
    x = controller_state(e2e_data.observations[:50])
    A, B = model(x)
    assert A.shape == (50, 4, 4) and B.shape == (50, 4, 2) and A.dtype == np.float64
    for method in ("analytic", "gauss_newton"):
        inv = reacher_inverse(method, model=model)
        # The learned model's form A(x) x + B(x) u has no offset param.
        assert set(inv.inverse.param_names) == {f"K{t}" for t in range(5)} | {"A", "B"}
        ds = relabel_reacher(e2e_data, inv, max_residual=None)
        assert ds.metadata["windows"] == 400 and np.isfinite(ds.goals).all()


def test_learned_model_predicts_held_out_episodes():
    from ohio_opt.problems.reacher.learned_model import LearnedModelConfig, fit_learned_model

    data = collect(flat_expert(action_noise=0.5, seed=5), episodes=10, seed=5, steps=300)
    model = fit_learned_model(data, LearnedModelConfig(epochs=10, validation_fraction=0.2))
    # The split is by episode: 2 whole episodes are held out.
    assert model.metrics["validation_transitions"] == 600
    x = controller_state(data.observations)
    y = controller_state(data.next_observations)
    still = np.mean((x - y) ** 2)  # predicting "no motion"
    assert model.metrics["validation_mse"] < 0.05 * still
    err = np.mean((model.predict(x, data.actions) - y) ** 2)
    assert err < 0.05 * still


def test_learned_model_inverses_reproduce_held_out_true_transitions():
    import torch

    from ohio_opt.problems.reacher.inverses import closed_loop_residual
    from ohio_opt.problems.reacher.learned_model import LearnedModelConfig, fit_learned_model

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # batch-32 Adam steps: more threads only contend
    try:
        train = collect(flat_expert(action_noise=0.5, seed=11), episodes=12, seed=11)
        model = fit_learned_model(train, LearnedModelConfig(max_transitions=12_000, epochs=10))
    finally:
        torch.set_num_threads(threads)
    held_out = collect(flat_expert(action_noise=0.5, seed=12), episodes=1, seed=12)
    lqr = ReacherLQR()
    # Reference scale: the observed end state as the goal, run through the same loop.
    naive = np.median(closed_loop_residual(observed_state_dataset(held_out), held_out, lqr,
                                           model=model))
    for method in ("analytic", "gauss_newton"):
        ds = relabel_reacher(held_out, reacher_inverse(method, lqr, model=model),
                             max_residual=None)
        # The learned-model goals, run with the learned gains through the true nonlinear
        # reacher, land near the observed end states of an episode the model never saw
        # (measured: median 0.034 for both methods, observed-state goals 0.62).
        err = closed_loop_residual(ds, held_out, lqr, model=model)
        assert np.median(err) < 0.05, (method, np.median(err))
        assert np.median(err) < 0.1 * naive, (method, np.median(err), naive)


def test_deploy_is_ohio_evaluate_of_the_episodes_a_rollout_records():
    seeds = episode_seeds(2, 7)
    for make in (hierarchical_expert, flat_expert):
        result = deploy(make(), seeds)
        recorded = rollout(make(), seeds)
        np.testing.assert_array_equal(result.returns, recorded["rewards"].sum(axis=1))
        np.testing.assert_array_equal(result.lengths, [1000, 1000])
    assert result.returns.min() > 900  # the experts solve the task
    with pytest.raises(InputError, match="consecutive task seeds"):
        deploy(flat_expert(), [0, 2])


def test_the_lqr_agent_holds_its_goal_and_gains_for_a_window():
    seeds = [3, 4]
    data = rollout(hierarchical_expert(goal_noise=0.5, seed=1), seeds, steps=12)
    goals = data["true_goals"]
    # The goal is chosen at steps 0, 5, 10 and held in between (the noise makes each new).
    assert all(np.array_equal(goals[:, t], goals[:, t - t % 5]) for t in range(12))
    assert not np.array_equal(goals[:, 0], goals[:, 5])
    x = controller_state(data["observations"])
    lqr = ReacherLQR()
    gains = lqr.gains_at(x[:, 5])
    for t in range(5, 10):  # the gains of the window's start state, K_{t - 5} at step t
        np.testing.assert_array_equal(data["actions"][:, t],
                                      lqr.act(x[:, t], goals[:, t], gains[:, t - 5]))


def test_the_lqr_agent_takes_gains_from_a_model():
    lqr = ReacherLQR()
    seeds = [3]
    base = rollout(hierarchical_expert(lqr), seeds, steps=40)
    same = rollout(lqr_agent(expert_goals, lqr, model=lqr.linearise), seeds, steps=40)
    np.testing.assert_allclose(same["actions"], base["actions"], atol=1e-12)

    def sluggish(x):  # a model whose actuators are half as strong: other gains
        A, B = lqr.linearise(x)
        return A, 0.5 * B

    other = rollout(lqr_agent(expert_goals, lqr, model=sluggish), seeds, steps=40)
    assert np.abs(other["actions"] - base["actions"]).max() > 1e-3


def test_table_config_refuses_unknown_rows_and_columns():
    from ohio_opt.problems.reacher.experiment import LEARNED_COLUMNS, TableConfig

    assert LEARNED_COLUMNS == ("numerical (learned)", "analytic (learned)",
                               "regularised analytic (learned)")
    with pytest.raises(InputError, match="unknown columns"):
        TableConfig(columns=("numeric",))
    with pytest.raises(InputError, match="unknown rows"):
        TableConfig(rows=("E2E-10X",))


def test_relabelled_dataset_feeds_derive_inverse_contract(e2e_data):
    inv = reacher_inverse("gauss_newton", ReacherLQR().scaled(control=10))
    res = inv.solve(controller_state(e2e_data.observations[:10:5]),
                    controller_state(e2e_data.next_observations[4:14:5]))
    assert isinstance(res, oo.InverseResult) and res.goals.shape == (2, 4)


# ------------------------------------------------------------------------ Table 1


def test_policy_targets_are_invariant_to_the_shoulder_winding(hr_data):
    from ohio_opt.problems.reacher.experiment import goal_offsets, goal_policy, policy_features

    ds = relabel_reacher(hr_data, reacher_inverse("analytic"))
    wound = ds.observations.copy()
    wound[:, 0] += 2 * np.pi
    np.testing.assert_allclose(policy_features(wound), policy_features(ds.observations),
                               atol=1e-12)
    offsets = goal_offsets(ds)
    assert offsets.shape == (len(ds), 4) and np.all(np.abs(offsets) <= 1)

    class Replay:  # a "policy" that returns the recorded offsets
        def act(self, feats, deterministic=True):
            return offsets

    # Deploying the offsets rebuilds the recovered goals (inside the bounds).
    inside = np.all(np.abs(offsets) < 1, axis=1)
    np.testing.assert_allclose(goal_policy(Replay())(ds.observations)[inside], ds.goals[inside],
                               atol=1e-9)


class _Replay:
    """A "policy" that returns fixed outputs and keeps what it was shown."""

    def __init__(self, out):
        self.out, self.seen = out, []

    def act(self, obs, deterministic=True):
        self.seen.append(obs)
        return self.out


def test_raw_absolute_targets_use_the_research_bounds_and_deploy_back(hr_data):
    from ohio_opt.problems.reacher.experiment import (
        ABSOLUTE_GOAL_BOUNDS,
        goal_policy,
        goal_targets,
    )

    ds = relabel_reacher(hr_data, reacher_inverse("analytic"))
    for method, (lo, hi) in ABSOLUTE_GOAL_BOUNDS.items():
        targets = goal_targets(ds, "raw", method)
        assert targets.shape == (len(ds), 4) and np.all(np.abs(targets) <= 1)
        inside = np.all((ds.goals > lo) & (ds.goals < hi), axis=1)
        assert inside.mean() > 0.5
        np.testing.assert_allclose(targets[inside], 2 * (ds.goals[inside] - lo) / (hi - lo) - 1,
                                   atol=1e-12)
        replay = _Replay(targets)  # a "policy" that returns the targets
        goals = goal_policy(replay, "raw", method)(ds.observations)
        # The raw observation goes in as it is (the shoulder's winding included) ...
        np.testing.assert_array_equal(replay.seen[0], ds.observations)
        # ... and the absolute goals come back inside the bounds.
        np.testing.assert_allclose(goals[inside], ds.goals[inside], atol=1e-9)
    # The analytic inverse's bounds differ from the numerical one's in the last entry only.
    assert ABSOLUTE_GOAL_BOUNDS["analytic"][1][3] == 20.0
    assert ABSOLUTE_GOAL_BOUNDS["gauss_newton"][1][3] == pytest.approx(4 * np.pi)
    # "features" is the relative parameterisation of the first Table 1.
    from ohio_opt.problems.reacher.experiment import goal_offsets

    np.testing.assert_array_equal(goal_targets(ds, "features", "analytic"), goal_offsets(ds))
    with pytest.raises(InputError, match="policy_input must be one of"):
        goal_targets(ds, "absolute")


def test_deployment_controller_and_options_are_checked():
    from ohio_opt.problems.reacher.experiment import (
        PRESETS,
        TableConfig,
        config_of,
        controller_for_row,
        deployed_controller,
    )

    for row in ("HR", "E2E", "E2E-10C", "E2E-10S"):
        assert deployed_controller(row) == ReacherLQR()
        assert deployed_controller(row, "row") == controller_for_row(row)
    assert deployed_controller("E2E-10C", "row").R == (1.0, 1.0)
    with pytest.raises(InputError, match="deploy must be one of"):
        TableConfig(deploy="learned")
    with pytest.raises(InputError, match="policy_input must be one of"):
        TableConfig(policy_input="absolute")
    assert (TableConfig().deploy, TableConfig().policy_input) == ("true", "raw")
    cfg = config_of(PRESETS["paper-s0-features"])
    assert (cfg.deploy, cfg.policy_input, cfg.seeds) == ("row", "features", (0,))
    assert (config_of(PRESETS["paper"]).deploy, config_of(PRESETS["paper"]).policy_input) == (
        "true", "raw")


@pytest.mark.slow
def test_example_prints_table_one(tmp_path):
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "reacher.py"), "--quick", "--out", str(tmp_path),
         "--results", str(tmp_path / "results")],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    for row in ("HR", "E2E", "E2E-10C", "E2E-10S"):
        assert f"| {row} |" in out.stdout
    assert "Observed State" in out.stdout and "End-to-End" in out.stdout
    assert (tmp_path / "reacher_table1.md").exists()
    # Every cell of the quick grid is in the store.
    assert len(list((tmp_path / "results" / "reacher" / "quick").glob("*.json"))) == 4 * 8


# ------------------------------------------------------------ SAC experts


def _curve_and_actions(folder):
    from ohio_opt.problems.reacher.train_experts import load_expert, read_curve

    sac = load_expert(folder / "expert.pt")
    obs = np.random.default_rng(0).standard_normal((4, 8)).astype(np.float32)
    return [r["return"] for r in read_curve(folder)], sac.act(obs), sac.total_updates


def test_training_cli_resumes_where_it_stopped(tmp_path):
    from ohio_opt.problems.reacher.train_experts import main

    args = ["--kind", "hierarchical", "--steps", "2000", "--hidden", "8", "--warmup", "150",
            "--eval-episodes", "0", "--checkpoint-episodes", "1"]
    main([*args, "--dir", str(tmp_path / "once")])
    # Interrupted after its first episode (checkpointed there), then the same command again.
    main([*args, "--dir", str(tmp_path / "twice"), "--max-minutes", "0"])
    stopped = tmp_path / "twice" / "hierarchical"
    assert (stopped / "latest").read_text() == "checkpoint-000001"
    assert not (stopped / "expert.pt").exists()
    main([*args, "--dir", str(tmp_path / "twice")])
    once, twice = (_curve_and_actions(tmp_path / d / "hierarchical") for d in ("once", "twice"))
    assert once[2] == twice[2] == 400 - 150 + 1
    assert once[0] == twice[0] and len(once[0]) == 2
    np.testing.assert_array_equal(once[1], twice[1])
    assert sorted(p.name for p in stopped.glob("checkpoint-*")) == ["checkpoint-000002"]


def test_training_cli_refuses_a_changed_configuration(tmp_path):
    from ohio_opt.problems.reacher.train_experts import main

    args = ["--kind", "hierarchical", "--warmup", "150", "--eval-episodes", "1", "--dir",
            str(tmp_path)]
    main([*args, "--steps", "2000", "--hidden", "8", "--max-minutes", "0"])
    curve = (tmp_path / "hierarchical" / "curve.csv").read_text().splitlines()
    # One high-level step per 5 control steps: 200 per episode, updates after the warm-up.
    assert len(curve) == 2 and curve[1].startswith("1,1000,51,")
    with pytest.raises(InputError, match="resume it with those settings"):
        main([*args, "--steps", "2000", "--hidden", "16"])
    # Fewer steps than first asked, but not fewer than done: it ends there.
    main([*args, "--steps", "1000", "--hidden", "8"])
    assert (tmp_path / "hierarchical" / "expert.pt").exists()
    main([*args, "--steps", "2000", "--hidden", "8"])
    with pytest.raises(InputError, match="already holds 2 episodes"):
        main([*args, "--steps", "1000", "--hidden", "8"])


def test_sac_experts_feed_the_table_datasets_labelled_with_their_steps(tmp_path):
    from ohio_opt.problems.reacher.experiment import TableConfig, collect_datasets, find_expert
    from ohio_opt.problems.reacher.train_experts import main

    with pytest.raises(InputError, match="train_experts --kind flat"):
        find_expert(tmp_path, "flat")
    main(["--kind", "flat", "--steps", "1000", "--hidden", "8", "--warmup", "950",
          "--eval-episodes", "0", "--dir", str(tmp_path)])
    main(["--kind", "hierarchical", "--steps", "2000", "--hidden", "8", "--warmup", "150",
          "--eval-episodes", "0", "--max-minutes", "0", "--dir", str(tmp_path)])
    data, info = collect_datasets(TableConfig(experts="sac", expert_dir=str(tmp_path),
                                              episodes=1))
    assert info["E2E"]["finished"] and info["E2E"]["updates"] == 51
    assert not info["HR"]["finished"] and info["HR"]["env_steps"] == 1000
    assert info["HR"]["path"].endswith("checkpoint-000001/sac.pt")
    assert len(data["HR"]) == len(data["E2E"]) == 1000
    assert data["HR"].metadata["behaviour"].startswith("SAC hierarchical")
    # The hierarchical expert's goals are recorded and are what the LQR tracked.
    assert data["HR"].true_goals.shape == (1000, 4)
    assert np.abs(data["E2E"].actions).max() <= 1.0


def test_paper_cells_are_the_ones_the_paper_reports():
    from ohio_opt.problems.paper import TABLE1
    from ohio_opt.problems.reacher.experiment import TableConfig, table_cells

    assert set(table_cells(TableConfig(cells="paper"))) == set(TABLE1)
    assert len(table_cells(TableConfig())) == 4 * 8
    with pytest.raises(InputError, match="experts"):
        TableConfig(experts="trained")


def test_observed_state_goal_is_undershot_by_the_lqr(hr_data):
    from ohio_opt.problems.reacher.diagnostics import APPROACH_DISTANCE, window_study

    ds = relabel_reacher(hr_data, reacher_inverse("gauss_newton"))
    w = window_study(hr_data, ds, min_tip=APPROACH_DISTANCE)
    assert 0 < w["windows"] < len(ds)
    # OHIO's goal reproduces the observed x_5 through the closed loop; the observed x_5
    # as goal is covered only in part (the LQR trades the terminal error against effort).
    assert w["goal_miss"] < 1e-3 and abs(w["goal_progress"] - 1) < 1e-2
    assert 0.2 < w["os_progress"] < 0.9 and w["os_miss"] > 0.05
    assert w["goal_offset"] > 3 * w["os_goal_offset"]
    assert w["tip_goal"] < w["tip_os"]
    assert window_study(hr_data, ds, min_tip=10.0) == {"windows": 0.0}


def test_observed_state_study_reports_every_variant(hr_data):
    from ohio_opt.problems.reacher.diagnostics import observed_state_study

    study = observed_state_study(hr_data, [7], bc_steps=20, alternatives=True)
    assert set(study["variants"]) == {f"{g} / {p}" for g in ("OHIO numerical", "Observed State")
                                      for p in ("relative", "absolute, raw observation")} | {
        "Observed State x_1 / relative", "Observed State (q_5, v = 0) / relative"}
    for v in study["variants"].values():
        assert len(v["returns"]) == 1 and len(v["trace"]) == 1000
        assert v["returns"][0] == sum(v["trace_rewards"])
        assert v["trace"][0] > 0 and 0 <= v["steps_to_first_reward"] <= 1000
    os_ = study["variants"]["Observed State / relative"]
    assert os_["goal_offset"] == pytest.approx(study["windows"]["os_goal_offset"])
    # One step covers less than the window (medians: both 0 where the arm rests at the
    # target); at rest keeps the angles' offset.
    assert study["variants"]["Observed State x_1 / relative"]["goal_offset"] <= \
        os_["goal_offset"]
    assert study["variants"]["Observed State (q_5, v = 0) / relative"]["goal_offset"] == \
        pytest.approx(os_["goal_offset"])
