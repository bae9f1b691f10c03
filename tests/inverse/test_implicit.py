"""Implicit controllers: inverse LP (dual_lp) and KKT sensitivities (kkt)."""

from __future__ import annotations

import casadi as ca
import cvxpy as cp
import numpy as np
import pytest

import ohio_opt as oo
from ohio_opt.errors import MethodNotApplicableError


def rebalancing_lp(n_nodes, edges, kind=ca.SX):
    """min c.f  s.t.  q + inflow - outflow >= q_hat,  outflow <= q,  f >= 0."""
    q, qh = kind.sym("q", n_nodes), kind.sym("qh", n_nodes)
    f, c = kind.sym("f", len(edges)), kind.sym("c", len(edges))
    inflow = ca.vertcat(*[sum(f[k] for k, (i, j) in enumerate(edges) if j == n)
                          for n in range(n_nodes)])
    outflow = ca.vertcat(*[sum(f[k] for k, (i, j) in enumerate(edges) if i == n)
                           for n in range(n_nodes)])
    pol = oo.ImplicitPolicy(state=q, goal=qh, action=f, params=c, objective=ca.dot(c, f),
                            constraints=[q + inflow - outflow >= qh, outflow <= q, f >= 0])
    return pol


def incidence(n_nodes, edges):
    inc = np.zeros((n_nodes, len(edges)))
    for k, (i, j) in enumerate(edges):
        inc[j, k] += 1
        inc[i, k] -= 1
    return inc


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dual_lp_on_random_min_cost_flows(seed):
    rng = np.random.default_rng(seed)
    n = 5
    edges = [(i, j) for i in range(n) for j in range(n) if i != j and rng.random() < 0.7]
    pol = rebalancing_lp(n, edges)
    inv = oo.derive_inverse(pol)
    assert inv.method == "dual_lp" and inv.case == "action"
    N = 25
    q = rng.integers(0, 10, (N, n)).astype(float)
    c = rng.uniform(1, 5, (N, len(edges)))
    # Reachable goals: where some feasible flow (outflow <= q) takes the vehicles.
    share = rng.dirichlet(np.ones(len(edges)), N) * rng.uniform(0, 1, (N, 1))
    out = np.zeros((n, len(edges)))
    for k, (i, _) in enumerate(edges):
        out[i, k] = 1
    f_any = share * (q @ out / np.maximum(out.sum(0), 1)) * 0.9
    goals_true = q + f_any @ incidence(n, edges).T
    flows = inv.forward(q, goals_true, params=c)
    res = inv.solve(q, actions=flows, params=c)
    assert res.converged.all()
    assert np.all(res.residual <= 1e-6 * (1 + np.abs(np.sum(c * flows, axis=1))))
    # The paper's closed form: the goal is the distribution the flows produce.
    np.testing.assert_allclose(res.goals, q + flows @ incidence(n, edges).T, atol=1e-7)
    # Re-solving the LP with the recovered goals gives the observed optimal value.
    again = inv.forward(q, res.goals, params=c)
    np.testing.assert_allclose(np.sum(c * again, axis=1), np.sum(c * flows, axis=1), atol=1e-6)


def test_dual_lp_flags_flows_that_are_not_optimal():
    edges = [(0, 1), (1, 0), (0, 2), (2, 0), (1, 2), (2, 1)]
    pol = rebalancing_lp(3, edges)
    inv = oo.derive_inverse(pol)
    q = np.array([[5.0, 0.0, 0.0]])
    c = np.array([[1.0, 1.0, 1.0, 1.0, 1.0, 1.0]])
    wasteful = np.array([[2.0, 2.0, 0.0, 0.0, 0.0, 0.0]])  # 0 -> 1 -> 0: a pointless cycle
    res = inv.solve(q, actions=wasteful, params=c)
    assert not res.converged[0] and res.residual[0] > 1.0
    negative = np.array([[-1.0, 0, 0, 0, 0, 0]])
    assert not inv.solve(q, actions=negative, params=c).converged[0]
    # An unreachable goal has no LP solution: forward says so with NaN, not a guess.
    assert np.isnan(inv.forward(q, np.array([[0.0, 0.0, 10.0]]), params=c)).all()


