"""ImplicitPolicy.from_cvxpy: controllers written in cvxpy, inverted by derive_inverse."""

from __future__ import annotations

import warnings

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


def test_piecewise_objectives_become_epigraph_lps_and_qps():
    """|e| in the objective is rewritten with auxiliaries: the class is exact, not NLP."""
    s, r = cp.Parameter(1, name="s"), cp.Parameter(1, name="r")
    a = cp.Variable(2, name="a")
    l1 = cp.Problem(cp.Minimize(cp.norm1(a - r) + cp.sum_squares(a)), [a <= s + 1])
    pol = oo.ImplicitPolicy.from_cvxpy(l1, state=s, goal=r, action=a)
    assert pol.problem_class == "qp" and pol.n_decision == 4  # two epigraph auxiliaries
    assert oo.derive_inverse(pol).method == "kkt"
    lp = cp.Problem(cp.Minimize(cp.norm1(a - r) + cp.norm_inf(a)), [a <= s + 1])
    pol = oo.ImplicitPolicy.from_cvxpy(lp, state=s, goal=r, action=a)
    assert pol.problem_class == "lp" and pol.n_decision == 5
    assert oo.derive_inverse(pol).method == "dual_lp"
    box = cp.Problem(cp.Minimize(cp.sum_squares(a - r)), [cp.abs(a) <= s + 1])
    pol = oo.ImplicitPolicy.from_cvxpy(box, state=s, goal=r, action=a)
    assert pol.problem_class == "qp" and pol.n_decision == 2  # |a| <= b needs none


def l1_tracking_mpc():
    """A 3-step scalar LP MPC: L1 tracking of a goal trajectory, L1 effort, |U| <= 1."""
    s, g = cp.Parameter(1, name="s"), cp.Parameter(3, name="g")
    U, X = cp.Variable(3, name="U"), cp.Variable(3, name="X")
    cons = [X[0] == 0.9 * s + 0.5 * U[0], X[1:] == 0.9 * X[:-1] + 0.5 * U[1:],
            cp.abs(U) <= 1]
    prob = cp.Problem(cp.Minimize(cp.norm1(X - g) + 0.1 * cp.norm1(U)), cons)
    return prob, s, g, U, X


def test_l1_tracking_lp_mpc_solves_like_cvxpy_and_recovers_goals():
    """The reported bug: norm1 in the objective went to sqpmethod and gave wrong moves."""
    prob, s, g, U, X = l1_tracking_mpc()
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=g, action=U[0])
    assert pol.problem_class == "lp" and (pol.n_action, pol.n_decision) == (1, 3 + 3 + 6)
    inv = oo.derive_inverse(pol)
    assert inv.method == "dual_lp"
    rng = np.random.default_rng(0)
    N = 16
    S, G = rng.uniform(-2, 2, (N, 1)), rng.uniform(-1.5, 1.5, (N, 3))
    ours = inv.forward(S, G)
    for k in range(N):  # our first move is optimal: cvxpy's optimum with it imposed
        s.value, g.value = S[k], G[k]
        best = prob.solve(solver=cp.HIGHS)
        fixed = cp.Problem(prob.objective, prob.constraints + [U[0] == ours[k, 0]])
        assert fixed.solve(solver=cp.HIGHS) == pytest.approx(best, abs=1e-7)
    res = inv.solve(S, actions=ours)
    assert res.converged.all() and np.all(res.residual <= 1e-6)
    np.testing.assert_allclose(inv.forward(S, res.goals), ours, atol=1e-8)
    # One observed move identifies at most one direction of the 3-dim goal: exactly one
    # where the move lies inside its bound |u| <= 1 (it moves with the goal), none where it
    # sits on the bound (the bound, not the goal, fixes it). The draw has both.
    inside = np.abs(ours[:, 0]) < 1 - 1e-9
    assert inside.any() and not inside.all()
    np.testing.assert_array_equal(res.rank, np.where(inside, 1, 0))


