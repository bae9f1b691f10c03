"""Goal priors in every inverse method, and the Laplace uncertainty of recovered goals."""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np
import pytest

import ohio_opt as oo
from ohio_opt.errors import IdentifiabilityWarning, InputError
from ohio_opt.problems.linear import SETTINGS, collect, controller


def lqr_data(n_episodes=6, steps=20):
    """The demo's one-step LQR: one input, two goal components (a rank-one map)."""
    setting = SETTINGS[0]
    data = collect(setting, episodes=n_episodes, steps=steps, seed=3)
    pols, dyn = controller(setting)
    return data, pols[0], dyn


def goal_map(inv, S):
    """``M`` of the affine goal-to-next-state map, by differences (exact: it is affine)."""
    n = inv.n_goal
    base = inv.forward(S[:1], np.zeros((1, n)))
    cols = [inv.forward(S[:1], np.eye(n)[i : i + 1]) - base for i in range(n)]
    return np.column_stack([c[0] for c in cols])


def null_basis(M):
    _, sv, vt = np.linalg.svd(M)
    rank = int(np.sum(sv > 1e-10 * sv[0]))
    return vt[rank:].T


def solve_quiet(inv, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentifiabilityWarning)
        return inv.solve(*args, **kwargs)


@pytest.mark.parametrize("method", ["analytic", "gauss_newton"])
def test_tiny_prior_weight_gives_todays_goals(method):
    data, pol, dyn = lqr_data()
    inv = oo.derive_inverse(pol, dyn, method=method, fallback=None) if method != "analytic" \
        else oo.derive_inverse(pol, dyn)
    S, T = data.observations, data.next_observations
    plain = solve_quiet(inv, S, T)
    # The limit W -> 0 is the goal nearest g0 among the best fits: today's least-norm goal
    # for g0 = 0 (on this rank-one map), and for any g0 where the map has full rank.
    tiny = inv.solve(S, T, prior=np.zeros(2), prior_weight=1e-9)
    np.testing.assert_allclose(tiny.goals, plain.goals, atol=1e-6)
    np.testing.assert_allclose(tiny.residual, plain.residual, atol=1e-6)
    assert tiny.converged.all()


@pytest.mark.parametrize("method", ["analytic", "gauss_newton", "regularised_analytic"])
def test_tiny_prior_weight_gives_todays_goals_on_a_full_rank_map(method, rng):
    inv = oo.derive_inverse(two_step_affine(), horizon=2, method=method)
    S = rng.uniform(-1, 1, (50, 2, 2))
    A = inv.forward(S, rng.uniform(-1, 1, (50, 2))).reshape(50, 2, 2)
    A = A + rng.normal(0, 0.05, A.shape)
    plain = inv.solve(S, actions=A)
    tiny = inv.solve(S, actions=A, prior=rng.uniform(-3, 3, (50, 2)), prior_weight=1e-9)
    np.testing.assert_allclose(tiny.goals, plain.goals, atol=1e-6)
    np.testing.assert_allclose(tiny.residual, plain.residual, atol=1e-6)


@pytest.mark.parametrize("method", ["analytic", "gauss_newton"])
def test_rank_deficient_map_free_directions_take_the_prior(method, rng):
    data, pol, dyn = lqr_data()
    inv = oo.derive_inverse(pol, dyn, method=method)
    S, T = data.observations, data.next_observations
    M = goal_map(inv, S)
    N = null_basis(M)
    assert N.shape == (2, 1)  # one input, two goal components
    g0 = rng.uniform(-2, 2, (len(S), 2))
    res = inv.solve(S, T, prior=g0, prior_weight=0.3)
    # The null-space component is exactly the prior's ...
    np.testing.assert_allclose(res.goals @ N, g0 @ N, atol=1e-9)
    # ... and without a prior it is not (the least-norm goal has none).
    plain = solve_quiet(inv, S, T)
    assert np.abs(plain.goals @ N - g0 @ N).max() > 0.1
    # The data residual is still reported on its own, and the fit is only traded, not lost.
    assert res.residual.shape == (len(S),)
    assert np.all(res.residual < 1.0)
    assert res.converged.all()  # a solution of the regularised problem
    np.testing.assert_array_equal(res.rank, 1)


