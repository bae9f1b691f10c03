"""The trajectory-level inverse: windows of one episode solved jointly (temporal prior)."""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import least_squares

import ohio_opt as oo
from ohio_opt.errors import IdentifiabilityWarning, InputError, MethodNotApplicableError
from ohio_opt.inverse.trajectory import block_tridiagonal_solve


def affine_policy():
    s, u = ca.SX.sym("s", 2), ca.SX.sym("u", 2)
    act = ca.mtimes(ca.DM([[-1.0, 0.3], [0.2, -0.8]]), s) + ca.mtimes(
        ca.DM([[1.0, 0.5], [-0.3, 1.2]]), u)
    return oo.ExplicitPolicy(state=s, goal=u, action=act)


def nonlinear_arm():
    s, u, a = ca.SX.sym("s", 2), ca.SX.sym("u", 2), ca.SX.sym("a", 2)
    act = ca.tanh(ca.mtimes(ca.DM([[-2.0, -1.0], [0.5, -1.5]]), s - u))
    nxt = ca.vertcat(s[0] + 0.1 * s[1] + 0.05 * a[1], s[1] + 0.1 * (a[0] - 0.5 * ca.sin(s[0])))
    return oo.ExplicitPolicy(state=s, goal=u, action=act), oo.Dynamics(
        state=s, action=a, next_state=nxt)


def episodes_of(lengths):
    return np.repeat(np.arange(len(lengths)), lengths)


def dense_joint(M_rows, b_rows, labels, lam, g0=None, W=None):
    """The joint least squares as one dense stacked system (reference)."""
    n, nu = len(M_rows), M_rows[0].shape[1]
    blocks, rhs = [], []
    for k in range(n):
        row = np.zeros((M_rows[k].shape[0], n * nu))
        row[:, k * nu:(k + 1) * nu] = M_rows[k]
        blocks.append(row)
        rhs.append(b_rows[k])
        if g0 is not None:
            row = np.zeros((nu, n * nu))
            row[:, k * nu:(k + 1) * nu] = W
            blocks.append(row)
            rhs.append(W @ g0[k])
        if k and labels[k] == labels[k - 1]:
            row = np.zeros((nu, n * nu))
            row[:, k * nu:(k + 1) * nu] = np.sqrt(lam) * np.eye(nu)
            row[:, (k - 1) * nu:k * nu] = -np.sqrt(lam) * np.eye(nu)
            blocks.append(row)
            rhs.append(np.zeros(nu))
    sol = np.linalg.lstsq(np.vstack(blocks), np.concatenate(rhs), rcond=None)[0]
    return sol.reshape(n, nu)


def test_block_tridiagonal_solve_matches_a_dense_solve(rng):
    n, nu, lam = 9, 3, 0.7
    link = np.array([False, True, True, False, True, False, True, True, True])
    R = rng.standard_normal((n, nu, nu))
    D = R @ np.swapaxes(R, 1, 2) + 3 * np.eye(nu)
    rhs = rng.standard_normal((n, nu))
    A = np.zeros((n * nu, n * nu))
    for k in range(n):
        A[k * nu:(k + 1) * nu, k * nu:(k + 1) * nu] = D[k]
        if link[k]:
            A[k * nu:(k + 1) * nu, (k - 1) * nu:k * nu] = -lam * np.eye(nu)
            A[(k - 1) * nu:k * nu, k * nu:(k + 1) * nu] = -lam * np.eye(nu)
    x = block_tridiagonal_solve(D, link, lam, rhs)
    np.testing.assert_allclose(x, np.linalg.solve(A, rhs.reshape(-1)).reshape(n, nu),
                               atol=1e-10)


