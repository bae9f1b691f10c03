"""One hierarchy, declared once: the controller and everything around it.

A :class:`Hierarchy` holds what relabelling and deployment both read: the low-level
controller (and its dynamics), the horizon ``T`` (low-level steps per goal), the maps from
observations to the controller's state, params and actions, the goal's natural bounds, and
the options of its inverse::

    hierarchy = oo.Hierarchy(policy, dynamics, horizon=5, state_fn=controller_state)
    high = oo.relabel(trajectories, hierarchy)             # hierarchy.inverse(), derived once
    learner.fit(high, steps=10_000)                          # any ohio_opt.rl algorithm
    agent = oo.HierarchicalAgent.from_hierarchy(hierarchy, learner, dataset=high)

Every function it holds is batched: it receives ``K`` observations at once, both when
``relabel`` calls it for the windows and when the agent calls it at a step (with ``K = 1``,
or the number of environments side by side).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._validation import bounds
from ._validation import horizon as check_horizon
from .declarations import Dynamics, ExplicitPolicy, ImplicitPolicy
from .errors import InputError
from .inverse import Inverse, derive_inverse

__all__ = ["Hierarchy"]

# Arguments of derive_inverse the hierarchy states itself, never among inverse_options.
_OWN_ARGUMENTS = ("policy", "dynamics", "horizon", "method")


def _is_policy(x: Any) -> bool:
    return isinstance(x, ExplicitPolicy | ImplicitPolicy)


@dataclass(frozen=True, eq=False)
class Hierarchy:
    """A low-level controller under a high-level goal, for relabelling and deployment.

    Validated when built; the inverse is derived on the first call of :meth:`inverse` and
    kept. ``relabel(trajectories, hierarchy)`` reads the inverse, horizon, functions and
    goal bounds from it; ``HierarchicalAgent.from_hierarchy(hierarchy, policy,
    dataset=high)`` deploys a high-level policy on the same controller.

    Parameters
    ----------
    controller : ExplicitPolicy, ImplicitPolicy, or sequence of ExplicitPolicy
        The low-level controller ``a = pi_l(s, u)``; a sequence gives one policy per
        low-level step and must have ``horizon`` entries (relabelling only: an agent needs
        one controller for every step, ``from_hierarchy(low_level_policy=...)``).
    dynamics : Dynamics or sequence of Dynamics, optional
        With dynamics, goals are recovered from each window's start and end states;
        without, from its observed states and actions.
    horizon : int
        Low-level steps per goal (``T``).
    state_fn : callable ``(observations (K, *observation_shape)) -> (K, n_state)``, optional
        The controller's state in an observation; by default observations are the
        (flattened) controller state.
    params_fn : callable ``(observations (K, ...), info) -> params``, optional
        The controller's per-step params for ``K`` observations, in the form
        ``Inverse.solve(params=)`` and ``evaluate(states, goals, params)`` take them (an
        array with ``K`` rows, a list of them, or a dict by name). ``info`` maps names to
        arrays with ``K`` rows: in ``relabel`` the trajectories' other fields at each
        window's first row (``actions``, ``rewards``, ``next_observations`` and every
        extra field), in deployment the environment's ``info`` (one value per
        environment; for one environment each numeric value gets a leading axis of
        one). By default the inverse reads the trajectories' ``params`` field (or one
        field per param name) and the controller gets no params.
    action_fn : callable ``(observations, actions) -> (K, n_action)``, optional
        Observed-action case only: maps logged actions to the controller's decision
        vector (for instance adding an LP's slack variables).
    goal_low, goal_high : scalar or array of length n_goal, optional
        The goal's natural bounds, both or neither. ``relabel`` scales goals to ``[-1,
        1]`` with them (by default with the range of the recovered goals); the agent
        decodes the high-level policy's outputs with the dataset's bounds, which must
        then be these.
    method : str
        The inverse method, ``"auto"`` or one of ``ohio_opt.METHODS``.
    inverse_options : mapping, optional
        Further ``derive_inverse`` options (``ridge=``, ``lower=``/``upper=``,
        ``restarts=``, ...).
    """

    controller: Any
    dynamics: Any = None
    horizon: int = 1
    state_fn: Callable[[np.ndarray], Any] | None = None
    params_fn: Callable[[np.ndarray, Mapping[str, Any]], Any] | None = None
    action_fn: Callable[[np.ndarray, np.ndarray], Any] | None = None
    goal_low: Any = None
    goal_high: Any = None
    method: str = "auto"
    inverse_options: Mapping[str, Any] = field(default_factory=dict)
    _inverse: list[Inverse] = field(default_factory=list, init=False, repr=False)

    def __post_init__(self) -> None:
        ctrl = self.controller
        if isinstance(ctrl, Sequence) and not isinstance(ctrl, str):
            if not ctrl or not all(isinstance(p, ExplicitPolicy) for p in ctrl):
                raise InputError(
                    "Hierarchy controller must be an ExplicitPolicy, an ImplicitPolicy or a "
                    "non-empty sequence of ExplicitPolicy (one per low-level step), got a "
                    f"{type(ctrl).__name__} of {[type(p).__name__ for p in ctrl] or 'nothing'}."
                )
        elif not _is_policy(ctrl):
            raise InputError(
                f"Hierarchy controller must be an ohio_opt.ExplicitPolicy, ImplicitPolicy or "
                f"a sequence of ExplicitPolicy, got {type(ctrl).__name__}; declare the "
                f"controller in CasADi symbols (or from cvxpy) first."
            )
        dyn = self.dynamics
        if dyn is not None and not isinstance(dyn, Dynamics) and not (
                isinstance(dyn, Sequence) and dyn and all(isinstance(d, Dynamics) for d in dyn)):
            raise InputError(
                f"Hierarchy dynamics must be an ohio_opt.Dynamics, a sequence of them, or "
                f"None (observed-action case), got {type(dyn).__name__}."
            )
        object.__setattr__(self, "horizon", check_horizon(self.horizon, "Hierarchy"))
        if isinstance(ctrl, Sequence) and len(ctrl) != self.horizon:
            raise InputError(
                f"Hierarchy controller has {len(ctrl)} policies but horizon={self.horizon}; "
                f"give one policy per low-level step, or horizon={len(ctrl)}."
            )
        for name in ("state_fn", "params_fn", "action_fn"):
            fn = getattr(self, name)
            if fn is not None and not callable(fn):
                raise InputError(
                    f"Hierarchy {name} must be a function or None, got {type(fn).__name__}."
                )
        if self.action_fn is not None and dyn is not None:
            raise InputError(
                "Hierarchy action_fn applies to the observed-action case; with dynamics "
                "goals are recovered from states, so drop action_fn (or the dynamics)."
            )
        if not isinstance(self.method, str):
            raise InputError(f"Hierarchy method must be a string such as 'auto', got "
                             f"{type(self.method).__name__}.")
        opts = self.inverse_options
        if not isinstance(opts, Mapping) or not all(isinstance(k, str) for k in opts):
            raise InputError(
                "Hierarchy inverse_options must be a dict of derive_inverse options by name, "
                f"for instance {{'ridge': 1e-6}}, got {opts!r}."
            )
        own = [k for k in opts if k in _OWN_ARGUMENTS]
        if own:
            raise InputError(
                f"Hierarchy inverse_options hold {own}, which the hierarchy states itself; "
                f"give them as Hierarchy(..., {own[0]}=...)."
            )
        object.__setattr__(self, "inverse_options", dict(opts))
        self._set_goal_bounds()

    def _set_goal_bounds(self) -> None:
        lo, hi = self.goal_low, self.goal_high
        if lo is None and hi is None:
            return
        if lo is None or hi is None:
            raise InputError("Hierarchy needs both goal_low and goal_high, or neither.")
        out = bounds(lo, hi, self.n_goal, names=("goal_low", "goal_high"), owner="Hierarchy",
                     label="Hierarchy goal bounds")
        for name, arr in zip(("goal_low", "goal_high"), out, strict=True):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_goal(self) -> int:
        """The goal's width."""
        ctrl = self.controller
        return int((ctrl[0] if isinstance(ctrl, Sequence) else ctrl).n_goal)

    @property
    def goal_bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(goal_low, goal_high)``, or None when the hierarchy states no bounds."""
        if self.goal_low is None:
            return None
        return self.goal_low, self.goal_high

    def inverse(self) -> Inverse:
        """The controller's inverse, ``derive_inverse`` of the hierarchy (derived once)."""
        if not self._inverse:
            self._inverse.append(derive_inverse(
                self.controller, self.dynamics, horizon=self.horizon, method=self.method,
                **self.inverse_options))
        return self._inverse[0]
