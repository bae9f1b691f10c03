"""ImplicitPolicy.from_cvxpy: controllers written in cvxpy, inverted by derive_inverse."""

from __future__ import annotations

import casadi as ca
import cvxpy as cp
import numpy as np
import pytest

import ohio_opt as oo
from ohio_opt.errors import DeclarationError


def cvxpy_rebalancing(n, edges):
    q, qh = cp.Parameter(n, name="q"), cp.Parameter(n, name="qh")
    c = cp.Parameter(len(edges), name="cost")
    f = cp.Variable(len(edges), name="f")
    inc = np.zeros((n, len(edges)))
    out = np.zeros((n, len(edges)))
    for k, (i, j) in enumerate(edges):
        inc[j, k] += 1
        inc[i, k] -= 1
        out[i, k] = 1
    prob = cp.Problem(cp.Minimize(c @ f), [q + inc @ f >= qh, out @ f <= q, f >= 0])
    return prob, q, qh, c, f, inc


def test_lp_from_cvxpy_inverts_like_the_casadi_declaration():
    rng = np.random.default_rng(0)
    n = 4
    edges = [(i, j) for i in range(n) for j in range(n) if i != j]
    prob, q, qh, c, f, inc = cvxpy_rebalancing(n, edges)
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=q, goal=qh, action=f)
    assert pol.problem_class == "lp"
    inv = oo.derive_inverse(pol)
    assert inv.method == "dual_lp" and inv.param_names == ("cost",)
    N = 8
    Q = rng.integers(0, 6, (N, n)).astype(float)
    C = rng.uniform(1, 3, (N, len(edges)))
    goals = np.array([rng.multinomial(int(x.sum()), np.ones(n) / n) for x in Q], float)
    flows = np.zeros((N, len(edges)))
    for i in range(N):  # the reference: cvxpy itself solves the controller
        q.value, qh.value, c.value = Q[i], goals[i], C[i]
        prob.solve(solver=cp.HIGHS)
        flows[i] = f.value
    ours = inv.forward(Q, goals, params={"cost": C})
    np.testing.assert_allclose(np.sum(C * ours, 1), np.sum(C * flows, 1), atol=1e-6)
    res = inv.solve(Q, actions=flows, params={"cost": C})
    assert res.converged.all()
    np.testing.assert_allclose(res.goals, Q + flows @ inc.T, atol=1e-6)


def test_qp_from_cvxpy_is_kkt_and_matches_cvxpy():
    s, u = cp.Parameter(2, name="s"), cp.Parameter(2, name="u")
    a = cp.Variable(1, name="a")
    A, B = np.array([[1, 0.5], [0, 1]]), np.array([[0.125], [0.5]])
    prob = cp.Problem(cp.Minimize(cp.sum_squares(A @ s + B @ a - u) + 0.1 * cp.sum_squares(a)),
                      [a <= 1, a >= -1])
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=u, action=a)
    assert pol.problem_class == "qp"
    inv = oo.derive_inverse(pol)
    assert inv.method == "kkt"
    S, U = np.array([[0.2, -0.1], [0.0, 0.3]]), np.array([[0.3, 0.2], [-0.2, 0.1]])
    ref = []
    for i in range(2):
        s.value, u.value = S[i], U[i]
        prob.solve(solver=cp.CLARABEL)
        ref.append(a.value)
    np.testing.assert_allclose(inv.forward(S, U), np.array(ref), atol=1e-6)
    res = inv.solve(S, actions=np.array(ref), init=np.zeros((2, 2)))
    assert res.converged.all()


