"""Declared dynamics: ``Dynamics``, the discrete-time step ``s' = f(s, a, p)``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from .._validation import as_real_array, is_real, positive_int
from ..errors import DeclarationError
from ._symbols import (
    Symbolic,
    _as_expression,
    _as_params,
    _as_vector_symbol,
    _check_declaration,
    _check_declared,
    _freeze,
    _indexed,
    _symbol_kind,
)

__all__ = ["Dynamics"]

_INTEGRATORS = ("euler", "rk4")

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
        from .._batch import evaluate_batched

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
        real = is_real(dt)
        if not (real and np.isfinite(dt) and dt > 0):
            raise DeclarationError(
                f"dt must be a positive finite real number (the step length), got {dt!r}"
                + ("" if real else f" of type {type(dt).__name__}") + "."
            )
        substeps = positive_int(substeps, "substeps", error=DeclarationError)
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