@pytest.mark.filterwarnings("ignore::ohio_opt.IdentifiabilityWarning")  # sum(a) <= 1.5 tight
def test_qp_with_l1_term_matches_cvxpy_and_inverts():
    s, g = cp.Parameter(2, name="s"), cp.Parameter(2, name="g")
    a = cp.Variable(2, name="a")
    prob = cp.Problem(cp.Minimize(cp.sum_squares(a - g) + 0.5 * cp.norm1(a - s)),
                      [cp.sum(a) <= 1.5])
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=g, action=a)
    inv = oo.derive_inverse(pol)
    assert pol.problem_class == "qp" and inv.method == "kkt"
    rng = np.random.default_rng(1)
    N = 12
    S, G = rng.uniform(-1, 1, (N, 2)), rng.uniform(-1, 1, (N, 2))
    ref = []
    for k in range(N):
        s.value, g.value = S[k], G[k]
        prob.solve(solver=cp.CLARABEL)
        ref.append(a.value.copy())
    ref = np.array(ref)
    np.testing.assert_allclose(inv.forward(S, G), ref, atol=1e-6)
    res = inv.solve(S, actions=ref, init=np.zeros((N, 2)))
    np.testing.assert_allclose(inv.forward(S, res.goals), ref, atol=1e-5)


@pytest.mark.parametrize("build, atom", [
    (lambda a, s, g: cp.Problem(cp.Minimize(-cp.norm1(a - g)), [cp.abs(a) <= 1]), "norm1"),
    (lambda a, s, g: cp.Problem(cp.Maximize(cp.abs(a[0] - g[0])), [cp.abs(a) <= 1]), "abs"),
    (lambda a, s, g: cp.Problem(cp.Minimize(cp.sum_squares(a - g)),
                                [cp.abs(a[0] - s[0]) == 0.5]), "abs"),
    (lambda a, s, g: cp.Problem(cp.Minimize(cp.sum_squares(cp.abs(a - g) - 1))), "abs"),
    (lambda a, s, g: cp.Problem(cp.Minimize(cp.sum_squares(a - g)), [cp.norm1(a) >= s[0]]),
     "norm1"),
    (lambda a, s, g: cp.Problem(cp.Minimize(cp.sum_squares(a - g)), [cp.min(a) <= s[0]]),
     "min"),
    (lambda a, s, g: cp.Problem(cp.Minimize(cp.sum_squares(a - g) + cp.max(-cp.abs(a)))),
     "abs"),
])
def test_piecewise_atoms_in_nonconvex_positions_are_refused(build, atom):
    s, g = cp.Parameter(2, name="s"), cp.Parameter(2, name="g")
    a = cp.Variable(2, name="a")
    prob = build(a, s, g)
    assert not prob.is_dcp()
    with pytest.raises(DeclarationError, match=f"atom {atom} .*not convex in it"):
        oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=g, action=a)


@pytest.mark.filterwarnings("ignore:You are solving a parameterized problem that is not DPP")
def test_piecewise_weights_need_a_known_sign():
    s, g = cp.Parameter(2, name="s"), cp.Parameter(2, name="g")
    a = cp.Variable(2, name="a")
    w = cp.Parameter(2, name="w")
    prob = cp.Problem(cp.Minimize(cp.sum_squares(a - g) + w @ cp.abs(a - s)))
    with pytest.raises(DeclarationError, match="nonneg=True"):
        oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=g, action=a)
    w = cp.Parameter(2, name="w", nonneg=True)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(a - g) + w @ cp.abs(a - s)),
                      [cp.min(a) >= -1, cp.max(a) <= 1])  # concave >= and convex <=: fine
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=g, action=a)
    assert pol.problem_class == "qp"
    inv = oo.derive_inverse(pol)
    S, G, W = np.array([[0.2, -0.4]]), np.array([[1.5, -0.1]]), np.array([[0.3, 2.5]])
    s.value, g.value, w.value = S[0], G[0], W[0]
    prob.solve(solver=cp.CLARABEL)
    np.testing.assert_allclose(inv.forward(S, G, params={"w": W}), [a.value], atol=1e-6)


