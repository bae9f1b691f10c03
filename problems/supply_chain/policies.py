"""Behaviour policies: the S-type (order-up-to) heuristic and MPC (MILP in HiGHS).

A policy maps the simulator's current state to actions for every episode of the batch,
``policy.act(sim) -> (B, 1 + stores)`` (production, then shipments). Both policies keep
their actions within the warehouse stock, the warehouse capacity and the production
capacity, and integral where the configuration's actions are (``"research_code"``). In the
``"paper_text"`` variant they also never overfill a store (hard store capacity); in the
``"research_code"`` variant store capacity is soft, as in the research code: the
order-up-to rule covers the backlog and the MPC plans with a capacity slack.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from ohio_opt.errors import InputError
from ohio_opt.solvers import SolveFailedError, Status

from .config import SupplyChainConfig, get_config
from .env import SupplyChainSimulator, ration, sample_demands

__all__ = [
    "Policy",
    "OrderUpToPolicy",
    "GridSearchResult",
    "grid_search_order_up_to",
    "MPCPolicy",
    "simulate_returns",
]

log = logging.getLogger(__name__)


class Policy(Protocol):
    """Anything with ``act(sim) -> (B, 1 + stores)`` and a ``name``."""

    name: str

    def act(self, sim: SupplyChainSimulator) -> np.ndarray: ...


# --------------------------------------------------------------------------- heuristic


class OrderUpToPolicy:
    """S-type policy: ship each store up to its level, produce the warehouse up to its level.

    Store ``i`` with stock ``x_i``, demand ``d_i`` and backlog ``b_i`` orders
    ``max(0, S_i - (x_i - d_i - b_i))`` in the ``"research_code"`` variant (the research
    code's inventory position, which covers the backlog), or ``max(0, S_i - y_i)`` with
    ``y_i = max(0, x_i - d_i - b_i)`` in ``"paper_text"`` (nothing is in transit with
    travel time 1). The warehouse then produces ``S_0 - (stock - shipped)``, within the
    production capacity and the warehouse capacity. Levels are clipped to the capacities.

    When the orders exceed the warehouse stock they are rationed proportionally. In the
    ``"research_code"`` variant the rule is the research code's: the orders are checked
    against, and rationed from, the warehouse stock *before* the production finishing this
    step is stocked (``stock - SupplyChainSimulator.arriving_production``), and each share is
    rounded down with no remainder handed out; the warehouse's production then counts the
    full stock. So after a step of heavy production the stores get less than the warehouse
    holds, which is what makes the paper's Heur datasets as weak as they are (1W10S with the
    paper's levels: 15 % of MPC-Oracle under this rule, 81 % if the full stock were
    rationed). In ``"paper_text"`` the full stock is rationed, in whole units where actions
    are integers, the remainder to the largest fractional shares.

    Parameters
    ----------
    config : SupplyChainConfig or str
    store_levels : (stores,) or (B, stores)
    warehouse_level : float or (B,)
    name : str
        Label in results and dataset metadata.
    """

    name = "heuristic"

    def __init__(self, config: SupplyChainConfig | str, store_levels: Any,
                 warehouse_level: Any, *, name: str = "heuristic") -> None:
        self.config = c = get_config(config)
        sl = np.asarray(store_levels, dtype=float)
        wl = np.asarray(warehouse_level, dtype=float)
        if sl.shape[-1:] != (c.n_stores,) or sl.ndim > 2:
            raise InputError(
                f"store_levels must have shape ({c.n_stores},) or (B, {c.n_stores}), got "
                f"{sl.shape}."
            )
        if wl.ndim > 1:
            raise InputError(f"warehouse_level must be a scalar or (B,), got {wl.shape}.")
        if not (np.all(np.isfinite(sl)) and np.all(np.isfinite(wl))):
            raise InputError(
                f"order-up-to levels must be finite numbers, got store_levels "
                f"{sl.tolist()} and warehouse_level {wl.tolist()}."
            )
        if np.any(sl < 0) or np.any(wl < 0):
            raise InputError("order-up-to levels must be non-negative.")
        self.store_levels = np.clip(sl, 0.0, c.store_capacity)
        self.warehouse_level = np.clip(wl, 0.0, c.warehouse_capacity)
        self.name = name

    def act(self, sim: SupplyChainSimulator) -> np.ndarray:
        c = self.config
        y = sim.available
        stock = y[:, 0]
        if c.research_code:
            orders = np.maximum(0.0, self.store_levels - (y[:, 1:] - sim.backlog_after_sales))
            orders = _ration_down(orders, stock - sim.arriving_production)
        else:
            orders = np.maximum(0.0, self.store_levels - y[:, 1:])
            orders = ration(orders, stock, c.integer_actions)
        left = np.maximum(0.0, stock - orders.sum(axis=1))
        room = np.minimum(c.production_capacity, c.warehouse_capacity - left)
        production = np.clip(self.warehouse_level - left, 0.0, room)
        if c.integer_actions:
            production = np.floor(production + 1e-9)
        return np.concatenate([production[:, None], orders], axis=1)

    def describe(self) -> dict[str, Any]:
        return {"policy": self.name, "store_levels": np.asarray(self.store_levels).tolist(),
                "warehouse_level": np.asarray(self.warehouse_level).tolist()}


def _ration_down(orders: np.ndarray, stock: np.ndarray) -> np.ndarray:
    """The research code's rationing: where ``orders (B, stores)`` exceed ``stock (B,)``,
    each store gets ``floor(stock x its share of the orders)``; elsewhere the orders."""
    total = orders.sum(axis=1)
    short = total > stock + 1e-9
    share = np.where(short, np.maximum(stock, 0.0) / np.maximum(total, 1e-300), 1.0)
    return np.where(short[:, None], np.floor(orders * share[:, None] + 1e-9), orders)


def simulate_returns(config: SupplyChainConfig, policy: Policy, demand: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Run ``policy`` on demand paths ``(B, T, stores)``: ``(returns (B,), violations (B,))``."""
    sim = SupplyChainSimulator(config, demand.shape[0])
    sim.reset(demand=demand)
    ret = np.zeros(demand.shape[0])
    viol = np.zeros(demand.shape[0], dtype=int)
    while not sim.done:
        _, r, _, info = sim.step(policy.act(sim))
        ret += r
        viol += info["violations"]
    return ret, viol


