"""Symbolic declarations: dynamics, explicit policies and implicit (optimisation) policies.

A declaration holds CasADi symbols (SX or MX) and expressions in them; it is validated on
construction and immutable afterwards. ``derive_inverse`` reads these declarations and
builds batched numeric functions from them.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ._batch import as_real_array
from .errors import DeclarationError

__all__ = [
    "Dynamics",
    "ExplicitPolicy",
    "ImplicitPolicy",
    "Constraint",
    "Symbolic",
    "check_finite_constants",
]

# CasADi SX or MX; typed loosely because casadi's stubs reject unions its API accepts.
Symbolic = Any

_INTEGRATORS = ("euler", "rk4")


# --------------------------------------------------------------------------- helpers


def _describe(x: Any) -> str:
    if isinstance(x, ca.SX | ca.MX):
        return f"{type(x).__name__} of shape {x.shape}"
    return type(x).__name__


def _as_symbol(x: Any, argument: str, *, allow_empty: bool = False) -> Symbolic:
    """Check that ``x`` is a pure CasADi symbol (or a vertcat of symbols) column vector."""
    if not isinstance(x, ca.SX | ca.MX):
        raise DeclarationError(
            f"{argument} must be a CasADi symbol (casadi.SX.sym or casadi.MX.sym), "
            f"got {_describe(x)}."
        )
    if not x.is_valid_input():
        raise DeclarationError(
            f"{argument} must be made of pure symbols (casadi.SX.sym(...) or a vertcat of "
            f"them), not an expression such as {str(x)[:60]!r}."
        )
    if x.numel() == 0 and not allow_empty:
        raise DeclarationError(f"{argument} has no elements; declare at least one.")
    return x


def _as_vector_symbol(x: Any, argument: str) -> Symbolic:
    x = _as_symbol(x, argument)
    if x.shape[1] != 1:
        raise DeclarationError(
            f"{argument} must be a column vector, got shape {x.shape}; "
            f"declare it as casadi.SX.sym(name, n)."
        )
    return x


def _as_params(params: Any, argument: str = "params") -> tuple[Symbolic, ...]:
    if params is None:
        return ()
    if isinstance(params, ca.SX | ca.MX):
        params = [params]
    if not isinstance(params, Sequence):
        raise DeclarationError(
            f"{argument} must be a CasADi symbol or a list of them, got {_describe(params)}."
        )
    out = tuple(_as_symbol(p, f"{argument}[{i}]") for i, p in enumerate(params))
    return out


def _as_expression(x: Any, argument: str) -> Symbolic:
    if isinstance(x, np.ndarray | float | int | ca.DM):
        raise DeclarationError(
            f"{argument} is a constant ({_describe(x)}); it must be a CasADi expression "
            f"in the declared symbols."
        )
    if not isinstance(x, ca.SX | ca.MX):
        raise DeclarationError(f"{argument} must be a CasADi expression, got {_describe(x)}.")
    if x.shape[1] != 1 and x.shape[0] == 1:
        x = x.T
    if x.shape[1] != 1:
        raise DeclarationError(f"{argument} must be a column vector, got shape {x.shape}.")
    return x


def _primitives(x: Symbolic) -> list[Symbolic]:
    return list(ca.symvar(x))


def _symbol_key(x: Symbolic) -> int:
    # Identity of a symbolic primitive: the node's hash (SX elements, MX nodes).
    return int(x.element_hash()) if isinstance(x, ca.SX) else hash(x)


def _check_declared(
    exprs: Sequence[tuple[str, Symbolic]], declared: Sequence[Symbolic], owner: str
) -> None:
    """Refuse expressions that contain symbols which are not declared inputs."""
    known = {_symbol_key(p) for d in declared for p in _primitives(d)}
    for name, expr in exprs:
        for prim in _primitives(expr):
            if _symbol_key(prim) not in known:
                raise DeclarationError(
                    f"{owner}: {name} contains the symbol {prim.name()!r}, which is not "
                    f"declared; pass it as state, goal, action or params."
                )


def _symbol_elements(x: Symbolic) -> list[tuple[int, str]]:
    """``(key, name)`` of every scalar symbol (SX) or symbol node (MX) of a pure input."""
    if isinstance(x, ca.SX):
        return [(int(e.element_hash()), str(e)) for e in ca.vertsplit(ca.vec(x))]
    return [(hash(p), str(p.name())) for p in x.primitives()]


def _check_distinct_inputs(owner: str, symbols: Sequence[tuple[str, Symbolic]]) -> None:
    """Refuse declared inputs (state, goal, action, params) that share a symbol.

    Each input must be its own symbol: a goal that is the state symbol, or a parameter
    reused as the action, makes the inverse ill-posed (and CasADi fails later, obscurely).
    """
    seen: dict[int, str] = {}
    for role, sym in symbols:
        for key, name in _symbol_elements(sym):
            if key in seen:
                first = seen[key]
                where = (f"{role} contains the symbol {name!r} twice" if first == role
                         else f"{first} and {role} share the symbol {name!r}")
                raise DeclarationError(
                    f"{owner}: {where}; state, goal, action and params must be distinct, "
                    f"disjoint symbols: declare each with its own casadi.SX.sym(name, n)."
                )
            seen[key] = role


def _check_kind(owner: str, symbols: Sequence[tuple[str, Symbolic]]) -> Any:
    kinds = {type(s) for _, s in symbols}
    if len(kinds) > 1:
        names = ", ".join(f"{n}: {type(s).__name__}" for n, s in symbols)
        raise DeclarationError(
            f"{owner} mixes SX and MX symbols ({names}); declare all of them with one kind."
        )
    return kinds.pop()


def _indexed(name: str, symbols: Sequence[Symbolic]) -> list[tuple[str, Symbolic]]:
    """``[("params[0]", p0), ...]``: the roles of a list of symbols in messages."""
    return [(f"{name}[{i}]", x) for i, x in enumerate(symbols)]


def _check_declaration(
    owner: str,
    inputs: Sequence[tuple[str, Symbolic]],
    outputs: Sequence[tuple[str, Symbolic]],
) -> None:
    """The checks every declaration shares, on its named inputs and expressions.

    One symbol kind (SX or MX) throughout; inputs that are distinct, disjoint symbols;
    expressions in the declared inputs only. Each refusal is a ``DeclarationError``
    naming ``owner`` and the offending role.
    """
    _check_kind(owner, [*inputs, *outputs])
    _check_distinct_inputs(owner, inputs)
    _check_declared(outputs, [x for _, x in inputs], owner)


def _freeze(obj: Any, **fields: Any) -> None:
    """Set the fields of a frozen declaration once, after validation."""
    for name, value in fields.items():
        object.__setattr__(obj, name, value)


def _nonfinite_constants(
    inputs: Sequence[Symbolic], outputs: Sequence[Symbolic], *, allow_inf: bool
) -> list[float]:
    """Non-finite numeric constants the expressions ``outputs`` use.

    NaN constants are always reported. Infinite ones are reported unless ``allow_inf``,
    or unless they only feed ``fmin``/``fmax`` (a clip without a bound).
    """
    f = ca.Function("constants", list(inputs), list(outputs))
    found: list[float] = []
    sx = f.is_a("SXFunction")
    inf_work: dict[int, float] = {}
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        if op == ca.OP_CONST:
            if sx:
                values = np.array([f.instruction_constant(k)], dtype=float)
            else:
                values = np.asarray(f.instruction_MX(k).to_DM().full(), dtype=float).ravel()
            nan = values[np.isnan(values)]
            inf = values[np.isinf(values)]
            found.extend(nan.tolist())
            for w in f.instruction_output(k):
                if inf.size and not allow_inf:
                    inf_work[w] = float(inf[0])
                else:
                    inf_work.pop(w, None)
            continue
        reads = [] if op == ca.OP_INPUT else list(f.instruction_input(k))
        if op not in (ca.OP_FMIN, ca.OP_FMAX):
            for w in reads:
                if w in inf_work:
                    found.append(inf_work.pop(w))
        if op != ca.OP_OUTPUT:
            for w in f.instruction_output(k):
                inf_work.pop(w, None)
    return found


def check_finite_constants(declaration: Any, label: str) -> None:
    """Refuse a declaration whose expressions contain NaN (or misplaced infinite) constants.

    A NaN gain or an infinite coefficient makes every recovered goal NaN (or the linear
    algebra fail); ``derive_inverse`` calls this on each policy and dynamics, ``label``
    naming it in the message ("policy", "policy[2]", "dynamics").
    """
    if isinstance(declaration, Dynamics):
        inputs = [declaration.state, declaration.action, *declaration.params]
        outputs, what, allow_inf = [declaration.next_state], "next_state", False
    elif isinstance(declaration, ExplicitPolicy):
        inputs = [declaration.state, declaration.goal, *declaration.params]
        outputs, what, allow_inf = [declaration.action], "action", False
    elif isinstance(declaration, ImplicitPolicy):
        inputs = [declaration.state, declaration.goal, declaration.action,
                  *declaration.auxiliaries, *declaration.params]
        outputs = [declaration.objective, declaration.constraint_expr]
        what, allow_inf = "objective or constraints", True
    else:
        return
    bad = _nonfinite_constants(inputs, outputs, allow_inf=allow_inf)
    if bad:
        kinds = sorted({"nan" if np.isnan(v) else ("inf" if v > 0 else "-inf") for v in bad})
        raise DeclarationError(
            f"the {label} ({type(declaration).__name__}) has {len(bad)} non-finite "
            f"constant(s) ({', '.join(kinds)}) in its {what}: a gain, matrix or offset it "
            f"was built from is not finite. Check the numbers it was declared with (for "
            f"instance np.isfinite(K).all()) and declare it again."
        )


# --------------------------------------------------------------------------- dynamics


@dataclass(frozen=True, eq=False)
class Dynamics:
    """Discrete-time dynamics ``s' = f(s, a, p)`` declared in CasADi symbols.

    Parameters
    ----------
    state, action : casadi.SX or casadi.MX
        Column-vector symbols of the state ``s`` and the low-level action ``a``.
    next_state : casadi expression
        The state one low-level step later, of the same width as ``state``.
    params : symbol or list of symbols, optional
        Quantities known per transition (linearisation points, costs); their values are
        given to ``Inverse.solve(params=...)``.
    """

    state: Symbolic
    action: Symbolic
    next_state: Symbolic
    params: tuple[Symbolic, ...] = ()

    def __init__(
        self, state: Symbolic, action: Symbolic, next_state: Symbolic, params: Any = None
    ) -> None:
        state = _as_vector_symbol(state, "Dynamics state")
        action = _as_vector_symbol(action, "Dynamics action")
        next_state = _as_expression(next_state, "Dynamics next_state")
        pars = _as_params(params, "Dynamics params")
        if next_state.shape[0] != state.shape[0]:
            raise DeclarationError(
                f"Dynamics next_state has {next_state.shape[0]} elements but state has "
                f"{state.shape[0]}; next_state must be the state one step later."
            )
        _check_declaration(
            "Dynamics",
            [("state", state), ("action", action), *_indexed("params", pars)],
            [("next_state", next_state)],
        )
        _freeze(self, state=state, action=action, next_state=next_state, params=pars)

    @property
    def n_state(self) -> int:
        return int(self.state.shape[0])

    @property
    def n_action(self) -> int:
        return int(self.action.shape[0])

    def function(self) -> ca.Function:
        """The step as a ``casadi.Function`` ``(s, a, *params) -> s'``."""
        names = ["s", "a"] + [f"p{i}" for i in range(len(self.params))]
        return ca.Function(
            "dynamics",
            [self.state, self.action, *self.params],
            [self.next_state],
            names,
            ["s_next"],
        )

    def step(self, states: Any, actions: Any, params: Any = None) -> np.ndarray:
        """Evaluate one step for a batch: ``(N, ns), (N, na) -> (N, ns)``."""
        from ._batch import evaluate_batched

        return evaluate_batched(
            self.function(), [states, actions], params, self.params, ("states", "actions")
        )

    @classmethod
    def linear(cls, A: Any, B: Any, c: Any = None, *, kind: str = "SX") -> Dynamics:
        """``s' = A s + B a (+ c)`` with numeric matrices.

        Parameters
        ----------
        A : (ns, ns) array
        B : (ns, na) array
        c : (ns,) array, optional
        kind : {"SX", "MX"}
            The symbol kind to declare the state and action with.
        """
        A_ = np.atleast_2d(as_real_array(A, "Dynamics.linear A", error=DeclarationError,
                                         expected="(ns, ns) matrix"))
        B_ = as_real_array(B, "Dynamics.linear B", error=DeclarationError,
                           expected="(ns, na) matrix")
        if B_.ndim == 1:
            B_ = B_[:, None]
        if A_.ndim != 2 or A_.shape[0] != A_.shape[1]:
            raise DeclarationError(f"A must be a square matrix, got shape {A_.shape}.")
        if B_.ndim != 2 or B_.shape[0] != A_.shape[0]:
            raise DeclarationError(
                f"B must have {A_.shape[0]} rows like A, got shape {B_.shape}."
            )
        if not (np.all(np.isfinite(A_)) and np.all(np.isfinite(B_))):
            raise DeclarationError(
                "A and B must be finite; they contain NaN or inf. Check how they were "
                "computed (np.isfinite(A).all(), np.isfinite(B).all())."
            )
        sym = _symbol_kind(kind)
        s = sym.sym("s", A_.shape[0])
        a = sym.sym("a", B_.shape[1])
        nxt = ca.mtimes(ca.DM(A_), s) + ca.mtimes(ca.DM(B_), a)
        if c is not None:
            c_ = as_real_array(c, "Dynamics.linear c", error=DeclarationError,
                               expected="vector").reshape(-1)
            if c_.shape != (A_.shape[0],) or not np.all(np.isfinite(c_)):
                raise DeclarationError(
                    f"c must be a finite vector of length {A_.shape[0]}, got shape {c_.shape}."
                )
            nxt = nxt + ca.DM(c_)
        return cls(state=s, action=a, next_state=nxt)

    @classmethod
    def from_ode(
        cls,
        state: Symbolic,
        action: Symbolic,
        rhs: Symbolic,
        dt: float,
        integrator: str = "rk4",
        params: Any = None,
        substeps: int = 1,
    ) -> Dynamics:
        """Discretise ``ds/dt = rhs(s, a, p)`` with a fixed-step integrator.

        Parameters
        ----------
        state, action, rhs, params
            As for the constructor, with ``rhs`` the time derivative of the state.
        dt : float
            The low-level step length; the action is held constant over it.
        integrator : {"rk4", "euler"}
            Explicit Runge-Kutta 4 or forward Euler.
        substeps : int
            Integrator steps per ``dt``.
        """
        state = _as_vector_symbol(state, "from_ode state")
        action = _as_vector_symbol(action, "from_ode action")
        rhs = _as_expression(rhs, "from_ode rhs")
        pars = _as_params(params, "from_ode params")
        if integrator not in _INTEGRATORS:
            raise DeclarationError(
                f"integrator must be one of {_INTEGRATORS}, got {integrator!r}."
            )
        real = isinstance(dt, int | float | np.integer | np.floating) and not isinstance(
            dt, bool | np.bool_)
        if not (real and np.isfinite(dt) and dt > 0):
            raise DeclarationError(
                f"dt must be a positive finite real number (the step length), got {dt!r}"
                + ("" if real else f" of type {type(dt).__name__}") + "."
            )
        if not (isinstance(substeps, int | np.integer) and not isinstance(substeps, bool)
                and substeps >= 1):
            raise DeclarationError(f"substeps must be a positive integer, got {substeps!r}.")
        substeps = int(substeps)
        if rhs.shape[0] != state.shape[0]:
            raise DeclarationError(
                f"rhs has {rhs.shape[0]} elements but state has {state.shape[0]}."
            )
        _check_declared([("rhs", rhs)], [state, action, *pars], "from_ode")
        f = ca.Function("rhs", [state, action, *pars], [rhs])
        h = float(dt) / substeps
        x = state
        for _ in range(substeps):
            if integrator == "euler":
                x = x + h * f(x, action, *pars)
            else:
                k1 = f(x, action, *pars)
                k2 = f(x + h / 2 * k1, action, *pars)
                k3 = f(x + h / 2 * k2, action, *pars)
                k4 = f(x + h * k3, action, *pars)
                x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return cls(state=state, action=action, next_state=x, params=list(pars) or None)