def test_dual_lp_with_free_actions_and_equalities(rng):
    """An LP without a >= 0: actions are split into positive and negative parts."""
    s, u, a = ca.SX.sym("s", 2), ca.SX.sym("u", 2), ca.SX.sym("a", 2)
    # min |a|_1 via a box: -1 <= a <= 1 ... with a == u - s: a tracks the goal exactly.
    pol = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=a[0] + 2 * a[1],
                            constraints=[a == u - s, a <= 5, a >= -5])
    inv = oo.derive_inverse(pol)
    S = rng.standard_normal((10, 2))
    U = S + rng.uniform(-3, 3, (10, 2))
    acts = U - S
    res = inv.solve(S, actions=acts)
    assert res.converged.all()
    np.testing.assert_allclose(res.goals, U, atol=1e-8)


def test_dual_lp_horizon_stacks_the_window():
    edges = [(0, 1), (1, 0), (1, 2), (2, 1)]
    pol = rebalancing_lp(3, edges)
    inv = oo.derive_inverse(pol, horizon=2)
    q0 = np.array([[4.0, 1.0, 0.0]])
    c = np.ones((1, 4))
    goal = np.array([[2.0, 2.0, 1.0]])  # reachable in one step: 0 -> 1 (2), 1 -> 2 (1)
    f0 = inv.forward(np.stack([q0, q0], axis=1), goal, params=c)[:, :4]
    q1 = q0 + f0 @ incidence(3, edges).T
    states = np.stack([q0, q1], axis=1)
    acts = inv.forward(states, goal, params=c).reshape(1, 2, 4)
    res = inv.solve(states, actions=acts, params=c)
    assert res.converged.all()
    # Reaching the goal at step 0 leaves nothing to do at step 1: both LPs stay optimal.
    again = inv.forward(states, res.goals, params=c).reshape(1, 2, 4)
    np.testing.assert_allclose((c[:, None, :] * again).sum(-1), (c[:, None, :] * acts).sum(-1),
                               atol=1e-7)


def qp_controller(kind=ca.MX, limit=1.0):
    s, u, a = kind.sym("s", 2), kind.sym("u", 2), kind.sym("a", 1)
    nxt = ca.mtimes(ca.DM([[1, 0.5], [0, 1]]), s) + ca.mtimes(ca.DM([[0.125], [0.5]]), a)
    qp = oo.ImplicitPolicy(state=s, goal=u, action=a,
                           objective=ca.sumsqr(nxt - u) + 0.1 * ca.sumsqr(a),
                           constraints=[a <= limit, a >= -limit])
    return qp, oo.Dynamics(state=s, action=a, next_state=nxt)


@pytest.mark.parametrize("kind", [ca.SX, ca.MX])
def test_kkt_observed_action_round_trip(kind, rng):
    qp, _ = qp_controller(kind)
    inv = oo.derive_inverse(qp)
    assert inv.method == "kkt"
    S = rng.uniform(-1, 1, (20, 2))
    U = S + rng.uniform(-0.3, 0.3, (20, 2))
    acts = inv.forward(S, U)
    assert np.abs(acts).max() < 1  # unsaturated
    res = inv.solve(S, actions=acts, init=np.zeros((20, 2)))
    assert res.converged.all()
    np.testing.assert_allclose(inv.forward(S, res.goals), acts, atol=1e-6)


def test_kkt_sensitivities_match_finite_differences(rng):
    qp, dyn = qp_controller()
    inv = oo.derive_inverse(qp, dyn, horizon=2)
    fm = inv._fmap.casadi  # the composed map through CasADi's solvers
    S = rng.uniform(-0.5, 0.5, (4, 2))
    U = S + rng.uniform(-0.2, 0.2, (4, 2))
    _, J = fm.value_and_jacobian(S.T, U.T)
    J = J.reshape(2, 4, 2).transpose(1, 0, 2)
    h = 1e-6
    for k in range(2):
        dU = np.zeros_like(U)
        dU[:, k] = h
        fd = (inv.forward(S, U + dU) - inv.forward(S, U - dU)) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], fd, atol=1e-6)