@dataclass(frozen=True)
class GridSearchResult:
    """Best levels of the order-up-to policy and the search's record."""

    store_levels: np.ndarray
    """(stores,) best order-up-to level per store."""
    warehouse_level: float
    """Best warehouse level."""
    mean_return: float
    """Mean return of the best levels over the search episodes."""
    evaluated: int
    """Number of level combinations tried."""

    def policy(self, config: SupplyChainConfig | str, name: str = "heuristic_tuned"
               ) -> OrderUpToPolicy:
        return OrderUpToPolicy(config, self.store_levels, self.warehouse_level, name=name)


def _evaluate_levels(c: SupplyChainConfig, stores: np.ndarray, warehouse: np.ndarray,
                     demand: np.ndarray) -> np.ndarray:
    """Mean return of each of ``G`` level settings over the same ``E`` demand paths."""
    G, E = stores.shape[0], demand.shape[0]
    pol = OrderUpToPolicy(c, np.repeat(stores, E, axis=0), np.repeat(warehouse, E))
    ret, _ = simulate_returns(c, pol, np.tile(demand, (G, 1, 1)))
    return ret.reshape(G, E).mean(axis=1)


def grid_search_order_up_to(
    config: SupplyChainConfig | str,
    episodes: int = 20,
    seed: int = 0,
    sweeps: int = 2,
    warehouse_step: float = 1.0,
) -> GridSearchResult:
    """Find the order-up-to levels by grid search on ``episodes`` demand paths.

    First a full grid over one common store level (``0 .. store capacity``, step 1) and the
    warehouse level (``0 .. warehouse capacity``, step ``warehouse_step``); then
    ``sweeps`` rounds of coordinate search, each store's level over its whole integer grid
    and the warehouse level over its grid, the others held. All candidates see the same
    demand paths (common random numbers), so the search is deterministic given ``seed``.
    """
    c = get_config(config)
    if episodes < 1 or sweeps < 0 or warehouse_step <= 0:
        raise InputError("episodes must be >= 1, sweeps >= 0 and warehouse_step > 0.")
    demand = sample_demands(c, episodes, seed)
    store_grid = np.arange(0.0, float(c.store_capacity.max()) + 1.0)
    wh_grid = np.arange(0.0, c.warehouse_capacity + 1e-9, warehouse_step)
    ss, ww = np.meshgrid(store_grid, wh_grid, indexing="ij")
    stores = np.repeat(ss.reshape(-1, 1), c.n_stores, axis=1)
    scores = _evaluate_levels(c, stores, ww.reshape(-1), demand)
    evaluated = scores.size
    best = int(np.argmax(scores))
    levels = np.minimum(stores[best].copy(), c.store_capacity)
    wh = float(ww.reshape(-1)[best])
    best_score = float(scores[best])
    for _ in range(sweeps):
        improved = False
        for i in range(c.n_stores):
            cand = np.repeat(levels[None], store_grid.size, axis=0)
            cand[:, i] = np.minimum(store_grid, c.store_capacity[i])
            sc = _evaluate_levels(c, cand, np.full(store_grid.size, wh), demand)
            evaluated += sc.size
            k = int(np.argmax(sc))
            if sc[k] > best_score + 1e-9:
                levels, best_score, improved = cand[k].copy(), float(sc[k]), True
        cand_w = np.repeat(levels[None], wh_grid.size, axis=0)
        sc = _evaluate_levels(c, cand_w, wh_grid, demand)
        evaluated += sc.size
        k = int(np.argmax(sc))
        if sc[k] > best_score + 1e-9:
            wh, best_score, improved = float(wh_grid[k]), float(sc[k]), True
        if not improved:
            break
    log.info("order-up-to grid search on %s: levels %s, warehouse %g, mean return %.1f",
             c.name, levels.tolist(), wh, best_score)
    return GridSearchResult(levels, wh, best_score, evaluated)


