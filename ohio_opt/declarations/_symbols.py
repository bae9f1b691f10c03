"""What every declaration shares: the symbol checks, one kind of symbol, distinct inputs.

A declaration holds CasADi symbols (SX or MX) and expressions in them; it is validated on
construction and immutable afterwards. These helpers are the checks and conversions the
declarations (``dynamics``, ``explicit``, ``implicit``) share.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

from ..errors import DeclarationError

# CasADi SX or MX; typed loosely because casadi's stubs reject unions its API accepts.
Symbolic = Any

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


def _symbol_kind(kind: str) -> Any:
    if kind == "SX":
        return ca.SX
    if kind == "MX":
        return ca.MX
    raise DeclarationError(f"kind must be 'SX' or 'MX', got {kind!r}.")
