"""NetworkFlow (OR-Tools) and the automatic dispatch of network LPs, cross-checked with
HiGHS."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import linear_sum_assignment
from solver_checks import min_cost_flow_lp, rebalancing_lp

from ohio_opt.solvers import (
    LinearProgram,
    LPResult,
    NetworkFlow,
    NotApplicableError,
    SolverInputError,
    Status,
    complete_graph,
    detect_network,
    network_lp,
    solve_lp_auto,
)


def _balanced_supply(rng: np.random.Generator, nodes: int) -> np.ndarray:
    s = rng.integers(-5, 6, nodes).astype(float)
    s[-1] -= s.sum()
    return s


@pytest.mark.parametrize("seed", range(4))
def test_min_cost_flow_matches_highs(seed: int) -> None:
    rng = np.random.default_rng(seed)
    t, h, cost, cap, inc = min_cost_flow_lp(rng, 12, 25)
    supply = _balanced_supply(rng, 12)
    fr = NetworkFlow(t, h, cost, supply, capacity=cap).solve()
    ref = LinearProgram(cost, A_eq=inc, b_eq=supply, ub=cap).solve()
    assert fr.status is ref.status
    if ref.status is Status.OPTIMAL:
        assert fr.backend == "ortools"
        assert fr.objective == pytest.approx(ref.objective, abs=1e-9)
        np.testing.assert_allclose(inc @ fr.flow, supply, atol=1e-12)
        assert np.all(fr.flow >= 0) and np.all(fr.flow <= cap)
        np.testing.assert_array_equal(fr.flow, np.round(fr.flow))  # integral data, exact


def test_lp_with_incidence_matrix_is_detected_and_dispatched() -> None:
    rng = np.random.default_rng(5)
    t, h, cost, cap, inc = min_cost_flow_lp(rng, 10, 20)
    supply = _balanced_supply(rng, 10)
    net = detect_network(A_eq=inc)
    assert net is not None and net.paired_rows == 0
    r = solve_lp_auto(cost, A_eq=inc, b_eq=supply, ub=cap)
    ref = LinearProgram(cost, A_eq=inc, b_eq=supply, ub=cap).solve()
    assert r.backend == "ortools"
    assert r.objective == pytest.approx(ref.objective, abs=1e-9)
    # Rows written as >= (negated incidence rows) are recognised through row flips.
    A_ub = sp.vstack([inc[:5], -inc[5:]]).tocsr()
    b_ub = np.concatenate([supply[:5], -supply[5:]]) + 1.0
    r2 = solve_lp_auto(cost, A_ub=A_ub, b_ub=b_ub, ub=cap)
    ref2 = LinearProgram(cost, A_ub=A_ub, b_ub=b_ub, ub=cap).solve()
    assert r2.backend == "ortools"
    assert r2.objective == pytest.approx(ref2.objective, abs=1e-9)
    assert np.all(A_ub @ r2.x <= b_ub + 1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_rebalancing_lp_dispatches_to_network_flow(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 8 + 3 * seed
    c, A, q, qhat = rebalancing_lp(n, rng)
    b = np.concatenate([q - qhat, q])
    net = detect_network(A_ub=A)
    assert net is not None and net.paired_rows == n
    r = solve_lp_auto(c, A_ub=A, b_ub=b, network=net)
    ref = LinearProgram(c, A_ub=A, b_ub=b).solve()
    assert r.backend == "ortools"
    assert r.status is Status.OPTIMAL
    assert r.objective == pytest.approx(ref.objective, abs=1e-9)
    assert np.all(A @ r.x <= b + 1e-9) and np.all(r.x >= 0)


def test_rebalancing_with_decimal_costs_is_exact_and_infeasible_goes_to_highs() -> None:
    rng = np.random.default_rng(11)
    c, A, q, qhat = rebalancing_lp(7, rng)
    c = c * 0.25 + 0.01  # two decimals: scaled exactly
    b = np.concatenate([q - qhat, q])
    r = solve_lp_auto(c, A_ub=A, b_ub=b)
    ref = LinearProgram(c, A_ub=A, b_ub=b).solve()
    assert r.backend == "ortools"
    assert r.objective == pytest.approx(ref.objective, abs=1e-9)
    # Irrational-looking costs: OR-Tools cannot be exact, HiGHS solves it.
    r_irr = solve_lp_auto(c * np.pi, A_ub=A, b_ub=b)
    assert r_irr.backend == "highs" and r_irr.status is Status.OPTIMAL
    # Goals above the fleet size: infeasible, decided by HiGHS.
    b_bad = np.concatenate([q - (qhat + 100.0), q])
    assert solve_lp_auto(c, A_ub=A, b_ub=b_bad).status is Status.INFEASIBLE


def test_non_network_lp_is_not_detected() -> None:
    A = np.array([[1.0, 2.0], [1.0, 1.0]])
    assert detect_network(A_ub=A) is None
    A3 = np.array([[1.0, 1.0, 0.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]])  # odd cycle
    assert detect_network(A_ub=A3) is None
    r = solve_lp_auto([-1.0, -1.0], A_ub=A, b_ub=[4.0, 3.0])
    assert r.backend == "highs" and r.objective == pytest.approx(-3.0)


def test_transportation_and_assignment() -> None:
    rng = np.random.default_rng(2)
    cost = rng.integers(1, 50, (6, 6)).astype(float)
    res = NetworkFlow.assignment(cost).solve()
    rows, cols = linear_sum_assignment(cost)
    assert res.objective == pytest.approx(cost[rows, cols].sum())
    assign = res.flow.reshape(6, 6)
    np.testing.assert_allclose(assign.sum(axis=0), 1.0)
    np.testing.assert_allclose(assign.sum(axis=1), 1.0)
    supply, demand = np.array([5.0, 7.0, 3.0]), np.array([4.0, 4.0, 2.0, 3.0])
    tc = rng.integers(1, 9, (3, 4)).astype(float)
    tr = NetworkFlow.transportation(tc, supply, demand).solve()
    f = tr.flow.reshape(3, 4)
    np.testing.assert_allclose(f.sum(axis=0), demand)
    assert np.all(f.sum(axis=1) <= supply + 1e-12)
    import cvxpy as cp

    x = cp.Variable((3, 4), nonneg=True)
    prob = cp.Problem(cp.Minimize(cp.sum(cp.multiply(tc, x))),
                      [cp.sum(x, axis=1) <= supply, cp.sum(x, axis=0) == demand])
    prob.solve(solver=cp.HIGHS)
    assert tr.objective == pytest.approx(prob.value, abs=1e-9)
    with pytest.raises(SolverInputError, match="total supply .* below total demand"):
        NetworkFlow.transportation(tc, supply, demand * 10)


def test_network_flow_errors_and_fallback_switch() -> None:
    with pytest.raises(SolverInputError, match="tail has 2 arcs and head 1"):
        NetworkFlow([0, 1], [1], [1.0, 1.0], [1.0, -1.0])
    net = NetworkFlow([0], [1], [np.sqrt(2)], [1.0, -1.0], fallback=False)
    with pytest.raises(NotApplicableError, match="fallback=True"):
        net.solve()
    ok = NetworkFlow([0], [1], [np.sqrt(2)], [1.0, -1.0]).solve()
    assert ok.backend == "highs" and ok.objective == pytest.approx(np.sqrt(2))
    infeasible = NetworkFlow([0], [1], [1.0], [2.0, -2.0], capacity=[1.0]).solve()
    assert infeasible.status is Status.INFEASIBLE


@pytest.mark.parametrize("seed", range(3))
def test_detection_survives_row_scaling_flips_lower_bounds_and_negative_costs(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    t, h, cost, cap, inc = min_cost_flow_lp(rng, 9, 15)
    supply = _balanced_supply(rng, 9)
    scale = rng.choice([-3.0, -1.0, 0.5, 2.0], size=9)
    A_eq = sp.diags(scale) @ inc
    b_eq = scale * supply
    lb = rng.integers(0, 2, t.size).astype(float)
    c = cost - 5.0  # negative costs on capacitated arcs
    r = solve_lp_auto(c, A_eq=A_eq, b_eq=b_eq, lb=lb, ub=cap)
    ref = LinearProgram(c, A_eq=A_eq, b_eq=b_eq, lb=lb, ub=cap).solve()
    assert r.status is ref.status
    if ref.status is Status.OPTIMAL:
        assert r.backend == "ortools"
        assert r.objective == pytest.approx(ref.objective, abs=1e-9)
        np.testing.assert_allclose(A_eq @ r.x, b_eq, atol=1e-9)
        assert np.all(r.x >= lb - 1e-12) and np.all(r.x <= cap + 1e-12)


# --------------------------------------------------------------------------- reduction


def _complete_graph(
    n: int, rng: np.random.Generator, *, loops: bool = True, shuffle: bool = False
) -> tuple[np.ndarray, np.ndarray, sp.csr_matrix, np.ndarray, np.ndarray]:
    """The rebalancing LP's ``A_ub`` on a complete digraph; with ``shuffle`` the columns
    and rows are permuted and the rows scaled by positive factors. Returns tail, head, the
    matrix, the row permutation and the row scales (``b_ub = scale * b[perm]``)."""
    I, J = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    I, J = I.ravel(), J.ravel()
    if not loops:
        I, J = I[I != J], J[I != J]
    if shuffle:
        cols = rng.permutation(I.size)
        I, J = I[cols], J[cols]
    E = I.size
    k = np.arange(E)
    R1 = sp.csr_matrix((np.r_[np.ones(E), -np.ones(E)], (np.r_[I, J], np.r_[k, k])),
                       shape=(n, E))
    R2 = sp.csr_matrix((np.ones(E), (I, k)), shape=(n, E))
    A = sp.vstack([R1, R2]).tocsr()
    perm, scale = np.arange(2 * n), np.ones(2 * n)
    if shuffle:
        perm = rng.permutation(2 * n)
        scale = rng.choice([0.5, 1.0, 2.0, 4.0], 2 * n)
        A = (sp.diags(scale) @ A[perm]).tocsr()
    return I, J, A, perm, scale


def _metric_costs(I: np.ndarray, J: np.ndarray, n: int, rng: np.random.Generator
                  ) -> np.ndarray:
    """Travel times rounded up: ceil is subadditive, so the triangle inequality holds."""
    pts = rng.uniform(0, 10, (n, 2))
    return np.ceil(np.linalg.norm(pts[I] - pts[J], axis=1) * 3.0)


def _goals(q: np.ndarray, kind: str, rng: np.random.Generator) -> np.ndarray:
    n = q.size
    share = {"surplus": 0.8, "balanced": 1.0, "infeasible": 1.2}[kind]
    return rng.multinomial(int(round(q.sum() * share)), np.ones(n) / n).astype(float)


def _check_against_highs(c: np.ndarray, A: sp.csr_matrix, b: np.ndarray, r: LPResult) -> None:
    ref = LinearProgram(c, A_ub=A, b_ub=b).solve()
    assert r.status is ref.status
    if ref.status is Status.OPTIMAL:
        assert r.objective == pytest.approx(ref.objective, abs=1e-9, rel=1e-12)
        assert r.objective == pytest.approx(c @ r.x, abs=1e-9)
        assert np.all(A @ r.x <= b + 1e-9) and np.all(r.x >= 0)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("kind", ["surplus", "balanced", "infeasible"])
def test_metric_complete_graph_takes_the_transportation_reduction(seed: int, kind: str) -> None:
    rng = np.random.default_rng(200 + seed)
    n = int(rng.integers(4, 16))
    I, J, A, perm, scale = _complete_graph(n, rng, loops=seed % 2 == 0, shuffle=seed >= 2)
    c = _metric_costs(I, J, n, rng)
    net = detect_network(A_ub=A)
    assert net is not None and net.reduction is not None
    red = net.reduction
    assert red.metric(c)
    q = rng.integers(0, 12, n).astype(float)
    qhat = _goals(q, kind, rng)
    b = scale * np.concatenate([q - qhat, q])[perm]
    r = solve_lp_auto(c, A_ub=A, b_ub=b, network=net)
    _check_against_highs(c, A, b, r)
    if kind == "infeasible":
        assert red.last_route == "infeasible" and r.status is Status.INFEASIBLE
        return
    assert red.last_route == "transport" and r.backend == "ortools"
    np.testing.assert_array_equal(r.x, np.round(r.x))  # integral data, exact
    # No transshipment: flow only from surplus (q > qhat) to deficit (q < qhat) nodes.
    used = r.x > 0
    assert np.all(q[I[used]] > qhat[I[used]]) and np.all(q[J[used]] < qhat[J[used]])


def test_reduction_handles_goals_met_decimals_and_irrational_costs() -> None:
    rng = np.random.default_rng(7)
    n = 9
    I, J, A, _, _ = _complete_graph(n, rng)
    c = _metric_costs(I, J, n, rng)
    net = detect_network(A_ub=A)
    assert net is not None and net.reduction is not None
    q = rng.integers(0, 10, n).astype(float)
    # Every goal met already: nothing moves.
    r0 = solve_lp_auto(c, A_ub=A, b_ub=np.concatenate([q - 0.5 * q, q]), network=net)
    assert net.reduction.last_route == "transport" and r0.objective == 0.0
    np.testing.assert_array_equal(r0.x, 0.0)
    qhat = _goals(q, "surplus", rng)
    b = np.concatenate([q - qhat, q])
    # Exact decimals are scaled to integers; "irrational" costs go to HiGHS, still reduced.
    for costs, backend in ((c * 0.25 + 0.01, "ortools"), (c * np.pi, "highs")):
        r = solve_lp_auto(costs, A_ub=A, b_ub=b, network=net)
        assert net.reduction.last_route == "transport" and r.backend == backend
        _check_against_highs(costs, A, b, r)
    # Fractional inventories: the reduced problem is solved with HiGHS.
    bq = np.concatenate([q - qhat * 0.9, q]) + 0.3
    r = solve_lp_auto(np.pi * c, A_ub=A, b_ub=bq, network=net)
    assert net.reduction.last_route == "transport"
    _check_against_highs(np.pi * c, A, bq, r)


def test_non_metric_costs_do_not_take_the_reduction() -> None:
    # Node 1 is idle but holds vehicles: 0 -> 1 -> 2 costs 2, the direct arc 0 -> 2 costs
    # 10. The LP transships through node 1 (using its outflow budget); the transportation
    # problem from {0} to {2} would pay 10 per vehicle.
    I, J, A, _, _ = _complete_graph(3, np.random.default_rng(0), loops=False)
    c = np.full(I.size, 10.0)
    c[(I == 0) & (J == 1)] = 1.0
    c[(I == 1) & (J == 2)] = 1.0
    q, qhat = np.array([2.0, 2.0, 0.0]), np.array([0.0, 2.0, 2.0])
    b = np.concatenate([q - qhat, q])
    net = detect_network(A_ub=A)
    assert net is not None and net.reduction is not None
    assert not net.reduction.metric(c)
    r = solve_lp_auto(c, A_ub=A, b_ub=b, network=net)
    assert net.reduction.last_route == "not_metric" and r.backend == "ortools"
    _check_against_highs(c, A, b, r)
    assert r.objective == pytest.approx(4.0)  # the reduction would give 20
    transport = NetworkFlow.transportation(np.array([[10.0]]), [2.0], [2.0]).solve()
    assert transport.objective == pytest.approx(20.0)
    # Random (non-metric) costs on larger complete graphs: same answers as HiGHS.
    rng = np.random.default_rng(3)
    for n in (6, 11):
        I, J, A, _, _ = _complete_graph(n, rng)
        c = rng.integers(1, 30, I.size).astype(float)
        net = detect_network(A_ub=A)
        assert net is not None and net.reduction is not None
        q = rng.integers(0, 12, n).astype(float)
        for kind in ("surplus", "infeasible"):
            b = np.concatenate([q - _goals(q, kind, rng), q])
            r = solve_lp_auto(c, A_ub=A, b_ub=b, network=net)
            # Feasibility does not depend on the costs, so it is still decided directly.
            assert net.reduction.last_route == (
                "not_metric" if kind == "surplus" else "infeasible")
            _check_against_highs(c, A, b, r)
    # Negative costs are not reduced either.
    assert not net.reduction.metric(c - 40.0)


def test_cost_check_is_cached_and_invalidated_when_costs_change() -> None:
    rng = np.random.default_rng(4)
    n = 8
    I, J, A, _, _ = _complete_graph(n, rng)
    c = _metric_costs(I, J, n, rng)
    q = rng.integers(1, 10, n).astype(float)
    b = np.concatenate([q - _goals(q, "surplus", rng), q])
    net = detect_network(A_ub=A)
    assert net is not None and net.reduction is not None
    red = net.reduction
    calls = []
    original = complete_graph._triangle

    def counting(C: np.ndarray) -> bool:
        calls.append(1)
        return original(C)

    complete_graph._triangle = counting
    try:
        for _ in range(3):
            solve_lp_auto(c, A_ub=A, b_ub=b, network=net)
        assert len(calls) == 1 and red.last_route == "transport"
        # Editing the same array in place breaks the triangle inequality: detected.
        arc = (I == 0) & (J == 1)
        kept = c[arc].copy()
        c[arc] = 1000.0
        r = solve_lp_auto(c, A_ub=A, b_ub=b, network=net)
        assert len(calls) == 2 and red.last_route == "not_metric"
        _check_against_highs(c, A, b, r)
        solve_lp_auto(c, A_ub=A, b_ub=b, network=net)
        assert len(calls) == 2  # the negative answer is cached too
        c[arc] = kept  # metric again
        r = solve_lp_auto(c, A_ub=A, b_ub=b, network=net)
        assert len(calls) == 3 and red.last_route == "transport"
        _check_against_highs(c, A, b, r)
        # New costs of the same values in a new array: no new check.
        solve_lp_auto(c.copy(), A_ub=A, b_ub=b, network=net)
        assert len(calls) == 3
    finally:
        complete_graph._triangle = original


def test_complete_graph_recognition() -> None:
    rng = np.random.default_rng(5)
    I, J, A, _, _ = _complete_graph(6, rng, shuffle=True)
    red = network_lp._detect_complete_graph(A)
    assert red is not None and red.num_nodes == 6
    # The recovered arcs are the columns' (tail, head) up to a renumbering of the nodes.
    relabel = np.full(6, -1)
    relabel[red.tail] = I
    np.testing.assert_array_equal(relabel[red.head], J)
    # A missing arc, a negated outflow row or an equality part: no reduction, detection
    # of the general network structure still works where it applies.
    I2, J2, A2, _, _ = _complete_graph(6, rng)
    drop = np.flatnonzero((I2 == 1) & (J2 == 2))[0]
    A_missing = A2[:, np.r_[0:drop, drop + 1:A2.shape[1]]]
    net = detect_network(A_ub=A_missing)
    assert net is not None and net.reduction is None
    A_neg = sp.vstack([A2[:6], -A2[6:]]).tocsr()
    assert network_lp._detect_complete_graph(A_neg) is None
    # Node 0's balance row as an equality: still a network (the same rows, one of them
    # "="), but not the all-inequality form the complete-graph reduction solves.
    net_eq = detect_network(A_ub=A2[1:], A_eq=A2[:1])
    assert net_eq is not None and (net_eq.m_ub, net_eq.m_eq) == (11, 1)
    assert net_eq.reduction is None
    assert detect_network(A_ub=A2).reduction is not None  # the same rows, all "<="
    # Column bounds other than 0 <= f leave the reduction aside.
    c = _metric_costs(I2, J2, 6, rng)
    q = rng.integers(1, 10, 6).astype(float)
    b = np.concatenate([q - _goals(q, "surplus", rng), q])
    net2 = detect_network(A_ub=A2)
    assert net2 is not None and net2.reduction is not None
    net2.reduction.last_route = ""
    r = solve_lp_auto(c, A_ub=A2, b_ub=b, ub=5.0, network=net2)
    ref = LinearProgram(c, A_ub=A2, b_ub=b, ub=5.0).solve()
    assert net2.reduction.last_route == "" and r.objective == pytest.approx(ref.objective)


def test_auto_detection_is_cached_by_matrix_contents() -> None:
    rng = np.random.default_rng(6)
    n = 7
    I, J, A, _, _ = _complete_graph(n, rng)
    c = _metric_costs(I, J, n, rng)
    q = rng.integers(1, 10, n).astype(float)
    b = np.concatenate([q - _goals(q, "surplus", rng), q])
    network_lp._DETECT_CACHE.clear()
    r1 = solve_lp_auto(c, A_ub=A, b_ub=b)
    net = network_lp._DETECT_CACHE[0][1]
    assert net is not None and net.reduction is not None
    assert net.reduction.last_route == "transport" and r1.backend == "ortools"
    r2 = solve_lp_auto(c, A_ub=A.copy(), b_ub=b)  # equal contents: the same structure
    assert network_lp._DETECT_CACHE[0][1] is net and len(network_lp._DETECT_CACHE) == 1
    assert r2.objective == r1.objective
    A_edit = A.copy()
    A_edit.data[0] = 2.0  # no longer the rebalancing LP
    solve_lp_auto(c, A_ub=A_edit, b_ub=b)
    assert network_lp._DETECT_CACHE[0][1] is not net and len(network_lp._DETECT_CACHE) == 2
