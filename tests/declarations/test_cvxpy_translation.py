"""from_cvxpy's translator, atom by atom, against cvxpy's own values and solutions."""

from __future__ import annotations

import casadi as ca
import cvxpy as cp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import ohio_opt as oo
from ohio_opt.declarations.from_cvxpy import _shape2, _Translator
from ohio_opt.errors import DeclarationError

# The leaves every case is built from: variables and parameters of each shape.
x = cp.Variable(3, name="x")
X = cp.Variable((2, 3), name="X")
y = cp.Variable(name="y")
p = cp.Parameter(3, name="p")
P = cp.Parameter((2, 3), name="P")
q = cp.Parameter(name="q")
LEAVES = (x, X, y, p, P, q)
M = np.array([[1.0, -2.0, 0.5], [0.3, 0.0, 4.0]])
PSD = np.array([[2.0, 0.5, 0.0], [0.5, 1.0, 0.2], [0.0, 0.2, 3.0]])
col = np.array([[1.5], [-2.0]])
Bmat = np.array([[0.125, 1.0], [0.5, -1.0], [2.0, 0.0]])

CASES = {
    # scalar and elementwise products (cvxpy's multiply subclasses MulExpression)
    "scalar*vector": lambda: 2 * x,
    "vector*scalar": lambda: x * 2,
    "scalar*matrix": lambda: 3 * X,
    "scalar_var*param": lambda: y * p,
    "scalar_param*var": lambda: q * x,
    "multiply_const": lambda: cp.multiply(np.array([1.0, -3.0, 0.5]), x),
    "multiply_param": lambda: cp.multiply(p, x),
    "multiply_matrix": lambda: cp.multiply(P, X),
    "multiply_col_broadcast": lambda: cp.multiply(col, X),
    "column_times_scalar": lambda: Bmat[:, 0] * x[1],
    "column_times_scalar_var": lambda: Bmat[:, 1] * y,
    # matrix products
    "matmul_const_vec": lambda: M @ x,
    "matmul_vec_vec": lambda: x @ p,
    "matmul_vec_mat": lambda: x @ X.T,
    "matmul_mat_vec": lambda: X @ p,
    "matmul_mat_mat": lambda: X @ P.T,
    "matmul_param_var": lambda: P @ x,
    "matmul_const_mat": lambda: M.T @ X,
    # indexing and slicing
    "index_int": lambda: x[1],
    "index_negative": lambda: x[-1],
    "index_reverse": lambda: x[::-1],
    "index_fancy": lambda: x[[0, 2]],
    "index_bool": lambda: x[np.array([True, False, True])],
    "index_row": lambda: X[0],
    "index_column": lambda: X[:, 1],
    "index_element": lambda: X[1, 2],
    "index_keep_row": lambda: X[0:1, :],
    "index_step": lambda: X[:, ::2],
    "index_pairs": lambda: X[[0, 1], [1, 2]],
    # sums
    "sum": lambda: cp.sum(x),
    "sum_matrix": lambda: cp.sum(X),
    "sum_axis0": lambda: cp.sum(X, axis=0),
    "sum_axis1": lambda: cp.sum(X, axis=1),
    "sum_axis0_keepdims": lambda: cp.sum(X, axis=0, keepdims=True),
    "sum_axis1_keepdims": lambda: cp.sum(X, axis=1, keepdims=True),
    "sum_vector_axis0": lambda: cp.sum(x, axis=0),
    "mean": lambda: cp.mean(x),
    # norms
    "norm2": lambda: cp.norm(x - p),
    "norm1": lambda: cp.norm(x, 1),
    "norm_inf": lambda: cp.norm(x, "inf"),
    "pnorm3": lambda: cp.norm(x, 3),
    "pnorm1.5": lambda: cp.pnorm(x, 1.5),
    "norm_fro": lambda: cp.norm(X, "fro"),
    "norm1_matrix": lambda: cp.norm1(X),
    "norm2_axis0": lambda: cp.norm(X, 2, axis=0),
    "norm1_axis1": lambda: cp.norm(X, 1, axis=1),
    "norm_inf_axis0": lambda: cp.norm_inf(X, axis=0),
    # quadratic forms and sums of squares
    "quad_form": lambda: cp.quad_form(x, PSD),
    "quad_form_shifted": lambda: cp.quad_form(x - p, PSD),
    "sum_squares": lambda: cp.sum_squares(2 * x - p),
    "sum_squares_matrix": lambda: cp.sum_squares(X - P),
    "quad_over_lin": lambda: cp.quad_over_lin(x, 2.0),
    # stacking
    "hstack_vectors": lambda: cp.hstack([x, p]),
    "hstack_scalars": lambda: cp.hstack([y, x[0], q]),
    "hstack_matrices": lambda: cp.hstack([X, P]),
    "vstack_vectors": lambda: cp.vstack([x, p]),
    "vstack_matrices": lambda: cp.vstack([X, P[0:1, :]]),
    "concatenate_axis0": lambda: cp.concatenate([X, P], axis=0),
    "concatenate_axis1": lambda: cp.concatenate([X, P], axis=1),
    # reshape, promote, broadcast, transpose, diagonals
    "reshape_F": lambda: cp.reshape(X, (3, 2), order="F"),
    "reshape_C": lambda: cp.reshape(X, (3, 2), order="C"),
    "vec_F": lambda: cp.vec(X, order="F"),
    "vec_C": lambda: cp.vec(X, order="C"),
    "reshape_vector_C": lambda: cp.reshape(x, (1, 3), order="C"),
    "promote_constant": lambda: x + 1,
    "promote_scalar_var": lambda: y + p,
    "broadcast_vector": lambda: X + x,
    "broadcast_column": lambda: X + col,
    "transpose": lambda: X.T,
    "transpose_product": lambda: (X @ P.T).T,
    "trace": lambda: cp.trace(X @ P.T),
    "diag_vec": lambda: cp.diag(x),
    "diag_mat": lambda: cp.diag(X @ P.T),
    "upper_tri": lambda: cp.upper_tri(cp.reshape(cp.hstack([x, p, x]), (3, 3), order="F")),
    # division by constants (and a parameter), negation, abs, power
    "div_scalar": lambda: x / 2,
    "div_vector": lambda: x / np.array([1.0, 2.0, 4.0]),
    "div_matrix": lambda: X / 3,
    "div_sum": lambda: cp.sum(x) / 4,
    "div_param": lambda: x / (q + 3),
    "neg": lambda: -x,
    "neg_matrix": lambda: -X,
    "sub": lambda: x - p,
    "abs": lambda: cp.abs(x - p),
    "abs_matrix": lambda: cp.abs(X),
    "square": lambda: cp.square(x),
    "power3": lambda: cp.power(x, 3),
    "power1": lambda: cp.power(x, 1),
    "sqrt": lambda: cp.sqrt(x + 2),
    "power_half_matrix": lambda: cp.power(X + 2, 0.5),
    # piecewise-linear atoms (their values; in problems they become epigraph rows)
    "maximum": lambda: cp.maximum(x, p),
    "maximum_three_broadcast": lambda: cp.maximum(X, x, 0.25),
    "pos": lambda: cp.pos(x - p),
    "neg_atom": lambda: cp.neg(X),
    "minimum": lambda: cp.minimum(X, P),
    "max": lambda: cp.max(x),
    "max_matrix": lambda: cp.max(X),
    "max_axis0": lambda: cp.max(X, axis=0),
    "min_axis1": lambda: cp.min(X, axis=1),
    "min_axis1_keepdims": lambda: cp.min(X, axis=1, keepdims=True),
    # a sample of compositions
    "mpc_step": lambda: cp.sum_squares(M[:, :2] @ X[:, 0] + Bmat[:2, 0] * x[0] - P[:, 1])
    + 0.1 * cp.sum_squares(x),
    "tracking": lambda: cp.sum(cp.multiply(p, cp.square(x - 1))) + q * cp.norm(X[:, 2], 1),
}


