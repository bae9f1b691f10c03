"""Controllers that are not what they are declared as: non-convex problems, norms with no
derivative at the origin, infeasible rows, and solvers that print."""

from __future__ import annotations

import warnings

import casadi as ca
import cvxpy as cp
import numpy as np
import pytest

import ohio_opt as oo
from ohio_opt.errors import DeclarationError


def test_non_dcp_cvxpy_problems_are_refused_with_cvxpys_reason():
    s, r, a = cp.Parameter(2), cp.Parameter(2), cp.Variable(2)
    prob = cp.Problem(cp.Maximize(cp.sum_squares(a - r) + cp.sum(a)), [a <= 1, a >= -1])
    assert not prob.is_dcp()
    with pytest.raises(DeclarationError, match="not DCP.*maximize a function that is convex"):
        oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=r, action=a)
    # A concave objective maximised is DCP, and is accepted.
    ok = cp.Problem(cp.Maximize(-cp.sum_squares(a - r) + cp.sum(a)), [a <= 1, a >= -1])
    pol = oo.ImplicitPolicy.from_cvxpy(ok, state=s, goal=r, action=a)
    np.testing.assert_allclose(pol.evaluate(np.zeros((1, 2)), [[0.2, 3.0]]), [[0.7, 1.0]],
                               atol=1e-9)


def test_a_concave_qp_is_refused_naming_the_direction_of_negative_curvature():
    s, u, a = ca.SX.sym("s"), ca.SX.sym("u", 2), ca.SX.sym("a", 2)
    pol = oo.ImplicitPolicy(state=s, goal=u, action=a,
                            objective=(a[0] - u[0]) ** 2 - 3 * (a[1] - u[1]) ** 2 + 0 * s,
                            constraints=[a <= 1, a >= -1])
    with pytest.raises(DeclarationError, match=r"not convex.*curvature -6 < 0 along the "
                                               r"decision direction \[0\.0, 1\.0\]"):
        oo.derive_inverse(pol)
    with pytest.raises(DeclarationError, match="not convex"):
        pol.evaluate(np.zeros((1, 1)), np.zeros((1, 2)))
    # Negative curvature only along a direction an equality fixes is no concavity.
    fixed = oo.ImplicitPolicy(state=s, goal=u, action=a,
                              objective=(a[0] - u[0]) ** 2 - a[1] ** 2 + 0 * s,
                              constraints=[a[1] == 0.5 * s + u[1]])
    assert fixed.problem_class == "qp"
    np.testing.assert_allclose(fixed.evaluate([[2.0]], [[0.3, 0.0]]), [[0.3, 1.0]],
                               atol=1e-9)


def test_norm_bounds_are_solved_at_the_origin_too(capfd):
    s, u, a = cp.Parameter(2), cp.Parameter(2), cp.Variable(2)
    b = cp.Parameter(nonneg=True)
    for bound, state, params in ((1.0, [s], None), (b, [s, b], "b")):
        prob = cp.Problem(cp.Minimize(cp.sum_squares(a - u)), [cp.norm(a, 2) <= bound])
        pol = oo.ImplicitPolicy.from_cvxpy(prob, state=state, goal=u, action=a)
        rng = np.random.default_rng(0)
        U = rng.normal(0, 1.5, (20, 2))
        U[0] = 0.0  # the action at the origin, where the norm has no derivative
        S = np.zeros((20, 3 if params else 2))
        if params:
            S[:, 2] = 1.0
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            out = pol.evaluate(S, U)
        np.testing.assert_allclose(out, U / np.maximum(1, np.linalg.norm(U, axis=1,
                                                                          keepdims=True)),
                                   atol=1e-8)
        inv = oo.derive_inverse(pol)
        res = inv.solve(S, actions=out)
        inside = np.linalg.norm(U, axis=1) < 1
        assert res.converged.all()
        np.testing.assert_allclose(res.goals[inside], U[inside], atol=1e-7)
    assert capfd.readouterr().out == ""


def test_norm_bounds_by_decisions_are_refused_naming_the_rewrite():
    s, u, a, t = cp.Parameter(2), cp.Parameter(2), cp.Variable(2), cp.Variable()
    prob = cp.Problem(cp.Minimize(cp.sum_squares(a - u) + t), [cp.norm(a, 2) <= t])
    with pytest.raises(DeclarationError, match=r"second-order cone.*sum_squares\(e\) <= b\*\*2"):
        oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=u, action=a)
    nested = cp.Problem(cp.Minimize(cp.sum_squares(a - u)), [cp.norm(a, 2) + a[0] <= 1])
    with pytest.raises(DeclarationError, match="inside a larger expression"):
        oo.ImplicitPolicy.from_cvxpy(nested, state=s, goal=u, action=a)


def test_a_failing_solver_prints_nothing_and_is_summarised_once(capfd):
    """An NLP whose constraint has a NaN derivative at the start (CasADi's norm_2 at 0):
    CasADi prints a warning and a dump per row; it is captured and said once."""
    s, u, a = ca.SX.sym("s"), ca.SX.sym("u", 2), ca.SX.sym("a", 2)
    pol = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=ca.sumsqr(a - u) + 0 * s,
                            constraints=[ca.norm_2(a) <= 1])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = pol.evaluate(np.zeros((30, 1)), np.ones((30, 2)))
    assert np.isnan(out).all()
    assert capfd.readouterr().out == "" and capfd.readouterr().err == ""
    printed = [w for w in caught if "printed" in str(w.message)]
    failed = [w for w in caught if "no solution for" in str(w.message)]
    assert len(printed) == 1, [str(w.message)[:150] for w in caught]
    assert "CasADi" in str(printed[0].message)
    assert len(failed) == 1, [str(w.message) for w in caught]
    assert "30 of 30 rows (rows 0, 1, 2, 3, 4, ...)" in str(
        failed[0].message)


@pytest.mark.parametrize("qp_solver", ["batched", "casadi"])
def test_forward_says_which_rows_are_infeasible(qp_solver):
    s, u, a = ca.SX.sym("s"), ca.SX.sym("u"), ca.SX.sym("a")
    pol = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=(a - s) ** 2,
                            constraints=[a >= u, a <= 1])
    inv = oo.derive_inverse(pol, qp_solver=qp_solver)
    U = np.array([[0.0], [2.0], [0.5], [3.0]])
    with pytest.warns(RuntimeWarning, match=r"no solution for 2 of 4 rows \(rows 1, 3\)"):
        out = inv.forward(np.zeros((4, 1)), U)
    assert np.isnan(out[[1, 3]]).all() and np.isfinite(out[[0, 2]]).all()
    # An LP says so too.
    lp = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=a + 0 * s,
                           constraints=[a >= u, a <= 1])
    with pytest.warns(RuntimeWarning, match=r"no solution for 2 of 4 rows \(rows 1, 3\)"):
        oo.derive_inverse(lp).forward(np.zeros((4, 1)), U)
