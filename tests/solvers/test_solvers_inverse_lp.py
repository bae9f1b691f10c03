"""Inverse LP: recovered goals make the observed solutions feasible and optimal."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from solver_checks import min_cost_flow_lp, rebalancing_lp

from ohio_opt.solvers import (
    InverseLP,
    InverseLPSettings,
    LinearProgram,
    SolverInputError,
    Status,
)


@pytest.mark.parametrize("seed", range(3))
def test_inverse_lp_on_random_min_cost_flow(seed: int) -> None:
    """Forward: min c'f  s.t.  inc f <= b0 + u (net outflow bounded by goals), f <= cap."""
    rng = np.random.default_rng(seed)
    nodes = 10
    t, h, cost, cap, inc = min_cost_flow_lp(rng, nodes, 20)
    E = t.size
    A = sp.vstack([inc, sp.eye(E)]).tocsr()
    B = sp.vstack([sp.eye(nodes), sp.csr_matrix((E, nodes))]).tocsr()
    N = 12
    b0 = np.concatenate([np.zeros(nodes), cap])
    # Random goals: demands at some nodes force flow through the graph.
    U = rng.integers(-6, 7, (N, nodes)).astype(float)
    U[:, -1] = 10.0
    costs = cost + rng.integers(0, 3, (N, E))  # per-instance costs
    fwd = LinearProgram(cost, A_ub=A, b_ub=b0 + (B @ U[0]))
    X = np.full((N, E), np.nan)
    for i in range(N):
        r = fwd.solve(c=costs[i], b_ub=b0 + B @ U[i])
        X[i] = r.x if r.status is Status.OPTIMAL else np.nan
    solved = np.isfinite(X).all(axis=1)
    assert solved.sum() >= 6
    X, costs, U = X[solved], costs[solved], U[solved]
    inv = InverseLP(A, B)
    res = inv.solve(X, c=costs, b0_ub=b0)
    assert res.converged.all(), res.residual
    assert (res.method == "tight").all()
    np.testing.assert_allclose(res.residual, 0.0, atol=1e-7)
    for i in range(len(X)):
        again = fwd.solve(c=costs[i], b_ub=b0 + B @ res.u[i])
        assert again.status is Status.OPTIMAL
        assert again.objective == pytest.approx(costs[i] @ X[i], abs=1e-7)
        assert np.all(A @ X[i] <= b0 + B @ res.u[i] + 1e-9)
    # The dual certificate is valid: lam >= 0 and reduced costs >= 0.
    assert np.all(res.duals_ub >= -1e-9) and np.all(res.reduced_costs >= -1e-7)


def test_inverse_lp_on_rebalancing_recovers_goals_exactly_feasible() -> None:
    rng = np.random.default_rng(4)
    n = 9
    c, A, q, qhat = rebalancing_lp(n, rng)
    B = sp.vstack([-sp.eye(n), sp.csr_matrix((n, n))]).tocsr()
    N = 15
    Q = rng.integers(0, 30, (N, n)).astype(float)
    Qhat = np.array([rng.multinomial(int(qi.sum() * 0.8), np.ones(n) / n) for qi in Q], float)
    fwd = LinearProgram(c, A_ub=A, b_ub=np.concatenate([q - qhat, q]))
    X = fwd.solve_many(b_ub=np.hstack([Q - Qhat, Q])).x
    res = InverseLP(A, B).solve(X, c=c, b0_ub=np.hstack([Q, Q]))
    assert res.converged.all()
    again = fwd.solve_many(b_ub=np.hstack([Q - res.u, Q]))
    np.testing.assert_allclose(again.objective, X @ c, atol=1e-7)