def _translate(expr):
    leaves = {v.id: ca.SX.sym(v.name(), *_shape2(v.shape)) for v in LEAVES}
    out = _Translator(leaves)(expr)
    syms = [leaves[v.id] for v in LEAVES]
    return ca.Function("f", syms, [out])


def _set_values(rng):
    vals = []
    for v in LEAVES:
        val = rng.uniform(-1, 1, v.shape) if v.shape else np.array(rng.uniform(-1, 1))
        v.value = val if v.shape else float(val)
        vals.append(np.asarray(val, dtype=float).reshape(_shape2(v.shape), order="F"))
    return vals


@pytest.mark.parametrize("case", sorted(CASES))
@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_each_atom_evaluates_like_cvxpy(case, seed):
    expr = CASES[case]()
    fn = _translate(expr)
    vals = _set_values(np.random.default_rng(seed))
    ours = np.asarray(fn(*vals).full() if not isinstance(fn(*vals), float) else fn(*vals))
    ref = np.asarray(expr.value, dtype=float).reshape(_shape2(expr.shape), order="F")
    assert ours.shape == ref.shape
    np.testing.assert_allclose(ours, ref, rtol=1e-10, atol=1e-10)


def test_elementwise_products_are_not_dot_products():
    """The reported bug: 2 * x became (2 x0 + 2 x1) in every row."""
    g = cp.Parameter(2, name="g")
    s = cp.Parameter(2, name="s")
    v = cp.Variable(2, name="v")
    prob = cp.Problem(cp.Minimize(cp.sum_squares(2 * v - g) + cp.sum(v - s)), [v <= 5])
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=g, action=v)
    f = ca.Function("obj", [pol.action, pol.state, pol.goal], [pol.objective])
    a, sv, gv = np.array([1.0, -2.0]), np.array([0.5, 0.25]), np.array([0.3, -0.7])
    v.value, s.value, g.value = a, sv, gv
    assert float(f(a, sv, gv)) == pytest.approx(float(prob.objective.value), abs=1e-12)


