"""ImplicitPolicy.from_cvxpy: controllers written in cvxpy, inverted by derive_inverse."""

from __future__ import annotations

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