def test_from_cvxpy_refuses_what_it_cannot_translate():
    x = cp.Variable(2)
    p, g = cp.Parameter(2), cp.Parameter(2)
    prob = cp.Problem(cp.Minimize(cp.log_sum_exp(x - g)), [x >= p])
    with pytest.raises(DeclarationError, match="atom log_sum_exp is not supported.*QuadForm"):
        oo.ImplicitPolicy.from_cvxpy(prob, state=p, goal=g, action=x)
    with pytest.raises(DeclarationError, match="cvxpy.Problem"):
        oo.ImplicitPolicy.from_cvxpy("min x", state=p, goal=g, action=x)
    ok = cp.Problem(cp.Minimize(cp.sum_squares(x - g)), [x >= p])
    with pytest.raises(DeclarationError, match="index expressions of one"):
        oo.ImplicitPolicy.from_cvxpy(ok, state=p, goal=g, action=2 * x)
    with pytest.raises(DeclarationError, match="named twice"):
        oo.ImplicitPolicy.from_cvxpy(ok, state=p, goal=g, action=[x[0], x])
    with pytest.raises(DeclarationError, match="does not appear in the problem"):
        oo.ImplicitPolicy.from_cvxpy(ok, state=p, goal=g, action=cp.Variable(2))
    with pytest.raises(DeclarationError, match="both state= and goal="):
        oo.ImplicitPolicy.from_cvxpy(ok, state=[p, g], goal=g, action=x)
    z = cp.Variable(2, integer=True)
    mixed = cp.Problem(cp.Minimize(cp.sum_squares(x - g) + cp.sum(z)), [x >= p, z >= 0])
    with pytest.raises(DeclarationError, match="attribute.*integer"):
        oo.ImplicitPolicy.from_cvxpy(mixed, state=p, goal=g, action=x)
    psd = cp.Problem(cp.Minimize(cp.sum_squares(x - g)), [cp.SOC(p[0], x)])
    with pytest.raises(DeclarationError, match="constraint SOC is not supported"):
        oo.ImplicitPolicy.from_cvxpy(psd, state=p, goal=g, action=x)


def test_variables_not_in_action_become_auxiliaries_and_attributes_constraints():
    x = cp.Variable(2, name="x", nonneg=True)
    y = cp.Variable(1, name="y", bounds=[-1.0, 2.0])
    p, g = cp.Parameter(2, name="p"), cp.Parameter(2, name="g")
    prob = cp.Problem(cp.Minimize(cp.sum_squares(x - g) + cp.sum_squares(y - p[0])),
                      [x[0] + y >= p[1]])
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=p, goal=g, action=x)
    assert pol.n_action == 2 and pol.n_decision == 3
    assert pol.auxiliaries[0].name() == "y"
    inv = oo.derive_inverse(pol)
    S = np.array([[-0.5, 0.0], [3.0, 4.0]])
    G = np.array([[-1.0, 0.5], [0.4, -0.3]])
    ref = []
    for i in range(2):
        p.value, g.value = S[i], G[i]
        prob.solve(solver=cp.CLARABEL)
        ref.append(x.value)
    # nonneg clips x_0 at 0 in the first row; in the second y stops at its bound 2, so
    # x_0 must make up the rest of x_0 + y >= 4: both attributes are kept as constraints.
    assert abs(ref[0][0]) < 1e-6 and ref[1][0] > 1.5
    np.testing.assert_allclose(inv.forward(S, G), np.array(ref), atol=1e-6)


def inventory_lp():
    """Order ``a`` now and ``o`` next step; shortfalls ``t >= u - i`` below the target u."""
    s, u = cp.Parameter(1, name="s"), cp.Parameter(1, name="u")
    a = cp.Variable(1, name="a", nonneg=True)
    o = cp.Variable(1, name="o", nonneg=True)
    i = cp.Variable(2, name="i")
    t = cp.Variable(2, name="t", nonneg=True)
    prob = cp.Problem(cp.Minimize(a + 0.5 * o + 3 * cp.sum(t) + 0.1 * cp.sum(i)),
                      [i[0] == s + a - 1, i[1] == i[0] + o - 1, t >= u - i, a <= 4, o <= 1])
    return prob, s, u, a


def test_lp_with_auxiliaries_recovers_the_goal_from_the_applied_order_only():
    prob, s, u, a = inventory_lp()
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=u, action=a)
    assert (pol.n_action, pol.n_decision, pol.problem_class) == (1, 6, "lp")
    inv = oo.derive_inverse(pol)
    assert inv.method == "dual_lp"
    rng = np.random.default_rng(0)
    N = 20
    S, U = rng.uniform(0, 2, (N, 1)), rng.uniform(0, 4, (N, 1))
    ref = []
    for k in range(N):
        s.value, u.value = S[k], U[k]
        prob.solve(solver=cp.HIGHS)
        ref.append(a.value)
    ref = np.array(ref)
    np.testing.assert_allclose(inv.forward(S, U), ref, atol=1e-9)
    res = inv.solve(S, actions=ref)
    assert res.converged.all() and np.all(res.residual <= 1e-6)
    np.testing.assert_allclose(inv.forward(S, res.goals), ref, atol=1e-8)
    # Where the order is strictly inside its bounds the target is identified.
    inside = (ref[:, 0] > 1e-6) & (ref[:, 0] < 4 - 1e-6)
    assert inside.sum() >= 5
    np.testing.assert_allclose(res.goals[inside], U[inside], atol=1e-7)
    # An order above the LP's limit is optimal for no target.
    bad = inv.solve(S[:2], actions=np.array([[5.0], [-1.0]]))
    assert not bad.converged.any() and np.all(bad.residual > 0.5)