def test_kkt_state_case_with_horizon(rng):
    qp, dyn = qp_controller()
    inv = oo.derive_inverse(qp, dyn, horizon=2)
    S = rng.uniform(-0.5, 0.5, (15, 2))
    U = S + rng.uniform(-0.2, 0.2, (15, 2))
    target = inv.forward(S, U)
    res = inv.solve(S, target)
    assert res.converged.mean() >= 0.9
    ok = res.converged
    np.testing.assert_allclose(inv.forward(S[ok], res.goals[ok]), target[ok], atol=1e-5)


def test_kkt_saturated_actions_are_reproduced_or_flagged():
    """A goal far away saturates the action: zero sensitivity at the start point."""
    qp, dyn = qp_controller(limit=0.2)
    inv = oo.derive_inverse(qp, dyn, horizon=1, lower=-4, upper=4)
    S = np.zeros((3, 2))
    U = np.array([[3.0, 0.0], [0.0, 0.0], [-3.0, 1.0]])
    target = inv.forward(S, U)
    res = inv.solve(S, target, init=np.full((3, 2), 3.5))
    # Whatever goal is returned must reproduce the observation where converged.
    np.testing.assert_allclose(inv.forward(S[res.converged], res.goals[res.converged]),
                               target[res.converged], atol=1e-6)
    assert res.converged.all()


def test_method_choice_for_implicit_policies():
    qp, dyn = qp_controller()
    with pytest.raises(MethodNotApplicableError, match="controller is a QP"):
        oo.derive_inverse(qp, method="dual_lp")
    with pytest.raises(MethodNotApplicableError, match="inverts explicit policies"):
        oo.derive_inverse(qp, dyn, method="analytic")
    lp = rebalancing_lp(2, [(0, 1), (1, 0)])
    with pytest.raises(MethodNotApplicableError, match="piecewise constant"):
        oo.derive_inverse(lp, method="kkt")
    with pytest.raises(MethodNotApplicableError, match="without dynamics"):
        d = oo.Dynamics(state=lp.state, action=lp.action,
                        next_state=lp.state + ca.vertcat(lp.action[1] - lp.action[0],
                                                         lp.action[0] - lp.action[1]))
        oo.derive_inverse(lp, d)
    s, u, a, k = (ca.SX.sym(n, 2) for n in "suak")
    goal_in_cost = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=ca.dot(u, a),
                                     constraints=[a >= 0, a <= s])
    with pytest.raises(MethodNotApplicableError, match="cost depends on the goal"):
        oo.derive_inverse(goal_in_cost)


# --------------------------------------------------------------- unreproducible observations


def _box_lp():
    """min a  s.t.  a >= g, a <= 10: an observed a > 10 is infeasible for every goal."""
    s, u, a = ca.SX.sym("s"), ca.SX.sym("u"), ca.SX.sym("a")
    return oo.ImplicitPolicy(state=s, goal=u, action=a, objective=a,
                             constraints=[a >= u, a <= 10])


def _one_step_data(actions):
    n = len(actions)
    return oo.Trajectories(
        observations=np.zeros((n, 1)), actions=np.asarray(actions, float).reshape(n, 1),
        rewards=np.zeros(n), terminals=np.zeros(n, bool), timeouts=np.ones(n, bool),
        next_observations=np.zeros((n, 1)))


def test_dual_lp_residual_measures_actions_no_goal_reproduces():
    inv = oo.derive_inverse(_box_lp())
    res = inv.solve(np.zeros((3, 1)), actions=np.array([[12.0], [5.0], [10.5]]))
    assert res.converged.tolist() == [False, True, False]
    np.testing.assert_allclose(res.residual, [2.0, 0.0, 0.5], atol=1e-12)
    high = oo.relabel(_one_step_data([12.0, 5.0, 10.5]), inv, max_residual=1e-6)
    assert len(high) == 1 and high.metadata["dropped_residual"] == 2
    np.testing.assert_allclose(high["goals"] if "goals" in high else high["actions"], [[5.0]])


