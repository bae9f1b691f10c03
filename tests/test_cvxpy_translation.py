"""from_cvxpy's translator, atom by atom, against cvxpy's own values and solutions."""

from __future__ import annotations

import casadi as ca
import cvxpy as cp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import ohio_opt as oo
from ohio_opt._cvxpy import _shape2, _Translator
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
    (lambda: cp.maximum(x, 0), "atom maximum is not supported"),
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
