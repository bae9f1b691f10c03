"""The vehicle-rebalancing LP on a complete digraph, solved as a transportation problem.

When the costs of the rebalancing LP (``out_i - in_i <= a_i``, ``out_i <= p_i``,
``f >= 0``) are non-negative and satisfy the triangle inequality, an optimal flow never
transships, and the LP reduces exactly to a transportation problem from the surplus to
the deficit nodes, with far fewer arcs (:class:`CompleteGraphReduction`). The
(once per cost array) triangle-inequality check is cached on the instance.
:func:`ohio_opt.solvers.detect_network` recognises the structure.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ._validation import as_vector
from .lp import LPResult
from .network_flow import NetworkFlow, _dot, _integer_scale
from .status import SolverError, Status

__all__ = ["CompleteGraphReduction"]

_METRIC_MAX_NODES = 1500
"""Largest node count for the O(n^3) triangle-inequality check (about 3e9 comparisons)."""


class CompleteGraphReduction:
    """The rebalancing LP on a complete digraph, reduced to a transportation problem.

    Recognised form (:func:`detect_network` attaches it to :attr:`LPNetwork.reduction`;
    rows in any order, each scaled by any positive factor, no equality rows)::

        out_i(f) - in_i(f) <= a_i    (balance row of node i; self-loops cancel in it)
        out_i(f) + f_ii    <= p_i    (outflow row of node i)
        f >= 0

    with exactly one column per ordered pair ``(i, j)``, ``i != j``, and at most one
    self-loop column per node. The vehicle-rebalancing LP ``sum_j (f_ji - f_ij) + q_i >=
    qhat_i``, ``sum_j f_ij <= q_i`` has ``a = q - qhat`` and ``p = q``.

    **Reduction.** Let ``u_i = min(a_i, p_i)`` on ``S = {i: a_i > 0, p_i > 0}`` and
    ``d_j = -a_j`` on ``D = {j: a_j < 0}``.

    1. *Feasibility* (any costs). If some ``p_i < 0``, node i's outflow row fails (its
       left side is ``>= 0``). Otherwise the feasible set is a polytope (``0 <= f_ij <=
       p_i``); if it is non-empty, step 2 with ``c = 0`` (metric) gives a feasible flow
       from ``S`` to ``D`` only, so ``sum(u) >= sum(d)``; conversely, if ``sum(u) >=
       sum(d)``, step 3 gives a feasible flow. So the LP is feasible iff ``p >= 0`` and
       ``sum(u) >= sum(d)``, whatever the costs.
    2. *No transshipment* (``c >= 0`` and ``c_ik <= c_ij + c_jk`` for distinct i, j, k).
       Among the optimal flows take one of least ``sum(f)``. (a) A self-loop ``f_ii > 0``
       can be zeroed: it only uses outflow budget, costs ``c_ii >= 0``. (b) If ``f_ij > 0``
       and ``f_jk > 0``, moving ``t = min(f_ij, f_jk)`` from the path ``i -> j -> k`` to
       the arc ``i -> k`` (cancelling it when ``i = k``) leaves every net flow, hence every
       balance row, unchanged, lowers ``out_j`` (outflow rows still hold), changes the
       cost by ``t (c_ik - c_ij - c_jk) <= 0`` (``-t (c_ij + c_ji) <= 0``). (c) Inflow into
       a node beyond ``max(-a_j, 0)`` can be cut back (constraints only loosen, cost
       ``<= 0``). Each step lowers ``sum(f)``, a contradiction; so no node both sends and
       receives, a sender has ``0 < out_i <= min(a_i, p_i)`` (so ``i in S``), and a
       receiver gets exactly ``d_j`` (so ``j in D``; every ``j in D`` must receive).
    3. *Conversely* any ``x >= 0`` on ``S x D`` with ``sum_j x_ij <= u_i`` and
       ``sum_i x_ij = d_j`` is LP-feasible when ``p >= 0``: a sender's rows read
       ``out_i <= a_i`` and ``out_i <= p_i``, a receiver's ``-d_j <= a_j`` and
       ``0 <= p_j``, an idle node's ``0 <= a_i`` and ``0 <= p_i``.

    So the LP and the transportation problem ``min sum c_ij x_ij`` over ``S x D`` have the
    same optimal value, and an optimal ``x`` is an optimal LP flow. For the rebalancing LP
    with ``qhat >= 0``, ``u_i = min(q_i - qhat_i, q_i) = q_i - qhat_i``: the outflow rows
    hold automatically. Non-metric costs (checked once per cost array, vectorised,
    exactly on integer-scaled costs, cached until the costs change) are not reduced; the
    general min-cost-flow path solves them. An instance keeps that cache and
    :attr:`last_route`, so share one between threads only with a lock.
    """

    def __init__(
        self,
        num_nodes: int,
        tail: np.ndarray,
        head: np.ndarray,
        balance_rows: np.ndarray,
        balance_inv_scale: np.ndarray,
        outflow_rows: np.ndarray,
        outflow_inv_scale: np.ndarray,
    ) -> None:
        self.num_nodes = num_nodes
        self.tail = tail
        """Tail node of each LP column."""
        self.head = head
        """Head node of each LP column (the tail for self-loops)."""
        self.num_arcs = int(tail.size)
        self.balance_rows = balance_rows
        """Row of ``A_ub`` holding node ``i``'s balance constraint."""
        self.balance_inv_scale = balance_inv_scale
        self.outflow_rows = outflow_rows
        """Row of ``A_ub`` holding node ``i``'s outflow constraint."""
        self.outflow_inv_scale = outflow_inv_scale
        self.pair = np.full((num_nodes, num_nodes), -1, dtype=np.int64)
        """``pair[i, j]``: the column of arc ``(i, j)`` (self-loops included, ``-1`` if
        none)."""
        self.pair[tail, head] = np.arange(self.num_arcs)
        self._arcs = tail != head
        self._cost_key: np.ndarray | None = None
        self._cost_matrix: np.ndarray | None = None
        self._cost_int: tuple[np.ndarray, int] | None = None
        self.last_route = ""
        """How the last :meth:`solve` went: ``"transport"`` (reduced and solved),
        ``"infeasible"`` (proved infeasible), ``"not_metric"`` or ``"fallback"`` (left
        to the general path)."""

    # ------------------------------------------------------------------ costs
    def metric(self, cost: Any) -> bool:
        """Whether ``cost`` (one entry per LP column) allows the reduction (cached)."""
        return self._costs(as_vector(cost, "cost", self.num_arcs)) is not None

    def _costs(self, c: np.ndarray) -> np.ndarray | None:
        """The dense ``(n, n)`` cost matrix (zero diagonal) if ``c`` is non-negative and
        metric, else None; recomputed only when ``c`` differs from the cached copy."""
        if self._cost_key is not None and np.array_equal(c, self._cost_key):
            return self._cost_matrix
        self._cost_key = c.copy()
        self._cost_matrix, self._cost_int = None, None
        n = self.num_nodes
        if np.any(c < 0) or n > _METRIC_MAX_NODES:
            return None
        t, h = self.tail[self._arcs], self.head[self._arcs]
        C = np.zeros((n, n))
        C[t, h] = c[self._arcs]
        ints = _integer_scale(C)
        ok = _triangle(C if ints is None else ints[0])
        if ok:
            self._cost_matrix, self._cost_int = C, ints
        return self._cost_matrix

    # ------------------------------------------------------------------ solve
    def solve(self, c: np.ndarray, b_ub: np.ndarray) -> LPResult | None:
        """Solve the LP with costs ``c`` and right-hand side ``b_ub`` through the
        reduction (``lb = 0``, ``ub = inf`` assumed); None leaves it to the general path."""
        E, n = self.num_arcs, self.num_nodes
        a = b_ub[self.balance_rows] * self.balance_inv_scale
        p = b_ub[self.outflow_rows] * self.outflow_inv_scale
        tol = 1e-9 * max(1.0, float(np.abs(a).max(initial=0)), float(np.abs(p).max(initial=0)))

        def infeasible() -> LPResult:
            self.last_route = "infeasible"
            return LPResult(Status.INFEASIBLE, np.full(E, np.nan), float("nan"),
                            backend="ortools")

        if np.any(p < -tol):
            return infeasible()
        send = (a > 0) & (p > 0)
        S, D = np.flatnonzero(send), np.flatnonzero(a < 0)
        u, d = np.minimum(a, p)[S], -a[D]
        tot_u, tot_d = float(u.sum()), float(d.sum())
        if tot_u < tot_d - tol * max(1, n):
            return infeasible()
        if np.any(p < 0) or tot_u < tot_d:  # within rounding: let HiGHS decide
            self.last_route = "fallback"
            return None
        C = self._costs(c)
        if C is None:
            self.last_route = "not_metric"
            return None
        t0 = time.perf_counter()
        x = np.zeros(E)
        if D.size == 0:
            self.last_route = "transport"
            return LPResult(Status.OPTIMAL, x, 0.0, backend="ortools")
        solved = self._transport(S, D, u, d)
        if solved is None:
            self.last_route = "fallback"
            return None
        flow, backend = solved
        x[self.pair[np.ix_(S, D)].ravel()] = flow
        self.last_route = "transport"
        return LPResult(Status.OPTIMAL, x, _dot(c, x),
                        solve_time=time.perf_counter() - t0, backend=backend)

    def _transport(self, S: np.ndarray, D: np.ndarray, u: np.ndarray, d: np.ndarray
                   ) -> tuple[np.ndarray, str] | None:
        """Optimal ``(|S| * |D|,)`` row-major flows of the transportation problem and the
        backend that found them (OR-Tools on integral data, else HiGHS)."""
        ns, nd = S.size, D.size
        flow_int = _integer_scale(np.concatenate([u, d]))
        if self._cost_matrix is None:  # pragma: no cover - set by the metric check first
            raise SolverError("internal: the reduction's cost matrix was not prepared.")
        if flow_int is None or self._cost_int is None:
            # Non-integral data: the (small) transportation problem with the HiGHS fallback.
            net = NetworkFlow.transportation(self._cost_matrix[np.ix_(S, D)], u, d)
            res = net.solve()
            return (res.flow, res.backend) if res.status is Status.OPTIMAL else None
        fi, fscale = flow_int
        ui, di = fi[:ns], fi[ns:]
        ci = self._cost_int[0][np.ix_(S, D)].ravel()
        big = int(di.sum())
        if max(big, 1) * max(int(ci.max(initial=0)), 1) * (ns * nd + ns) >= 2**62:
            return None
        from ortools.graph.python import min_cost_flow

        sink = ns + nd
        src = np.arange(ns, dtype=np.int32)
        tail = np.concatenate([np.repeat(src, nd), src])
        head = np.concatenate([np.tile(np.arange(ns, sink, dtype=np.int32), ns),
                               np.full(ns, sink, dtype=np.int32)])
        cap = np.concatenate([np.minimum.outer(ui, di).ravel(), ui])
        cost = np.concatenate([ci, np.zeros(ns, dtype=np.int64)])
        supply = np.concatenate([ui, -di, [big - int(ui.sum())]])
        smcf = min_cost_flow.SimpleMinCostFlow()
        arcs = smcf.add_arcs_with_capacity_and_unit_cost(tail, head, cap, cost)
        smcf.set_nodes_supplies(np.arange(sink + 1, dtype=np.int32), supply)
        if smcf.solve() != smcf.OPTIMAL:
            return None
        return np.asarray(smcf.flows(arcs[: ns * nd]), dtype=float) / fscale, "ortools"