# --------------------------------------------------------------------------- MPC


MPC_SLACK_WEIGHT = 1000.0
"""Weight of the MPC's store-capacity slack in the ``"research_code"`` variant: large
against every per-unit profit (<= 15 + 22.5), so capacity slack is minimised first."""


class _MPCModel:
    """The planning MILP for ``h`` decision steps, built once in HiGHS, re-solved with new
    initial state and demand.

    Variables per decision step ``k``: production ``p_k``, shipments ``f_k``, warehouse
    stock ``W_{k+1}``, store stock on arrival ``I_{k+1}``; where step ``k+1`` is still in
    the episode, sales ``S_{k+1}``, stock after sales ``Y_{k+1}`` and backlog ``B_{k+1}``.

    ``soft`` (the research code's environment): holding is charged on ``Y`` and on the
    warehouse stock after shipping, ``I`` is unbounded, and ``Y_{k+1} <= cap + E_{k+1}``
    with the slack ``E`` weighted ``MPC_SLACK_WEIGHT`` (lexicographically first). Otherwise
    holding is charged on ``I`` and ``W`` and ``I <= cap`` is a hard bound.
    """

    def __init__(self, c: SupplyChainConfig, h: int, final_sales: bool, integer: bool,
                 time_limit: float, mip_rel_gap: float, soft: bool = False) -> None:
        import highspy

        n = c.n_stores
        self.n, self.h = n, h
        cols_lo: list[float] = []
        cols_hi: list[float] = []
        cost: list[float] = []
        integ: list[int] = []

        def add(count: int, lo: float | np.ndarray, hi: float | np.ndarray, cst: Any,
                is_int: bool) -> np.ndarray:
            start = len(cost)
            cols_lo.extend(np.broadcast_to(lo, (count,)).tolist())
            cols_hi.extend(np.broadcast_to(hi, (count,)).tolist())
            cost.extend(np.broadcast_to(cst, (count,)).tolist())
            integ.extend([1 if is_int else 0] * count)
            return np.arange(start, start + count)

        hs = np.asarray(c.storage_cost)
        P, F, W, I, S, Y, B, E = [], [], [], [], [], [], [], []
        for k in range(h):
            P.append(add(1, 0.0, c.production_capacity, c.production_cost, integer)[0])
            if soft:
                # Warehouse holding hs0 (W_k - sum f_k) for k = 0..h-1 (W_0 is given).
                F.append(add(n, 0.0, np.inf, c.transport_cost - hs[0], integer))
                W.append(add(1, 0.0, c.warehouse_capacity, hs[0] if k < h - 1 else 0.0,
                             False)[0])
                I.append(add(n, 0.0, np.inf, 0.0, False))
            else:
                F.append(add(n, 0.0, np.inf, c.transport_cost, integer))
                W.append(add(1, 0.0, c.warehouse_capacity, hs[0], False)[0])
                I.append(add(n, 0.0, c.store_capacity, hs[1:], False))
            if k < h - 1 or final_sales:
                S.append(add(n, 0.0, np.inf, -c.price, False))
                Y.append(add(n, 0.0, np.inf, hs[1:] if soft else 0.0, False))
                B.append(add(n, 0.0, np.inf, c.backorder_cost, False))
                if soft:
                    E.append(add(n, 0.0, np.inf, MPC_SLACK_WEIGHT, False))
        rows: list[tuple[list[int], list[float]]] = []
        lo: list[float] = []
        hi: list[float] = []
        self.stock_row = self.balance_row = -1
        self.arrival_rows = np.zeros(n, dtype=int)
        self.backlog_rows = np.zeros((len(S), n), dtype=int)

        def row(idx: list[int], val: list[float], lower: float, upper: float) -> int:
            rows.append((idx, val))
            lo.append(lower)
            hi.append(upper)
            return len(rows) - 1

        for k in range(h):
            # Shipments come out of the warehouse's stock: sum f_k <= W_k.
            idx, val = list(F[k]), [1.0] * n
            if k > 0:
                idx.append(W[k - 1])
                val.append(-1.0)
            r = row(idx, val, -np.inf, 0.0)
            if k == 0:
                self.stock_row = r
            # W_{k+1} = W_k - sum f_k + p_k.
            idx, val = [W[k], P[k], *F[k]], [1.0, -1.0] + [1.0] * n
            if k > 0:
                idx.append(W[k - 1])
                val.append(-1.0)
            r = row(idx, val, 0.0, 0.0)
            if k == 0:
                self.balance_row = r
            for i in range(n):
                # I_{k+1} = Y_k + f_k.
                idx, val = [I[k][i], F[k][i]], [1.0, -1.0]
                if k > 0:
                    idx.append(Y[k - 1][i])
                    val.append(-1.0)
                r = row(idx, val, 0.0, 0.0)
                if k == 0:
                    self.arrival_rows[i] = r
            if k < len(S):
                for i in range(n):
                    # Y_{k+1} = I_{k+1} - S_{k+1};  B_{k+1} = B_k + d_{k+1} - S_{k+1}.
                    row([Y[k][i], I[k][i], S[k][i]], [1.0, -1.0, 1.0], 0.0, 0.0)
                    idx, val = [B[k][i], S[k][i]], [1.0, 1.0]
                    if k > 0:
                        idx.append(B[k - 1][i])
                        val.append(-1.0)
                    self.backlog_rows[k, i] = row(idx, val, 0.0, 0.0)
                    if soft:
                        # Y_{k+1} - E_{k+1} <= cap (soft store capacity after sales).
                        row([Y[k][i], E[k][i]], [1.0, -1.0], -np.inf,
                            float(c.store_capacity[i]))
        self.row_lo = np.array(lo)
        self.row_hi = np.array(hi)
        self.n_sales = len(S)
        self.P, self.F = np.array(P), np.array(F)
        lp = highspy.HighsLp()
        ncol, nrow = len(cost), len(rows)
        lp.num_col_, lp.num_row_ = ncol, nrow
        lp.col_cost_ = np.array(cost)
        lp.col_lower_ = np.array(cols_lo)
        lp.col_upper_ = np.array(cols_hi)
        lp.row_lower_ = self.row_lo
        lp.row_upper_ = self.row_hi
        starts, index, value = [0], [], []
        for idx, val in rows:
            index.extend(idx)
            value.extend(val)
            starts.append(len(index))
        lp.a_matrix_.format_ = highspy.MatrixFormat.kRowwise
        lp.a_matrix_.start_ = np.array(starts, dtype=np.int32)
        lp.a_matrix_.index_ = np.array(index, dtype=np.int32)
        lp.a_matrix_.value_ = np.array(value, dtype=float)
        lp.a_matrix_.num_col_ = ncol
        lp.a_matrix_.num_row_ = nrow
        if integer:
            lp.integrality_ = [highspy.HighsVarType.kInteger if i else
                               highspy.HighsVarType.kContinuous for i in integ]
        hgh = highspy.Highs()
        hgh.setOptionValue("output_flag", False)
        hgh.setOptionValue("time_limit", float(time_limit))
        hgh.setOptionValue("mip_rel_gap", float(mip_rel_gap))
        hgh.passModel(lp)
        self._h: Any = hgh
        self._status_ok = (highspy.HighsModelStatus.kOptimal,
                           highspy.HighsModelStatus.kTimeLimit)
        self._rows = np.arange(nrow, dtype=np.int32)

    def solve(self, stock: float, available: np.ndarray, backlog: np.ndarray,
              demand: np.ndarray) -> np.ndarray:
        """First-step ``(production, shipments)``.

        Doing nothing is always feasible, so a run without a solution is a solver failure
        and raises ``SolveFailedError`` (a ``ValueError``) instead of acting on garbage.
        """
        lo, hi = self.row_lo.copy(), self.row_hi.copy()
        hi[self.stock_row] = stock
        lo[self.balance_row] = hi[self.balance_row] = stock
        lo[self.arrival_rows] = hi[self.arrival_rows] = available
        if self.n_sales:
            rhs = demand[: self.n_sales].copy()
            rhs[0] += backlog
            lo[self.backlog_rows] = hi[self.backlog_rows] = rhs
        h = self._h
        h.changeRowsBounds(len(self._rows), self._rows, lo, hi)
        run_status = h.run()
        model_status = h.getModelStatus()
        if model_status not in self._status_ok or not h.getInfo().primal_solution_status:
            raise SolveFailedError(
                f"the MPC MILP returned no solution (HiGHS run {run_status}, model "
                f"{model_status}). A 'threads' option that differs from the thread count of "
                f"HiGHS's global scheduler, set by an earlier solve in this process, fails "
                f"MIP runs this way; leave 'threads' at its default.",
                Status.NUMERICAL_ERROR,
            )
        x = np.asarray(h.getSolution().col_value)
        return np.concatenate([[x[self.P[0]]], x[self.F[0]]])