def test_inverse_lp_general_formulation_with_shared_goal() -> None:
    """One goal u raises two rows at once: the tight system is inconsistent."""
    # min -x1 - x2  s.t.  x1 <= 1 + u,  x2 <= 2 + u,  x1 + x2 <= 10, x >= 0.
    A = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    B = np.array([[1.0], [1.0], [0.0]])
    b0 = np.array([1.0, 2.0, 10.0])
    c = np.array([-1.0, 0.0])  # x2 is free of cost: any x2 <= 2 + u is optimal
    x_obs = np.array([2.5, 1.0])  # x1 tight needs u = 1.5, x2 tight would need u = -1
    inv = InverseLP(A, B)
    res = inv.solve(x_obs, c=c, b0_ub=b0)
    assert res.method[0] == "alternating_lp"
    assert res.converged[0]
    assert res.u[0, 0] == pytest.approx(1.5)
    r = LinearProgram(c, A_ub=A, b_ub=b0 + B @ res.u[0]).solve()
    assert r.objective == pytest.approx(c @ x_obs, abs=1e-8)
    # An observation that no u can make optimal: x1 interior but not x2 (u is shared).
    bad = inv.solve(np.array([1.0, 3.5]), c=[-1.0, -1.0], b0_ub=b0)
    assert not bad.converged[0] and bad.residual[0] > 1e-3


def test_inverse_lp_flags_infeasible_observations_and_validates_input() -> None:
    A = np.array([[1.0, 1.0]])
    B = np.zeros((1, 1))  # u does not enter: x1 + x2 <= 1 cannot be relaxed
    inv = InverseLP(A, B, A_eq=np.zeros((0, 2)), B_eq=np.zeros((0, 1)))
    res = inv.solve(np.array([[2.0, 2.0], [0.5, 0.5], [np.nan, 0.0]]), c=[-1.0, -1.0],
                    b0_ub=[1.0])
    assert not res.converged[0] and res.primal_violation[0] == pytest.approx(3.0)
    assert res.converged[1]
    assert res.status[2] is Status.INVALID_INPUT and not res.converged[2]
    with pytest.raises(SolverInputError, match="B_ub has 2 rows but A_ub has 1"):
        InverseLP(A, np.zeros((2, 1)))
    with pytest.raises(SolverInputError, match=r"x_obs must have shape \(N, 2\)"):
        inv.solve(np.zeros((3, 5)), c=[1.0, 1.0])
    with pytest.raises(SolverInputError, match="give A_eq and B_eq together"):
        InverseLP(A, np.zeros((1, 1)), A_eq=np.ones((1, 2)))


def test_inverse_lp_with_equality_rows_recovers_supplies() -> None:
    """Forward: min c'f  s.t.  inc f = u (node supplies are the goals), f <= cap."""
    rng = np.random.default_rng(7)
    nodes = 8
    t, h, cost, cap, inc = min_cost_flow_lp(rng, nodes, 14)
    E = t.size
    u_true = rng.integers(-3, 4, nodes).astype(float)
    u_true[-1] -= u_true.sum()
    fwd = LinearProgram(cost, A_ub=sp.eye(E), b_ub=cap, A_eq=inc, b_eq=u_true)
    r = fwd.solve()
    assert r.status is Status.OPTIMAL
    inv = InverseLP(sp.eye(E), sp.csr_matrix((E, nodes)), A_eq=inc, B_eq=sp.eye(nodes))
    res = inv.solve(r.x, c=cost, b0_ub=cap, b0_eq=np.zeros(nodes))
    assert res.converged[0] and res.method[0] == "tight"
    np.testing.assert_allclose(res.u[0], u_true, atol=1e-9)
    assert res.residual[0] == pytest.approx(0.0, abs=1e-8)


def test_inverse_lp_goal_bounds_use_the_general_formulation() -> None:
    # min -x  s.t.  x <= u,  x >= 0; observed x* = 2.
    A, B = np.array([[1.0]]), np.array([[1.0]])
    fits = InverseLP(A, B, u_lower=0.0, u_upper=5.0).solve([2.0], c=[-1.0])
    assert fits.method[0] == "tight" and fits.converged[0]
    assert fits.u[0, 0] == pytest.approx(2.0)
    too_low = InverseLP(A, B, u_upper=1.0).solve([2.0], c=[-1.0])
    assert too_low.method[0] == "alternating_lp"
    assert too_low.status[0] is Status.INFEASIBLE and not too_low.converged[0]
    too_high = InverseLP(A, B, u_lower=3.0).solve([2.0], c=[-1.0])
    assert too_high.status[0] is Status.OPTIMAL and not too_high.converged[0]
    assert too_high.u[0, 0] == pytest.approx(3.0)
    assert too_high.duality_gap[0] == pytest.approx(1.0)  # gap: x could reach 3
    assert too_high.residual[0] == pytest.approx(1.0 / 3.0)  # relative to 1 + |c^T x*|


