"""Analytic inverses: exact round trips on random linear systems, weighting and ridge."""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ohio_opt as oo
from ohio_opt.models import goal_conditioned_lqr, riccati_gains


def random_stable_system(rng, n, m):
    A = rng.standard_normal((n, n))
    A *= 0.95 / max(1.0, np.max(np.abs(np.linalg.eigvals(A))))
    B = rng.standard_normal((n, m))
    return A, B


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(1, 5),
    horizon=st.integers(1, 6),
    m_extra=st.integers(0, 2),
)
def test_round_trip_random_lqr(seed, n, horizon, m_extra):
    """s_T from a true goal -> recovered goal -> the same s_T (relative error <= 1e-8)."""
    rng = np.random.default_rng(seed)
    m = max(1, n - m_extra)
    A, B = random_stable_system(rng, n, m)
    dyn = oo.Dynamics.linear(A, B)
    gains = riccati_gains(A, B, np.eye(n), 0.1 * np.eye(m), horizon)
    pols = goal_conditioned_lqr(gains, state=dyn.state)
    inv = oo.derive_inverse(pols, dyn, horizon=horizon)
    assert inv.method == "analytic"
    N = 64
    S0 = rng.standard_normal((N, n))
    U = rng.standard_normal((N, n))
    s = S0.copy()
    for K in gains:
        s = s @ A.T + ((s - U) @ K.T) @ B.T
    res = inv.solve(S0, s)
    reproduced = inv.forward(S0, res.goals)
    rel = np.linalg.norm(reproduced - s, axis=1) / (1 + np.linalg.norm(s, axis=1))
    assert rel.max() <= 1e-8
    assert res.converged.all()
    # Where the goal-to-state map has full column rank the goal itself is identified.
    M = inv.forward(np.zeros((n, n)), np.eye(n)) - inv.forward(np.zeros((n, n)), np.zeros((n, n)))
    if np.linalg.matrix_rank(M, tol=1e-9) == n and np.linalg.cond(M) < 1e6:
        np.testing.assert_allclose(res.goals, U, atol=1e-6 * (1 + np.abs(U).max()))


def test_state_dependent_map_uses_batched_path(rng):
    """A controller whose gain depends on the state is still affine in the goal."""
    s, u, a = ca.SX.sym("s", 2), ca.SX.sym("u", 2), ca.SX.sym("a", 1)
    dyn = oo.Dynamics(state=s, action=a, next_state=ca.vertcat(s[0] + 0.1 * s[1],
                                                               s[1] + 0.1 * ca.sin(s[0]) + 0.1 * a))
    gain = ca.horzcat(-(1 + s[0] ** 2), -1.0)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=ca.mtimes(gain, s - u))
    inv = oo.derive_inverse(pol, dyn, horizon=1)
    assert inv.method == "analytic"
    S = rng.standard_normal((40, 2))
    U = rng.standard_normal((40, 2))
    target = inv.forward(S, U)
    res = inv.solve(S, target)
    np.testing.assert_allclose(inv.forward(S, res.goals), target, atol=1e-10)


def test_params_enter_the_map(rng):
    """Per-transition linearisation matrices passed as params."""
    s, u, a = ca.SX.sym("s", 2), ca.SX.sym("u", 2), ca.SX.sym("a", 1)
    Am, Bm = ca.SX.sym("A", 2, 2), ca.SX.sym("B", 2, 1)
    dyn = oo.Dynamics(state=s, action=a, next_state=ca.mtimes(Am, s) + ca.mtimes(Bm, a),
                      params=[Am, Bm])
    pol = oo.ExplicitPolicy(state=s, goal=u, action=ca.DM([[-1.0, -1.5]]) @ (s - u))
    inv = oo.derive_inverse(pol, dyn, horizon=2)
    assert inv.param_names == ("A", "B")
    N = 30
    As = np.eye(2) + 0.1 * rng.standard_normal((N, 2, 2))
    Bs = rng.standard_normal((N, 2, 1))
    S, U = rng.standard_normal((N, 2)), rng.standard_normal((N, 2))
    x = S.copy()
    for _ in range(2):
        act = (x - U) @ np.array([[-1.0, -1.5]]).T
        x = np.einsum("nij,nj->ni", As, x) + np.einsum("nij,nj->ni", Bs, act)
    res = inv.solve(S, x, params={"A": As, "B": Bs})
    np.testing.assert_allclose(inv.forward(S, res.goals, params={"A": As, "B": Bs}), x, atol=1e-9)
    # The same params flattened column-major, as CasADi orders matrix entries.
    flat = np.concatenate([As.transpose(0, 2, 1).reshape(N, 4), Bs.reshape(N, 2)], axis=1)
    res_flat = inv.solve(S, x, params=flat)
    np.testing.assert_allclose(res_flat.goals, res.goals, atol=1e-12)


