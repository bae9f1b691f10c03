"""Declared explicit policies: ``ExplicitPolicy``, a controller ``a = f(s, u, p)``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ..errors import DeclarationError
from ._symbols import (
    Symbolic,
    _as_expression,
    _as_params,
    _as_vector_symbol,
    _check_declaration,
    _freeze,
    _indexed,
)

__all__ = ["ExplicitPolicy"]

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
        from .._batch import evaluate_batched

        return evaluate_batched(
            self.function(), [states, goals], params, self.params, ("states", "goals")
        )