def casadi_mpc(split):
    """A 3-step scalar MPC in CasADi: applied move u0, plan rest and predicted states."""
    s, r = ca.SX.sym("s", 1), ca.SX.sym("r", 1)
    U, Xp = ca.SX.sym("U", 3), ca.SX.sym("X", 3)
    cost = ca.sumsqr(Xp - r) + 0.1 * ca.sumsqr(U)
    prev = ca.vertcat(s, Xp[:2])
    cons = [Xp == 0.9 * prev + 0.5 * U, U <= 1, U >= -1]
    if split:
        return oo.ImplicitPolicy(state=s, goal=r, action=U[0], objective=cost,
                                 constraints=cons, auxiliaries=[U[1:], Xp])
    return oo.ImplicitPolicy(state=s, goal=r, action=ca.vertcat(U, Xp), objective=cost,
                             constraints=cons)


def test_casadi_policy_with_auxiliaries_applies_and_inverts_the_first_move():
    pol, full = casadi_mpc(True), casadi_mpc(False)
    assert (pol.n_action, pol.n_decision, full.n_action) == (1, 6, 6)
    inv, inv_full = oo.derive_inverse(pol), oo.derive_inverse(full)
    S = np.linspace(-1, 1, 7)[:, None]
    R = S + np.linspace(-0.3, 0.3, 7)[:, None]
    a = inv.forward(S, R)
    assert a.shape == (7, 1)
    np.testing.assert_allclose(a, inv_full.forward(S, R)[:, :1], atol=1e-9)
    res = inv.solve(S, actions=a, init=np.zeros((7, 1)))
    assert res.converged.all()
    np.testing.assert_allclose(res.goals, R, atol=1e-6)


def test_auxiliaries_are_validated():
    s, r, a, x = (ca.SX.sym(n, 1) for n in ("s", "r", "a", "x"))
    with pytest.raises(DeclarationError, match="share the symbol"):
        oo.ImplicitPolicy(state=s, goal=r, action=a, objective=(a - r) ** 2, auxiliaries=[a])
    with pytest.raises(DeclarationError, match="auxiliaries\\[0\\].*does not appear"):
        oo.ImplicitPolicy(state=s, goal=r, action=a, objective=(a - r) ** 2 + s,
                          auxiliaries=[x])
    with pytest.raises(DeclarationError, match="auxiliaries"):
        oo.ImplicitPolicy(state=s, goal=r, action=a, objective=(a - r) ** 2,
                          auxiliaries=[x + 1])
    # The class counts the auxiliaries: quadratic only in x is still a QP.
    qp = oo.ImplicitPolicy(state=s, goal=r, action=a, objective=a + x ** 2,
                           constraints=[a + x >= r], auxiliaries=x)
    assert qp.problem_class == "qp" and qp.n_decision == 2


def test_nonsmooth_objectives_are_not_passed_off_as_qps():
    """CasADi reports |a| with zero curvature; the class must still say NLP, not QP/LP."""
    s, r = cp.Parameter(1, name="s"), cp.Parameter(1, name="r")
    a = cp.Variable(2, name="a")
    l1 = cp.Problem(cp.Minimize(cp.norm1(a - r) + cp.sum_squares(a)), [a <= s + 1])
    assert oo.ImplicitPolicy.from_cvxpy(l1, state=s, goal=r, action=a).problem_class == "nlp"
    box = cp.Problem(cp.Minimize(cp.sum_squares(a - r)), [cp.abs(a) <= s + 1])
    assert oo.ImplicitPolicy.from_cvxpy(box, state=s, goal=r, action=a).problem_class == "qp"
