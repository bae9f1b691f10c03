"""Set-valued inverses: where a constraint holds the action, a range of goals explains it."""

from __future__ import annotations

import casadi as ca
import cvxpy as cp
import numpy as np
import pytest

import ohio_opt as oo


def _linear_cost_qp():
    """``min 1/2 |a - s|^2 - u.a`` in a box cut by ``sum(a) <= 1.5``: ``a`` is the
    projection of ``s + u``, so a goal pushing into an active constraint is not seen."""
    s, u, a = cp.Parameter(3), cp.Parameter(3), cp.Variable(3)
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(a - s) - cp.sum(cp.multiply(u, a))),
                      [a <= 1.0, a >= -1.0, cp.sum(a) <= 1.5])
    return oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=u, action=a)


def test_kkt_reports_rows_whose_goal_an_active_constraint_hides():
    rng = np.random.default_rng(0)
    inv = oo.derive_inverse(_linear_cost_qp(), method="kkt")
    N = 300
    S, U = rng.normal(0, 0.3, (N, 3)), rng.normal(0, 0.4, (N, 3))
    A = inv.forward(S, U)
    tight = (np.abs(A) > 1 - 1e-7).any(axis=1) | (A.sum(axis=1) > 1.5 - 1e-7)
    assert 20 < tight.sum() < 150
    with pytest.warns(oo.errors.IdentifiabilityWarning):
        res = inv.solve(S, actions=A)
    assert res.converged.all()
    err = np.abs(res.goals - U).max(axis=1)
    # Every row whose goal a constraint hides is reported; every reported one is right.
    assert not res.determined[tight].any()
    assert res.determined[~tight].all()
    assert err[res.determined].max() < 1e-6
    assert np.all(res.rank[tight] < 3) and np.all(res.rank[~tight] == 3)
    gr = res.goal_range
    assert gr is not None and gr.shape == (N, 3, 2)
    assert np.all(gr[..., 0] <= res.goals + 1e-12) and np.all(res.goals <= gr[..., 1] + 1e-12)
    # Rows whose only tight constraint is one bound: that component is free to one side,
    # and every goal in the range gives the observed action.
    one_bound = tight & ((np.abs(A) > 1 - 1e-7).sum(axis=1) == 1) & (A.sum(axis=1) < 1.4)
    assert one_bound.sum() >= 5
    rows = np.flatnonzero(one_bound)
    k = np.argmax(np.abs(A[rows]), axis=1)
    width = gr[rows, k, 1] - gr[rows, k, 0]
    assert np.all(np.isinf(width))
    probe = res.goals[rows].copy()
    side = np.sign(A[rows, k])
    probe[np.arange(rows.size), k] += 2.0 * side  # deeper into the active bound
    np.testing.assert_allclose(inv.forward(S[rows], probe), A[rows], atol=1e-9)


def test_kkt_goal_range_of_a_saturated_tracking_qp():
    s, u, a = ca.SX.sym("s"), ca.SX.sym("u"), ca.SX.sym("a")
    pol = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=(a - u) ** 2 + 0 * s,
                            constraints=[a <= 1, a >= -1])
    inv = oo.derive_inverse(pol, method="kkt")
    U = np.array([[-2.5], [-0.3], [0.4], [1.7]])
    S = np.zeros((4, 1))
    res = inv.solve(S, actions=inv.forward(S, U))
    gr = res.goal_range
    assert gr is not None
    np.testing.assert_allclose(gr[0, 0], [-np.inf, -1.0], atol=1e-8)
    np.testing.assert_allclose(gr[3, 0], [1.0, np.inf], atol=1e-8)
    np.testing.assert_allclose(gr[1:3, 0, 0], U[1:3, 0], atol=1e-8)
    np.testing.assert_allclose(gr[1:3, 0, 1], U[1:3, 0], atol=1e-8)
    assert res.determined.tolist() == [False, True, True, False]
    assert res.rank.tolist() == [0, 1, 1, 0]