@pytest.mark.parametrize("make, match", [
    (lambda: cp.log_sum_exp(x), "atom log_sum_exp is not supported"),
    (lambda: cp.entr(x), "atom entr is not supported"),
    (lambda: cp.exp(x), "atom exp is not supported"),
    (lambda: cp.cumsum(x), "atom cumsum is not supported"),
    (lambda: cp.huber(x), "atom huber is not supported"),
])
def test_unsupported_atoms_are_named_with_the_supported_list(make, match):
    with pytest.raises(DeclarationError, match=match) as err:
        _translate(make())
    assert "supported atoms are" in str(err.value) and "QuadForm" in str(err.value)


# --------------------------------------------------------------------------- whole problems


def _cvxpy_actions(prob, assign, action_expr, n):
    out = []
    for i in range(n):
        assign(i)
        prob.solve(solver=cp.CLARABEL if prob.objective.args[0].is_quadratic()
                   and not prob.objective.args[0].is_affine() else cp.HIGHS)
        assert prob.status == cp.OPTIMAL
        out.append(np.atleast_1d(np.asarray(action_expr.value, dtype=float)).ravel(order="F"))
    return np.array(out)


@pytest.mark.filterwarnings("ignore:You are solving a parameterized problem that is not DPP")
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_qp_with_elementwise_weights_matches_cvxpy(seed):
    rng = np.random.default_rng(seed)
    s, g, w = cp.Parameter(3, name="s"), cp.Parameter(3, name="g"), cp.Parameter(3, name="w")
    a = cp.Variable(3, name="a")
    prob = cp.Problem(
        cp.Minimize(cp.sum_squares(cp.multiply(w, a) + 0.5 * s - g) + 0.1 * cp.sum_squares(a)
                    + cp.quad_form(a - s, PSD)),
        [a <= 1, -a <= 1, cp.sum(a) <= 2])
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=g, action=a)
    assert pol.problem_class == "qp"
    inv = oo.derive_inverse(pol)
    assert inv.method == "kkt" and inv.param_names == ("w",)
    N = 8
    S, G, W = rng.uniform(-1, 1, (N, 3)), rng.uniform(-1, 1, (N, 3)), rng.uniform(0.5, 2, (N, 3))

    def assign(i):
        s.value, g.value, w.value = S[i], G[i], W[i]

    ref = _cvxpy_actions(prob, assign, a, N)
    np.testing.assert_allclose(inv.forward(S, G, params={"w": W}), ref, atol=2e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lp_with_matrix_parameters_and_stacking_matches_cvxpy(seed):
    rng = np.random.default_rng(seed)
    s, g = cp.Parameter(2, name="s"), cp.Parameter(2, name="g")
    c = cp.Parameter(4, name="c")
    a = cp.Variable(4, name="a", nonneg=True)
    A = np.array([[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0]])
    prob = cp.Problem(cp.Minimize(c @ a),
                      [cp.hstack([A[0] @ a, 2 * a[2] + 2 * a[3]]) >= g + cp.multiply([1, 2], s),
                       a <= 10 * np.ones(4), cp.sum(cp.reshape(a, (2, 2), order="C"), axis=0)
                       <= 15])
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=g, action=a)
    assert pol.problem_class == "lp"
    inv = oo.derive_inverse(pol)
    N = 8
    S, G = rng.uniform(0, 1, (N, 2)), rng.uniform(0, 3, (N, 2))
    C = rng.uniform(1, 2, (N, 4))

    def assign(i):
        s.value, g.value, c.value = S[i], G[i], C[i]

    ref = _cvxpy_actions(prob, assign, a, N)
    np.testing.assert_allclose(inv.forward(S, G, params={"c": C}), ref, atol=1e-7)