def test_gauss_newton_and_analytic_agree_under_a_full_prior(rng):
    data, pol, dyn = lqr_data()
    S, T = data.observations, data.next_observations
    g0 = rng.uniform(-1, 1, (len(S), 2))
    W = np.array([[0.5, 0.1], [0.0, 0.2]])
    a = oo.derive_inverse(pol, dyn).solve(S, T, prior=g0, prior_weight=W)
    g = oo.derive_inverse(pol, dyn, method="gauss_newton").solve(S, T, prior=g0,
                                                                 prior_weight=W)
    np.testing.assert_allclose(g.goals, a.goals, atol=1e-8)
    np.testing.assert_allclose(g.residual, a.residual, atol=1e-8)
    assert a.converged.all() and g.converged.all()


def test_ridge_and_prior_combine_as_stacked_least_squares(rng):
    data, pol, dyn = lqr_data()
    S, T = data.observations[:10], data.next_observations[:10]
    inv = oo.derive_inverse(pol, dyn, ridge=0.2)
    g0 = rng.uniform(-1, 1, (10, 2))
    res = inv.solve(S, T, prior=g0, prior_weight=np.array([0.4, 0.9]))
    M = goal_map(inv, S)
    for i in range(10):
        c = inv.forward(S[i : i + 1], np.zeros((1, 2)))[0]
        A = np.vstack([M, np.sqrt(0.2) * np.eye(2), np.diag([0.4, 0.9])])
        b = np.concatenate([T[i] - c, np.zeros(2), np.diag([0.4, 0.9]) @ g0[i]])
        np.testing.assert_allclose(res.goals[i], np.linalg.lstsq(A, b, rcond=None)[0],
                                   atol=1e-10)


def nonlinear_arm():
    s, u, a = ca.SX.sym("s", 2), ca.SX.sym("u", 2), ca.SX.sym("a", 1)
    act = ca.tanh(ca.mtimes(ca.DM([[-2.0, -1.0]]), s - u))
    nxt = ca.vertcat(s[0] + 0.1 * s[1], s[1] + 0.1 * (a - 0.5 * ca.sin(s[0])))
    return oo.ExplicitPolicy(state=s, goal=u, action=act), oo.Dynamics(
        state=s, action=a, next_state=nxt)


@pytest.mark.parametrize("method", ["adam", "cem", "gauss_newton"])
def test_iterative_methods_pull_free_directions_to_the_prior(method, rng):
    pol, dyn = nonlinear_arm()
    inv = oo.derive_inverse(pol, dyn, horizon=2, method=method)
    S = rng.uniform(-0.5, 0.5, (30, 2))
    U = S + rng.uniform(-0.4, 0.4, (30, 2))
    T = inv.forward(S, U)
    g0 = U + rng.normal(0, 0.3, (30, 2))
    plain = solve_quiet(inv, S, T)
    res = inv.solve(S, T, prior=g0, prior_weight=0.05)
    # The controller sees only -2 u0 - u1: the direction (1, -2) is free.
    free = np.array([1.0, -2.0]) / np.sqrt(5.0)
    gap_plain = np.abs((plain.goals - g0) @ free)
    gap_prior = np.abs((res.goals - g0) @ free)
    assert np.median(gap_prior) < 0.2 * np.median(gap_plain)
    assert np.median(res.residual) < 1e-2


def test_gauss_newton_free_direction_is_the_prior_exactly(rng):
    pol, dyn = nonlinear_arm()
    inv = oo.derive_inverse(pol, dyn, horizon=2, method="gauss_newton")
    S = rng.uniform(-0.5, 0.5, (30, 2))
    U = S + rng.uniform(-0.4, 0.4, (30, 2))
    T = inv.forward(S, U)
    g0 = U + rng.normal(0, 0.3, (30, 2))
    res = inv.solve(S, T, prior=g0, prior_weight=0.05)
    free = np.array([1.0, -2.0]) / np.sqrt(5.0)
    np.testing.assert_allclose(res.goals @ free, g0 @ free, atol=1e-7)
    assert res.converged.all()


def test_regularised_analytic_objective_has_the_prior():
    data, pol, dyn = lqr_data()
    S, T = data.observations, data.next_observations
    inv = oo.derive_inverse(pol, dyn, method="regularised_analytic", max_iterations=5000,
                            loss_change_tol=1e-12)
    exact = oo.derive_inverse(pol, dyn).solve(S, T, prior=np.ones(2), prior_weight=0.5)
    res = inv.solve(S, T, prior=np.ones(2), prior_weight=0.5)
    np.testing.assert_allclose(res.goals, exact.goals, atol=2e-2)