def test_kkt_goal_in_an_active_constraint_is_determined():
    """A goal that is the bound itself is seen where the bound holds the action."""
    s, u, a = ca.SX.sym("s"), ca.SX.sym("u"), ca.SX.sym("a")
    pol = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=(a - s) ** 2,
                            constraints=[a <= u])
    inv = oo.derive_inverse(pol, method="kkt")
    S, U = np.array([[2.0], [2.0]]), np.array([[0.5], [3.0]])
    res = inv.solve(S, actions=inv.forward(S, U), init=np.array([[0.0], [0.0]]))
    assert res.goal_range is not None
    assert res.determined[0] and res.rank[0] == 1
    np.testing.assert_allclose(res.goals[0], [0.5], atol=1e-8)
    # Slack at the observation: any goal at or above the action explains it.
    assert not res.determined[1] and res.rank[1] == 0
    assert res.goal_range[1, 0, 1] == np.inf and res.goal_range[1, 0, 0] <= 2.0 + 1e-8


@pytest.mark.parametrize("nu", [2, 3])
def test_kkt_box_tracking_interior_actions_converge(nu):
    """Observed actions inside the box have one goal (in closed form); the inverse finds
    it even where an iterate's action would hit a bound the observation is far from."""
    rng = np.random.default_rng(1 + nu)
    s, u, a = cp.Parameter(nu), cp.Parameter(nu), cp.Variable(nu)
    M = rng.normal(size=(nu, nu))
    prob = cp.Problem(cp.Minimize(cp.sum_squares(a - 2.0 * (u - s))
                                  + 0.1 * cp.sum_squares(M @ a)), [a <= 1.0, a >= -1.0])
    inv = oo.derive_inverse(oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=u, action=a),
                            method="kkt")
    N = 1000
    S = rng.normal(0, 1, (N, nu))
    U = S + rng.normal(0, 0.6, (N, nu))
    A = inv.forward(S, U)
    interior = (np.abs(A) < 1 - 1e-6).all(axis=1)
    res = inv.solve(S, actions=A)
    assert interior.sum() > 200
    assert res.converged[interior].all()
    assert not res.fallback_used[interior].any()
    assert np.abs(res.goals[interior] - U[interior]).max() < 1e-6
    assert res.determined[interior].all()
    assert res.converged.all()


# ------------------------------------------------------------------------ dual_lp


def test_dual_lp_goal_ranges_where_the_tight_rows_change():
    """``max a`` under ``a <= u_1`` and ``a <= u_2``: the observation binds the smaller
    bound only, so the other component is free above (with full rank of the tight rows);
    ``max a`` under one bound is determined."""
    s, u, a = ca.SX.sym("s"), ca.SX.sym("u", 2), ca.SX.sym("a")
    pol = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=-a + 0 * s,
                            constraints=[a <= u[0], a <= u[1], a >= -100])
    inv = oo.derive_inverse(pol)
    assert inv.method == "dual_lp"
    U = np.array([[3.0, 5.0], [-2.0, 1.0]])
    S = np.zeros((2, 1))
    A = inv.forward(S, U)
    res = inv.solve(S, actions=A)
    assert res.converged.all() and not res.determined.any()
    gr = res.goal_range
    assert gr is not None
    # The tight goal (both bounds at the action), each component free above it.
    np.testing.assert_allclose(res.goals, A[:, [0, 0]], atol=1e-9)
    np.testing.assert_allclose(gr[..., 0], res.goals, atol=1e-9)
    assert np.all(np.isinf(gr[..., 1]))
    # Every goal in the range makes the observed action optimal.
    for k in range(2):
        probe = res.goals.copy()
        probe[:, k] = np.where(np.isinf(gr[:, k, 1]), res.goals[:, k] + 7.0, gr[:, k, 1])
        np.testing.assert_allclose(inv.forward(S, probe), A, atol=1e-9)
    assert np.all(res.rank < 2)

    one = oo.ImplicitPolicy(state=s, goal=u[:1], action=a, objective=-a + 0 * s,
                            constraints=[a <= u[0], a >= -100])
    inv1 = oo.derive_inverse(one)
    r1 = inv1.solve(S, actions=inv1.forward(S, U[:, :1]))
    assert r1.determined.all() and r1.goal_range is not None
    np.testing.assert_allclose(r1.goal_range[:, 0, 0], U[:, 0], atol=1e-9)
    np.testing.assert_allclose(r1.goal_range[:, 0, 1], U[:, 0], atol=1e-9)


