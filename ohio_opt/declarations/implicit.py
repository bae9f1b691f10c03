"""Declared implicit policies: ``ImplicitPolicy``, a controller that solves an LP, QP or NLP.

The declaration holds the problem in CasADi symbols; ``from_cvxpy`` (the cvxpy front end,
``from_cvxpy.py``) builds one from a cvxpy problem, and ``evaluate`` runs the batched
forward solve (``forward.py``).
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ..errors import DeclarationError
from ._symbols import (
    Symbolic,
    _as_params,
    _as_vector_symbol,
    _check_declaration,
    _describe,
    _freeze,
    _indexed,
    _symbol_key,
)

__all__ = ["ImplicitPolicy", "Constraint"]

@dataclass(frozen=True)
class Constraint:
    """One block of constraints in canonical form ``lower <= expr <= upper``."""

    expr: Symbolic
    lower: np.ndarray
    upper: np.ndarray

    @property
    def is_equality(self) -> np.ndarray:
        return np.asarray(self.lower == self.upper)


def _parse_constraint(c: Any, index: int) -> Constraint:
    """Turn a CasADi comparison into ``g <= 0`` or ``g == 0`` rows."""
    where = f"ImplicitPolicy constraints[{index}]"
    if isinstance(c, bool | np.bool_):
        raise DeclarationError(
            f"{where} is a Python bool ({c}); write the comparison with CasADi expressions, "
            f"e.g. `f >= 0`, and avoid chained comparisons like `0 <= f <= 1`."
        )
    if not isinstance(c, ca.SX | ca.MX):
        raise DeclarationError(
            f"{where} must be a CasADi comparison (expr <= b, expr >= b, expr == b), "
            f"got {_describe(c)}."
        )
    if isinstance(c, ca.MX):
        if c.is_op(ca.OP_LE) or c.is_op(ca.OP_LT):
            g = ca.vec(c.dep(0) - c.dep(1))
            n = g.shape[0]
            return Constraint(g, np.full(n, -np.inf), np.zeros(n))
        if c.is_op(ca.OP_EQ):
            g = ca.vec(c.dep(0) - c.dep(1))
            n = g.shape[0]
            return Constraint(g, np.zeros(n), np.zeros(n))
        raise DeclarationError(
            f"{where} is not a comparison; write it as expr <= b, expr >= b or expr == b."
        )
    rows, lows, ups = [], [], []
    flat = ca.vec(c)
    for k in range(flat.shape[0]):
        e = flat[k]
        if e.is_zero() or e.is_one():
            raise DeclarationError(
                f"{where} row {k} is constant ({e}); it involves no decision variable."
            )
        if e.op() in (ca.OP_LE, ca.OP_LT):
            rows.append(e.dep(0) - e.dep(1))
            lows.append(-np.inf)
            ups.append(0.0)
        elif e.op() == ca.OP_EQ:
            rows.append(e.dep(0) - e.dep(1))
            lows.append(0.0)
            ups.append(0.0)
        else:
            raise DeclarationError(
                f"{where} row {k} is not a comparison; write it as expr <= b, expr >= b or "
                f"expr == b."
            )
    return Constraint(ca.vertcat(*rows), np.array(lows), np.array(ups))


@dataclass(frozen=True, eq=False)
class ImplicitPolicy:
    """A low-level controller that solves an optimisation problem.

    ``(a, x) = argmin_{a, x} objective(s, u, a, x, p)  s.t.  constraints(s, u, a, x, p)``,
    and the controller applies ``a``.

    The decision vector is ``(action, *auxiliaries)``: the *action* ``a`` is what the
    controller applies (and what a dataset logs); the *auxiliaries* ``x`` are the other
    decision variables, solved for and discarded, such as an MPC's predicted states and
    the rest of its plan. ``n_action`` is the width of the applied action only. The
    forward map returns the action; the inverse compares the observed action only, and
    the auxiliaries are whatever makes it optimal.

    The problem should be convex. A QP whose Hessian (constant in the decision vector)
    has negative curvature on the null space of its equality constraints is refused
    (``problem_class`` raises a ``DeclarationError`` naming the direction); a Hessian
    that moves with the state, goal or params is not checked. NLP controllers are solved
    by CasADi's SQP method from a zero start and get a *local* solution: for a
    non-convex NLP, the action (and so the inverse) is that of the stationary point the
    solver reaches, which need not be the global optimum.

    Parameters
    ----------
    state, goal : casadi symbols
        Column vectors of the state ``s`` and goal ``u``.
    action : casadi symbol
        The applied decision variable ``a`` (pure symbol, column vector). With SX, a
        slice of a symbol is a pure symbol too, so ``action=V[:2]`` and
        ``auxiliaries=[V[2:]]`` split one decision vector ``V``.
    objective : casadi expression
        Scalar cost.
    constraints : list of CasADi comparisons
        ``expr <= b``, ``expr >= b`` or ``expr == b``, as ``casadi.Opti.subject_to`` takes
        them; vector comparisons give one row per element.
    params : symbol or list of symbols, optional
        Quantities known per transition (edge costs, capacities).
    auxiliaries : symbol or list of symbols, optional
        The decision variables that are not applied (pure-symbol column vectors, disjoint
        from every other symbol); each must appear in the problem.
    """

    state: Symbolic
    goal: Symbolic
    action: Symbolic
    objective: Symbolic
    constraints: tuple[Constraint, ...] = ()
    params: tuple[Symbolic, ...] = ()
    auxiliaries: tuple[Symbolic, ...] = ()

    def __init__(
        self,
        state: Symbolic,
        goal: Symbolic,
        action: Symbolic,
        objective: Symbolic,
        constraints: Sequence[Any] = (),
        params: Any = None,
        auxiliaries: Any = None,
    ) -> None:
        state = _as_vector_symbol(state, "ImplicitPolicy state")
        goal = _as_vector_symbol(goal, "ImplicitPolicy goal")
        action = _as_vector_symbol(action, "ImplicitPolicy action")
        pars = _as_params(params, "ImplicitPolicy params")
        auxs = _as_params(auxiliaries, "ImplicitPolicy auxiliaries")
        for i, x in enumerate(auxs):
            _as_vector_symbol(x, f"ImplicitPolicy auxiliaries[{i}]")
        if not isinstance(objective, ca.SX | ca.MX) or objective.numel() != 1:
            raise DeclarationError(
                f"ImplicitPolicy objective must be a scalar CasADi expression, got "
                f"{_describe(objective)}."
            )
        if isinstance(constraints, ca.SX | ca.MX) or not isinstance(constraints, Sequence):
            raise DeclarationError(
                "ImplicitPolicy constraints must be a list of CasADi comparisons, got "
                f"{_describe(constraints)}; wrap a single one in a list."
            )
        parsed = tuple(_parse_constraint(c, i) for i, c in enumerate(constraints))
        _check_declaration(
            "ImplicitPolicy",
            [("state", state), ("goal", goal), ("action", action), *_indexed("params", pars),
             *_indexed("auxiliaries", auxs)],
            [("objective", objective),
             *[(f"constraints[{i}]", c.expr) for i, c in enumerate(parsed)]],
        )
        g_all = ca.vertcat(objective, *[c.expr for c in parsed])
        if not ca.depends_on(g_all, goal):
            raise DeclarationError(
                "ImplicitPolicy: neither the objective nor the constraints depend on the goal, "
                "so no goal can be recovered; use the goal symbol in the problem."
            )
        if not ca.depends_on(g_all, action):
            raise DeclarationError(
                "ImplicitPolicy: the problem does not involve the action symbol; the action "
                "must be a decision variable of the objective and constraints."
            )
        for i, x in enumerate(auxs):
            if not ca.depends_on(g_all, x):
                raise DeclarationError(
                    f"ImplicitPolicy: auxiliaries[{i}] ({x.shape[0]} elements) does not appear "
                    f"in the objective or the constraints; drop it."
                )
        _freeze(self, state=state, goal=goal, action=action, objective=objective,
                constraints=parsed, params=pars, auxiliaries=auxs)

    @classmethod
    def from_cvxpy(cls, problem: Any, *, state: Any, goal: Any, action: Any) -> ImplicitPolicy:
        """Declare the controller from a cvxpy ``Problem``.

        Parameters
        ----------
        problem : cvxpy.Problem
            The controller's LP/QP/NLP; its objective and constraints are translated atom
            by atom into CasADi expressions
            (``ohio_opt.declarations.from_cvxpy.SUPPORTED_ATOMS`` lists the atoms; any
            other is refused with a DeclarationError naming it). The variable
            attributes ``nonneg``, ``nonpos`` and ``bounds`` become constraints. The
            piecewise-linear atoms of the decision variables (``abs``, ``norm1``,
            ``norm_inf``, ``maximum``/``pos``, ``minimum``/``neg``, ``max``, ``min``)
            become extra auxiliaries with linear rows (the epigraph reformulation, exact
            where the problem is DCP in them; elsewhere they are refused), so an L1
            objective gives an LP and a QP with an L1 term a QP. A Euclidean-norm bound
            ``norm(e, 2) <= b`` with ``b`` free of decision variables becomes
            ``sum_squares(e) <= b**2`` (and ``b >= 0``), whose derivatives exist where
            ``e = 0``; a norm bounded by decisions (a second-order cone), or nested in a
            constraint, is refused naming that rewrite. A problem that breaks cvxpy's
            DCP rules (``problem.is_dcp()`` False) is refused with cvxpy's explanation.
        state, goal : cvxpy.Parameter or list of them
            The parameters holding the state and the goal, stacked in the order given
            (matrix parameters flattened column-major).
        action : cvxpy.Variable, index expression of one, or list of them
            The applied action: whole variables, or elements of one, such as the first
            move ``U[:, 0]`` of a plan ``U``, stacked in the order given. Every other
            element of every variable of the problem becomes an auxiliary (one auxiliary
            symbol per variable, named after it), as do the epigraph variables (named
            after their atom, such as ``norm1_epigraph``).

        Other parameters of the problem become ``params`` under their cvxpy names.
        """
        from .from_cvxpy import translate_cvxpy

        return cls(**translate_cvxpy(problem, state, goal, action))

    @property
    def n_state(self) -> int:
        return int(self.state.shape[0])

    @property
    def n_goal(self) -> int:
        return int(self.goal.shape[0])

    @property
    def n_action(self) -> int:
        """Width of the applied action (not counting the auxiliaries)."""
        return int(self.action.shape[0])

    @property
    def decision(self) -> Symbolic:
        """The full decision vector ``(action, *auxiliaries)``."""
        if not self.auxiliaries:
            return self.action
        return ca.vertcat(self.action, *self.auxiliaries)

    @property
    def n_decision(self) -> int:
        """Width of the full decision vector; ``n_action`` plus the auxiliaries'."""
        return int(self.decision.shape[0])

    def evaluate(self, states: Any, goals: Any, params: Any = None) -> np.ndarray:
        """Actions for a batch: ``(N, ns), (N, nu) -> (N, na)``, the controller's own solve.

        The problem is solved for every row over the full decision vector and only the
        applied action is returned (the auxiliaries are dropped). LPs are solved on their
        matrices through ``ohio_opt.solvers`` (HiGHS, as ``derive_inverse(...).forward``
        with ``dual_lp``), QPs with constant Hessian and constraint matrix by the batched
        active-set solver ``ohio_opt.solvers.batch_qp.solve_qp_batch`` (as ``kkt``), other
        QPs and NLPs by CasADi (``qrqp`` / ``sqpmethod``). Rows whose problem is
        infeasible or unbounded, or whose solve fails, are NaN. ``params`` as for
        ``Inverse.solve``: an ``(N, n_params)`` array or a dict by name. So a declaration
        is itself a low-level policy for ``ohio_opt.HierarchicalAgent``.
        """
        from .forward import evaluate_implicit

        return evaluate_implicit(self, states, goals, params)

    @property
    def constraint_expr(self) -> Symbolic:
        """All constraint rows stacked, ``lower <= g <= upper``."""
        if not self.constraints:
            return type(self.action)(0, 1)
        return ca.vertcat(*[c.expr for c in self.constraints])

    @property
    def constraint_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.constraints:
            return np.zeros(0), np.zeros(0)
        return (
            np.concatenate([c.lower for c in self.constraints]),
            np.concatenate([c.upper for c in self.constraints]),
        )

    @property
    def problem_class(self) -> str:
        """``"lp"``, ``"qp"`` or ``"nlp"`` in the full decision vector.

        Raises ``DeclarationError`` where a nonsmooth operation (``fabs``, ``fmax``,
        ``fmin``, ``norm_1``, ``sign``, comparisons, ...) is applied to the decision
        variables: CasADi reports such terms with zero curvature (so ``|a|`` would pass for
        linear) and its Newton-type NLP solver returns wrong answers at their kinks, so no
        class is right for them. Rewrite them with auxiliaries (the epigraph
        reformulation: for ``|e|`` in the objective an auxiliary ``t`` with ``t >= e``,
        ``t >= -e``, and ``t`` in its place; ``|e| <= b`` as ``e <= b``, ``-e <= b``), or
        write the controller in cvxpy and use ``from_cvxpy``, which does so.
        """
        g = self.constraint_expr
        x = self.decision
        for where, expr in (("the objective", self.objective), ("a constraint", g)):
            op = _nonsmooth_in(expr, x)
            if op is not None:
                raise DeclarationError(
                    f"ImplicitPolicy: {where} applies the nonsmooth operation {op} to the "
                    f"decision variables, which CasADi's solvers cannot solve reliably (they "
                    f"see zero curvature and wrong derivatives at the kinks). Rewrite it with "
                    f"auxiliaries: for |e| in the objective add an auxiliary t with "
                    f"constraints t >= e and t >= -e and use t instead (max(e1, e2): t >= e1, "
                    f"t >= e2); write |e| <= b as e <= b and -e <= b. Or write the controller "
                    f"in cvxpy and use ImplicitPolicy.from_cvxpy, which does this rewrite."
                )
        linear_constraints = g.numel() == 0 or bool(ca.is_linear(g, x))
        if not linear_constraints:
            return "nlp"
        if bool(ca.is_linear(self.objective, x)):
            return "lp"
        if bool(ca.is_quadratic(self.objective, x)):
            _check_convex_qp(self)
            return "qp"
        return "nlp"