def qp_controller():
    s, u, a = ca.SX.sym("s", 2), ca.SX.sym("u", 2), ca.SX.sym("a", 1)
    nxt = ca.mtimes(ca.DM([[1, 0.5], [0, 1]]), s) + ca.mtimes(ca.DM([[0.125], [0.5]]), a)
    return oo.ImplicitPolicy(state=s, goal=u, action=a,
                             objective=ca.sumsqr(nxt - u) + 0.1 * ca.sumsqr(a),
                             constraints=[a <= 5.0, a >= -5.0])


@pytest.mark.solvers
def test_kkt_prior_fills_the_free_direction(rng):
    inv = oo.derive_inverse(qp_controller())
    assert inv.method == "kkt"
    S = rng.uniform(-1, 1, (20, 2))
    U = S + rng.uniform(-0.3, 0.3, (20, 2))
    A = inv.forward(S, U)
    plain = solve_quiet(inv, S, actions=A)
    tiny = inv.solve(S, actions=A, prior=np.zeros(2), prior_weight=1e-9)
    np.testing.assert_allclose(tiny.goals, plain.goals, atol=1e-5)
    g0 = U + rng.normal(0, 0.5, (20, 2))
    res = inv.solve(S, actions=A, prior=g0, prior_weight=0.1)
    # Unconstrained here, the action is affine in the goal: its null space is free.
    J = np.column_stack([(inv.forward(S[:1], np.eye(2)[i : i + 1])
                          - inv.forward(S[:1], np.zeros((1, 2))))[0] for i in range(2)])
    N = null_basis(J)
    np.testing.assert_allclose(res.goals @ N, g0 @ N, atol=1e-6)
    assert res.converged.all()


def min_of_two_lp():
    """min -a s.t. a <= u0, a <= u1, a >= 0: the action is min(u0, u1)."""
    s, u, a = ca.SX.sym("s", 1), ca.SX.sym("u", 2), ca.SX.sym("a", 1)
    return oo.ImplicitPolicy(state=s, goal=u, action=a, objective=-a[0],
                             constraints=[a <= u[0], a <= u[1], a >= 0, a <= 10 + s])


@pytest.mark.solvers
def test_dual_lp_prior_picks_the_optimal_goal_nearest_the_prior():
    inv = oo.derive_inverse(min_of_two_lp())
    assert inv.method == "dual_lp"
    S = np.zeros((3, 1))
    A = np.ones((3, 1))
    plain = solve_quiet(inv, S, actions=A)
    np.testing.assert_allclose(plain.goals, 1.0, atol=1e-9)  # both rows tight
    g0 = np.array([[1.0, 3.0], [5.0, 2.0], [0.5, 0.2]])
    res = inv.solve(S, actions=A, prior=g0, prior_weight=1.0)
    # The nearest goals (L1) with min(u0, u1) = 1.
    expected = np.array([[1.0, 3.0], [5.0, 1.0], [1.0, 1.0]])
    np.testing.assert_allclose(res.goals, expected, atol=1e-7)
    assert res.converged.all()
    np.testing.assert_allclose(inv.forward(S, res.goals), A, atol=1e-7)
    # W -> 0 keeps a goal that makes the action optimal.
    tiny = inv.solve(S, actions=A, prior=g0, prior_weight=1e-9)
    assert tiny.converged.all()
    np.testing.assert_allclose(inv.forward(S, tiny.goals), A, atol=1e-7)


@pytest.mark.parametrize("bad, match", [
    (dict(prior=np.zeros(3)), "prior must have shape"),
    (dict(prior=np.zeros((4, 2))), "prior must have shape"),
    (dict(prior=np.array([np.nan, 0.0])), "non-finite"),
    (dict(prior=np.zeros(2), prior_weight=-1.0), ">= 0"),
    (dict(prior=np.zeros(2), prior_weight=np.zeros(3)), "prior_weight must be"),
    (dict(prior=np.zeros(2), prior_weight=np.zeros((2, 3))), "prior_weight must be"),
    (dict(prior=np.zeros(2), prior_weight=np.inf), "finite"),
    (dict(prior_weight=1.0), "without prior"),
    (dict(noise_variance=-1.0), "noise_variance"),
    (dict(return_covariance="yes"), "return_covariance"),
])
def test_bad_priors_are_refused(bad, match):
    data, pol, dyn = lqr_data()
    inv = oo.derive_inverse(pol, dyn)
    with pytest.raises(InputError, match=match):
        inv.solve(data.observations[:5], data.next_observations[:5], **bad)