@pytest.mark.parametrize("with_prior", [False, True])
def test_affine_joint_goals_equal_the_stacked_least_squares(with_prior, rng):
    inv = oo.derive_inverse(affine_policy(), horizon=2)
    labels = episodes_of([4, 1, 5])
    n = labels.size
    S = rng.uniform(-1, 1, (n, 2, 2))
    A = inv.forward(S, rng.uniform(-1, 1, (n, 2))).reshape(n, 2, 2)
    A = A + rng.normal(0, 0.1, A.shape)
    lam = 0.8
    g0 = rng.uniform(-1, 1, (n, 2)) if with_prior else None
    W = np.diag([0.3, 0.6]) if with_prior else None
    res = inv.solve_trajectory(S, actions=A, episodes=labels, temporal_prior=lam, prior=g0,
                               prior_weight=W)
    M_rows, b_rows = [], []
    for k in range(n):
        c = inv.forward(S[k:k + 1], np.zeros((1, 2)))[0]
        M = np.column_stack([inv.forward(S[k:k + 1], np.eye(2)[i:i + 1])[0] - c
                             for i in range(2)])
        M_rows.append(M)
        b_rows.append(A[k].reshape(-1) - c)
    ref = dense_joint(M_rows, b_rows, labels, lam, g0, W)
    np.testing.assert_allclose(res.goals, ref, atol=1e-9)
    # The residual is each window's data mismatch under its joint goal.
    np.testing.assert_allclose(
        res.residual, np.linalg.norm(inv.forward(S, res.goals) - A.reshape(n, -1), axis=1),
        atol=1e-12)
    assert res.converged.all()
    assert np.isfinite(res.goal_std).all()


def test_zero_temporal_prior_gives_the_per_window_goals(rng):
    inv = oo.derive_inverse(affine_policy(), horizon=2)
    S = rng.uniform(-1, 1, (12, 2, 2))
    A = inv.forward(S, rng.uniform(-1, 1, (12, 2))).reshape(12, 2, 2)
    A = A + rng.normal(0, 0.1, A.shape)
    g0 = rng.uniform(-1, 1, (12, 2))
    joint = inv.solve_trajectory(S, actions=A, episodes=np.zeros(12), temporal_prior=0.0,
                                 prior=g0, prior_weight=0.5)
    single = inv.solve(S, actions=A, prior=g0, prior_weight=0.5)
    np.testing.assert_allclose(joint.goals, single.goals, atol=1e-9)


def test_nonlinear_joint_goals_solve_the_joint_problem(rng):
    pol, dyn = nonlinear_arm()
    inv = oo.derive_inverse(pol, dyn, horizon=2, method="gauss_newton")
    labels = episodes_of([5, 3])
    n = labels.size
    S = rng.uniform(-0.5, 0.5, (n, 2))
    U = S + rng.uniform(-0.4, 0.4, (n, 2))
    T = inv.forward(S, U) + rng.normal(0, 0.02, (n, 2))
    lam = 0.05
    res = inv.solve_trajectory(S, T, episodes=labels, temporal_prior=lam)

    def stacked(x):
        g = x.reshape(n, 2)
        r = [(inv.forward(S, g) - T).reshape(-1)]
        linked = labels[1:] == labels[:-1]
        r.append((np.sqrt(lam) * (g[1:] - g[:-1]))[linked].reshape(-1))
        return np.concatenate(r)

    ref = least_squares(stacked, U.reshape(-1), xtol=1e-14, ftol=1e-14, gtol=1e-14).x
    np.testing.assert_allclose(res.goals, ref.reshape(n, 2), atol=1e-6)
    assert res.converged.all()


def test_temporal_prior_reduces_the_goal_error_of_noisy_windows(rng):
    inv = oo.derive_inverse(affine_policy(), horizon=2)
    labels = episodes_of([20] * 10)
    n = labels.size
    true = np.repeat(rng.uniform(-1, 1, (10, 2)), 20, axis=0)  # one goal per episode
    S = rng.uniform(-1, 1, (n, 2, 2))
    A = inv.forward(S, true).reshape(n, 2, 2) + rng.normal(0, 0.3, (n, 2, 2))
    single = inv.solve(S, actions=A)
    joint = inv.solve_trajectory(S, actions=A, episodes=labels, temporal_prior=5.0)
    err_single = np.linalg.norm(single.goals - true, axis=1).mean()
    err_joint = np.linalg.norm(joint.goals - true, axis=1).mean()
    assert err_joint < 0.5 * err_single


def test_bad_trajectory_inputs_are_refused(rng):
    inv = oo.derive_inverse(affine_policy(), horizon=2)
    S = rng.uniform(-1, 1, (4, 2, 2))
    A = inv.forward(S, np.zeros((4, 2))).reshape(4, 2, 2)
    with pytest.raises(InputError, match="episodes must hold one label per row"):
        inv.solve_trajectory(S, actions=A, episodes=np.zeros(3), temporal_prior=1.0)
    with pytest.raises(InputError, match="temporal_prior"):
        inv.solve_trajectory(S, actions=A, episodes=np.zeros(4), temporal_prior=-1.0)