# Policies whose QP Hessian was checked (declarations are immutable: once is enough).
_CONVEX_CHECKED: weakref.WeakSet[Any] = weakref.WeakSet()


def _check_convex_qp(policy: ImplicitPolicy) -> None:
    """Refuse a QP whose Hessian has negative curvature on the equality constraints'
    null space, naming the direction; a Hessian that moves with the state, goal or
    params is not checked here (it is per transition)."""
    if policy in _CONVEX_CHECKED:
        return
    x = policy.decision
    known = ca.vertcat(policy.state, policy.goal, *[ca.vec(q) for q in policy.params])
    H = ca.hessian(policy.objective, x)[0]
    if ca.depends_on(H, known):
        _CONVEX_CHECKED.add(policy)
        return
    Hv = np.asarray(ca.Function("H", [], [ca.densify(H)]).call([])[0].full(), dtype=float)
    Z = np.eye(Hv.shape[0])
    g = policy.constraint_expr
    if g.numel():
        lo, hi = policy.constraint_bounds
        eq = np.flatnonzero(lo == hi)
        Jg = ca.jacobian(g, x)
        if eq.size and not ca.depends_on(Jg, known):
            Jv = np.asarray(ca.Function("J", [], [ca.densify(Jg)]).call([])[0].full())[eq]
            _, sv, vt = np.linalg.svd(Jv)
            r = int(np.sum(sv > 1e-10 * max(sv.max(initial=0.0), 1.0)))
            Z = vt[r:].T
    if Z.shape[1]:
        Hr = 0.5 * (Z.T @ Hv @ Z + (Z.T @ Hv @ Z).T)
        w, V = np.linalg.eigh(Hr)
        scale = max(1.0, float(np.abs(Hv).max(initial=0.0)))
        if w[0] < -1e-9 * scale:
            d = Z @ V[:, 0]
            d = d / np.abs(d).max() * np.sign(d[np.argmax(np.abs(d))])
            names = [str(e) for e in ca.vertsplit(x)] if isinstance(x, ca.SX) else None
            where = ("" if names is None else " (" + ", ".join(
                f"{n}: {v:.3g}" for n, v in zip(names, d, strict=True) if abs(v) > 1e-6)
                + ")")
            raise DeclarationError(
                f"ImplicitPolicy: the objective is quadratic but not convex: it has curvature "
                f"{w[0]:.3g} < 0 along the decision direction {np.round(d, 6).tolist()}"
                f"{where}, so its solvers would return a stationary point (a maximiser along "
                f"that direction), not a minimum. Minimise a convex objective (negate a "
                f"maximised concave one), or add constraints that fix that direction."
            )
    _CONVEX_CHECKED.add(policy)


