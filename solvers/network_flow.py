"""Min-cost flow, transportation and assignment problems through OR-Tools.

:class:`NetworkFlow` wraps OR-Tools' ``SimpleMinCostFlow`` (cost scaling, integer data),
which solves min-cost flow problems one to two orders of magnitude faster than a simplex
code. OR-Tools works on integers. Data with at most :data:`MAX_DECIMALS` decimals is
scaled to integers exactly (costs by one factor, supplies and capacities by another);
anything else makes :meth:`NetworkFlow.solve` fall back to the LP (HiGHS) unless told
otherwise.

Recognising min-cost flows inside general LPs is :mod:`ohio_opt.solvers.network_lp`; the
rebalancing LP's transportation reduction is :mod:`ohio_opt.solvers.complete_graph`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from ._validation import as_vector
from .lp import LinearProgram
from .status import NotApplicableError, SolverInputError, Status

__all__ = ["NetworkFlow", "FlowResult", "MAX_DECIMALS"]

logger = logging.getLogger(__name__)

MAX_DECIMALS = 6
"""Largest number of decimals for which float data is scaled to integers exactly."""
_INT_LIMIT = 2**53
"""Integers above this lose exactness as floats; scaled data must stay below it."""


def _integer_scale(values: np.ndarray) -> tuple[np.ndarray, int] | None:
    """Return ``(ints, scale)`` with ``values * scale == ints`` exactly, or None."""
    finite = values[np.isfinite(values)]
    for decimals in range(MAX_DECIMALS + 1):
        scale = 10**decimals
        scaled = finite * scale
        rounded = np.round(scaled)
        tol = 1e-9 * np.maximum(1.0, np.abs(scaled))
        if np.all(np.abs(scaled - rounded) <= tol):
            if rounded.size and np.max(np.abs(rounded)) >= _INT_LIMIT:
                return None
            out = np.zeros(values.shape, dtype=np.int64)
            out[np.isfinite(values)] = rounded.astype(np.int64)
            return out, scale
    return None


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """``a @ b`` without BLAS: OpenBLAS's threaded ``ddot`` can take milliseconds on a
    loaded machine (threads waiting for cores), the plain reduction microseconds."""
    return float(np.multiply(a, b).sum())


@dataclass
class FlowResult:
    """Solution of a min-cost flow problem."""

    status: Status
    """Outcome of the solve."""
    flow: np.ndarray
    """Flow on each arc, shape ``(num_arcs,)``; NaN when not optimal."""
    objective: float
    """Total cost ``cost @ flow``."""
    backend: str = "ortools"
    """``"ortools"`` or ``"highs"`` (LP fallback for non-integral data)."""
    solve_time: float = 0.0
    """Seconds spent in the backend."""


class NetworkFlow:
    """Min-cost flow ``min cost @ f  s.t.  out(f) - in(f) = supply, lower <= f <= capacity``.

    Parameters
    ----------
    tail, head : array_like of int, shape (num_arcs,)
        Arc end points, nodes numbered ``0 .. num_nodes - 1``.
    cost : array_like, shape (num_arcs,)
        Cost per unit of flow.
    supply : array_like, shape (num_nodes,)
        Net supply of each node (negative for demand); must sum to zero.
    capacity : array_like, shape (num_arcs,), optional
        Upper bounds on the flows (``np.inf`` allowed, the default).
    lower : array_like, shape (num_arcs,), optional
        Lower bounds on the flows (default 0).
    num_nodes : int, optional
        Number of nodes; default ``max(tail, head) + 1``.
    fallback : bool
        Solve non-integral data as an LP with HiGHS instead of raising.
    """

    def __init__(
        self,
        tail: Any,
        head: Any,
        cost: Any,
        supply: Any,
        capacity: Any = None,
        lower: Any = None,
        num_nodes: int | None = None,
        fallback: bool = True,
    ) -> None:
        self.tail = np.asarray(tail, dtype=np.int64).ravel()
        self.head = np.asarray(head, dtype=np.int64).ravel()
        if self.tail.shape != self.head.shape:
            raise SolverInputError(
                f"tail has {self.tail.size} arcs and head {self.head.size}; they must agree."
            )
        self.num_arcs = int(self.tail.size)
        top = int(max(self.tail.max(initial=-1), self.head.max(initial=-1))) + 1
        self.num_nodes = top if num_nodes is None else int(num_nodes)
        if top > self.num_nodes or self.tail.min(initial=0) < 0 or self.head.min(initial=0) < 0:
            raise SolverInputError(
                f"arc end points must lie in 0..{self.num_nodes - 1}; got range "
                f"{min(self.tail.min(initial=0), self.head.min(initial=0))}..{top - 1}."
            )
        self.cost = as_vector(cost, "cost", self.num_arcs)
        self.supply = as_vector(supply, "supply", self.num_nodes)
        self.capacity = as_vector(capacity, "capacity", self.num_arcs, allow_inf=True,
                                  default=np.inf)
        self.lower = as_vector(lower, "lower", self.num_arcs, default=0.0)
        if np.any(self.lower > self.capacity):
            raise SolverInputError("lower exceeds capacity on some arcs; check the bounds.")
        self.fallback = fallback

    @classmethod
    def transportation(
        cls, cost: Any, supply: Any, demand: Any, *, fallback: bool = True
    ) -> NetworkFlow:
        """Transportation problem ``min sum c_ij f_ij, sum_j f_ij <= s_i, sum_i f_ij = d_j``.

        Supplies may exceed the demand; the surplus stays at the sources.
        """
        cost_m = np.asarray(cost, dtype=float)
        if cost_m.ndim != 2:
            raise SolverInputError(f"cost must be a (sources, sinks) matrix, got {cost_m.shape}.")
        ns, nd = cost_m.shape
        s = as_vector(supply, "supply", ns)
        d = as_vector(demand, "demand", nd)
        if s.sum() < d.sum() - 1e-12:
            raise SolverInputError(
                f"total supply {s.sum()} is below total demand {d.sum()}; the problem is "
                "infeasible."
            )
        ii, jj = np.meshgrid(np.arange(ns), np.arange(nd), indexing="ij")
        sink = ns + nd
        tail = np.concatenate([ii.ravel(), np.arange(ns)])
        head = np.concatenate([ns + jj.ravel(), np.full(ns, sink)])
        c = np.concatenate([cost_m.ravel(), np.zeros(ns)])
        sup = np.concatenate([s, -d, [-(s.sum() - d.sum())]])
        net = cls(tail, head, c, sup, num_nodes=ns + nd + 1, fallback=fallback)
        net._n_report = ns * nd
        return net

    @classmethod
    def assignment(cls, cost: Any, *, fallback: bool = True) -> NetworkFlow:
        """Assignment problem on a square cost matrix: each row matched to one column."""
        cost_m = np.asarray(cost, dtype=float)
        if cost_m.ndim != 2 or cost_m.shape[0] != cost_m.shape[1]:
            raise SolverInputError(f"cost must be a square matrix, got shape {cost_m.shape}.")
        n = cost_m.shape[0]
        return cls.transportation(cost_m, np.ones(n), np.ones(n), fallback=fallback)

    _n_report: int | None = None

    def solve(
        self, *, supply: Any = None, cost: Any = None, capacity: Any = None
    ) -> FlowResult:
        """Solve, optionally with new supplies, costs or capacities.

        For problems built with :meth:`transportation` or :meth:`assignment` the returned
        flow covers the source-sink arcs only (row-major ``(sources, sinks)``).
        """
        sup = self.supply if supply is None else as_vector(supply, "supply", self.num_nodes)
        c = self.cost if cost is None else as_vector(cost, "cost", self.num_arcs)
        cap = self.capacity if capacity is None else as_vector(
            capacity, "capacity", self.num_arcs, allow_inf=True
        )
        res = self._solve(sup, c, cap)
        if self._n_report is not None and res.status is Status.OPTIMAL:
            res.flow = res.flow[: self._n_report]
            res.objective = _dot(c[: self._n_report], res.flow)
        return res

    def _solve(self, supply: np.ndarray, cost: np.ndarray, cap: np.ndarray) -> FlowResult:
        lower = self.lower
        # Shift lower bounds out: f = lower + g, 0 <= g <= cap - lower.
        shift = np.zeros(self.num_nodes)
        if np.any(lower != 0):
            np.add.at(shift, self.tail, -lower)
            np.add.at(shift, self.head, lower)
        sup = supply + shift
        if abs(sup.sum()) > 1e-9 * max(1.0, np.abs(sup).sum()):
            return FlowResult(Status.INFEASIBLE, np.full(self.num_arcs, np.nan), float("nan"))
        ucap = cap - lower
        infinite = ~np.isfinite(ucap)
        if np.any(infinite & (cost < 0)):
            return self._lp_fallback(supply, cost, cap, "negative-cost arcs without capacity")
        cost_int = _integer_scale(cost)
        flow_int = _integer_scale(np.concatenate([sup, np.where(infinite, 0.0, ucap)]))
        if cost_int is None or flow_int is None:
            return self._lp_fallback(supply, cost, cap, "data not representable as integers")
        ci, _ = cost_int
        fi, fscale = flow_int
        sup_i = fi[: self.num_nodes]
        cap_i = fi[self.num_nodes :]
        # An optimal flow without negative cycles carries at most the total supply per arc.
        big = max(int(np.clip(sup_i, 0, None).sum()), 1)
        cap_i = np.where(infinite, big, cap_i)
        if big * max(int(np.abs(ci).max(initial=0)), 1) * max(self.num_arcs, 1) >= 2**62:
            return self._lp_fallback(supply, cost, cap, "integer data too large for OR-Tools")
        from ortools.graph.python import min_cost_flow

        t0 = time.perf_counter()
        smcf = min_cost_flow.SimpleMinCostFlow()
        arcs = smcf.add_arcs_with_capacity_and_unit_cost(
            self.tail.astype(np.int32), self.head.astype(np.int32), cap_i, ci
        )
        smcf.set_nodes_supplies(np.arange(self.num_nodes, dtype=np.int32), sup_i)
        code = smcf.solve()
        elapsed = time.perf_counter() - t0
        if code == smcf.OPTIMAL:
            flow = lower + np.asarray(smcf.flows(arcs), dtype=float) / fscale
            return FlowResult(Status.OPTIMAL, flow, _dot(cost, flow), "ortools", elapsed)
        if code == smcf.INFEASIBLE or code == smcf.UNBALANCED:
            status = Status.INFEASIBLE
        else:
            return self._lp_fallback(supply, cost, cap, f"OR-Tools returned status {code}")
        return FlowResult(status, np.full(self.num_arcs, np.nan), float("nan"), "ortools", elapsed)

    def _lp_fallback(
        self, supply: np.ndarray, cost: np.ndarray, cap: np.ndarray, why: str
    ) -> FlowResult:
        if not self.fallback:
            raise NotApplicableError(
                f"OR-Tools cannot solve this network exactly ({why}); pass fallback=True to "
                "solve it as an LP with HiGHS."
            )
        logger.info("network flow: %s; solving as an LP with HiGHS", why)
        lp = LinearProgram(cost, A_eq=self.incidence(), b_eq=supply, lb=self.lower, ub=cap)
        res = lp.solve()
        return FlowResult(res.status, res.x, res.objective, "highs", res.solve_time)

    def incidence(self) -> sp.csr_matrix:
        """Node-arc incidence matrix (``+1`` at the tail, ``-1`` at the head)."""
        cols = np.arange(self.num_arcs)
        data = np.concatenate([np.ones(self.num_arcs), -np.ones(self.num_arcs)])
        return sp.csr_matrix(
            (data, (np.concatenate([self.tail, self.head]), np.concatenate([cols, cols]))),
            shape=(self.num_nodes, self.num_arcs),
        )