# ------------------------------------------------------------------ uncertainty


def two_step_affine(sigma_check=False):
    """Observed-action case, horizon 2: four targets, two goal components, full rank."""
    s, u = ca.SX.sym("s", 2), ca.SX.sym("u", 2)
    act = ca.mtimes(ca.DM([[-1.0, 0.3], [0.2, -0.8]]), s) + ca.mtimes(
        ca.DM([[1.0, 0.5], [-0.3, 1.2]]), u)
    return oo.ExplicitPolicy(state=s, goal=u, action=act)


def test_goal_std_matches_a_monte_carlo_on_a_linear_map(rng):
    inv = oo.derive_inverse(two_step_affine(), horizon=2)
    n, sigma = 4000, 0.05
    S = np.repeat(rng.uniform(-1, 1, (1, 2, 2)), n, axis=0)
    U = np.repeat(np.array([[0.4, -0.7]]), n, axis=0)
    A = inv.forward(S, U).reshape(n, 2, 2)
    noisy = A + rng.normal(0, sigma, A.shape)
    res = inv.solve(S, actions=noisy, return_covariance=True)
    # sigma^2 estimated from the residuals with n_target - n_goal = 2 dof each.
    np.testing.assert_allclose(res.noise_variance, sigma**2, rtol=0.05)
    np.testing.assert_allclose(res.residual_dof, 2.0, atol=1e-9)
    empirical = np.cov((res.goals - U).T)
    d = np.diag(empirical)
    # Four standard errors of each Monte Carlo covariance entry.
    se = np.sqrt((np.outer(d, d) + empirical**2) / n)
    assert np.all(np.abs(res.goal_covariance[0] - empirical) <= 4 * se)
    np.testing.assert_allclose(res.goal_std[0], np.sqrt(np.diag(empirical)), rtol=0.05)
    # A given noise variance is used as is.
    given = inv.solve(S[:3], actions=noisy[:3], noise_variance=4 * sigma**2)
    np.testing.assert_allclose(given.goal_std, 2 * res.goal_std[:3], rtol=0.06)


def test_goal_covariance_under_a_prior_is_the_posterior(rng):
    """With g ~ N(g0, sigma^2 (W^T W)^-1) and noise sigma^2, the goal error has covariance
    sigma^2 (J^T J + W^T W)^-1 (the Laplace posterior, exact for a linear map)."""
    inv = oo.derive_inverse(two_step_affine(), horizon=2)
    n, sigma = 6000, 0.1
    W = np.diag([2.0, 0.5])
    S = np.repeat(rng.uniform(-1, 1, (1, 2, 2)), n, axis=0)
    g0 = np.array([0.3, 0.1])
    U = g0 + rng.normal(0, sigma, (n, 2)) @ np.linalg.inv(W).T
    A = inv.forward(S, U).reshape(n, 2, 2) + rng.normal(0, sigma, (n, 2, 2))
    res = inv.solve(S, actions=A, prior=g0, prior_weight=W, noise_variance=sigma**2,
                    return_covariance=True)
    empirical = np.cov((res.goals - U).T)
    d = np.diag(empirical)
    # Four standard errors of each Monte Carlo covariance entry.
    se = np.sqrt((np.outer(d, d) + empirical**2) / n)
    assert np.all(np.abs(res.goal_covariance[0] - empirical) <= 4 * se)


def test_unidentified_components_have_infinite_std():
    data, pol, dyn = lqr_data()
    inv = oo.derive_inverse(pol, dyn)
    res = solve_quiet(inv, data.observations, data.next_observations, noise_variance=0.01)
    # One input, two components, both mixed into the free direction.
    assert np.isinf(res.goal_std).all()
    with_prior = inv.solve(data.observations, data.next_observations, prior=np.zeros(2),
                           prior_weight=0.1, noise_variance=0.01)
    assert np.isfinite(with_prior.goal_std).all()
    assert np.all(with_prior.goal_std <= np.sqrt(0.01) / 0.1 + 1e-12)