_NONSMOOTH_OPS = {
    getattr(ca, name): name[3:].lower() for name in (
        "OP_FABS", "OP_FMAX", "OP_FMIN", "OP_SIGN", "OP_FLOOR", "OP_CEIL", "OP_FMOD",
        "OP_REMAINDER", "OP_COPYSIGN", "OP_IF_ELSE_ZERO", "OP_MMAX", "OP_MMIN", "OP_NORM1",
        "OP_NORMINF", "OP_LT", "OP_LE", "OP_EQ", "OP_NE", "OP_NOT", "OP_AND", "OP_OR",
    ) if hasattr(ca, name)
}


def _nonsmooth_in(expr: Symbolic, x: Symbolic) -> str | None:
    """The first nonsmooth operation ``expr`` applies to something depending on ``x``."""
    if expr.numel() == 0 or not ca.depends_on(expr, x):
        return None
    stack = list(ca.vertsplit(ca.vec(expr))) if isinstance(expr, ca.SX) else [expr]
    seen: set[int] = set()
    while stack:
        node = stack.pop()
        key = _symbol_key(node)
        if key in seen or node.is_symbolic() or node.is_constant():
            continue
        seen.add(key)
        if node.op() in _NONSMOOTH_OPS and ca.depends_on(node, x):
            return _NONSMOOTH_OPS[node.op()]
        stack.extend(node.dep(i) for i in range(node.n_dep()))
    return None
