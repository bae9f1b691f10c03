"""Numerical inverses on a saturated controller over nonlinear dynamics."""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from systems import saturated_pendulum

import ohio_opt as oo
from ohio_opt.errors import ConvergenceWarning


def _data(inv, rng, n=60):
    S = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-2, 2, n)])
    U = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1, 1, n)])
    return S, U, inv.forward(S, U)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), horizon=st.integers(1, 4))
def test_gauss_newton_round_trip_saturated_pendulum(seed, horizon):
    """Every recovered goal reproduces the observed state after the horizon."""
    pol, dyn = saturated_pendulum()
    inv = oo.derive_inverse(pol, dyn, horizon=horizon)
    assert inv.method == "gauss_newton"
    rng = np.random.default_rng(seed)
    S, _, target = _data(inv, rng)
    res = inv.solve(S, target)
    reproduced = inv.forward(S, res.goals)
    err = np.linalg.norm(reproduced - target, axis=1)
    np.testing.assert_allclose(err, res.residual, atol=1e-12)
    assert np.all(err[res.converged] <= 1e-6 * (1 + np.linalg.norm(target[res.converged], axis=1)))
    # Reachable targets (they came from some goal) are recovered for nearly all transitions.
    assert res.converged.mean() >= 0.95


def test_cem_fallback_rescues_fully_saturated_starts():
    """Started deep in saturation the Jacobian is zero; the CEM fallback finds the goal."""
    pol, dyn = saturated_pendulum(limit=0.5)
    # The single start alone (no multi-start, which would find these goals too).
    inv_plain = oo.derive_inverse(pol, dyn, horizon=2, fallback=None, init="zeros",
                                  multistart="off")
    inv = oo.derive_inverse(pol, dyn, horizon=2, init="zeros", lower=-1, upper=1,
                            multistart="off")
    S = np.zeros((6, 2))
    # Goals whose actions saturate at the start, but are distinguishable by the state.
    U = np.array([[0.05, 0.0], [-0.05, 0.1], [0.03, -0.1], [0.0, 0.08], [0.02, 0.02],
                  [-0.04, -0.02]])
    target = inv.forward(S, U)
    init = np.full((6, 2), 0.4)  # saturated: K (s - u) = 6 * 0.4 + 2 * 0.4 = 3.2 > 0.5
    plain = inv_plain.solve(S, target, init=init)
    assert not plain.converged.any()
    res = inv.solve(S, target, init=init)
    assert res.fallback_used.any()
    assert res.residual.max() < 1e-4
    assert (res.residual < plain.residual).all()


def test_adam_matches_the_recipe_and_stops_early(rng):
    pol, dyn = saturated_pendulum()
    inv = oo.derive_inverse(pol, dyn, horizon=2, method="adam", max_iterations=3000)
    assert inv.settings.learning_rate == 0.01 and inv.settings.check_every == 10
    S, U, target = _data(inv, rng, 20)
    res = inv.solve(S, target)
    assert res.iterations.max() <= 3000
    assert np.median(res.residual) < 0.05
    gn = oo.derive_inverse(pol, dyn, horizon=2).solve(S, target)
    assert np.median(gn.residual) <= np.median(res.residual)


def test_cem_alone_solves_small_problems(rng):
    pol, dyn = saturated_pendulum()
    inv = oo.derive_inverse(pol, dyn, horizon=1, method="cem", lower=-2, upper=2, seed=3)
    S, U, target = _data(inv, rng, 15)
    res = inv.solve(S, target)
    assert np.median(res.residual) < 1e-3
    again = inv.solve(S, target)
    np.testing.assert_array_equal(again.goals, res.goals)  # seeded: reproducible


def test_box_bounds_are_respected(rng):
    pol, dyn = saturated_pendulum()
    inv = oo.derive_inverse(pol, dyn, horizon=1, lower=[-0.5, -0.5], upper=[0.5, 0.5])
    S, U, target = _data(inv, rng, 30)
    res = inv.solve(S, target)
    assert res.goals.min() >= -0.5 - 1e-12 and res.goals.max() <= 0.5 + 1e-12
    inside = np.all(np.abs(U) <= 0.5, axis=1)
    assert res.converged[inside].mean() >= 0.9


def test_init_options(rng):
    pol, dyn = saturated_pendulum()
    S, U = rng.standard_normal((5, 2)) * 0.3, rng.standard_normal((5, 2)) * 0.3
    inv = oo.derive_inverse(pol, dyn, horizon=1, max_iterations=1, fallback=None)
    target = inv.forward(S, U)
    # One iteration from the true goal stays at the true goal.
    res = inv.solve(S, target, init=U)
    np.testing.assert_allclose(res.goals, U, atol=1e-12)
    assert res.converged.all() and (res.iterations == 0).all()