def test_no_residual_dof_leaves_the_noise_variance_undetermined():
    s, u = ca.SX.sym("s", 2), ca.SX.sym("u", 2)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=u - s)
    inv = oo.derive_inverse(pol)
    S = np.zeros((4, 2))
    res = inv.solve(S, actions=np.ones((4, 2)))
    assert np.isnan(res.noise_variance).all() and np.isnan(res.goal_std).all()
    known = inv.solve(S, actions=np.ones((4, 2)), noise_variance=0.25)
    np.testing.assert_allclose(known.goal_std, 0.5)


def test_numerical_methods_report_the_laplace_std(rng):
    pol, dyn = nonlinear_arm()
    inv = oo.derive_inverse(pol, dyn, horizon=2, method="gauss_newton")
    S = rng.uniform(-0.5, 0.5, (20, 2))
    U = S + rng.uniform(-0.4, 0.4, (20, 2))
    T = inv.forward(S, U)
    res = inv.solve(S, T, prior=U, prior_weight=0.5, noise_variance=1e-4,
                    return_covariance=True)
    assert res.goal_std.shape == (20, 2) and np.isfinite(res.goal_std).all()
    np.testing.assert_allclose(res.goal_std, np.sqrt(np.einsum("nii->ni",
                                                               res.goal_covariance)))


@pytest.mark.solvers
def test_auxiliary_lp_prior_picks_the_optimal_goal_nearest_the_prior():
    """min -a + 0.1 z s.t. a <= z, z <= u0, z <= u1: the auxiliary z completes a = min(u)."""
    s, u = ca.SX.sym("s", 1), ca.SX.sym("u", 2)
    x = ca.SX.sym("x", 2)  # the action and one auxiliary
    pol = oo.ImplicitPolicy(state=s, goal=u, action=x[:1], auxiliaries=[x[1:]],
                            objective=-x[0] + 0.1 * x[1],
                            constraints=[x[0] <= x[1], x[1] <= u[0], x[1] <= u[1], x >= 0,
                                         x[1] <= 10 + s])
    inv = oo.derive_inverse(pol)
    assert inv.method == "dual_lp"
    S, A = np.zeros((2, 1)), np.ones((2, 1))
    g0 = np.array([[1.0, 3.0], [5.0, 2.0]])
    res = inv.solve(S, actions=A, prior=g0)
    np.testing.assert_allclose(res.goals, [[1.0, 3.0], [5.0, 1.0]], atol=1e-7)
    assert res.converged.all()
    np.testing.assert_allclose(inv.forward(S, res.goals), A, atol=1e-7)


# ------------------------------------------------------------------ relabel


def noisy_lqr_trajectories(noise=0.05, episodes=8, steps=15):
    data, pol, dyn = lqr_data(n_episodes=episodes, steps=steps)
    rng = np.random.default_rng(11)
    fields = data.as_dict()
    fields["next_observations"] = fields["next_observations"] + rng.normal(
        0, noise, fields["next_observations"].shape)
    core = {k: fields.pop(k) for k in ("observations", "actions", "rewards", "terminals",
                                       "timeouts", "next_observations")}
    return oo.Trajectories(**core, **fields, metadata=data.metadata), pol, dyn


def test_relabel_prior_toward_the_end_state_and_pooled_std(tmp_path):
    data, pol, dyn = noisy_lqr_trajectories()
    inv = oo.derive_inverse(pol, dyn)
    high = oo.relabel(data, inv, prior=lambda w: w["targets"], prior_weight=0.2,
                      progress=False)
    direct = inv.solve(data.observations, data.next_observations,
                       prior=data.next_observations, prior_weight=0.2)
    np.testing.assert_allclose(high["goals"], direct.goals, atol=1e-12)
    # The noise variance is pooled over the whole dataset, the same in any chunking.
    np.testing.assert_allclose(high["goal_std"], direct.goal_std, rtol=1e-9)
    chunked = oo.relabel(data, inv, prior=lambda w: w["targets"], prior_weight=0.2,
                         progress=False, chunk_size=7)
    np.testing.assert_allclose(chunked["goal_std"], high["goal_std"], rtol=1e-9)
    meta = high.metadata
    assert meta["prior"] == {"kind": "callable", "weight": 0.2}
    assert meta["uncertainty"]["noise_variance_source"] == "estimated"
    np.testing.assert_allclose(meta["uncertainty"]["noise_variance"],
                               direct.noise_variance[0], rtol=1e-9)
    assert "goal_covariance" not in high
    # The dataset keeps its uncertainty through a file.
    loaded = oo.HighLevelDataset.load(high.save(tmp_path / "high"))
    np.testing.assert_array_equal(loaded["goal_std"], high["goal_std"])