def _symbol_kind(kind: str) -> Any:
    if kind == "SX":
        return ca.SX
    if kind == "MX":
        return ca.MX
    raise DeclarationError(f"kind must be 'SX' or 'MX', got {kind!r}.")


# --------------------------------------------------------------------------- policies


@dataclass(frozen=True, eq=False)
class ExplicitPolicy:
    """A low-level controller given in closed form, ``a = f(s, u, p)``.

    Parameters
    ----------
    state : casadi symbol
        Column vector of the controller's state ``s``.
    goal : casadi symbol
        Column vector of the high-level goal ``u`` the controller tracks.
    action : casadi expression
        The low-level action in terms of ``state``, ``goal`` and ``params``; it must
        depend on ``goal``.
    params : symbol or list of symbols, optional
        Quantities known per transition, given to ``Inverse.solve(params=...)``.
    """

    state: Symbolic
    goal: Symbolic
    action: Symbolic
    params: tuple[Symbolic, ...] = ()

    def __init__(self, state: Symbolic, goal: Symbolic, action: Symbolic, params: Any = None):
        state = _as_vector_symbol(state, "ExplicitPolicy state")
        goal = _as_vector_symbol(goal, "ExplicitPolicy goal")
        action = _as_expression(action, "ExplicitPolicy action")
        pars = _as_params(params, "ExplicitPolicy params")
        _check_declaration(
            "ExplicitPolicy",
            [("state", state), ("goal", goal), *_indexed("params", pars)],
            [("action", action)],
        )
        if not ca.depends_on(action, goal):
            raise DeclarationError(
                "ExplicitPolicy action does not depend on the goal, so no goal can be "
                "recovered from it; write the action in terms of the goal symbol."
            )
        _freeze(self, state=state, goal=goal, action=action, params=pars)

    @property
    def n_state(self) -> int:
        return int(self.state.shape[0])

    @property
    def n_goal(self) -> int:
        return int(self.goal.shape[0])

    @property
    def n_action(self) -> int:
        return int(self.action.shape[0])

    def function(self) -> ca.Function:
        """The controller as a ``casadi.Function`` ``(s, u, *params) -> a``."""
        names = ["s", "u"] + [f"p{i}" for i in range(len(self.params))]
        return ca.Function(
            "policy", [self.state, self.goal, *self.params], [self.action], names, ["a"]
        )

    def evaluate(self, states: Any, goals: Any, params: Any = None) -> np.ndarray:
        """Actions for a batch: ``(N, ns), (N, nu) -> (N, na)``."""
        from ._batch import evaluate_batched

        return evaluate_batched(
            self.function(), [states, goals], params, self.params, ("states", "goals")
        )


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
            by atom into CasADi expressions (``ohio_opt._cvxpy.SUPPORTED_ATOMS`` lists the
            atoms; any other is refused with a DeclarationError naming it). The variable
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
        from ._cvxpy import translate_cvxpy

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
        from ._implicit import evaluate_implicit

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