class MPCPolicy:
    """Receding-horizon MILP: plan ``horizon`` steps on a demand forecast, apply the first.

    Parameters
    ----------
    config : SupplyChainConfig or str
    horizon : int
        Planning steps (the code's 10); cut at the episode's end.
    forecast : {"expected", "oracle"}
        ``"expected"``: the demand's conditional mean (rounded to integers for the MILP),
        an unbiased forecast whose error is the demand noise (the behaviour policy "MPC");
        ``"oracle"``: the realised future demand (perfect foresight, "MPC-Oracle", the
        normalising reference).
    integer : bool
        Production and shipments integer (a MILP, as in the code); False solves the LP
        relaxation.
    time_limit, mip_rel_gap : float
        HiGHS limits per solve.
    """

    def __init__(self, config: SupplyChainConfig | str, horizon: int = 10,
                 forecast: str = "expected", integer: bool = True, time_limit: float = 10.0,
                 mip_rel_gap: float = 1e-4) -> None:
        self.config = get_config(config)
        if not (isinstance(horizon, int) and horizon >= 1):
            raise InputError(f"horizon must be a positive integer, got {horizon!r}.")
        if forecast not in ("expected", "oracle"):
            raise InputError(f"forecast must be 'expected' or 'oracle', got {forecast!r}.")
        self.horizon, self.forecast, self.integer = horizon, forecast, bool(integer)
        self.time_limit, self.mip_rel_gap = float(time_limit), float(mip_rel_gap)
        self.name = "mpc_oracle" if forecast == "oracle" else "mpc"
        self._models: dict[tuple[int, bool], _MPCModel] = {}

    def _model(self, t: int) -> _MPCModel:
        T = self.config.episode_length
        h = min(self.horizon, T - t)
        key = (h, t + h <= T - 1)
        if key not in self._models:
            self._models[key] = _MPCModel(self.config, h, key[1], self.integer,
                                          self.time_limit, self.mip_rel_gap,
                                          soft=self.config.soft_store_capacity)
        return self._models[key]

    def act(self, sim: SupplyChainSimulator) -> np.ndarray:
        c = self.config
        model = self._model(sim.t)
        if self.forecast == "oracle":
            d = sim.future_demand(model.h)
        else:
            # Integral demand keeps the MILP as easy as the oracle's (fractional right-hand
            # sides made HiGHS hit its time limit); rounding moves the mean by < 0.5.
            d = sim.forecast(model.h)
            d = np.round(d) if self.integer else d
        y = sim.available
        back = sim.backlog_after_sales
        out = np.zeros((sim.batch_size, 1 + c.n_stores))
        for b in range(sim.batch_size):
            out[b] = model.solve(float(y[b, 0]), y[b, 1:], back[b], d[b])
        if self.integer:
            out = np.round(out)
        return _feasible(c, y, out)

    def describe(self) -> dict[str, Any]:
        return {"policy": self.name, "horizon": self.horizon, "forecast": self.forecast,
                "integer": self.integer}


def _feasible(c: SupplyChainConfig, y: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Clip solver round-off so that actions stay within the warehouse stock, the warehouse
    and production capacities and (hard capacity only) the store capacities."""
    out = np.maximum(a, 0.0)
    if not c.soft_store_capacity:
        out[:, 1:] = np.minimum(out[:, 1:], np.maximum(0.0, c.store_capacity - y[:, 1:]))
    out[:, 1:] = ration(out[:, 1:], y[:, 0], c.integer_actions)
    position = y[:, 0] - out[:, 1:].sum(axis=1)
    out[:, 0] = np.clip(out[:, 0], 0.0,
                        np.maximum(0.0, np.minimum(c.production_capacity,
                                                   c.warehouse_capacity - position)))
    return out
