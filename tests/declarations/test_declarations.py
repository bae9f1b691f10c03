"""Symbolic declarations: what they accept, what they refuse and why."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import ohio_opt as oo
from ohio_opt.errors import DeclarationError


@pytest.mark.parametrize("kind", [ca.SX, ca.MX])
def test_dynamics_step_matches_numpy(kind):
    A = np.array([[1.0, 0.1], [0.0, 0.9]])
    B = np.array([[0.0], [0.1]])
    s, a = kind.sym("s", 2), kind.sym("a", 1)
    dyn = oo.Dynamics(state=s, action=a, next_state=ca.mtimes(ca.DM(A), s) + ca.mtimes(ca.DM(B), a))
    S = np.random.default_rng(0).standard_normal((7, 2))
    U = np.random.default_rng(1).standard_normal((7, 1))
    np.testing.assert_allclose(dyn.step(S, U), S @ A.T + U @ B.T, atol=1e-14)


def test_linear_constructor_with_offset():
    dyn = oo.Dynamics.linear(np.eye(2), [[1.0], [0.0]], c=[0.5, -0.5])
    out = dyn.step(np.zeros((1, 2)), np.ones((1, 1)))
    np.testing.assert_allclose(out, [[1.5, -0.5]])


def test_from_ode_rk4_is_fourth_order():
    s, a = ca.SX.sym("s", 1), ca.SX.sym("a", 1)
    # ds/dt = -s: exact solution s0 * exp(-dt).
    exact = np.exp(-0.1)
    errs = []
    for sub in (1, 2):
        dyn = oo.Dynamics.from_ode(s, a, -s + 0 * a, dt=0.1, substeps=sub)
        errs.append(abs(float(dyn.step([[1.0]], [[0.0]])[0, 0]) - exact))
    assert errs[1] < errs[0] / 12  # halving the step cuts the error by about 2^4


def test_from_ode_euler():
    s, a = ca.SX.sym("s", 1), ca.SX.sym("a", 1)
    dyn = oo.Dynamics.from_ode(s, a, a, dt=0.5, integrator="euler")
    np.testing.assert_allclose(dyn.step([[1.0]], [[2.0]]), [[2.0]])


def test_explicit_policy_evaluate_batched():
    s, u = ca.SX.sym("s", 2), ca.SX.sym("u", 2)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=ca.DM([[1.0, 2.0]]) @ (s - u))
    S = np.arange(6.0).reshape(3, 2)
    G = np.ones((3, 2))
    np.testing.assert_allclose(pol.evaluate(S, G)[:, 0], (S - G) @ [1.0, 2.0])


def test_explicit_policy_params_are_declared_inputs():
    s, u, k = ca.SX.sym("s", 1), ca.SX.sym("u", 1), ca.SX.sym("k", 1)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=k * (s - u), params=k)
    out = pol.evaluate([[1.0], [2.0]], [[0.0], [0.0]], params=[[3.0], [4.0]])
    np.testing.assert_allclose(out[:, 0], [3.0, 8.0])


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda s, u, a: oo.ExplicitPolicy(state=s * 2, goal=u, action=u), "pure symbols"),
        (
            lambda s, u, a: oo.ExplicitPolicy(state=s, goal=u, action=s * 2),
            "does not depend on the goal",
        ),
        (
            lambda s, u, a: oo.ExplicitPolicy(state=s, goal=u, action=u + ca.SX.sym("z")),
            "not declared",
        ),
        (lambda s, u, a: oo.ExplicitPolicy(state=np.zeros(2), goal=u, action=u), "CasADi symbol"),
        (
            lambda s, u, a: oo.Dynamics(state=s, action=a, next_state=a),
            "has 1 elements but state has 2",
        ),
        (
            lambda s, u, a: oo.Dynamics(state=s, action=a, next_state=ca.MX.sym("m", 2)),
            "mixes SX and MX",
        ),
        (
            lambda s, u, a: oo.ExplicitPolicy(state=ca.SX.sym("M", 2, 2), goal=u, action=u),
            "column vector",
        ),
        (lambda s, u, a: oo.Dynamics.from_ode(s, a, s, dt=-1.0), "positive"),
        (lambda s, u, a: oo.Dynamics.from_ode(s, a, s, dt=0.1, integrator="cvode"), "integrator"),
        (lambda s, u, a: oo.Dynamics.linear(np.ones((2, 3)), np.ones((2, 1))), "square"),
    ],
)
def test_declarations_refuse_bad_input(build, match):
    s, u, a = ca.SX.sym("s", 2), ca.SX.sym("u", 2), ca.SX.sym("a", 1)
    with pytest.raises(DeclarationError, match=match):
        build(s, u, a)


def test_declarations_are_immutable():
    s, u = ca.SX.sym("s", 1), ca.SX.sym("u", 1)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=s - u)
    with pytest.raises(AttributeError):
        pol.goal = ca.SX.sym("v", 1)  # type: ignore[misc]


def test_implicit_policy_parses_comparisons_and_classifies():
    q, qh, f = ca.SX.sym("q", 2), ca.SX.sym("qh", 2), ca.SX.sym("f", 2)
    lp = oo.ImplicitPolicy(
        state=q,
        goal=qh,
        action=f,
        objective=ca.sum1(f),
        constraints=[q + ca.vertcat(f[1] - f[0], f[0] - f[1]) >= qh, f >= 0, f[0] == qh[0]],
    )
    lo, hi = lp.constraint_bounds
    assert lp.constraint_expr.shape[0] == 5
    assert list(hi) == [0, 0, 0, 0, 0] and list(lo[:4]) == [-np.inf] * 4 and lo[4] == 0
    assert lp.problem_class == "lp"
    qp = oo.ImplicitPolicy(
        state=q, goal=qh, action=f, objective=ca.sumsqr(f - qh), constraints=[f <= 1]
    )
    assert qp.problem_class == "qp"
    nlp = oo.ImplicitPolicy(
        state=q, goal=qh, action=f, objective=ca.sum1(ca.exp(f - qh)), constraints=[]
    )
    assert nlp.problem_class == "nlp"


@pytest.mark.parametrize("kind", [ca.SX, ca.MX])
def test_implicit_policy_refuses_bad_constraints(kind):
    q, qh, f = kind.sym("q", 2), kind.sym("qh", 2), kind.sym("f", 2)
    with pytest.raises(DeclarationError, match="list of CasADi comparisons"):
        oo.ImplicitPolicy(state=q, goal=qh, action=f, objective=ca.sum1(f), constraints=f >= 0)
    with pytest.raises(DeclarationError, match="not a comparison"):
        oo.ImplicitPolicy(state=q, goal=qh, action=f, objective=ca.sum1(f), constraints=[f + qh])
    with pytest.raises(DeclarationError, match="Python bool"):
        oo.ImplicitPolicy(state=q, goal=qh, action=f, objective=ca.sum1(f), constraints=[True])
    with pytest.raises(DeclarationError, match="depend on the goal"):
        oo.ImplicitPolicy(state=q, goal=qh, action=f, objective=ca.sum1(f), constraints=[f >= q])
    with pytest.raises(DeclarationError, match="scalar"):
        oo.ImplicitPolicy(state=q, goal=qh, action=f, objective=f, constraints=[f >= qh])


@pytest.mark.parametrize("kind", [ca.SX, ca.MX])
def test_shared_symbols_are_refused_for_both_kinds(kind):
    s, u, a = kind.sym("s", 2), kind.sym("u", 2), kind.sym("a", 1)
    with pytest.raises(DeclarationError, match="state and goal share the symbol"):
        oo.ExplicitPolicy(state=s, goal=s, action=ca.sum1(s))
    with pytest.raises(DeclarationError, match=r"state and params\[0\] share"):
        oo.Dynamics(state=s, action=a, next_state=s + a, params=[s])
    with pytest.raises(DeclarationError, match="twice"):
        oo.ExplicitPolicy(state=s, goal=ca.vertcat(u, u), action=ca.sum1(u))


@pytest.mark.parametrize("kind", [ca.SX, ca.MX])
def test_finite_constant_check_finds_nan_and_misplaced_inf(kind):
    from ohio_opt.declarations import check_finite_constants

    s, u = kind.sym("s", 2), kind.sym("u", 2)
    good = ca.DM([[-1.0, -1.2]]) @ (s - u)
    # An unbounded clip is a legitimate use of inf; a NaN anywhere is not.
    check_finite_constants(oo.ExplicitPolicy(state=s, goal=u, action=ca.fmin(good, np.inf)),
                           "policy")
    for bad, what in [(ca.DM([[np.nan, 1.0]]) @ (s - u), "nan"),
                      (good + ca.DM([np.inf]), "inf"),
                      (ca.fmin(good, np.nan), "nan")]:
        with pytest.raises(DeclarationError, match=rf"policy \(ExplicitPolicy\).*\({what}\)"):
            check_finite_constants(oo.ExplicitPolicy(state=s, goal=u, action=bad), "policy")


def test_from_ode_accepts_numpy_scalars_and_matches_float():
    s, a = ca.SX.sym("s", 2), ca.SX.sym("a", 1)
    rhs = ca.vertcat(s[1], -s[0] + a[0])
    ref = oo.Dynamics.from_ode(s, a, rhs, dt=0.05)
    x, act = np.array([[0.3, -0.1]]), np.array([[0.2]])
    for dt in (np.float32(0.05), np.float64(0.05)):
        got = oo.Dynamics.from_ode(s, a, rhs, dt=dt).step(x, act)
        np.testing.assert_allclose(got, ref.step(x, act), rtol=1e-6)