def test_unicycle_observed_action_nonlinear(rng):
    """Observed-action case of a nonlinear (trigonometric) controller."""
    s, u = ca.SX.sym("s", 3), ca.SX.sym("u", 2)
    dx, dy = u[0] - s[0], u[1] - s[1]
    heading = ca.atan2(dy, dx) - s[2]
    v = 1.5 * ca.tanh(ca.sqrt(dx**2 + dy**2 + 1e-9))
    w = 2.0 * ca.tanh(ca.sin(heading))
    pol = oo.ExplicitPolicy(state=s, goal=u, action=ca.vertcat(v, w))
    inv = oo.derive_inverse(pol)
    assert inv.method == "gauss_newton"
    S = np.column_stack([rng.uniform(-1, 1, (40, 2)), rng.uniform(-0.5, 0.5, 40)])
    U = S[:, :2] + rng.uniform(0.3, 1.0, (40, 2)) * rng.choice([-1, 1], (40, 2))
    acts = pol.evaluate(S, U)
    res = inv.solve(S, actions=acts, init=S[:, :2] + 0.1)
    np.testing.assert_allclose(pol.evaluate(S, res.goals)[res.converged], acts[res.converged],
                               atol=1e-5)
    assert res.converged.mean() >= 0.9


@pytest.mark.parametrize("method", ["gauss_newton", "adam", "cem"])
def test_numerical_methods_agree_on_linear_maps(method, rng):
    """On an affine map every method must find the analytic answer (up to its tolerance)."""
    A, B = np.array([[1.0, 0.5], [0.0, 1.0]]), np.array([[0.125, 0.0], [0.5, 0.3]])
    dyn = oo.Dynamics.linear(A, B)
    s, u = dyn.state, ca.SX.sym("u", 2)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=ca.DM([[-1.0, -0.5], [0.2, -1.0]]) @ (s - u))
    opts = {"lower": -3, "upper": 3} if method == "cem" else {}
    inv = oo.derive_inverse(pol, dyn, horizon=1, method=method, **opts)
    n = 100 if method == "cem" else 10
    S, U = rng.uniform(-1, 1, (n, 2)), rng.uniform(-1, 1, (n, 2))
    target = inv.forward(S, U)
    res = inv.solve(S, target)
    if method == "adam":
        # The research code's recipe stops early: it gets close, not exact.
        assert np.median(res.residual) < 1e-2
    elif method == "cem":
        # Paper's stopping rule (4 stale iterations) may stop a few transitions early.
        assert np.mean(np.all(np.abs(res.goals - U) < 1e-3, axis=1)) >= 0.8
    else:
        np.testing.assert_allclose(res.goals, U, atol=1e-7)


# ----------------------------------------------------------------- identifiability (rank)


def cart_pole(dt=0.02):
    """Cart-pole (x, x', theta, theta') under a clipped state-feedback tracking a 4-D goal."""
    s, u, a = ca.SX.sym("s", 4), ca.SX.sym("u", 4), ca.SX.sym("a", 1)
    mc, mp, length, g = 1.0, 0.1, 0.5, 9.81
    th, thd = s[2], s[3]
    tmp = (a[0] + mp * length * thd**2 * ca.sin(th)) / (mc + mp)
    thdd = (g * ca.sin(th) - ca.cos(th) * tmp) / (
        length * (4.0 / 3.0 - mp * ca.cos(th) ** 2 / (mc + mp)))
    xdd = tmp - mp * length * thdd * ca.cos(th) / (mc + mp)
    dyn = oo.Dynamics.from_ode(s, a, ca.vertcat(s[1], xdd, thd, thdd), dt=np.float32(dt))
    K = ca.DM([[1.0, 1.5, 18.0, 3.0]])
    pol = oo.ExplicitPolicy(state=s, goal=u, action=ca.fmin(ca.fmax(K @ (s - u), -10), 10))
    return pol, dyn