def mpc_problem(T=5, first_move_only=True, matrix_plan=True):
    """A 5-step double-integrator MPC tracking a position target."""
    A, B = np.array([[1.0, 0.5], [0.0, 1.0]]), np.array([[0.125], [0.5]])
    x0, r = cp.Parameter(2, name="x0"), cp.Parameter(1, name="r")
    Xs = cp.Variable((2, T + 1), name="X")
    U = cp.Variable((1, T), name="U") if matrix_plan else cp.Variable(T, name="U")
    cost, cons = 0, [Xs[:, 0] == x0]
    for k in range(T):
        uk = U[:, k] if matrix_plan else U[k]
        move = B @ uk if matrix_plan else B[:, 0] * uk
        cost += cp.sum_squares(Xs[0, k + 1] - r) + 0.1 * cp.sum_squares(uk) \
            + 0.01 * cp.square(Xs[1, k + 1])
        cons += [Xs[:, k + 1] == A @ Xs[:, k] + move, cp.abs(uk) <= 1]
    prob = cp.Problem(cp.Minimize(cost), cons)
    first = (U[:, 0] if matrix_plan else U[0]) if first_move_only else [U, Xs]
    return prob, x0, r, U, first


@pytest.mark.parametrize("matrix_plan", [True, False])
def test_five_step_mpc_applies_its_first_move_like_cvxpy(matrix_plan):
    prob, x0, r, U, first = mpc_problem(matrix_plan=matrix_plan)
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=x0, goal=r, action=first)
    assert pol.n_action == 1 and pol.n_decision == 5 + 12
    assert pol.problem_class == "qp"  # |u| <= 1 is kept as two linear rows
    inv = oo.derive_inverse(pol)
    rng = np.random.default_rng(3)
    N = 12
    S = rng.uniform(-1, 1, (N, 2))
    R = S[:, :1] + rng.uniform(-0.4, 0.4, (N, 1))

    def assign(i):
        x0.value, r.value = S[i], R[i]

    ref = _cvxpy_actions(prob, assign, U[0, 0] if matrix_plan else U[0], N)
    acts = inv.forward(S, R)
    assert acts.shape == (N, 1)
    np.testing.assert_allclose(acts, ref, atol=2e-6)
    # The inverse uses the observed first move only and recovers the target.
    free = np.abs(ref[:, 0]) < 0.999
    res = inv.solve(S[free], actions=ref[free], init=np.zeros((int(free.sum()), 1)))
    assert res.converged.all()
    np.testing.assert_allclose(res.goals, R[free], atol=1e-4)


# ------------------------------------------------------------- piecewise atoms as epigraphs

# Convex piecewise terms of v = a - s (a in R^4), each a scalar.
w_nonneg = cp.Parameter(4, name="w", nonneg=True)
PIECEWISE = {
    "norm1": lambda v: cp.norm1(v),
    "norm_inf": lambda v: cp.norm_inf(v),
    "sum_abs": lambda v: cp.sum(cp.abs(v)),
    "pnorm1": lambda v: cp.pnorm(v, 1),
    "norm_inf_via_norm": lambda v: cp.norm(v, "inf"),
    "pos": lambda v: cp.sum(cp.pos(v)),
    "neg": lambda v: cp.sum(cp.neg(v)),
    "max": lambda v: cp.max(v),
    "minus_min": lambda v: -cp.min(v),
    "maximum_of_three": lambda v: cp.sum(cp.maximum(v, -2 * v[::-1], 0.2)),
    "minus_minimum": lambda v: -cp.sum(cp.minimum(v, 0.1)),
    "weighted_abs": lambda v: w_nonneg @ cp.abs(v),
    "norm1_of_abs": lambda v: cp.norm1(cp.abs(v) + 1),
    "norm1_axis0": lambda v: cp.sum(cp.norm1(cp.reshape(v, (2, 2), order="F"), axis=0)),
    "norm_inf_axis1": lambda v: cp.sum(cp.norm_inf(cp.reshape(v, (2, 2), order="F"),
                                                   axis=1)),
    "max_axis0_keepdims": lambda v: cp.sum(cp.max(cp.reshape(v, (2, 2), order="F"), axis=0,
                                                  keepdims=True)),
    "repeated_atom": lambda v: (lambda r: cp.sum(r) + 2 * r[0])(cp.abs(v)),
}


