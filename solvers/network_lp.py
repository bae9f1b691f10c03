"""Network structure inside a general LP, and the LP solve that dispatches on it.

A linear program whose constraint matrix is a node-arc incidence matrix (every column has
at most one ``+1`` and one ``-1``, possibly after multiplying rows by ``-1``) is a
min-cost flow problem, solved by :class:`~ohio_opt.solvers.NetworkFlow`.
:func:`detect_network` recognises such LPs, including the common case where a capacity
row such as ``sum_j f_ij <= q_i`` overlaps an incidence row: it is turned into an
equality with a slack column and subtracted from the overlapping row (a unimodular row
operation), which restores the incidence structure (the vehicle-rebalancing LP is of this
kind). It also recognises the rebalancing LP on a complete digraph
(:class:`~ohio_opt.solvers.CompleteGraphReduction`). :func:`solve_lp_auto` solves an LP
through the structure it finds, remembering the last few structures, and through HiGHS
otherwise.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ._validation import as_matrix, as_vector
from .complete_graph import CompleteGraphReduction
from .lp import LinearProgram, LPResult, LPSettings
from .network_flow import NetworkFlow, _dot
from .status import SolverInputError, Status

__all__ = ["LPNetwork", "detect_network", "solve_lp_auto"]

logger = logging.getLogger(__name__)


@dataclass
class LPNetwork:
    """How an LP maps onto a min-cost flow (returned by :func:`detect_network`).

    Node ``k < num_rows`` stands for (transformed) constraint row ``k``; node ``num_rows``
    is a super node that absorbs slack. ``supply = row_map @ b - node_shift(lb)``.
    """

    n: int
    """Number of LP columns."""
    num_nodes: int
    """Nodes of the network (rows plus the super node)."""
    tail: np.ndarray
    """Arc tails; the first ``n`` arcs are the LP columns, the rest slack arcs."""
    head: np.ndarray
    """Arc heads."""
    row_map: sp.csr_matrix
    """``(num_rows, m_ub + m_eq)`` map from the LP right-hand side to node supplies."""
    column_incidence: sp.csr_matrix
    """``(num_rows, n)`` signed incidence of the LP columns in the transformed rows."""
    n_slack_arcs: int
    """Arcs added for inequality rows and paired capacity rows (cost 0, unbounded)."""
    paired_rows: int
    """How many capacity rows were eliminated by a row difference."""
    free_columns: np.ndarray
    """LP columns in no constraint (set to a bound by their cost sign)."""
    m_ub: int = 0
    """Number of inequality rows of the LP."""
    m_eq: int = 0
    """Number of equality rows of the LP."""
    reduction: CompleteGraphReduction | None = None
    """The complete-graph rebalancing structure, when the LP has it (see
    :class:`CompleteGraphReduction`); :func:`solve_lp_auto` then tries the transportation
    reduction first."""

    def to_flow(self, c: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray
                ) -> NetworkFlow:
        """The :class:`NetworkFlow` for costs ``c``, rhs ``b`` (ub rows then eq rows), bounds."""
        supply_rows = self.row_map @ b
        if np.any(lb != 0):
            supply_rows = supply_rows - self.column_incidence @ lb
        supply = np.append(supply_rows, -supply_rows.sum())
        cost = np.concatenate([c, np.zeros(self.n_slack_arcs)])
        cap = np.concatenate([ub - lb, np.full(self.n_slack_arcs, np.inf)])
        # Columns in no row are decided by their cost sign outside the network.
        cost[self.free_columns] = 0.0
        cap[self.free_columns] = 0.0
        return NetworkFlow(self.tail, self.head, cost, supply, capacity=cap,
                           num_nodes=self.num_nodes)


def _normalise_rows(M: sp.csr_matrix, b: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray] | None:
    """Scale each row so its entries are +-1; None if a row has unequal magnitudes."""
    M = M.tocsr()
    M.eliminate_zeros()
    absdata = np.abs(M.data)
    counts = np.diff(M.indptr)
    if absdata.size == 0:
        return M, b
    rowmax = np.maximum.reduceat(absdata, M.indptr[:-1][counts > 0])
    rowmin = np.minimum.reduceat(absdata, M.indptr[:-1][counts > 0])
    if np.any(rowmax - rowmin > 1e-12 * rowmax):
        return None
    scale = np.ones(M.shape[0])
    scale[counts > 0] = rowmax
    D = sp.diags(1.0 / scale)
    return (D @ M).tocsr(), b / scale


def _two_colour(M: sp.csc_matrix) -> np.ndarray | None:
    """Row flips (+1/-1) making every column have at most one +1 and one -1, or None."""
    m = M.shape[0]
    counts = np.diff(M.indptr)
    if np.any(counts > 2):
        return None
    two = np.flatnonzero(counts == 2)
    start = M.indptr[two]
    r1, r2 = M.indices[start], M.indices[start + 1]
    same = np.sign(M.data[start]) == np.sign(M.data[start + 1])
    # Signed-graph 2-colouring on the doubled graph: vertex r (kept) and r + m (flipped).
    src = np.concatenate([r1, r1 + m])
    dst = np.concatenate([np.where(same, r2 + m, r2), np.where(same, r2, r2 + m)])
    g = sp.csr_matrix((np.ones(src.size), (src, dst)), shape=(2 * m, 2 * m))
    _, label = connected_components(g, directed=False)
    if np.any(label[:m] == label[m:]):
        return None
    return np.where(label[:m] < label[m:], 1.0, -1.0)


def detect_network(
    A_ub: Any = None, A_eq: Any = None, n: int | None = None, *, pair_rows: bool = True
) -> LPNetwork | None:
    """Recognise the LP ``A_ub x <= b_ub, A_eq x = b_eq, lb <= x <= ub`` as a min-cost flow.

    Parameters
    ----------
    A_ub, A_eq : sparse or dense matrices, optional
        Constraint matrices (as in :class:`LinearProgram`).
    n : int, optional
        Number of columns when both matrices are absent.
    pair_rows : bool
        Also try eliminating capacity rows that overlap incidence rows (see module doc).

    Returns
    -------
    LPNetwork or None
        The mapping, or None when the matrix is not (reducible to) an incidence matrix.
    """
    mats = [as_matrix(a, name) for a, name in ((A_ub, "A_ub"), (A_eq, "A_eq")) if a is not None]
    if not mats and n is None:
        raise SolverInputError("give A_ub, A_eq or n.")
    ncol = mats[0].shape[1] if mats else int(n)  # type: ignore[arg-type]
    Aub = as_matrix(A_ub, "A_ub") if A_ub is not None else sp.csr_matrix((0, ncol))
    Aeq = as_matrix(A_eq, "A_eq") if A_eq is not None else sp.csr_matrix((0, ncol))
    m_ub, m_eq = Aub.shape[0], Aeq.shape[0]
    m = m_ub + m_eq
    reduction = _detect_complete_graph(Aub) if m_eq == 0 else None
    M = sp.vstack([Aub, Aeq], format="csr")
    norm = _normalise_rows(M, np.ones(m))
    if norm is None:
        return None
    M, inv_scale = norm  # inv_scale = 1 / row scale
    is_eq = np.concatenate([np.zeros(m_ub, bool), np.ones(m_eq, bool)])
    row_map = sp.diags(inv_scale).tocsr()  # b_rows = row_map @ b
    extra_cols: list[tuple[int, int]] = []  # slack columns: (+1 row, -1 row)
    flips = _two_colour(M.tocsc())
    paired = 0
    if flips is None and pair_rows:
        res = _pair_rows(M, is_eq)
        if res is None:
            return None
        M, R, extra_cols, is_eq = res
        row_map = (R @ row_map).tocsr()
        paired = int(R.nnz - m)
        flips = _two_colour(
            sp.hstack([M, _slack_matrix(extra_cols, m)], format="csc")
        )
        if flips is None:
            return None
    elif flips is None:
        return None
    F = sp.diags(flips)
    M = (F @ M).tocsc()
    row_map = (F @ row_map).tocsr()
    flipped = flips < 0  # a flipped "<=" row reads ">="
    # Arcs for LP columns.
    counts = np.diff(M.indptr)
    sup_node = m
    tail = np.full(ncol, sup_node, dtype=np.int64)
    head = np.full(ncol, sup_node, dtype=np.int64)
    for k in (0, 1):
        cols = np.flatnonzero(counts > k)
        idx = M.indptr[cols] + k
        rows, vals = M.indices[idx], M.data[idx]
        tail[cols[vals > 0]] = rows[vals > 0]
        head[cols[vals < 0]] = rows[vals < 0]
    free = np.flatnonzero(counts == 0)
    # Slack arcs: paired-row slacks, then one per inequality row.
    s_tail = [t for t, _ in extra_cols]
    s_head = [h for _, h in extra_cols]
    s_tail_arr = np.asarray(s_tail, dtype=np.int64)
    s_head_arr = np.asarray(s_head, dtype=np.int64)
    # A flipped pair slack keeps its sense only if both rows flipped alike (they are equal
    # colour by construction, since the slack is itself a network column).
    if s_tail_arr.size:
        swap = flipped[s_tail_arr]
        s_tail_arr, s_head_arr = (np.where(swap, s_head_arr, s_tail_arr),
                                  np.where(swap, s_tail_arr, s_head_arr))
    ineq = np.flatnonzero(~is_eq)
    le_rows = ineq[~flipped[ineq]]
    ge_rows = ineq[flipped[ineq]]
    tail_all = np.concatenate([tail, s_tail_arr, le_rows, np.full(ge_rows.size, sup_node)])
    head_all = np.concatenate([head, s_head_arr, np.full(le_rows.size, sup_node), ge_rows])
    return LPNetwork(
        n=ncol,
        num_nodes=m + 1,
        tail=tail_all,
        head=head_all,
        row_map=row_map,
        column_incidence=M.tocsr(),
        n_slack_arcs=int(tail_all.size - ncol),
        paired_rows=paired,
        free_columns=free,
        m_ub=m_ub,
        m_eq=m_eq,
        reduction=reduction,
    )


def _slack_matrix(extra_cols: list[tuple[int, int]], m: int) -> sp.csr_matrix:
    k = len(extra_cols)
    if k == 0:
        return sp.csr_matrix((m, 0))
    rows = np.array([[p, q] for p, q in extra_cols]).ravel()
    cols = np.repeat(np.arange(k), 2)
    data = np.tile([1.0, -1.0], k)
    return sp.csr_matrix((data, (rows, cols)), shape=(m, k))


def _pair_rows(
    M: sp.csr_matrix, is_eq: np.ndarray
) -> tuple[sp.csr_matrix, sp.csr_matrix, list[tuple[int, int]], np.ndarray] | None:
    """Subtract capacity rows from the incidence rows they overlap (see module doc).

    Returns the new matrix, the row combination ``R`` (new rhs = ``R @ b``), the slack
    columns ``(row where +1, row where -1)`` and the new equality flags.
    """
    m = M.shape[0]
    pos = (M > 0).astype(float)
    neg = (M < 0).astype(float)
    agree = (pos @ pos.T + neg @ neg.T).tocoo()
    nnz = np.diff(M.indptr)
    keep = (agree.row != agree.col) & (nnz[agree.col] < nnz[agree.row])
    keep &= agree.data >= 0.5 * nnz[agree.col]
    r_big, r_small, score = agree.row[keep], agree.col[keep], agree.data[keep]
    order = np.argsort(-score, kind="stable")
    used_big = np.zeros(m, bool)
    used_small = np.zeros(m, bool)
    pairs: list[tuple[int, int]] = []
    for k in order:
        big, small = int(r_big[k]), int(r_small[k])
        if used_big[big] or used_small[small] or used_small[big] or used_big[small]:
            continue
        used_big[big] = used_small[small] = True
        pairs.append((big, small))
    if not pairs:
        return None
    big_idx = np.array([p[0] for p in pairs])
    small_idx = np.array([p[1] for p in pairs])
    R = sp.identity(m, format="lil")
    for big, small in pairs:
        R[big, small] = -1.0
    R = R.tocsr()
    M2 = (R @ M).tocsr()
    M2.data = np.round(M2.data, 12)
    M2.eliminate_zeros()
    if M2.data.size and np.any(np.abs(np.abs(M2.data) - 1.0) > 1e-12):
        return None
    extra: list[tuple[int, int]] = []
    new_eq = is_eq.copy()
    for big, small in zip(big_idx, small_idx, strict=True):
        if not is_eq[small]:
            # small: a x + s = b_small (s >= 0); big - small: ... - s.
            extra.append((int(small), int(big)))
            new_eq[small] = True
    return M2, R, extra, new_eq


def _detect_complete_graph(Aub: sp.csr_matrix) -> CompleteGraphReduction | None:
    """Recognise ``A_ub`` as the rows of :class:`CompleteGraphReduction`, or None."""
    m, E = Aub.shape
    n = m // 2
    if m < 4 or m % 2 or not n * (n - 1) <= E <= n * n:
        return None
    M = Aub.tocsr(copy=True)
    M.sum_duplicates()
    M.eliminate_zeros()
    if np.any(np.diff(M.indptr) == 0):
        return None
    norm = _normalise_rows(M, np.ones(m))
    if norm is None:
        return None
    M, inv_scale = norm
    coo = M.tocoo()
    r, j, v = coo.row, coo.col, np.sign(coo.data)
    bal = np.zeros(m, dtype=bool)
    bal[r[v < 0]] = True  # balance rows have -1 entries, outflow rows only +1
    if int(bal.sum()) != n:
        return None
    on_bal = bal[r]
    oe, pe, ne = ~on_bal, on_bal & (v > 0), on_bal & (v < 0)
    if np.any(np.bincount(j[oe], minlength=E) != 1):
        return None
    pc, nc = np.bincount(j[pe], minlength=E), np.bincount(j[ne], minlength=E)
    if np.any(pc > 1) or np.any(pc != nc):
        return None
    arcs = pc == 1
    if int(arcs.sum()) != n * (n - 1):
        return None
    out_rows = np.flatnonzero(~bal)
    node_of_row = np.full(m, -1, dtype=np.int64)
    node_of_row[out_rows] = np.arange(n)
    out_row = np.empty(E, dtype=np.int64)
    out_row[j[oe]] = r[oe]
    tail = node_of_row[out_row]
    tail_bal = np.full(E, -1, dtype=np.int64)
    head_bal = np.full(E, -1, dtype=np.int64)
    tail_bal[j[pe]] = r[pe]
    head_bal[j[ne]] = r[ne]
    # Balance row of each node: the +1 row of its out-arcs, consistently and one-to-one.
    node_of_row[tail_bal[arcs]] = tail[arcs]
    bal_rows = np.flatnonzero(bal)
    if np.any(node_of_row[tail_bal[arcs]] != tail[arcs]) or np.any(node_of_row[bal_rows] < 0):
        return None
    balance_rows = np.full(n, -1, dtype=np.int64)
    balance_rows[node_of_row[bal_rows]] = bal_rows
    if np.any(balance_rows < 0):
        return None
    head = tail.copy()
    head[arcs] = node_of_row[head_bal[arcs]]
    if np.any(head[arcs] == tail[arcs]) or np.unique(tail * n + head).size != E:
        return None
    return CompleteGraphReduction(
        n, tail, head, balance_rows, inv_scale[balance_rows], out_rows, inv_scale[out_rows]
    )


_DETECT_CACHE: list[tuple[tuple[Any, ...], LPNetwork | None]] = []
"""The last few structures :func:`solve_lp_auto` detected, keyed by matrix contents."""
_DETECT_CACHE_SIZE = 2


def _matrix_key(A_ub: Any, A_eq: Any, n: int) -> tuple[Any, ...]:
    key: list[Any] = [n]
    for A, name in ((A_ub, "A_ub"), (A_eq, "A_eq")):
        if A is None:
            key.append(None)
            continue
        M = as_matrix(A, name)
        key.append((M.shape, M.indptr, M.indices, M.data))
    return tuple(key)


def _same_key(k1: tuple[Any, ...], k2: tuple[Any, ...]) -> bool:
    if k1[0] != k2[0]:
        return False
    for a, b in zip(k1[1:], k2[1:], strict=True):
        if a is None or b is None:
            if a is not b:
                return False
            continue
        if a[0] != b[0] or a[3].size != b[3].size:
            return False
        if not all(np.array_equal(x, y) for x, y in zip(a[1:], b[1:], strict=True)):
            return False
    return True


def _detect_cached(A_ub: Any, A_eq: Any, n: int) -> LPNetwork | None:
    """:func:`detect_network`, remembered for the last few matrices (compared by
    contents, so a rebuilt but equal matrix hits and an edited one misses)."""
    key = _matrix_key(A_ub, A_eq, n)
    for k, net in _DETECT_CACHE:
        if _same_key(k, key):
            return net
    net = detect_network(A_ub, A_eq, n)
    stored = (key[0],) + tuple(
        None if part is None else (part[0], part[1].copy(), part[2].copy(), part[3].copy())
        for part in key[1:]
    )
    _DETECT_CACHE.insert(0, (stored, net))
    del _DETECT_CACHE[_DETECT_CACHE_SIZE:]
    return net


def solve_lp_auto(
    c: Any,
    A_ub: Any = None,
    b_ub: Any = None,
    A_eq: Any = None,
    b_eq: Any = None,
    lb: Any = 0.0,
    ub: Any = np.inf,
    *,
    network: LPNetwork | None | bool = True,
    cross_check: bool = False,
    settings: LPSettings | None = None,
) -> LPResult:
    """Solve an LP, dispatching to OR-Tools min-cost flow when its structure allows.

    Parameters
    ----------
    c, A_ub, b_ub, A_eq, b_eq, lb, ub
        As in :class:`LinearProgram`.
    network : LPNetwork, bool or None
        ``True`` detects the structure (cost: a few sparse products; the last two
        matrices' structures are remembered, compared by contents), an
        :class:`LPNetwork` from an earlier :func:`detect_network` skips detection (use it
        when solving the same structure repeatedly), ``False``/None forces HiGHS. A
        complete-graph rebalancing LP with metric costs, ``lb = 0`` and ``ub = inf`` is
        solved as the transportation problem of :class:`CompleteGraphReduction`; other
        network LPs as a min-cost flow on the full network.
    cross_check : bool
        Also solve with HiGHS and log a warning if the optimal values differ.
    settings : LPSettings, optional
        Settings for the HiGHS path.

    Returns
    -------
    LPResult
        ``backend`` says which solver ran. On the network path ``duals_ub``, ``duals_eq``,
        ``reduced_costs`` and the basis are None (OR-Tools reports flows only); solve with
        :class:`LinearProgram` when you need them.
    """
    c_arr = as_vector(c, "c", int(np.size(c)))
    n = c_arr.size
    lb_arr = as_vector(lb, "lb", n, allow_inf=True)
    ub_arr = as_vector(ub, "ub", n, allow_inf=True)
    if isinstance(network, LPNetwork):
        if network.n != n:
            raise SolverInputError(
                f"the network structure has {network.n} columns but c has {n}; detect it "
                "again for this LP."
            )
        m_ub, m_eq = network.m_ub, network.m_eq  # the matrices were checked at detection
    else:
        m_ub = 0 if A_ub is None else as_matrix(A_ub, "A_ub").shape[0]
        m_eq = 0 if A_eq is None else as_matrix(A_eq, "A_eq").shape[0]
    b_ub_arr = as_vector(b_ub, "b_ub", m_ub, default=None if m_ub else 0.0)
    b_eq_arr = as_vector(b_eq, "b_eq", m_eq, default=None if m_eq else 0.0)
    structure: LPNetwork | None = None
    if isinstance(network, LPNetwork):
        structure = network
    elif network is True and np.all(np.isfinite(lb_arr)):
        structure = _detect_cached(A_ub, A_eq, n)

    def highs() -> LPResult:
        return LinearProgram(c_arr, A_ub, b_ub_arr, A_eq, b_eq_arr, lb_arr, ub_arr,
                             settings).solve()

    def checked(result: LPResult) -> LPResult:
        if cross_check:
            ref = highs()
            if ref.status is not result.status or (
                ref.status is Status.OPTIMAL
                and abs(ref.objective - result.objective) > 1e-6 * max(1.0, abs(ref.objective))
            ):
                logger.warning(
                    "network-flow result (%s, %s) differs from HiGHS (%s, %s)",
                    result.status.value, result.objective, ref.status.value, ref.objective,
                )
        return result

    if structure is None:
        return highs()
    red = structure.reduction
    if red is not None and not np.any(lb_arr) and np.all(ub_arr == np.inf):
        reduced = red.solve(c_arr, b_ub_arr)
        if reduced is not None:
            return checked(reduced)
    flow_net = structure.to_flow(c_arr, np.concatenate([b_ub_arr, b_eq_arr]), lb_arr, ub_arr)
    fr = flow_net.solve()
    x = lb_arr + fr.flow[:n] if fr.status is Status.OPTIMAL else np.full(n, np.nan)
    status = fr.status
    if structure.free_columns.size and status is Status.OPTIMAL:
        fc = structure.free_columns
        if np.any((c_arr[fc] < 0) & ~np.isfinite(ub_arr[fc])):
            status = Status.UNBOUNDED
        x[fc] = np.where(c_arr[fc] < 0, ub_arr[fc], lb_arr[fc])
    if status is Status.INFEASIBLE and fr.backend == "ortools":
        # OR-Tools cannot tell infeasible from unbounded-capacity artefacts; let HiGHS decide.
        return highs()
    return checked(LPResult(
        status=status,
        x=x,
        objective=_dot(c_arr, x) if status is Status.OPTIMAL else float("nan"),
        solve_time=fr.solve_time,
        backend=fr.backend,
    ))