@pytest.mark.parametrize("method", ["gauss_newton", "adam", "cem"])
def test_cart_pole_one_input_four_dim_goal_is_rank_one(method, rng):
    """One force, a 4-D goal: at most one goal direction is seen, whatever the method."""
    pol, dyn = cart_pole()
    inv = oo.derive_inverse(pol, dyn, horizon=2, method=method)
    n = 12
    S = 0.05 * rng.standard_normal((n, 4))
    U = 0.05 * rng.standard_normal((n, 4))
    target = inv.forward(S, U)
    with pytest.warns(oo.IdentifiabilityWarning, match=rf"{n} of {n} transitions.*rank 1 < 4"
                      r".*keep the starting goal") as record:
        res = inv.solve(S, target)
    assert sum(issubclass(w.category, oo.IdentifiabilityWarning) for w in record) == 1
    assert res.rank.shape == (n,) and (res.rank == 1).all()
    if method == "gauss_newton":
        assert res.converged.all()
        # Reproduced to rounding, yet far from the true goals in the unseen directions.
        np.testing.assert_allclose(inv.forward(S, res.goals), target, atol=1e-9)
        assert np.abs(res.goals - U).max() > 1e-2


def test_identified_nonlinear_goal_does_not_warn(rng):
    """A scalar goal (the angle) of the saturated pendulum: rank 1 == n_goal, no warning."""
    s, u, a = ca.SX.sym("s", 2), ca.SX.sym("u", 1), ca.SX.sym("a", 1)
    omega_next = s[1] + 0.05 * (-9.81 * ca.sin(s[0]) + a[0])
    dyn = oo.Dynamics(state=s, action=a, next_state=ca.vertcat(s[0] + 0.05 * omega_next,
                                                               omega_next))
    pol = oo.ExplicitPolicy(state=s, goal=u, action=ca.fmin(ca.fmax(
        -6.0 * (s[0] - u[0]) - 2.0 * s[1], -2.0), 2.0))
    S = 0.1 * rng.standard_normal((30, 2))
    U = 0.1 * rng.standard_normal((30, 1))
    for method in ("gauss_newton", "adam", "cem"):
        inv = oo.derive_inverse(pol, dyn, method=method)
        with warnings.catch_warnings():
            warnings.simplefilter("error", oo.IdentifiabilityWarning)
            # CEM may stop short of the tolerance on a few rows: that is said apart (a
            # ConvergenceWarning), not as an undetermined goal.
            if method == "cem":
                warnings.simplefilter("ignore", ConvergenceWarning)
            res = inv.solve(S, inv.forward(S, U))
        assert (res.rank == 1).all(), method


def test_saturated_transitions_have_rank_zero():
    """Deep in saturation the action ignores the goal: rank 0, reported per transition."""
    pol, dyn = saturated_pendulum(limit=0.5)
    inv = oo.derive_inverse(pol, dyn, fallback=None, init="zeros", max_iterations=1)
    S = np.array([[0.0, 0.0], [3.0, 3.0]])  # the second is saturated at u = 0
    target = inv.forward(S, np.zeros((2, 2)))
    with pytest.warns(oo.IdentifiabilityWarning, match="rank 0.*saturates"):
        res = inv.solve(S, target)
    np.testing.assert_array_equal(res.rank, [1, 0])


def _lp_policies():
    s, u, a = ca.SX.sym("s", 1), ca.SX.sym("u", 2), ca.SX.sym("a", 2)
    # Each goal component bounds its own action: both are seen.
    full = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=-ca.sum1(a) + 0 * s[0],
                             constraints=[a <= u, a >= 0])
    # Only the sum of the goal's components bounds the actions.
    low = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=-a[0] - 2 * a[1] + 0 * s[0],
                            constraints=[a[0] + a[1] <= u[0] + u[1], a >= 0, a[0] <= 5])
    return full, low


def test_dual_lp_rank_of_the_tight_constraints(rng):
    full, low = _lp_policies()
    S = rng.standard_normal((8, 1))
    U = rng.uniform(0.5, 2.0, (8, 2))
    inv = oo.derive_inverse(full)
    assert inv.method == "dual_lp"
    with warnings.catch_warnings():
        warnings.simplefilter("error", oo.IdentifiabilityWarning)
        res = inv.solve(S, actions=inv.forward(S, U))
    assert (res.rank == 2).all()
    inv = oo.derive_inverse(low)
    with pytest.warns(oo.IdentifiabilityWarning, match="8 of 8.*tight at the observed action"
                      ".*rank 1 < 2"):
        res = inv.solve(S, actions=inv.forward(S, U))
    assert res.converged.all() and (res.rank == 1).all()


def test_kkt_rank_comes_from_the_sensitivities(rng):
    """A QP tracking u0 + u1 with one action: rank 1 through the KKT sensitivities."""
    s, u, a = ca.SX.sym("s", 1), ca.SX.sym("u", 2), ca.SX.sym("a", 1)
    pol = oo.ImplicitPolicy(state=s, goal=u, action=a,
                            objective=(a[0] - u[0] - u[1] - s[0]) ** 2,
                            constraints=[a <= 10, a >= -10])
    inv = oo.derive_inverse(pol)
    assert inv.method == "kkt"
    S, U = rng.standard_normal((6, 1)), 0.5 * rng.standard_normal((6, 2))
    with pytest.warns(oo.IdentifiabilityWarning, match="6 of 6.*rank 1 < 2"):
        res = inv.solve(S, actions=inv.forward(S, U))
    assert res.converged.all() and (res.rank == 1).all()