def test_observed_action_fewer_actions_than_goal_dims(rng):
    """One action, three goal dims: the least-norm goal reproduces the action exactly."""
    s, u = ca.SX.sym("s", 3), ca.SX.sym("u", 3)
    K = np.array([[-1.0, -0.5, 2.0]])
    pol = oo.ExplicitPolicy(state=s, goal=u, action=ca.DM(K) @ (s - u))
    inv = oo.derive_inverse(pol)
    assert inv.case == "action" and inv.method == "analytic"
    S = rng.standard_normal((50, 3))
    act = rng.standard_normal((50, 1))
    res = inv.solve(S, actions=act)
    np.testing.assert_allclose((S - res.goals) @ K.T, act, atol=1e-12)
    # Least norm: the recovered goal has no component orthogonal to K's row space.
    P = np.eye(3) - K.T @ K / (K @ K.T)
    np.testing.assert_allclose(res.goals @ P, 0, atol=1e-12)


def test_observed_action_with_horizon_uses_every_step(rng):
    s, u = ca.SX.sym("s", 2), ca.SX.sym("u", 2)
    gains = [np.array([[-1.0, -0.2]]), np.array([[-0.3, -1.0]])]
    pols = [oo.ExplicitPolicy(state=s, goal=u, action=ca.DM(K) @ (s - u)) for K in gains]
    inv = oo.derive_inverse(pols, horizon=2)
    S = rng.standard_normal((20, 2, 2))
    U = rng.standard_normal((20, 2))
    acts = np.stack([(S[:, t] - U) @ gains[t].T for t in range(2)], axis=1)
    res = inv.solve(S, actions=acts)
    np.testing.assert_allclose(res.goals, U, atol=1e-10)


def test_covariance_weighting_changes_the_fit(rng):
    """With an inconsistent target, the weighted fit favours the trusted coordinate."""
    s, u = ca.SX.sym("s", 1), ca.SX.sym("u", 1)
    # Two observed "actions" of one goal: y = (u, 2u); noise makes them disagree.
    pol = oo.ExplicitPolicy(state=s, goal=u, action=ca.vertcat(u - s, 2 * (u - s)))
    S = np.zeros((1, 1))
    y = np.array([[1.0, 4.0]])
    plain = oo.derive_inverse(pol).solve(S, actions=y).goals[0, 0]
    np.testing.assert_allclose(plain, (1 + 8) / 5)  # least squares: (1*1 + 2*4) / (1 + 4)
    trust_first = oo.derive_inverse(pol, covariance=[1e-6, 1.0]).solve(S, actions=y).goals[0, 0]
    assert abs(trust_first - 1.0) < 1e-3
    res = oo.derive_inverse(pol).solve(S, actions=y)
    # No goal reproduces y, but the least-squares goal solves the fit: converged by
    # stationarity (noise the goal cannot remove), with the residual reported.
    assert res.converged[0] and res.residual[0] > 0.5


def test_ridge_shrinks_towards_zero(rng):
    s, u = ca.SX.sym("s", 2), ca.SX.sym("u", 2)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=ca.DM([[1.0, 0.0], [0.0, 1.0]]) @ (u - s))
    S = rng.standard_normal((10, 2))
    y = rng.standard_normal((10, 2))
    g0 = oo.derive_inverse(pol).solve(S, actions=y).goals
    g1 = oo.derive_inverse(pol, ridge=1.0).solve(S, actions=y).goals
    np.testing.assert_allclose(g1, (y + S) / 2, atol=1e-12)  # (I + I)^-1 (y + s)
    np.testing.assert_allclose(g0, y + S, atol=1e-12)