def test_dual_lp_unbounded_lp_is_refused_or_flagged():
    s, u, a = ca.SX.sym("s"), ca.SX.sym("u"), ca.SX.sym("a")
    unbounded = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=-a,
                                  constraints=[a >= u])
    with pytest.raises(MethodNotApplicableError, match="unbounded below for every goal"):
        oo.derive_inverse(unbounded)
    # A cost from the data: unbounded for some transitions only -> residual inf, flagged.
    c = ca.SX.sym("c")
    per_cost = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=c * a, params=c,
                                 constraints=[a >= u])
    res = oo.derive_inverse(per_cost).solve(np.zeros((2, 1)), actions=[[3.0], [3.0]],
                                            params=np.array([[1.0], [-1.0]]))
    assert res.converged.tolist() == [True, False]
    assert res.residual[1] == np.inf and not np.isnan(res.residual).any()


def test_kkt_flags_observed_actions_that_violate_the_constraints():
    s, u, a = ca.SX.sym("s"), ca.SX.sym("u"), ca.SX.sym("a")
    qp = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=(a - s) ** 2,
                           constraints=[a >= u, a <= 10])
    inv = oo.derive_inverse(qp, fallback=None)
    res = inv.solve(np.zeros((2, 1)), actions=np.array([[12.0], [5.0]]),
                    init=np.array([[11.0], [4.0]]))
    assert res.converged.tolist() == [False, True]
    assert res.residual[0] >= 2.0 - 1e-9 and res.residual[1] <= 1e-9
    inv = oo.derive_inverse(qp)
    high = oo.relabel(_one_step_data([12.0, 5.0]), inv, max_residual=1e-6)
    assert len(high) == 1 and high.metadata["dropped_residual"] == 1


# --------------------------------------------------------------- batched against per-transition


def test_dual_lp_closed_form_certificates_match_the_per_lp_path():
    rng = np.random.default_rng(3)
    edges = [(i, j) for i in range(4) for j in range(4) if i != j]
    pol = rebalancing_lp(4, edges)
    fast, ref = (oo.derive_inverse(pol, closed_form_certificate=flag) for flag in (True, False))
    N = 60
    q = rng.uniform(0, 10, (N, 4))
    c = rng.uniform(1, 5, (N, len(edges)))
    goals = q + rng.uniform(-1, 1, (N, 4))
    goals += (q.sum(1, keepdims=True) - goals.sum(1, keepdims=True)) / 4
    flows = fast.forward(q, goals, params=c)
    ok = np.isfinite(flows).all(1)
    q, c, flows = q[ok], c[ok], flows[ok]
    # A pointless cycle 0 -> 1 -> 0 on some: feasible but not optimal for any goal.
    flows[::4, edges.index((0, 1))] += 0.5
    flows[::4, edges.index((1, 0))] += 0.5
    a, b = fast.solve(q, actions=flows, params=c), ref.solve(q, actions=flows, params=c)
    np.testing.assert_allclose(a.goals, b.goals, atol=1e-10)
    np.testing.assert_allclose(a.residual, b.residual, rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(a.converged, b.converged)
    assert a.converged.mean() > 0.5 and not a.converged[::4].all()


def mpc_cvxpy(horizon=4, dt=0.2):
    A = np.array([[1.0, dt], [0.0, 1.0]])
    B = np.array([[0.5 * dt * dt], [dt]])
    x0, g = cp.Parameter(2, name="x0"), cp.Parameter(2, name="goal")
    X, U = cp.Variable((2, horizon + 1), name="X"), cp.Variable((1, horizon), name="U")
    cost, cons = 0, [X[:, 0] == x0]
    for k in range(horizon):
        cost = cost + cp.sum_squares(X[:, k + 1] - g) + 0.1 * cp.sum_squares(U[:, k])
        cons += [X[:, k + 1] == A @ X[:, k] + B @ U[:, k], U[:, k] <= 1, U[:, k] >= -1]
    return cp.Problem(cp.Minimize(cost), cons), x0, g, X, U


@pytest.mark.parametrize("applied_only", [False, True])
def test_kkt_batched_qp_matches_casadi_on_a_cvxpy_mpc(applied_only, rng):
    prob, x0, g, X, U = mpc_cvxpy()
    action = U[:, 0] if applied_only else [X, U]
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=x0, goal=g, action=action)
    fast = oo.derive_inverse(pol)
    ref = oo.derive_inverse(pol, qp_solver="casadi")
    S = rng.uniform(-1, 1, (40, 2))
    G = S + rng.uniform(-0.8, 0.8, (40, 2))
    a_fast, a_ref = fast.forward(S, G), ref.forward(S, G)
    np.testing.assert_allclose(a_fast, a_ref, atol=1e-7)
    if not applied_only:
        assert (np.abs(a_fast[:, -4:]).max(1) >= 1 - 1e-9).any()  # some saturate
        r_fast = fast.solve(S, actions=a_fast)
        r_ref = ref.solve(S, actions=a_fast)
        np.testing.assert_array_equal(r_fast.converged, r_ref.converged)
        ok = r_fast.converged
        assert ok.mean() > 0.8
        np.testing.assert_allclose(r_fast.goals[ok], r_ref.goals[ok], atol=1e-6)
        np.testing.assert_allclose(r_fast.residual[ok], r_ref.residual[ok], atol=1e-8)