@pytest.mark.solvers
def test_dual_lp_refuses_the_temporal_prior():
    s, u, a = ca.SX.sym("s", 1), ca.SX.sym("u", 2), ca.SX.sym("a", 1)
    lp = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=-a[0],
                           constraints=[a <= u[0], a <= u[1], a >= 0, a <= 10 + s])
    inv = oo.derive_inverse(lp)
    with pytest.raises(MethodNotApplicableError, match="temporal_prior"):
        inv.solve_trajectory(np.zeros((3, 1)), actions=np.ones((3, 1)), episodes=np.zeros(3),
                             temporal_prior=1.0)


def lqr_trajectories(rng, episodes=6, steps=12):
    """Double integrator under a stationary LQR with noisy logged next states."""
    from ohio_opt.problems.linear import SETTINGS, collect, controller

    data = collect(SETTINGS[3], episodes=episodes, steps=steps, seed=5)
    pols, dyn = controller(SETTINGS[3])
    return data, pols[0], dyn


def test_relabel_temporal_prior_matches_solve_trajectory(rng):
    data, pol, dyn = lqr_trajectories(rng)
    inv = oo.derive_inverse(pol, dyn)
    high = oo.relabel(data, inv, temporal_prior=2.0, prior=np.zeros(2), prior_weight=0.1,
                      progress=False)
    starts = high["start_index"]
    episode = np.cumsum(np.concatenate([[0], data.episode_ends[:-1]]))[starts]
    direct = inv.solve_trajectory(data.observations[starts], data.next_observations[starts],
                                  episodes=episode, temporal_prior=2.0, prior=np.zeros(2),
                                  prior_weight=0.1)
    np.testing.assert_allclose(high["goals"], direct.goals, atol=1e-12)
    np.testing.assert_allclose(high["goal_std"], direct.goal_std, rtol=1e-9)
    assert high.metadata["trajectory"]["temporal_prior"] == 2.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentifiabilityWarning)
        plain = oo.relabel(data, inv, progress=False)
    assert not np.allclose(plain["goals"], high["goals"])


def test_goal_std_is_the_marginal_of_the_joint_posterior(rng):
    inv = oo.derive_inverse(affine_policy(), horizon=2)
    labels = episodes_of([4, 1, 3])
    n = labels.size
    S = rng.uniform(-1, 1, (n, 2, 2))
    A = inv.forward(S, rng.uniform(-1, 1, (n, 2))).reshape(n, 2, 2)
    lam, sigma2, W = 0.7, 0.01, np.diag([0.3, 0.5])
    res = inv.solve_trajectory(S, actions=A, episodes=labels, temporal_prior=lam,
                               prior=np.zeros(2), prior_weight=W, noise_variance=sigma2,
                               return_covariance=True)
    # The dense joint Hessian and its inverse's diagonal blocks.
    H = np.zeros((2 * n, 2 * n))
    hat = 0.0
    Ms = []
    for k in range(n):
        c = inv.forward(S[k:k + 1], np.zeros((1, 2)))[0]
        M = np.column_stack([inv.forward(S[k:k + 1], np.eye(2)[i:i + 1])[0] - c
                             for i in range(2)])
        Ms.append(M)
        H[2 * k:2 * k + 2, 2 * k:2 * k + 2] += M.T @ M + W.T @ W
        if k and labels[k] == labels[k - 1]:
            for a, b, sign in ((k, k, 1), (k - 1, k - 1, 1), (k, k - 1, -1), (k - 1, k, -1)):
                H[2 * a:2 * a + 2, 2 * b:2 * b + 2] += sign * lam * np.eye(2)
    C = np.linalg.inv(H)
    for k in range(n):
        np.testing.assert_allclose(res.goal_covariance[k], sigma2 * C[2 * k:2 * k + 2,
                                                                      2 * k:2 * k + 2],
                                   rtol=1e-8, atol=1e-14)
        hat += np.trace(Ms[k] @ C[2 * k:2 * k + 2, 2 * k:2 * k + 2] @ Ms[k].T)
    np.testing.assert_allclose(res.residual_dof.sum(), 4 * n - hat, rtol=1e-8)