def test_relabel_exports_covariance_and_given_noise():
    data, pol, dyn = noisy_lqr_trajectories()
    inv = oo.derive_inverse(pol, dyn)
    high = oo.relabel(data, inv, prior=np.zeros(2), prior_weight=0.5, noise_variance=0.01,
                      goal_covariance=True, progress=False)
    direct = inv.solve(data.observations, data.next_observations, prior=np.zeros(2),
                       prior_weight=0.5, noise_variance=0.01, return_covariance=True)
    np.testing.assert_allclose(high["goal_covariance"], direct.goal_covariance, rtol=1e-9)
    assert high.metadata["uncertainty"] == {"method": "laplace", "noise_variance": 0.01,
                                            "noise_variance_source": "given",
                                            "covariance": True}
    assert high.metadata["prior"]["kind"] == "constant"


def test_relabel_prior_per_row_is_taken_at_window_starts():
    data, pol, dyn = noisy_lqr_trajectories()
    inv = oo.derive_inverse(pol, dyn)
    per_row = data["true_goals"]
    high = oo.relabel(data, inv, prior=per_row, progress=False)
    direct = inv.solve(data.observations, data.next_observations, prior=per_row)
    np.testing.assert_allclose(high["goals"], direct.goals, atol=1e-12)
    assert high.metadata["prior"]["kind"] == "per_row"
    # Toward the true goals the free direction is exact: the goal error shrinks.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentifiabilityWarning)
        plain = oo.relabel(data, inv, progress=False)
    err = np.linalg.norm(high["goals"] - per_row, axis=1).mean()
    err_plain = np.linalg.norm(plain["goals"] - per_row, axis=1).mean()
    assert err < 0.5 * err_plain


@pytest.mark.parametrize("kwargs, match", [
    (dict(prior=np.zeros(3)), "prior must be a"),
    (dict(prior=lambda w: np.zeros((2, 2))), "one prior goal per window"),
    (dict(prior_weight=1.0), "without prior"),
    (dict(temporal_prior=-1.0), "temporal_prior"),
    (dict(goal_covariance=1), "goal_covariance"),
])
def test_relabel_refuses_bad_priors(kwargs, match):
    data, pol, dyn = noisy_lqr_trajectories()
    inv = oo.derive_inverse(pol, dyn)
    with pytest.raises(InputError, match=match):
        oo.relabel(data, inv, progress=False, **kwargs)


def test_confidence_weights():
    data, pol, dyn = noisy_lqr_trajectories()
    inv = oo.derive_inverse(pol, dyn)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentifiabilityWarning)
        plain = oo.relabel(data, inv, progress=False)
    # Rank one, no prior: every goal has an undetermined component, so weight 0 ...
    assert np.isinf(plain["goal_std"]).any(axis=1).all()
    np.testing.assert_array_equal(plain.confidence_weights(), 0.0)
    high = oo.relabel(data, inv, prior=lambda w: w["targets"], prior_weight=0.2,
                      progress=False)
    w = high.confidence_weights()
    np.testing.assert_allclose(w.mean(), 1.0)
    assert np.all(w > 0)
    # ... and more uncertain goals weigh less.
    var = np.mean((high["goal_std"] / ((high.goal_high - high.goal_low) / 2)) ** 2, axis=1)
    order = np.argsort(var)
    assert np.all(np.diff(w[order]) <= 1e-12)
    with pytest.raises(oo.errors.DatasetError, match="floor"):
        high.confidence_weights(floor=0.0)