def test_kkt_batched_state_case_jacobian_matches_finite_differences(rng):
    qp, dyn = qp_controller(ca.SX)
    inv = oo.derive_inverse(qp, dyn, horizon=3)
    assert inv._impl.fmap is not inv._impl._casadi_map  # the batched path is in use
    S = rng.uniform(-0.5, 0.5, (6, 2))
    U = S + rng.uniform(-0.8, 0.8, (6, 2))
    y, J = inv._impl.fmap.value_and_jacobian(S.T, U.T)
    J = J.reshape(2, 6, 2).transpose(1, 0, 2)
    ref = oo.derive_inverse(qp, dyn, horizon=3, qp_solver="casadi")
    np.testing.assert_allclose(y.T, ref.forward(S, U), atol=1e-9)
    h = 1e-6
    for k in range(2):
        dU = np.zeros_like(U)
        dU[:, k] = h
        fd = (inv.forward(S, U + dU) - inv.forward(S, U - dU)) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], fd, atol=1e-6)


@pytest.mark.parametrize("controller", ["qp-batched", "qp-casadi", "nlp"])
def test_kkt_flags_unreproducible_actions_on_every_solver_path(controller):
    """Observed actions above the bound ``a <= 10`` make the forward problem infeasible at
    the goals Gauss-Newton tries (``a >= u`` with ``u > 10``): those transitions are
    flagged, the others solved, and the batch never fails (CasADi's solvers raise on an
    infeasible instance; the batched evaluation isolates it)."""
    s, u, a = ca.SX.sym("s"), ca.SX.sym("u"), ca.SX.sym("a")
    curvature = a**4 if controller == "nlp" else 0.1 * a**2
    pol = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=(a - s) ** 2 + curvature,
                            constraints=[a >= u, a <= 10])
    assert pol.problem_class == ("nlp" if controller == "nlp" else "qp")
    options = {"qp_solver": "casadi"} if controller == "qp-casadi" else {}
    actions = np.array([[12.0], [5.0], [3.0], [10.5]])
    start = {}
    if controller == "nlp":  # Gauss-Newton alone (CEM over SQP solves only costs time)
        options["fallback"] = None
        start["init"] = actions - 1.0
    inv = oo.derive_inverse(pol, **options)
    res = inv.solve(np.zeros((4, 1)), actions=actions, **start)
    assert res.converged.tolist() == [False, True, True, False]
    assert np.all(res.residual[[0, 3]] >= np.array([2.0, 0.5]) - 1e-9)
    assert not np.isnan(res.residual).any()
    np.testing.assert_allclose(res.goals[[1, 2], 0], [5.0, 3.0], atol=1e-7)
    # The forward map at a goal with no feasible action: NaN, not an exception.
    out = inv.forward(np.zeros((2, 1)), np.array([[11.0], [4.0]]))
    assert np.isnan(out[0]).all() and np.isfinite(out[1]).all()