def test_regularised_analytic_is_early_stopped_adam(rng):
    A, B = np.array([[1.0, 0.5], [0.0, 1.0]]), np.array([[0.125], [0.5]])
    dyn = oo.Dynamics.linear(A, B)
    gains = riccati_gains(A, B, np.eye(2), [[0.1]], 3)
    pols = goal_conditioned_lqr(gains, state=dyn.state)
    inv = oo.derive_inverse(pols, dyn, horizon=3, method="regularised_analytic")
    assert inv.method == "regularised_analytic" and inv.settings.max_iterations == 1000
    S = rng.standard_normal((25, 2))
    U = rng.uniform(-1, 1, (25, 2))
    sT = inv.forward(S, U)
    res = inv.solve(S, sT)
    exact = oo.derive_inverse(pols, dyn, horizon=3).solve(S, sT)
    assert res.iterations.max() <= 1000 and res.iterations.min() > 0
    # Early stopping regularises: the residual is small but not driven to zero ...
    assert np.median(res.residual) < 0.2
    # ... and the goals stay closer to the start (the observed s_T) than the exact inverse.
    assert np.mean(np.linalg.norm(res.goals - sT, axis=1)) <= np.mean(
        np.linalg.norm(exact.goals - sT, axis=1)
    )


def test_throughput_path_is_constant_operator(rng):
    """A time-invariant LQR is inverted with one matrix product over the batch."""
    A, B = np.eye(4) + 0.01 * rng.standard_normal((4, 4)), rng.standard_normal((4, 2))
    dyn = oo.Dynamics.linear(A, B)
    pols = goal_conditioned_lqr(riccati_gains(A, B, np.eye(4), np.eye(2), 5), state=dyn.state)
    inv = oo.derive_inverse(pols, dyn, horizon=5)
    assert inv._fmap.constant_affine is not None
    S, U = rng.standard_normal((1000, 4)), rng.standard_normal((1000, 4))
    res = inv.solve(S, inv.forward(S, U))
    assert res.converged.all()


@pytest.mark.parametrize("kind", [ca.SX, ca.MX])
def test_mx_and_sx_declarations_agree(kind, rng):
    s, u, a = kind.sym("s", 2), kind.sym("u", 2), kind.sym("a", 1)
    A = ca.DM([[1, 0.5], [0, 1]])
    B = ca.DM([[0.125], [0.5]])
    dyn = oo.Dynamics(state=s, action=a, next_state=ca.mtimes(A, s) + ca.mtimes(B, a))
    pol = oo.ExplicitPolicy(state=s, goal=u, action=ca.mtimes(ca.DM([[-1.0, -1.2]]), s - u))
    inv = oo.derive_inverse(pol, dyn, horizon=4)
    assert inv.method == "analytic"
    S, U = rng.standard_normal((10, 2)), rng.standard_normal((10, 2))
    target = inv.forward(S, U)
    res = inv.solve(S, target)
    # One action and a time-invariant gain: dx_T/du = (sum_k A_cl^k) B K has rank one, so
    # only the reproduction of s_T is identified, not the goal itself.
    np.testing.assert_allclose(inv.forward(S, res.goals), target, atol=1e-10)
    assert res.converged.all()


def test_one_dynamics_per_step_with_distinct_params(rng):
    """Linearisations at each step of the window, as separately named params."""
    s, u, a = ca.SX.sym("s", 2), ca.SX.sym("u", 2), ca.SX.sym("a", 1)
    T = 3
    dyns = []
    for t in range(T):
        At, Bt = ca.SX.sym(f"A{t}", 2, 2), ca.SX.sym(f"B{t}", 2, 1)
        dyns.append(oo.Dynamics(state=s, action=a, next_state=ca.mtimes(At, s) + ca.mtimes(Bt, a),
                                params=[At, Bt]))
    K = np.array([[-1.0, -1.5]])
    pol = oo.ExplicitPolicy(state=s, goal=u, action=ca.DM(K) @ (s - u))
    inv = oo.derive_inverse(pol, dyns, horizon=T)
    assert inv.method == "analytic" and inv.param_names == ("A0", "B0", "A1", "B1", "A2", "B2")
    N = 20
    mats = {f"A{t}": np.eye(2) + 0.1 * rng.standard_normal((N, 2, 2)) for t in range(T)}
    mats.update({f"B{t}": rng.standard_normal((N, 2, 1)) for t in range(T)})
    S, U = rng.standard_normal((N, 2)), rng.standard_normal((N, 2))
    x = S.copy()
    for t in range(T):
        act = (x - U) @ K.T
        x = np.einsum("nij,nj->ni", mats[f"A{t}"], x) + np.einsum("nij,nj->ni", mats[f"B{t}"], act)
    res = inv.solve(S, x, params=mats)
    np.testing.assert_allclose(inv.forward(S, res.goals, params=mats), x, atol=1e-9)
    with pytest.raises(oo.InverseError, match="2 dynamics were given for horizon=3"):
        oo.derive_inverse(pol, dyns[:2], horizon=T)