def _piecewise_problem(term, quadratic):
    s, g = cp.Parameter(4, name="s"), cp.Parameter(4, name="g")
    a = cp.Variable(4, name="a")
    tracking = 0.5 * cp.sum_squares(a - g) if quadratic else cp.norm1(a - g)
    prob = cp.Problem(cp.Minimize(tracking + 0.7 * term(a - s)),
                      [cp.abs(a) <= 1.5, cp.sum(a) <= 2])
    return prob, s, g, a


def _piecewise_data(seed, n):
    rng = np.random.default_rng(seed)
    return (rng.uniform(-1, 1, (n, 4)), rng.uniform(-2, 2, (n, 4)),
            rng.uniform(0.2, 2, (n, 4)))


def _cvxpy_solutions(prob, s, g, a, S, G, W):
    ref = []
    for k in range(len(S)):
        s.value, g.value, w_nonneg.value = S[k], G[k], W[k]
        prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
        ref.append(a.value.copy())
    return np.array(ref)


def _ipopt_actions(pol, S, G, W):
    """The translated problem solved by Ipopt: checks the translation, not our solvers."""
    lo, hi = pol.constraint_bounds
    p = ca.vertcat(pol.state, pol.goal, *[ca.vec(q) for q in pol.params])
    nlp = {"x": pol.decision, "p": p, "f": pol.objective, "g": pol.constraint_expr}
    solver = ca.nlpsol("check", "ipopt", nlp, {"print_time": False, "ipopt.print_level": 0,
                                               "ipopt.sb": "yes", "ipopt.tol": 1e-12})
    out = []
    for k in range(len(S)):
        values = np.r_[S[k], G[k], W[k]] if pol.params else np.r_[S[k], G[k]]
        sol = solver(x0=0, p=values, lbg=lo, ubg=hi)
        assert solver.stats()["success"]
        out.append(np.asarray(sol["x"][: pol.n_action]).ravel())
    return np.array(out)


@pytest.mark.filterwarnings("ignore:You are solving a parameterized problem that is not DPP")
@pytest.mark.parametrize("case", sorted(PIECEWISE))
def test_piecewise_atoms_in_a_qp_translate_exactly(case):
    """QP + piecewise term: a QP over (a, epigraph auxiliaries) with cvxpy's solution."""
    prob, s, g, a = _piecewise_problem(PIECEWISE[case], quadratic=True)
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=g, action=a)
    assert pol.problem_class == "qp" and pol.n_decision > 4
    S, G, W = _piecewise_data(len(case), 8)
    ref = _cvxpy_solutions(prob, s, g, a, S, G, W)
    np.testing.assert_allclose(_ipopt_actions(pol, S, G, W), ref, atol=1e-6)


# The kkt forward map (its QP solvers) on the elementwise-bound epigraphs; the max-type ones
# are checked above and, as LPs, below.
QP_FORWARD = ("norm1", "sum_abs", "pnorm1", "pos", "neg", "norm_inf", "max", "weighted_abs",
              "norm1_of_abs", "norm1_axis0", "repeated_atom", "minus_minimum")


@pytest.mark.filterwarnings("ignore:You are solving a parameterized problem that is not DPP")
@pytest.mark.parametrize("case", QP_FORWARD)
def test_piecewise_atoms_in_a_qp_solve_like_cvxpy(case):
    prob, s, g, a = _piecewise_problem(PIECEWISE[case], quadratic=True)
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=g, action=a)
    inv = oo.derive_inverse(pol)
    assert inv.method == "kkt"
    S, G, W = _piecewise_data(len(case), 8)
    ref = _cvxpy_solutions(prob, s, g, a, S, G, W)
    params = {"w": W} if "w" in inv.param_names else None
    np.testing.assert_allclose(inv.forward(S, G, params=params), ref, atol=1e-6)


