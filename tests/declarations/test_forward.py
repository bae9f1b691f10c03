"""ImplicitPolicy.evaluate: the controller's own batched solve, checked against cvxpy."""

from __future__ import annotations

import casadi as ca
import cvxpy as cp
import numpy as np
import pytest

import ohio_opt as oo
from ohio_opt.errors import InputError

pytestmark = pytest.mark.solvers


def l1_mpc():
    """An LP MPC: track the goal with the second state of a 3-step plan, L1 costs."""
    s, u = cp.Parameter(2, name="s"), cp.Parameter(2, name="u")
    U = cp.Variable((2, 3), name="U")
    X = cp.Variable((2, 4), name="X")
    cons = [X[:, 0] == s, cp.abs(U) <= 1]
    cons += [X[:, k + 1] == X[:, k] + 0.5 * U[:, k] for k in range(3)]
    # Later moves cost more, so the plan moves as early as it can: a unique first move.
    cost = cp.norm1(X[:, 3] - u) + cp.sum(cp.multiply(np.array([1.0, 2.0, 3.0]) * 0.01,
                                                      cp.abs(U)))
    prob = cp.Problem(cp.Minimize(cost), cons)
    return prob, s, u, U


def tracking_qp(weight_param=False):
    """A QP with a param ``w``: a weight on the effort (the Hessian moves with it, so the
    solve goes through CasADi) or an offset of the target (constant matrices: batched)."""
    s, u = cp.Parameter(2, name="s"), cp.Parameter(2, name="u")
    w = cp.Parameter(nonneg=True, name="w")
    a = cp.Variable(2, name="a")
    A = np.array([[1.0, 0.2], [0.0, 1.0]])
    if weight_param:
        cost = cp.sum_squares(A @ s + a - u) + w * cp.sum_squares(a)
    else:
        cost = cp.sum_squares(A @ s + a - u - w) + 0.2 * cp.sum_squares(a)
    prob = cp.Problem(cp.Minimize(cost), [a <= 0.6, a >= -0.6, cp.sum(a) <= 0.8])
    return prob, s, u, w, a


def reference(prob, leaves, values, var, cols=None, **solve):
    """cvxpy's own solution, row by row."""
    out = []
    for row in zip(*values, strict=True):
        for leaf, v in zip(leaves, row, strict=True):
            leaf.value = v
        prob.solve(**solve)
        x = np.asarray(var.value)
        out.append(x[:, 0] if cols == "first" else x)
    return np.array(out)


def test_lp_with_auxiliaries_matches_cvxpy_and_the_inverse_forward():
    rng = np.random.default_rng(0)
    prob, s, u, U = l1_mpc()
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=u, action=U[:, 0])
    assert pol.problem_class == "lp" and pol.auxiliaries
    S = rng.uniform(-1, 1, (12, 2))
    G = S + rng.uniform(-2, 2, (12, 2))
    ours = pol.evaluate(S, G)
    assert ours.shape == (12, 2)  # the applied action only, the plan dropped
    ref = reference(prob, [s, u], [S, G], U, "first", solver=cp.HIGHS)
    np.testing.assert_allclose(ours, ref, atol=1e-6)
    inv = oo.derive_inverse(pol)
    assert inv.method == "dual_lp"
    np.testing.assert_allclose(inv.forward(S, G), ours, atol=1e-9)


@pytest.mark.parametrize("weight_param", [False, True], ids=["batched", "casadi"])
def test_qp_matches_cvxpy_and_kkt_forward(weight_param):
    rng = np.random.default_rng(1)
    prob, s, u, w, a = tracking_qp(weight_param)
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=u, action=a)
    assert pol.problem_class == "qp"
    from ohio_opt.declarations.forward import QPStep, forward_solver

    try:
        QPStep(pol)
        batched = True
    except oo.MethodNotApplicableError:
        batched = False
    assert batched is not weight_param
    assert forward_solver(pol) is forward_solver(pol)  # built once per declaration
    S = rng.uniform(-1, 1, (15, 2))
    G = S + rng.uniform(-1.5, 1.5, (15, 2))
    W = rng.uniform(0.05, 0.5, (15, 1))
    ours = pol.evaluate(S, G, {"w": W})
    ref = reference(prob, [s, u, w], [S, G, W[:, 0]], a, solver=cp.CLARABEL)
    np.testing.assert_allclose(ours, ref, atol=1e-6)
    assert np.abs(ours).max() >= 0.6 - 1e-9  # some rows are at a bound
    inv = oo.derive_inverse(pol, method="kkt")
    np.testing.assert_allclose(inv.forward(S, G, params={"w": W}), ours, atol=1e-8)


def test_nlp_matches_cvxpy_and_kkt_forward():
    rng = np.random.default_rng(2)
    s, u = cp.Parameter(2, name="s"), cp.Parameter(2, name="u")
    a = cp.Variable(2, name="a")
    prob = cp.Problem(cp.Minimize(cp.sum(cp.power(a + 0.5 * s - u, 4)) + cp.sum_squares(a)),
                      [a <= 0.7, a >= -0.7])
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=u, action=a)
    assert pol.problem_class == "nlp"
    S = rng.uniform(-1, 1, (6, 2))
    G = rng.uniform(-2, 2, (6, 2))
    ours = pol.evaluate(S, G)
    ref = reference(prob, [s, u], [S, G], a, solver=cp.CLARABEL)
    np.testing.assert_allclose(ours, ref, atol=1e-5)
    inv = oo.derive_inverse(pol)
    assert inv.method == "kkt"
    np.testing.assert_allclose(inv.forward(S, G), ours, atol=1e-8)


def test_infeasible_rows_are_nan_and_bad_shapes_refused():
    s, u, a = ca.SX.sym("s"), ca.SX.sym("u"), ca.SX.sym("a")
    # a >= u and a <= s: infeasible where u > s.
    pol = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=a, constraints=[a >= u, a <= s])
    out = pol.evaluate(np.array([[1.0], [0.0]]), np.array([[0.5], [0.5]]))
    np.testing.assert_allclose(out[0], [0.5])
    assert np.isnan(out[1]).all()
    with pytest.raises(InputError, match="goals"):
        pol.evaluate(np.zeros((2, 1)), np.zeros((3, 1)))


def test_an_implicit_policy_is_a_low_level_policy_for_the_agent():
    rng = np.random.default_rng(3)
    prob, s, u, w, a = tracking_qp()
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=u, action=a)
    goal = np.array([0.3, -0.2])
    agent = oo.HierarchicalAgent(lambda obs: goal, pol, horizon=2,
                                 params_fn=lambda obs, info: np.array([0.1]))
    obs = rng.uniform(-1, 1, 2)
    action = agent.step(obs)
    np.testing.assert_allclose(action, pol.evaluate(obs[None], goal[None], {"w": [[0.1]]})[0])
    batched = oo.HierarchicalAgent(lambda obs: np.tile(goal, (len(obs), 1)), pol, horizon=2,
                                   batched=True,
                                   params_fn=lambda obs, info: np.full((len(obs), 1), 0.1))
    many = rng.uniform(-1, 1, (4, 2))
    np.testing.assert_allclose(batched.step(many),
                               pol.evaluate(many, np.tile(goal, (4, 1)), np.full((4, 1), 0.1)))