# ----------------------------------------------------------------- identifiability (rank)


def _quickstart_parts():
    """The README's Quickstart: 2-D state, one input, 2-D goal."""
    A, B = np.array([[1.0, 0.5], [0.0, 1.0]]), np.array([[0.125], [0.5]])
    dyn = oo.Dynamics.linear(A, B)
    u = ca.SX.sym("u", 2)
    pol = oo.ExplicitPolicy(state=dyn.state, goal=u, action=ca.DM([[-1.2, -1.5]]) @ (dyn.state - u))
    return pol, dyn


def _quickstart(horizon):
    return oo.derive_inverse(*_quickstart_parts(), horizon=horizon)


@pytest.mark.parametrize("horizon", [1, 3])
def test_quickstart_goal_is_not_identified_and_says_so(horizon, rng):
    """The goal enters only through K u (one number): rank 1 < 2 at every horizon."""
    inv = _quickstart(horizon)
    S0, U = rng.standard_normal((200, 2)), rng.standard_normal((200, 2))
    ST = inv.forward(S0, U)
    with pytest.warns(oo.IdentifiabilityWarning, match=r"200 of 200 transitions.*rank 1 < 2.*"
                      r"least-norm.*fewer goal dimensions.*prior on the goal") as record:
        res = inv.solve(S0, ST)
    assert len([w for w in record if issubclass(w.category, oo.IdentifiabilityWarning)]) == 1
    assert res.rank.dtype.kind == "i" and res.rank.shape == (200,)
    assert (res.rank == 1).all()
    # The data are reproduced, yet the goals are not the true ones: the warning is earned.
    np.testing.assert_allclose(inv.forward(S0, res.goals), ST, atol=1e-12)
    assert np.abs(res.goals - U).max() > 0.1
    assert "rank-deficient 200" in repr(res)


def test_full_rank_goal_does_not_warn(rng):
    """Two inputs for a 2-D goal: the map is invertible, rank 2, no warning."""
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    dyn = oo.Dynamics.linear(A, np.eye(2))
    u = ca.SX.sym("u", 2)
    pol = oo.ExplicitPolicy(state=dyn.state, goal=u, action=ca.DM([[-1.0, 0.2], [0.0, -0.8]])
                            @ (dyn.state - u))
    inv = oo.derive_inverse(pol, dyn, horizon=2)
    S0, U = rng.standard_normal((50, 2)), rng.standard_normal((50, 2))
    with warnings.catch_warnings():
        warnings.simplefilter("error", oo.IdentifiabilityWarning)
        res = inv.solve(S0, inv.forward(S0, U))
    assert (res.rank == 2).all()
    np.testing.assert_allclose(res.goals, U, atol=1e-10)
    for method in ("regularised_analytic", "gauss_newton"):
        other = oo.derive_inverse(pol, dyn, horizon=2, method=method)
        with warnings.catch_warnings():
            warnings.simplefilter("error", oo.IdentifiabilityWarning)
            assert (other.solve(S0, inv.forward(S0, U)).rank == 2).all()