@pytest.mark.filterwarnings("ignore:You are solving a parameterized problem that is not DPP")
@pytest.mark.parametrize("case", sorted(PIECEWISE))
def test_piecewise_atoms_in_an_lp_reach_cvxpy_optimum(case):
    """L1 tracking + piecewise term: an LP (dual_lp); our action attains cvxpy's optimum
    (LP solutions need not be unique, so the optimal values are compared)."""
    prob, s, g, a = _piecewise_problem(PIECEWISE[case], quadratic=False)
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=g, action=a)
    assert pol.problem_class == "lp"
    inv = oo.derive_inverse(pol)
    assert inv.method == "dual_lp"
    S, G, W = _piecewise_data(len(case) + 1, 8)
    params = {"w": W} if "w" in inv.param_names else None
    ours = inv.forward(S, G, params=params)
    for k in range(len(S)):
        s.value, g.value, w_nonneg.value = S[k], G[k], W[k]
        best = prob.solve(solver=cp.HIGHS)
        a.value = ours[k]
        assert all(c.violation().max() <= 1e-8 for c in prob.constraints)
        assert prob.objective.value == pytest.approx(best, abs=1e-7)


@pytest.mark.parametrize("sense", ["min", "max"])
def test_piecewise_constraints_and_maximised_concave_objectives(sense):
    """norm1 <= b and max <= b (convex on the left), min >= b (concave on the right), and
    Maximize of a concave objective, all rewritten exactly."""
    s, g = cp.Parameter(3, name="s"), cp.Parameter(3, name="g")
    a = cp.Variable(3, name="a")
    cons = [cp.norm1(a - s) <= 1.0, cp.max(a) <= 0.8, cp.min(a) >= -0.9 + s[0]]
    obj = (cp.Minimize(cp.sum_squares(a - g) + cp.norm_inf(a)) if sense == "min"
           else cp.Maximize(-cp.sum_squares(a - g) - cp.norm_inf(a)))
    prob = cp.Problem(obj, cons)
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=g, action=a)
    assert pol.problem_class == "qp"
    rng = np.random.default_rng(5)
    S, G = rng.uniform(-0.3, 0.3, (8, 3)), rng.uniform(-2, 2, (8, 3))
    ref = []
    for k in range(len(S)):
        s.value, g.value = S[k], G[k]
        prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
        ref.append(a.value.copy())
    np.testing.assert_allclose(_ipopt_actions(pol, S, G, None), np.array(ref), atol=1e-6)
    # Its LP twin (L1 tracking) goes to dual_lp and attains cvxpy's optimum.
    lp = cp.Problem(cp.Minimize(cp.norm1(a - g) + cp.norm_inf(a)), cons)
    inv = oo.derive_inverse(oo.ImplicitPolicy.from_cvxpy(lp, state=s, goal=g, action=a))
    assert inv.method == "dual_lp"
    ours = inv.forward(S, G)
    for k in range(len(S)):
        s.value, g.value = S[k], G[k]
        best = lp.solve(solver=cp.HIGHS)
        a.value = ours[k]
        assert all(c.violation().max() <= 1e-8 for c in cons)
        assert lp.objective.value == pytest.approx(best, abs=1e-7)


def test_piecewise_atoms_of_parameters_only_stay_values():
    """|s| multiplying the action is data, not a decision: no auxiliary is added."""
    s, g = cp.Parameter(2, name="s"), cp.Parameter(2, name="g")
    a = cp.Variable(2, name="a")
    prob = cp.Problem(cp.Minimize(cp.sum_squares(a - g) + cp.abs(s) @ a + cp.max(s) * a[0]))
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=g, action=a)
    assert pol.n_decision == 2 and pol.problem_class == "qp"
    S, G = np.array([[-1.0, 0.5]]), np.array([[0.3, 0.2]])
    # a = g - (|s| + max(s) e0) / 2
    expected = G - (np.abs(S) + np.array([[0.5, 0.0]])) / 2
    np.testing.assert_allclose(oo.derive_inverse(pol).forward(S, G), expected, atol=1e-9)


@pytest.mark.parametrize("p", [3, 1.5, 0.5])
def test_pnorms_of_decisions_other_than_1_2_inf_are_refused(p):
    s, g = cp.Parameter(2, name="s"), cp.Parameter(2, name="g")
    a = cp.Variable(2, name="a", nonneg=True)
    prob = (cp.Problem(cp.Minimize(cp.sum_squares(a - g) + cp.pnorm(a - s, p))) if p > 1
            else cp.Problem(cp.Maximize(cp.pnorm(a, p)), [a <= g + s]))
    with pytest.raises(DeclarationError, match=f"pnorm with p = {p:g} of decision variables "
                                               f"is not supported.*p = 1 and p = inf"):
        oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=g, action=a)