def test_dual_lp_transport_with_l1_deviation_reports_supply_short_rows():
    """Deliveries tracking goals with an L1 penalty: where supply runs short, raising a
    short customer's goal changes nothing, so those rows are not determined."""
    rng = np.random.default_rng(0)
    ni, nj = 2, 4
    supply, goal = cp.Parameter(ni), cp.Parameter(nj)
    cost = cp.Parameter((ni, nj))
    f = cp.Variable((ni, nj), nonneg=True)
    prob = cp.Problem(cp.Minimize(cp.sum(cp.multiply(cost, f))
                                  + 10.0 * cp.norm1(cp.sum(f, axis=0) - goal)),
                      [cp.sum(f, axis=1) <= supply])
    inv = oo.derive_inverse(oo.ImplicitPolicy.from_cvxpy(prob, state=supply, goal=goal,
                                                         action=f))
    assert inv.method == "dual_lp"
    N = 60
    S, U = rng.uniform(2, 6, (N, ni)), rng.uniform(0.5, 3.0, (N, nj))
    C = rng.uniform(1, 3, (N, ni * nj))
    A = inv.forward(S, U, params=C)
    short = S.sum(axis=1) < U.sum(axis=1) - 1e-9
    assert 5 < short.sum() < N - 5
    res = inv.solve(S, actions=A, params=C)
    assert res.converged.all()
    assert not res.determined[short].any() and res.determined[~short].all()
    assert np.abs(res.goals - U)[res.determined].max() < 1e-6
    gr = res.goal_range
    assert gr is not None
    assert np.all((gr[..., 0] - 1e-6 <= U) & (U <= gr[..., 1] + 1e-6))


@pytest.mark.parametrize("horizon", [1, 2])
def test_kkt_state_case_reports_rows_whose_goal_an_active_constraint_hides(horizon):
    """The same QP driving ``x+ = x + a``, the goal read from the window's end state: a
    Gauss-Newton that stops on the edge of the flat set (the bound tight, its multiplier
    zero) sees a full-rank state Jacobian there; the observed-action view of the window
    rolled out at the recovered goal reports every such row (before: 25 of the 53 rows of
    horizon 1 came back determined with goals off by up to 0.39)."""
    x, a = ca.SX.sym("x", 3), ca.SX.sym("a", 3)
    dyn = oo.Dynamics(state=x, action=a, next_state=x + a)
    inv = oo.derive_inverse(_linear_cost_qp(), dyn, horizon=horizon, method="kkt")
    rng = np.random.default_rng(0)
    N = 300
    S, U = rng.normal(0, 0.3, (N, 3)), rng.normal(0, 0.4, (N, 3))
    Y = inv.forward(S, U)
    # The actions of every step of the window, to know which rows a constraint holds.
    states, tight = S.copy(), np.zeros(N, bool)
    single = oo.derive_inverse(_linear_cost_qp(), method="kkt")
    for _ in range(horizon):
        A = single.forward(states, U)
        tight |= (np.abs(A) > 1 - 1e-7).any(axis=1) | (A.sum(axis=1) > 1.5 - 1e-7)
        states = states + A
    np.testing.assert_allclose(states, Y, atol=1e-9)
    assert 20 < tight.sum() < N  # (horizon 2: a row tight at one step only may be determined)
    with pytest.warns(oo.errors.IdentifiabilityWarning, match="set-valued"):
        res = inv.solve(S, Y)
    # Horizon 2: a few rows end where no start reaches the action; they say so.
    assert res.converged.mean() >= (1.0 if horizon == 1 else 0.97)
    err = np.abs(res.goals - U).max(axis=1)
    fit = res.converged & ~tight
    assert res.determined[fit].all() and err[fit].max() < 1e-6
    assert not (res.determined & (err > 1e-6)).any()  # every reported-determined goal right
    gr = res.goal_range
    assert gr is not None and gr.shape == (N, 3, 2)
    # Goals inside a reported range give the observed end state.
    free = (np.isfinite(gr).all(axis=2) & (gr[..., 1] - gr[..., 0] > 1e-3)
            & res.converged[:, None])
    rows, k = np.nonzero(free)
    probe = res.goals[rows].copy()
    probe[np.arange(rows.size), k] = gr[rows, k].mean(axis=1)
    np.testing.assert_allclose(inv.forward(S[rows], probe), Y[rows], atol=1e-7)