# --------------------------------------------------------------- the method table


def test_every_method_says_why_it_does_not_apply():
    from ohio_opt.inverse import registry
    from ohio_opt.inverse.problem import compose, compose_implicit

    lp = rebalancing_lp(2, [(0, 1), (1, 0)])
    qp, dyn = qp_controller()
    s, u = ca.SX.sym("s", 2), ca.SX.sym("u", 2)
    explicit = compose(oo.ExplicitPolicy(state=s, goal=u, action=ca.sin(s - u)), None, 1)
    maps = {"explicit": explicit, "lp": compose_implicit(lp, None, 1),
            "qp": compose_implicit(qp, dyn, 1)}
    applies = {(m.__name__, k): m.applies_to(f) is None
               for m in registry() for k, f in maps.items()}
    assert {k for k, ok in applies.items() if ok} == {
        ("GaussNewton", "explicit"), ("Adam", "explicit"), ("CEM", "explicit"),
        ("DualLP", "lp"), ("KKT", "qp"),
    }
    for (name, kind), ok in applies.items():
        m = next(c for c in registry() if c.__name__ == name)
        sibling = any(applies[(c.__name__, kind)] for c in registry()
                      if c.name == m.name and c is not m)
        if not ok and not sibling:  # a refusal users see names what to use instead
            reason = m.applies_to(maps[kind])
            assert any(f"'{other}'" in reason for other in oo.METHODS if other != m.name), (
                name, kind, reason)


def test_auto_refusal_lists_each_candidates_reason():
    lp = rebalancing_lp(2, [(0, 1), (1, 0)])
    d = oo.Dynamics(state=lp.state, action=lp.action,
                    next_state=lp.state + ca.vertcat(lp.action[1] - lp.action[0],
                                                     lp.action[0] - lp.action[1]))
    with pytest.raises(MethodNotApplicableError) as err:
        oo.derive_inverse(lp, d)
    text = str(err.value)
    assert text.startswith("no inverse method applies to this controller")
    assert "method='dual_lp' does not apply" in text and "without dynamics" in text
    assert "method='kkt' does not apply" in text and "piecewise constant" in text
    assert "analytic" not in text  # only the methods for implicit controllers


def test_forced_dual_lp_takes_the_auxiliary_variant_where_the_lp_has_auxiliaries():
    from ohio_opt.inverse.auxiliary_lp import AuxiliaryDualLP
    from ohio_opt.inverse.implicit import DualLP

    s, u = ca.SX.sym("s", 1), ca.SX.sym("u", 1)
    a, t = ca.SX.sym("a", 1), ca.SX.sym("t", 1)
    # min t with t >= |a - u|, |a| <= s: the applied a tracks u within the box.
    pol = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=t[0],
                            constraints=[t >= a - u, t >= u - a, a <= s, -a <= s],
                            auxiliaries=[t])
    inv = oo.derive_inverse(pol, method="dual_lp")
    assert type(inv._impl) is AuxiliaryDualLP and inv.method == "dual_lp"
    plain = oo.derive_inverse(rebalancing_lp(2, [(0, 1), (1, 0)]), method="dual_lp")
    assert type(plain._impl) is DualLP
    S = np.array([[1.0], [2.0]])
    np.testing.assert_allclose(inv.forward(S, np.array([[0.5], [3.0]])), [[0.5], [2.0]],
                               atol=1e-9)
