"""The low-level LP controller of the supply chain, declared in CasADi, and its inverse.

Given the goal ``u = (desired production, desired shipment to each store)`` and the state
``s = (warehouse stock, store stock s_i)``, the controller chooses production ``p`` and
shipments ``f``. ``s_i`` is ``env.SupplyChainSimulator.controller_stock``: in the default
``"research_code"`` variant the most stock that can remain after the next step's sales
(``x_i - d_i - b_i - dmin_i(t+1)``, negative when backlog or coming demand exceed the
stock), so the capacity row rules out the excess after sales that this variant charges
(OHIO never violates it) without capping sales at the capacity; in ``"paper_text"`` the
stock after this step's sales, so it bounds the stock on arrival. The shipment goals'
natural bound is ``config.shipment_high``.

    lexicographically minimise   ( sum_i e_i ,  |p - u_0| + sum_i |f_i - u_i| )
    subject to   s_i + f_i - e_i <= cap_i      (store capacity, e >= 0 the excess)
                 sum_i f_i <= s_0              (warehouse stock)
                 s_0 - sum_i f_i + p <= cap_0  (warehouse capacity)
                 p <= production capacity,   p, f, e >= 0,

the absolute values written with split variables (``p - d_p^+ + d_p^- = u_0`` and so on).
The store goal is a desired *inflow*, as in the research code: that is what makes the
appendix's closed form read "store goal = incoming flow, production goal = realised
production".

Lexicographic order by one weighted LP. The objective is ``W sum_i e_i + (sum of
deviations)`` with ``W = CAPACITY_WEIGHT = 3``. Any ``W > 2`` gives exactly the
lexicographic solutions: at an optimum ``e_i = max(0, s_i + f_i - cap_i)``; if some
``e_i`` exceeds its least value ``max(0, s_i - cap_i)`` then ``f_i > 0`` and lowering
``f_i`` by ``eps`` (and ``p`` by ``eps`` where the warehouse capacity binds, which with
``s_0 <= cap_0``, true of every state the environment produces, needs ``p > 0``) stays
feasible, lowers ``W sum e`` by ``W eps`` and raises the
deviations by at most ``2 eps``. So every optimum of the weighted LP has the least total
excess, and among those it minimises the deviations: the lexicographic optimum.
``LPController.solve_lexicographic`` does the two solves and the tests compare them.

The goal enters only equality right-hand sides with constant matrices, so
``derive_inverse`` gives ``"dual_lp"``. Observed (production, shipments) are lifted to
the LP's decision vector with zero deviations and the least excess; when the action is
feasible and overfills no store, that vector is optimal for the goal equal to it, which
is the closed form, and the duality gap certifies it.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

import ohio_opt as oo
from ohio_opt.errors import InputError
from ohio_opt.solvers import LinearProgram, Status

from .config import SupplyChainConfig, get_config

__all__ = ["CAPACITY_WEIGHT", "LPController", "ControllerResult"]

CAPACITY_WEIGHT = 3.0
"""Weight of store-capacity excess over the L1 deviations; any value > 2 is exact."""


class ControllerResult:
    """Solutions of a batch of controller LPs.

    Attributes
    ----------
    actions : (N, 1 + stores) production and shipments (the environment's action)
    decision : (N, n_lp) the LP's full decision vector
    excess : (N,) total store-capacity excess ``sum e``
    deviation : (N,) L1 deviation from the goals
    ok : (N,) bool, solved to optimality
    """

    def __init__(self, decision: np.ndarray, n_stores: int, ok: np.ndarray) -> None:
        n = n_stores
        self.decision = decision
        self.actions = decision[:, : 1 + n]
        self.deviation = decision[:, 1 + n : 3 * n + 3].sum(axis=1)
        self.excess = decision[:, 3 * n + 3 :].sum(axis=1)
        self.ok = ok


class LPController:
    """The goal-conditioned LP of one configuration.

    Attributes
    ----------
    policy : ohio_opt.ImplicitPolicy
        The declaration (state ``stock`` (1 + stores), goal ``goal`` (1 + stores), action
        ``lp_decision`` (4 stores + 3)).
    inverse : ohio_opt.Inverse
        ``derive_inverse(policy)``, method ``"dual_lp"``.
    cost : (4 stores + 3,)
        The LP's cost vector (weight on the excess, 1 on each deviation).
    goal_low, goal_high : (1 + stores,)
        Natural goal bounds: production within capacity, shipments within
        ``config.shipment_high``.
    """

    def __init__(self, config: SupplyChainConfig | str, weight: float = CAPACITY_WEIGHT) -> None:
        self.config = c = get_config(config)
        if not weight > 2:
            raise InputError(
                f"weight must exceed 2 for the weighted LP to equal the lexicographic one, got "
                f"{weight}."
            )
        self.weight = float(weight)
        n = c.n_stores
        self.n_stores = n
        self.n_decision = 4 * n + 3
        s = ca.SX.sym("stock", n + 1)
        u = ca.SX.sym("goal", n + 1)
        a = ca.SX.sym("lp_decision", self.n_decision)
        p, f = a[0], a[1 : n + 1]
        dp_plus, dp_minus = a[n + 1], a[n + 2]
        df_plus, df_minus = a[n + 3 : 2 * n + 3], a[2 * n + 3 : 3 * n + 3]
        e = a[3 * n + 3 :]
        cap = ca.DM(c.store_capacity)
        objective = (self.weight * ca.sum1(e) + dp_plus + dp_minus + ca.sum1(df_plus)
                     + ca.sum1(df_minus))
        constraints = [
            a >= 0,
            p <= c.production_capacity,
            ca.sum1(f) <= s[0],
            s[0] - ca.sum1(f) + p <= c.warehouse_capacity,
            s[1:] + f - e <= cap,
            p - dp_plus + dp_minus == u[0],
            f - df_plus + df_minus == u[1:],
        ]
        self.policy = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=objective,
                                        constraints=constraints)
        self.inverse = oo.derive_inverse(self.policy)
        self.goal_low = np.zeros(n + 1)
        self.goal_high = np.concatenate([[c.production_capacity], c.shipment_high])
        self._build_lp(s, u, a)

    # ------------------------------------------------------------------ forward
    def _build_lp(self, s: Any, u: Any, a: Any) -> None:
        """The declaration's rows ``G a + H u + E s + k`` as a HiGHS LP (one source of truth)."""
        pol = self.policy
        g = pol.constraint_expr
        lo, hi = pol.constraint_bounds
        mats = ca.Function("rows", [], [ca.jacobian(g, a), ca.jacobian(g, u), ca.jacobian(g, s),
                                        ca.substitute(ca.substitute(ca.substitute(
                                            g, a, ca.DM.zeros(a.shape[0])), u,
                                            ca.DM.zeros(u.shape[0])), s,
                                            ca.DM.zeros(s.shape[0])),
                                        ca.gradient(pol.objective, a)])
        G, H, E, k, cost = (np.asarray(m.full()) for m in mats.call([]))
        k = k.reshape(-1)
        eq = lo == hi
        self._H, self._E, self._k, self._eq = H, E, k, eq
        self.cost = cost.reshape(-1)
        self._lp = LinearProgram(c=self.cost, A_ub=G[~eq], b_ub=np.zeros(int((~eq).sum())),
                                 A_eq=G[eq], b_eq=np.zeros(int(eq.sum())), lb=-np.inf,
                                 ub=np.inf)
        self._G = G
        n = self.n_stores
        e_rows = np.zeros((n, self.n_decision))
        e_rows[:, 3 * n + 3 :] = np.eye(n)
        self._excess_cost = e_rows.sum(axis=0)
        self._deviation_cost = np.zeros(self.n_decision)
        self._deviation_cost[1 + n : 3 * n + 3] = 1.0

    def _rhs(self, states: np.ndarray, goals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        offset = goals @ self._H.T + states @ self._E.T + self._k
        rhs = -offset
        return rhs[:, ~self._eq], rhs[:, self._eq]

    def _check(self, states: Any, goals: Any) -> tuple[np.ndarray, np.ndarray]:
        S = np.atleast_2d(np.asarray(states, dtype=float))
        U = np.atleast_2d(np.asarray(goals, dtype=float))
        w = self.n_stores + 1
        if S.ndim != 2 or S.shape[1] != w:
            raise InputError(f"states must have shape (N, {w}), got {np.shape(states)}.")
        if U.ndim != 2 or U.shape[1] != w:
            raise InputError(
                f"goals must have shape (N, {w}) (production, then one shipment per store), "
                f"got {np.shape(goals)}; a high-level policy (goal_fn) must return {w} goal "
                "entries per state."
            )
        if U.shape != S.shape:
            raise InputError(
                f"goals must have the states' shape {S.shape} (production, then one shipment "
                f"per store), got {np.shape(goals)}."
            )
        if not (np.all(np.isfinite(S)) and np.all(np.isfinite(U))):
            raise InputError("states and goals must be finite.")
        return S, U

    def solve(self, states: Any, goals: Any) -> ControllerResult:
        """Solve the (weighted, hence lexicographic) LP for a batch.

        Parameters
        ----------
        states : (N, 1 + stores)
            Warehouse stock, then each store's ``controller_stock``.
        goals : (N, 1 + stores)
            Desired production, then desired shipment to each store.
        """
        S, U = self._check(states, goals)
        b_ub, b_eq = self._rhs(S, U)
        # Cold starts: which optimal vertex comes back (ties among stores when the
        # warehouse is short) must not depend on what was solved before.
        batch = self._lp.solve_many(b_ub=b_ub, b_eq=b_eq, warm_start=False)
        x = np.where(batch.ok[:, None], batch.x, np.nan)
        # HiGHS returns values within its tolerance; keep the physical quantities >= 0.
        x = np.where(np.isfinite(x), np.maximum(x, 0.0), x)
        return ControllerResult(x, self.n_stores, batch.ok)

    def act(self, states: Any, goals: Any) -> np.ndarray:
        """Production and shipments ``(N, 1 + stores)`` for goals (raises if an LP fails)."""
        res = self.solve(states, goals)
        if not res.ok.all():
            bad = int(np.flatnonzero(~res.ok)[0])
            raise InputError(
                f"the controller LP failed for row {bad} (state {np.atleast_2d(states)[bad]}); "
                f"the warehouse stock must be non-negative and within its capacity."
            )
        return res.actions

    def evaluate(self, states: Any, goals: Any, params: Any = None) -> np.ndarray:
        """The low-level policy of ``ohio_opt.HierarchicalAgent`` and
        ``ohio_opt.envs.GoalConditionedEnv``: goals ``(N, 1 + stores)`` are clipped to the
        natural bounds ``[goal_low, goal_high]`` and solved by :meth:`act`. Where the
        environment's actions are integers (``"research_code"``) the solution is floored,
        which with integral states keeps every LP constraint, so the environment's rounding
        cannot break one."""
        if params is not None:
            raise InputError("the supply-chain LP has no per-step parameters; pass params=None.")
        S, U = self._check(states, goals)
        actions = self.act(S, np.clip(U, self.goal_low, self.goal_high))
        if self.config.integer_actions:
            actions = np.floor(actions + 1e-6)
        return actions

    def solve_lexicographic(self, states: Any, goals: Any) -> ControllerResult:
        """The two-solve reference: least excess first, then least deviation at that excess."""
        S, U = self._check(states, goals)
        b_ub, b_eq = self._rhs(S, U)
        first = LinearProgram(c=self._excess_cost, A_ub=self._G[~self._eq], b_ub=b_ub[0],
                              A_eq=self._G[self._eq], b_eq=b_eq[0], lb=-np.inf, ub=np.inf)
        A2 = np.vstack([self._G[~self._eq], self._excess_cost[None]])
        second = LinearProgram(c=self._deviation_cost, A_ub=A2, b_ub=np.zeros(A2.shape[0]),
                               A_eq=self._G[self._eq], b_eq=b_eq[0], lb=-np.inf, ub=np.inf)
        out = np.full((S.shape[0], self.n_decision), np.nan)
        ok = np.zeros(S.shape[0], dtype=bool)
        for i in range(S.shape[0]):
            r1 = first.solve(b_ub=b_ub[i], b_eq=b_eq[i])
            if r1.status is not Status.OPTIMAL:
                continue
            r2 = second.solve(b_ub=np.append(b_ub[i], r1.objective + 1e-9), b_eq=b_eq[i])
            if r2.status is Status.OPTIMAL:
                out[i], ok[i] = r2.x, True
        return ControllerResult(out, self.n_stores, ok)

    # ------------------------------------------------------------------ inverse
    def lift(self, states: Any, actions: Any) -> np.ndarray:
        """The LP decision vector of observed ``(production, shipments)``: zero deviations,
        least excess ``e_i = max(0, s_i + f_i - cap_i)``. Shape ``(N, 4 stores + 3)``."""
        S = np.atleast_2d(np.asarray(states, dtype=float))
        A = np.atleast_2d(np.asarray(actions, dtype=float))
        n = self.n_stores
        if A.shape != (S.shape[0], n + 1):
            raise InputError(
                f"actions must have shape ({S.shape[0]}, {n + 1}) (production, shipments), "
                f"got {A.shape}."
            )
        out = np.zeros((S.shape[0], self.n_decision))
        out[:, : n + 1] = A
        out[:, 3 * n + 3 :] = np.maximum(0.0, S[:, 1:] + A[:, 1:] - self.config.store_capacity)
        return out

    def closed_form_goals(self, actions: Any) -> np.ndarray:
        """The appendix's inverse: production goal = realised production, store goal =
        incoming flow. ``(N, 1 + stores) -> (N, 1 + stores)``."""
        return np.atleast_2d(np.asarray(actions, dtype=float)).copy()

    def recover_goals(self, states: Any, actions: Any) -> oo.InverseResult:
        """Goals making observed ``(production, shipments)`` optimal, via ``dual_lp``."""
        S = np.atleast_2d(np.asarray(states, dtype=float))
        return self.inverse.solve(S, actions=self.lift(S, actions))