def _random_flow_batch(seed: int, N: int = 40):
    rng = np.random.default_rng(seed)
    nodes = 8
    t, h, cost, cap, inc = min_cost_flow_lp(rng, nodes, 16)
    E = t.size
    A = sp.vstack([inc, sp.eye(E)]).tocsr()
    B = sp.vstack([sp.eye(nodes), sp.csr_matrix((E, nodes))]).tocsr()
    b0 = np.concatenate([np.zeros(nodes), cap])
    U = rng.integers(-6, 7, (N, nodes)).astype(float)
    U[:, -1] = 10.0
    costs = cost + rng.uniform(0, 3, (N, E))
    fwd = LinearProgram(cost, A_ub=A, b_ub=b0)
    sol = fwd.solve_many(c=costs, b_ub=b0 + U @ B.T)
    ok = sol.ok
    return A, B, b0, sol.x[ok], costs[ok]


@pytest.mark.parametrize("seed", range(2))
def test_closed_form_certificates_match_the_lp_path(seed: int) -> None:
    A, B, b0, X, costs = _random_flow_batch(seed)
    # Perturb some observations off optimality: those need the LP path and must agree too.
    X = X.copy()
    X[::5] += 0.5
    fast = InverseLP(A, B).solve(X, c=costs, b0_ub=b0)
    ref = InverseLP(A, B, settings=InverseLPSettings(closed_form_certificate=False,
                                                     block_size=7)).solve(
        X, c=costs, b0_ub=b0)
    # Integral flows are often degenerate (more tight rows than flows): those need LPs.
    assert (fast.certificate == "closed_form").any()
    assert (ref.certificate == "lp").all()
    np.testing.assert_allclose(fast.u, ref.u, atol=1e-9)
    np.testing.assert_allclose(fast.residual, ref.residual, rtol=1e-6, atol=1e-8)
    np.testing.assert_array_equal(fast.converged, ref.converged)
    assert not fast.converged[::5].all() and fast.converged.mean() >= 0.5
    # The closed-form certificates are valid dual solutions.
    cf = fast.certificate == "closed_form"
    assert np.all(fast.duals_ub[cf] >= 0) and np.all(fast.reduced_costs[cf] >= 0)
    np.testing.assert_allclose(
        fast.reduced_costs[cf], costs[cf] + fast.duals_ub[cf] @ A.toarray(), atol=1e-9)


def test_observations_no_goal_reproduces_have_a_positive_residual() -> None:
    """min x s.t. -x <= -u (x >= u), x <= 10: an observed x = 12 is infeasible for all u."""
    A, B = np.array([[-1.0], [1.0]]), np.array([[-1.0], [0.0]])
    res = InverseLP(A, B).solve([[12.0], [4.0], [-1.0]], c=[1.0], b0_ub=[0.0, 10.0])
    assert not res.converged[0] and res.residual[0] == pytest.approx(2.0)
    assert res.converged[1] and res.residual[1] == pytest.approx(0.0, abs=1e-12)
    # A negative entry breaks x >= 0 for every u: it counts in the residual.
    assert not res.converged[2] and res.residual[2] == pytest.approx(1.0)
    assert np.isfinite(res.residual).all()


def test_unbounded_forward_lp_gives_an_infinite_residual() -> None:
    """min c x s.t. x1 - x2 <= u: with c = (1, -1) x2 grows without bound."""
    A, B = np.array([[1.0, -1.0]]), np.array([[1.0]])
    costs = np.array([[1.0, 1.0], [1.0, -1.0], [2.0, 1.0]])
    for block in (1, 8):
        res = InverseLP(A, B, settings=InverseLPSettings(block_size=block)).solve(
            [[0.0, 0.0]] * 3, c=costs)
        assert res.status[1] is Status.UNBOUNDED
        assert res.residual[1] == np.inf and not res.converged[1]
        assert res.converged[[0, 2]].all() and np.isfinite(res.residual[[0, 2]]).all()