def test_offline_rl_samples_in_proportion_to_the_weights():
    """BC and IQL take per-sample weights: zero-weight samples are never drawn."""
    import torch

    from ohio_opt.rl import BC, IQL, BCConfig, IQLConfig, NetworkConfig
    from ohio_opt.rl.utils import TransitionBuffer

    small = NetworkConfig(hidden_dims=(32, 32))

    n = 400
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, 2))
    # Two conflicting labels for the same inputs: the weights decide which one is learnt.
    actions = np.where(np.arange(n)[:, None] % 2 == 0, 0.6, -0.6) * np.ones((1, 1))
    data = {"observations": obs, "actions": actions, "rewards": np.zeros(n),
            "next_observations": obs, "terminals": np.zeros(n, bool),
            "timeouts": np.zeros(n, bool)}
    weights = (np.arange(n) % 2 == 0).astype(float)
    buf = TransitionBuffer(data, (2,), (1,))
    buf.set_sample_weights(weights)
    drawn = buf.sample(2000, torch.Generator().manual_seed(0))["actions"]
    assert torch.all(drawn > 0)
    bc = BC(BCConfig(seed=0, batch_size=64, log_interval=300, network=small), (2,), (1,))
    bc.fit(data, 300, progress=False, sample_weights=weights)
    assert np.all(bc.act(obs[:20]) > 0.3)
    iql = IQL(IQLConfig(seed=0, batch_size=64, log_interval=150, network=small), (2,), (1,))
    iql.fit(data, 150, progress=False, sample_weights=1.0 - weights)
    assert np.all(iql.act(obs[:20]) < -0.1)
    with pytest.raises(oo.errors.DatasetError, match="sample_weights"):
        bc.fit(data, 1, progress=False, sample_weights=np.zeros(n))
    with pytest.raises(oo.errors.DatasetError, match="one weight per transition"):
        bc.fit(data, 1, progress=False, sample_weights=np.ones(3))


def test_relabel_checkpoint_is_keyed_to_the_prior(tmp_path):
    data, pol, dyn = noisy_lqr_trajectories()
    inv = oo.derive_inverse(pol, dyn)
    ck = tmp_path / "ck"
    first = oo.relabel(data, inv, prior=np.zeros(2), prior_weight=0.5, checkpoint=ck,
                       chunk_size=16, progress=False)
    again = oo.relabel(data, inv, prior=np.zeros(2), prior_weight=0.5, checkpoint=ck,
                       chunk_size=16, progress=False)
    np.testing.assert_array_equal(again["goals"], first["goals"])
    np.testing.assert_array_equal(again["goal_std"], first["goal_std"])
    with pytest.raises(oo.errors.DatasetError, match="different run"):
        oo.relabel(data, inv, prior=np.zeros(2), prior_weight=0.7, checkpoint=ck,
                   chunk_size=16, progress=False)
    with pytest.raises(oo.errors.DatasetError, match="different run"):
        oo.relabel(data, inv, prior=np.ones(2), prior_weight=0.5, checkpoint=ck,
                   chunk_size=16, progress=False)


def test_a_prior_silences_the_identifiability_warning():
    data, pol, dyn = lqr_data()
    inv = oo.derive_inverse(pol, dyn)
    S, T = data.observations, data.next_observations
    with pytest.warns(IdentifiabilityWarning, match="put a prior on the goal"):
        inv.solve(S, T)
    with warnings.catch_warnings():
        warnings.simplefilter("error", IdentifiabilityWarning)
        res = inv.solve(S, T, prior=np.zeros(2))
    np.testing.assert_array_equal(res.rank, 1)  # the rank still describes the data alone


def test_a_given_target_covariance_is_the_noise_model(rng):
    inv = oo.derive_inverse(two_step_affine(), horizon=2, covariance=np.diag([1e-2, 4e-2,
                                                                              1e-2, 4e-2]))
    S = rng.uniform(-1, 1, (6, 2, 2))
    A = inv.forward(S, rng.uniform(-1, 1, (6, 2))).reshape(6, 2, 2)
    res = inv.solve(S, actions=A + rng.normal(0, 0.1, A.shape), return_covariance=True)
    np.testing.assert_array_equal(res.noise_variance, 1.0)
    G = np.array([[1.0, 0.5], [-0.3, 1.2]])
    M = np.vstack([G, G])
    expected = np.linalg.inv(M.T @ np.diag([1e2, 25.0, 1e2, 25.0]) @ M)
    np.testing.assert_allclose(res.goal_covariance, np.broadcast_to(expected, (6, 2, 2)),
                               rtol=1e-9)