@pytest.mark.parametrize("kind", [ca.SX, ca.MX])
def test_casadi_nonsmooth_decision_terms_are_refused_not_solved_wrongly(kind):
    s, r, a = kind.sym("s", 1), kind.sym("r", 2), kind.sym("a", 2)
    l1 = oo.ImplicitPolicy(state=s, goal=r, action=a,
                           objective=ca.sum1(ca.fabs(a - r)) + ca.sumsqr(a),
                           constraints=[a <= s + 1])
    with pytest.raises(DeclarationError, match="objective applies the nonsmooth operation "
                                               "fabs.*t >= e and t >= -e.*from_cvxpy"):
        oo.derive_inverse(l1)
    cons = oo.ImplicitPolicy(state=s, goal=r, action=a, objective=ca.sumsqr(a - r),
                             constraints=[ca.fmax(a[0], a[1]) <= s])
    with pytest.raises(DeclarationError, match="a constraint applies the nonsmooth operation "
                                               "fmax"):
        oo.derive_inverse(cons)
    # Nonsmooth terms of the state, goal or params only are fine.
    ok = oo.ImplicitPolicy(state=s, goal=r, action=a, objective=ca.sumsqr(a - ca.fabs(r)),
                           constraints=[a <= ca.fmax(s, 0)])
    assert ok.problem_class == "qp"
    # The same L1 controller written with epigraph auxiliaries by hand solves correctly.
    t = kind.sym("t", 2)
    epi = oo.ImplicitPolicy(state=s, goal=r, action=a, objective=ca.sum1(t) + ca.sumsqr(a),
                            constraints=[a <= s + 1, t >= a - r, t >= r - a], auxiliaries=t)
    inv = oo.derive_inverse(epi)
    S, R = np.array([[0.0], [-0.8]]), np.array([[2.0, 0.2], [-3.0, 1.0]])
    # Per coordinate: min |a - r| + a^2 below s + 1 gives a = clip(r, -1/2, 1/2), then the
    # bound s + 1.
    expected = np.minimum(np.clip(R, -0.5, 0.5), S + 1)
    np.testing.assert_allclose(inv.forward(S, R), expected, atol=1e-6)


# --------------------------------------------------------------------------- rank


def test_auxiliary_dual_lp_rank_is_full_where_the_auxiliaries_are_pinned():
    """z = max(a - 1, 0) is fixed by the observed a, so it absorbs no goal direction."""
    s, g = cp.Parameter(2, name="s"), cp.Parameter(2, name="g")
    a, z = cp.Variable(2, name="a"), cp.Variable(2, name="z", nonneg=True)
    prob = cp.Problem(cp.Minimize(cp.sum(a) + cp.sum(z)), [a >= g + s, z >= a - 1, a <= 5])
    inv = oo.derive_inverse(oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=g, action=a))
    rng = np.random.default_rng(2)
    S, G = rng.uniform(0, 1, (10, 2)), rng.uniform(0, 1, (10, 2))
    with warnings.catch_warnings():
        warnings.simplefilter("error", oo.IdentifiabilityWarning)
        res = inv.solve(S, actions=inv.forward(S, G))
    assert res.converged.all() and np.all(res.rank == 2)
    np.testing.assert_allclose(res.goals, G, atol=1e-7)


def test_auxiliary_dual_lp_rank_counts_goal_directions_the_auxiliaries_absorb():
    """g[1] only bounds the unobserved z, which follows it: the data cannot see it."""
    s, g = cp.Parameter(1, name="s"), cp.Parameter(2, name="g")
    a, z = cp.Variable(1, name="a"), cp.Variable(1, name="z")
    prob = cp.Problem(cp.Minimize(a + z), [a >= g[0] + s, z >= g[1], a <= 5, z <= 5])
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=g, action=a)
    inv = oo.derive_inverse(pol)
    rng = np.random.default_rng(3)
    S, G = rng.uniform(0, 1, (6, 1)), rng.uniform(0, 1, (6, 2))
    with pytest.warns(oo.IdentifiabilityWarning, match="6 of 6 transitions.*rank 1 < 2"):
        res = inv.solve(S, actions=inv.forward(S, G))
    assert res.converged.all() and np.all(res.rank == 1) and res.n_rank_deficient == 6
    np.testing.assert_allclose(res.goals[:, 0], G[:, 0], atol=1e-7)
    assert "rank-deficient 6" in repr(res)


def test_lp_auxiliary_rank_on_small_matrices():
    from ohio_opt.inverse.identifiability import lp_auxiliary_rank

    B, A = np.eye(2), np.array([[0.0], [1.0]])
    one = np.ones((1, 2), dtype=bool)
    assert lp_auxiliary_rank(B, A, one, np.ones((1, 1), bool)).tolist() == [1]
    assert lp_auxiliary_rank(B, A, one, np.zeros((1, 1), bool)).tolist() == [2]
    # Only the second row tight: the movable auxiliary absorbs the goal's one direction.
    tight = np.array([[False, True], [True, True]])
    assert lp_auxiliary_rank(B, A, tight, np.ones((2, 1), bool)).tolist() == [0, 1]