@pytest.mark.parametrize("method", ["cem", "gauss_newton"])
def test_sampled_goals_do_not_depend_on_the_batch_they_are_solved_in(method):
    """CEM's noise is keyed to each transition's data: solving in chunks gives the same bits
    (relabelling in any chunking, and resumed runs, match an uninterrupted run)."""
    pol, dyn = saturated_pendulum(limit=1.0)
    inv = oo.derive_inverse(pol, dyn, horizon=3, method=method, lower=-3, upper=3)
    rng = np.random.default_rng(4)
    S = np.column_stack([rng.uniform(-1, 1, 40), rng.uniform(-2, 2, 40)])
    # Noisy data from saturating goals: windows no goal reproduces exactly.
    target = inv.forward(S, rng.uniform(-3, 3, (40, 2))) + 0.05 * rng.standard_normal((40, 2))
    whole = inv.solve(S, target)
    if method == "gauss_newton":
        assert whole.fallback_used.any()  # the saturated windows go through CEM
    parts = [inv.solve(S[i:j], target[i:j]) for i, j in ((0, 7), (7, 8), (8, 40))]
    np.testing.assert_array_equal(np.vstack([p.goals for p in parts]), whole.goals)
    reversed_order = inv.solve(S[::-1], target[::-1])
    np.testing.assert_array_equal(reversed_order.goals[::-1], whole.goals)
    # A different seed draws different samples.
    if method == "cem":
        other = oo.derive_inverse(pol, dyn, horizon=3, method="cem", lower=-3, upper=3, seed=1)
        assert not np.array_equal(other.solve(S, target).goals, whole.goals)


def _clipped_tracker():
    """``a = clip(2 (g - s), -1, 1)``: from ``g = 0`` every action with ``s > 0.5`` is
    clipped at -1 and Gauss-Newton sees a zero gradient."""
    s, g = ca.SX.sym("s"), ca.SX.sym("g")
    return oo.ExplicitPolicy(state=s, goal=g, action=ca.fmin(ca.fmax(2 * (g - s), -1), 1))


@pytest.mark.filterwarnings("ignore::ohio_opt.IdentifiabilityWarning")
def test_gauss_newton_restarts_leave_the_saturated_plateau():
    rng = np.random.default_rng(0)
    S = rng.uniform(0.6, 1.0, (40, 1))
    truth = S + rng.uniform(-0.4, 0.4, (40, 1))
    A = np.clip(2 * (truth - S), -1, 1)
    pol = _clipped_tracker()
    kw = dict(method="gauss_newton", lower=-1.5, upper=1.5, fallback=None, multistart="off")
    stalled = oo.derive_inverse(pol, **kw).solve(S, actions=A)
    assert not stalled.converged.any()  # zero gradient at the zero start
    inv = oo.derive_inverse(pol, restarts=8, **kw)
    res = inv.solve(S, actions=A)
    assert res.converged.mean() >= 0.85
    np.testing.assert_allclose(res.goals[res.converged], truth[res.converged], atol=1e-9)
    # Each transition's draws are keyed to its data: any chunking gives the same bits.
    parts = [inv.solve(S[i:j], actions=A[i:j]) for i, j in ((0, 5), (5, 6), (6, 40))]
    np.testing.assert_array_equal(np.vstack([p.goals for p in parts]), res.goals)
    np.testing.assert_array_equal(np.concatenate([p.iterations for p in parts]), res.iterations)
    other = oo.derive_inverse(pol, restarts=8, seed=3, **kw).solve(S, actions=A)
    assert not np.array_equal(other.iterations, res.iterations)


@pytest.mark.parametrize(
    "kwargs, match",
    [({"restarts": -1}, "restarts"), ({"restarts": 1.5}, "restarts"),
     ({"restarts": 2, "lower": None}, "finite lower= and upper="),
     ({"seed": -2}, "seed")],
)
def test_gauss_newton_restarts_refused(kwargs, match):
    kw = {"method": "gauss_newton", "lower": -1.0, "upper": 1.0, **kwargs}
    with pytest.raises(oo.InputError, match=match):
        oo.derive_inverse(_clipped_tracker(), **kw)