def _triangle(C: np.ndarray) -> bool:
    """``C[i, k] <= C[i, j] + C[j, k]`` for all i, j, k (``C >= 0``, zero diagonal).

    Vectorised over ``(i, k)``: ``min_j (C[i, j] + C[j, k])`` is accumulated one ``j`` at a
    time into preallocated buffers (n^3 additions, in the narrowest integer type that
    cannot overflow: int16 for costs below 2^14, about 5 ms for 300 nodes). Integer
    matrices are compared exactly. Float matrices (costs that are no exact decimals) get a
    slack of a few rounding errors, ``8 eps (C[i, j] + C[j, k])``, so that equalities such
    as ``3 pi = pi + 2 pi`` are not lost to rounding; a violation that small changes the
    reduced optimum by at most ~1e-15 relative."""
    n = C.shape[0]
    exact = np.issubdtype(C.dtype, np.integer)
    if exact:
        top = int(C.max(initial=0))
        C = C.astype(np.int16 if top < 2**14 else np.int32 if top < 2**30 else np.int64)
    through = np.empty_like(C)
    best = C.copy()
    for j in range(n):
        np.add(C[:, j : j + 1], C[j : j + 1, :], out=through)
        np.minimum(best, through, out=best)
    if exact:
        return bool(np.all(best >= C))
    return bool(np.all(best * (1.0 + 8 * np.finfo(float).eps) >= C))