def test_time_varying_gains_identify_the_goal(rng):
    """One input but a different gain per step: over three steps the goal is determined."""
    A, B = np.array([[1.0, 0.5], [0.0, 1.0]]), np.array([[0.125], [0.5]])
    dyn = oo.Dynamics.linear(A, B)
    gains = riccati_gains(A, B, np.eye(2), 0.1 * np.eye(1), 3)
    pols = goal_conditioned_lqr(gains, state=dyn.state)
    inv = oo.derive_inverse(pols, dyn, horizon=3)
    S0, U = rng.standard_normal((30, 2)), rng.standard_normal((30, 2))
    M = inv.forward(np.zeros((2, 2)), np.eye(2)) - inv.forward(np.zeros((2, 2)), np.zeros((2, 2)))
    assert np.linalg.svd(M, compute_uv=False)[1] > 1e-3  # two well-separated directions
    with warnings.catch_warnings():
        warnings.simplefilter("error", oo.IdentifiabilityWarning)
        res = inv.solve(S0, inv.forward(S0, U))
    assert (res.rank == 2).all()
    np.testing.assert_allclose(res.goals, U, atol=1e-8)


def test_rank_per_transition_on_the_batched_path(rng):
    """With params the map changes per transition: a zero input matrix gives rank 0 there."""
    s, u, a = ca.SX.sym("s", 2), ca.SX.sym("u", 2), ca.SX.sym("a", 2)
    Bm = ca.SX.sym("B", 2, 2)
    dyn = oo.Dynamics(state=s, action=a, next_state=s + ca.mtimes(Bm, a), params=[Bm])
    pol = oo.ExplicitPolicy(state=s, goal=u, action=u - s)
    N = 6
    Bs = np.tile(np.eye(2), (N, 1, 1))
    Bs[2] = np.array([[1.0, 1.0], [1.0, 1.0]])  # rank 1
    Bs[4] = 0.0  # rank 0
    for method in ("analytic", "regularised_analytic"):
        inv = oo.derive_inverse(pol, dyn, method=method)
        S0 = rng.standard_normal((N, 2))
        with pytest.warns(oo.IdentifiabilityWarning, match="2 of 6 transitions.*rank 0"):
            res = inv.solve(S0, S0 + 0.1, params={"B": Bs})
        np.testing.assert_array_equal(res.rank, [2, 2, 1, 2, 0, 2])


def test_ridge_is_a_prior_but_the_rank_is_still_reported(rng):
    inv = _quickstart(1)
    ridge = oo.derive_inverse(*_quickstart_parts(), ridge=1e-3)
    S0 = rng.standard_normal((10, 2))
    ST = inv.forward(S0, rng.standard_normal((10, 2)))
    with pytest.warns(oo.IdentifiabilityWarning):
        res = ridge.solve(S0, ST)
    assert (res.rank == 1).all()


def test_result_repr_is_a_short_summary(rng):
    inv = _quickstart(1)
    S0 = rng.standard_normal((5000, 2))
    with pytest.warns(oo.IdentifiabilityWarning):
        res = inv.solve(S0, inv.forward(S0, rng.standard_normal((5000, 2))))
    text = repr(res)
    assert len(text) < 200 and "\n" not in text
    assert text.startswith("InverseResult(N=5000, method='analytic', converged 5000/5000")
    assert "residual max" in text and "median" in text and "rank-deficient 5000" in text
    plain = oo.InverseResult(goals=np.zeros((3, 2)), residual=np.zeros(3),
                             converged=np.ones(3, bool), iterations=np.zeros(3, int),
                             method="analytic", fallback_used=np.zeros(3, bool))
    assert (plain.rank == -1).all() and "rank not computed" in repr(plain)


def test_relabel_warns_once_for_all_its_chunks(rng):
    inv = _quickstart(1)
    n = 200
    S = rng.standard_normal((n, 2))
    ST = inv.forward(S, rng.standard_normal((n, 2)))
    traj = oo.Trajectories(observations=S, actions=np.zeros((n, 1)), rewards=np.zeros(n),
                           terminals=np.arange(n) % 10 == 9, timeouts=np.zeros(n, bool),
                           next_observations=ST)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        high = oo.relabel(traj, inv, chunk_size=16, progress=False)
    ours = [w for w in record if issubclass(w.category, oo.IdentifiabilityWarning)]
    assert len(ours) == 1 and f"{len(high)} of {len(high)} transitions" in str(ours[0].message)
    assert ours[0].filename == __file__
