"""Agents that act in an environment: hierarchical (goal + controller) and end-to-end.

:class:`HierarchicalAgent` asks the high-level policy for a goal every ``horizon`` steps and,
in between, applies the low-level controller to the current state and that goal, as in
OHIO; :meth:`HierarchicalAgent.from_hierarchy` builds it from the
:class:`~ohio_opt.Hierarchy` the data were relabelled with. :class:`EndToEndAgent` maps
observations straight to environment actions (the paper's end-to-end baselines, with the
same encoders). Neither imports torch: a trained algorithm from :mod:`ohio_opt.rl` is used
through its ``act`` method, and the set its actions live in through its
``action_support`` (an :class:`ActionSupport`), which maps them to and from a goal's or an
action's natural bounds.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ohio_opt._validation import horizon as check_horizon
from ohio_opt.datasets import HighLevelDataset, scale, unscale
from ohio_opt.errors import InputError
from ohio_opt.hierarchy import Hierarchy

__all__ = ["ActionSupport", "HierarchicalAgent", "EndToEndAgent", "LowLevelCall", "unscale",
           "scale", "support_of"]

SupportKind = Literal["interval", "simplex", "box", "real"]


@dataclass(frozen=True)
class ActionSupport:
    """The set an action head's outputs live in, and the map to natural bounds.

    Kinds:

    - ``"interval"``: ``[-1, 1]`` per entry (tanh-Gaussian, deterministic tanh, and the
      Gaussian whose mean is squashed by tanh, whose targets are scaled to ``[-1, 1]``).
      Values in natural bounds ``[low, high]`` are :func:`scale`-d into it and outputs
      are clipped to ``[-1, 1]`` and :func:`unscale`-d back.
    - ``"simplex"``: rows on the probability simplex over the last axis (Dirichlet);
      outputs are shares, already in natural units.
    - ``"box"``: ``[0, high]`` per entry (a Beta scaled by its capacity); outputs are
      natural units.
    - ``"real"``: unbounded (a Gaussian without squashing); outputs are natural units.

    ``high`` is the box's upper bound (``None`` for the other kinds).
    """

    kind: SupportKind
    high: Any = None

    def __post_init__(self) -> None:
        if self.kind not in ("interval", "simplex", "box", "real"):
            raise InputError(
                f"unknown support {self.kind!r}; choose 'interval', 'simplex', 'box' or 'real'"
            )
        if self.kind == "box" and self.high is None:
            raise InputError("a 'box' support needs its upper bound high")

    @property
    def scaled(self) -> bool:
        """Whether natural values are mapped into ``[-1, 1]`` (the ``"interval"`` kind)."""
        return self.kind == "interval"

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` of the support itself (``±inf`` where it has none)."""
        if self.kind == "interval":
            return np.array(-1.0), np.array(1.0)
        if self.kind == "simplex":
            return np.array(0.0), np.array(1.0)
        if self.kind == "box":
            return np.array(0.0), np.asarray(self.high, dtype=np.float64)
        return np.array(-np.inf), np.array(np.inf)

    def encode(self, values: Any, low: Any = None, high: Any = None) -> np.ndarray:
        """Natural values (in ``[low, high]``) as training targets in this support."""
        values = np.asarray(values, dtype=np.float64)
        if not self.scaled:
            return values
        if low is None or high is None:
            raise InputError("an 'interval' support encodes values given their bounds: pass "
                             "low and high")
        return scale(values, low, high)

    def decode(self, actions: Any, low: Any = None, high: Any = None) -> np.ndarray:
        """Outputs of the head as natural values (in ``[low, high]`` for ``"interval"``)."""
        if not self.scaled:
            return np.asarray(actions, dtype=np.float64)
        if low is None or high is None:
            raise InputError("an 'interval' support decodes outputs given their bounds: pass "
                             "low and high")
        return unscale(np.clip(actions, -1.0, 1.0), low, high)


#: The support of a policy without ``action_support``: ``[-1, 1]`` when bounds are given.
INTERVAL = ActionSupport("interval")


def support_of(policy: Any, default: ActionSupport | None = INTERVAL) -> ActionSupport | None:
    """``policy.action_support`` when it declares one, else ``default``."""
    support = getattr(policy, "action_support", None)
    if support is None:
        return default
    if not isinstance(support, ActionSupport):
        raise InputError(
            f"{type(policy).__name__}.action_support must be an ohio_opt.agent.ActionSupport, "
            f"got {type(support).__name__}"
        )
    return support


def _bounds(low: Any, high: Any, what: str) -> tuple[np.ndarray, np.ndarray] | None:
    if low is None and high is None:
        return None
    if low is None or high is None:
        raise InputError(f"give both {what}_low and {what}_high, or neither")
    lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    if lo.shape != hi.shape:
        raise InputError(
            f"{what}_low and {what}_high must have the same shape; got shapes {lo.shape} "
            f"and {hi.shape}"
        )
    bad = np.flatnonzero(~(hi > lo).reshape(-1))
    if bad.size:
        i = int(bad[0])
        raise InputError(
            f"{what}_low must be below {what}_high in every component, but {bad.size} "
            f"component(s) have low >= high (first: component {i}, low "
            f"{lo.reshape(-1)[i]:g} >= high {hi.reshape(-1)[i]:g}); swap or fix the bounds"
        )
    return lo, hi


def _flag(value: Any, name: str) -> bool:
    """``value`` as a bool, refused unless it is one (a string "False" would be true)."""
    if not isinstance(value, bool | np.bool_):
        raise InputError(f"{name} must be True or False, got {value!r}.")
    return bool(value)


def _policy_fn(policy: Any, deterministic: bool) -> Callable[[np.ndarray], np.ndarray]:
    """``observation -> output`` of a trained algorithm (``act``, given float32
    observations, torch's precision) or of a function (given them as they are)."""
    act = getattr(policy, "act", None)
    if act is not None:
        params = inspect.signature(act).parameters
        if "deterministic" in params:
            return lambda obs: np.asarray(act(np.asarray(obs, dtype=np.float32),
                                              deterministic=deterministic))
        return lambda obs: np.asarray(act(np.asarray(obs, dtype=np.float32)))
    if callable(policy):
        return lambda obs: np.asarray(policy(np.asarray(obs)))
    raise InputError(
        f"policy {type(policy).__name__} has no act() and is not callable; pass a trained "
        "ohio_opt.rl algorithm or a function observation -> goal"
    )


def _rows_of_one(info: Mapping[str, Any]) -> dict[str, Any]:
    """One step's ``info`` as a batch of one: numeric values get a leading axis."""
    out: dict[str, Any] = {}
    for key, value in info.items():
        arr = np.asarray(value) if not isinstance(value, Mapping) else None
        out[key] = arr[None] if arr is not None and arr.dtype.kind in "biufc" else value
    return out


class LowLevelCall:
    """Calls a low-level policy on one state or on a batch, whatever form it takes.

    ``policy`` is an object with a batched ``evaluate(states, goals[, params])`` (an
    :class:`~ohio_opt.ExplicitPolicy`, an :class:`~ohio_opt.ImplicitPolicy` or a domain's
    controller) or a function ``(state, goal[, params]) -> action``. Anything else is
    refused here, when the agent or env wrapper is built.
    """

    def __init__(self, policy: Any) -> None:
        if hasattr(policy, "evaluate"):
            self.batched = True
        elif callable(policy):
            self.batched = False
        else:
            raise InputError(
                f"low_level_policy {type(policy).__name__} has no evaluate() and is not "
                "callable; pass an object with a batched evaluate(states, goals) (e.g. an "
                "ExplicitPolicy) or a function (state, goal) -> action"
            )
        self.policy = policy

    def many(self, states: np.ndarray, goals: np.ndarray, params: Any = None) -> np.ndarray:
        """Actions for a batch (needs a batched ``evaluate``)."""
        if params is None:
            return np.asarray(self.policy.evaluate(states, goals))
        return np.asarray(self.policy.evaluate(states, goals, params))

    def one(self, state: np.ndarray, goal: np.ndarray, params: Any = None) -> np.ndarray:
        """The action for one state (a batch of one through a batched ``evaluate``)."""
        if self.batched:
            if params is not None:
                params = ([np.asarray(q)[None] for q in params]
                          if isinstance(params, list | tuple) else np.asarray(params)[None])
            return self.many(state[None], goal[None], params)[0]
        if params is None:
            return np.asarray(self.policy(state, goal))
        return np.asarray(self.policy(state, goal, params))


class HierarchicalAgent:
    """High-level goals every ``horizon`` steps, low-level control in between.

    A window is the ``horizon`` steps one goal is in force; the goal is chosen at its
    first step, from that step's observation.

    Parameters
    ----------
    high_level_policy
        A trained algorithm (its ``act(observation, deterministic=...)`` is used) or a
        callable ``observation -> goal``.
    low_level_policy
        An object with a batched ``evaluate(states, goals, params=None) -> actions``
        (:class:`~ohio_opt.ExplicitPolicy`; :class:`~ohio_opt.ImplicitPolicy`, whose
        ``evaluate`` solves its optimisation problem for the batch and applies the
        action part of the solution; or a domain's own controller), or a callable
        ``(state, goal) -> action`` (``(state, goal, params)`` with ``params_fn``); or a
        sequence of ``horizon`` of them, one per step of a window (step ``t`` of every
        window applies the ``t``-th, as a :class:`~ohio_opt.Hierarchy` controller of
        one policy per step).
    horizon
        Low-level steps per goal (``T``).
    state_fn
        Maps an environment observation to the controller's state (default: identity).
    goal_low, goal_high
        The goal's natural bounds. When given, the high-level policy's outputs are decoded
        by its :class:`ActionSupport` (``high_level_policy.action_support``; ``[-1, 1]``
        for a policy without one): outputs in ``[-1, 1]`` are clipped and mapped to
        ``[goal_low, goal_high]``, shares (Dirichlet) and capacity-scaled values (Beta)
        are goals as they are.
    params_fn
        ``(observation, info) -> params`` for controllers with per-step parameters (for
        one observation, or the batch with ``batched=True``). :meth:`from_hierarchy`
        takes the hierarchy's batched ``(observations, info)`` form instead, the one
        ``relabel`` uses. Called at every step unless ``hold_params``.
    hold_params
        Call ``params_fn`` only at a window's first step, with the observation the goal
        is chosen from, and give its params to every step of the window (as ``relabel``
        reads a window's params at its first row): for controllers whose params depend
        on the window's start state, such as gains linearised there.
    action_low, action_high
        When given, actions are clipped to these bounds.
    deterministic
        Ask the high-level policy for its deterministic goal.
    batched
        Observations carry a leading batch axis (episodes run side by side, as in a
        vectorised environment): goals and actions are computed for the whole batch, and
        a batched ``evaluate`` gets the batch as it is.
    """

    def __init__(
        self,
        high_level_policy: Any,
        low_level_policy: Any,
        horizon: int,
        *,
        state_fn: Callable[[np.ndarray], np.ndarray] | None = None,
        goal_low: Any = None,
        goal_high: Any = None,
        params_fn: Callable[[np.ndarray, dict], Any] | None = None,
        action_low: Any = None,
        action_high: Any = None,
        deterministic: bool = True,
        batched: bool = False,
        hold_params: bool = False,
    ) -> None:
        self.horizon = check_horizon(horizon)
        deterministic, batched = _flag(deterministic, "deterministic"), _flag(batched, "batched")
        hold_params = _flag(hold_params, "hold_params")
        self._high = _policy_fn(high_level_policy, deterministic)
        self.low_level_policy = low_level_policy
        if isinstance(low_level_policy, Sequence) and not isinstance(low_level_policy, str):
            if len(low_level_policy) != self.horizon:
                raise InputError(
                    f"low_level_policy is a sequence of {len(low_level_policy)} policies but "
                    f"horizon={self.horizon}; give one policy per step of a window, or one "
                    f"policy for every step."
                )
            self._lows = [LowLevelCall(p) for p in low_level_policy]
        else:
            self._lows = [LowLevelCall(low_level_policy)]
        if batched and not all(low.batched for low in self._lows):
            raise InputError("batched=True needs a low_level_policy with a batched "
                             "evaluate(states, goals)")
        self.batched = bool(batched)
        self.state_fn = state_fn
        self.goal_bounds = _bounds(goal_low, goal_high, "goal")
        self.goal_support = support_of(high_level_policy)
        self.action_bounds = _bounds(action_low, action_high, "action")
        if params_fn is not None and not callable(params_fn):
            raise InputError(f"params_fn must be a function (observation, info) -> params or "
                             f"None, got {type(params_fn).__name__}.")
        if hold_params and params_fn is None:
            raise InputError("hold_params=True holds params_fn's params for a window; pass "
                             "params_fn too (or drop hold_params).")
        self.params_fn = params_fn
        self.hold_params = bool(hold_params)
        # From a Hierarchy: its batched state_fn/params_fn see one observation as a batch.
        self._rows_of_one = False
        self.goal: np.ndarray | None = None
        self._held: Any = None
        self.steps = 0

    @classmethod
    def from_hierarchy(
        cls,
        hierarchy: Hierarchy,
        high_level_policy: Any,
        dataset: HighLevelDataset | None = None,
        *,
        low_level_policy: Any = None,
        action_low: Any = None,
        action_high: Any = None,
        deterministic: bool = True,
        batched: bool = False,
    ) -> HierarchicalAgent:
        """The agent of ``high_level_policy`` on the hierarchy's controller.

        Reads the horizon, ``state_fn`` and ``params_fn`` from ``hierarchy`` and the goal
        bounds from ``dataset`` (the high-level dataset the policy learnt from), else from
        the hierarchy. The params are read at each window's first step and held for the
        window (``hold_params``), as ``relabel`` reads them at the window's start. The
        hierarchy's functions are batched: at a step they receive the observation as a
        batch of one (``(1, *observation_shape)``, and the ``info`` with a leading axis of
        one on each numeric value), or the whole batch with ``batched=True``.

        Parameters
        ----------
        hierarchy : Hierarchy
            The hierarchy the dataset was relabelled with.
        high_level_policy
            A trained algorithm (``act``) or a callable ``observation -> goal``.
        dataset : HighLevelDataset, optional
            Its ``goal_low``/``goal_high`` decode the policy's outputs; they must equal the
            hierarchy's where it states bounds, and its horizon the hierarchy's.
        low_level_policy : optional
            The controller to deploy, with a batched ``evaluate(states, goals[, params])``,
            or a sequence of ``horizon`` of them, one per step of a window; by default the
            hierarchy's (one policy, or one per step as the hierarchy states it).
        action_low, action_high, deterministic, batched
            As for :class:`HierarchicalAgent`.
        """
        if not isinstance(hierarchy, Hierarchy):
            raise InputError(f"from_hierarchy needs an ohio_opt.Hierarchy, got "
                             f"{type(hierarchy).__name__}.")
        if dataset is not None and not isinstance(dataset, HighLevelDataset):
            raise InputError(f"dataset must be the HighLevelDataset the policy learnt from, "
                             f"got {type(dataset).__name__}.")
        stated = None if dataset is None else dataset.metadata.get("horizon")
        if stated is not None and stated != hierarchy.horizon:
            raise InputError(
                f"the dataset was relabelled with horizon {stated} but the hierarchy has "
                f"horizon {hierarchy.horizon}; deploy with the hierarchy the dataset was "
                f"relabelled with."
            )
        bounds = hierarchy.goal_bounds
        if dataset is not None:
            if bounds is not None and not (np.array_equal(bounds[0], dataset.goal_low)
                                           and np.array_equal(bounds[1], dataset.goal_high)):
                raise InputError(
                    f"the dataset's goal bounds ({dataset.goal_low.tolist()}, "
                    f"{dataset.goal_high.tolist()}) differ from the hierarchy's "
                    f"({bounds[0].tolist()}, {bounds[1].tolist()}); deploy with the "
                    f"hierarchy the dataset was relabelled with."
                )
            bounds = (dataset.goal_low, dataset.goal_high)
        support = support_of(high_level_policy)
        if bounds is None and support is not None and support.scaled:
            raise InputError(
                "the high-level policy's outputs lie in [-1, 1] and need the goal bounds "
                "to become goals; pass dataset= (the HighLevelDataset it learnt from) or "
                "give the Hierarchy goal_low/goal_high."
            )
        low = hierarchy.controller if low_level_policy is None else low_level_policy
        per_step = isinstance(low, Sequence) and not isinstance(low, str)
        for policy in (low if per_step else [low]):
            if not hasattr(policy, "evaluate"):
                raise InputError(
                    f"from_hierarchy calls the controller's batched evaluate(states, goals[, "
                    f"params]); {type(policy).__name__} has none. Build "
                    f"HierarchicalAgent(...) directly for a per-state function."
                )
        agent = cls(high_level_policy, low, hierarchy.horizon, state_fn=hierarchy.state_fn,
                    goal_low=None if bounds is None else bounds[0],
                    goal_high=None if bounds is None else bounds[1],
                    params_fn=hierarchy.params_fn, action_low=action_low,
                    action_high=action_high, deterministic=deterministic, batched=batched,
                    hold_params=hierarchy.params_fn is not None)
        agent._rows_of_one = not batched
        return agent

    def reset(self) -> None:
        """Start a new episode: the next step asks for a new goal."""
        self.goal = None
        self._held = None
        self.steps = 0

    def high_level_goal(self, observation: np.ndarray) -> np.ndarray:
        """The controller goal for ``observation`` (decoded to the goal's bounds when set)."""
        goal = self._high(observation)
        if self.goal_bounds is not None and self.goal_support is not None:
            goal = self.goal_support.decode(goal, *self.goal_bounds)
        return np.asarray(goal, dtype=np.float64)

    def _params(self, observation: np.ndarray, info: dict | None) -> Any:
        """``params_fn`` at ``observation`` (None without one)."""
        if self.params_fn is None:
            return None
        obs = np.asarray(observation, dtype=np.float64)
        if self._rows_of_one:  # the hierarchy's batched functions, on a batch of one
            return self.params_fn(obs[None], _rows_of_one(info or {}))
        return self.params_fn(obs, info or {})

    def _apply(self, observation: np.ndarray, goal: np.ndarray, params: Any,
               step: int) -> np.ndarray:
        obs = np.asarray(observation, dtype=np.float64)
        low = self._lows[step % len(self._lows)]
        if self._rows_of_one:
            rows = obs[None]
            state = np.asarray(self.state_fn(rows) if self.state_fn else rows.reshape(1, -1),
                               dtype=np.float64)
            action = low.many(state, np.asarray(goal)[None], params)[0]
        else:
            state = np.asarray(self.state_fn(obs) if self.state_fn else obs, dtype=np.float64)
            if self.batched:
                action = low.many(state, goal, params)
            else:
                action = low.one(state, goal, params)
        if self.action_bounds is not None:
            action = np.clip(action, *self.action_bounds)
        return action

    def low_level_action(
        self, observation: np.ndarray, goal: np.ndarray, info: dict | None = None,
        step: int = 0,
    ) -> np.ndarray:
        """The controller's action for the current state and ``goal``, with the params of
        ``params_fn`` at this observation; ``step`` (the step within the window) picks the
        policy where there is one per step."""
        return self._apply(observation, goal, self._params(observation, info), int(step))

    def step(self, observation: np.ndarray, info: dict | None = None) -> np.ndarray:
        """The action for this environment step (new goal every ``horizon`` steps)."""
        t = self.steps % self.horizon
        if self.goal is None or t == 0:
            self.goal = self.high_level_goal(observation)
            if self.hold_params:
                self._held = self._params(observation, info)
        self.steps += 1
        params = self._held if self.hold_params else self._params(observation, info)
        return self._apply(observation, self.goal, params, t)

    def act(self, observation: np.ndarray) -> np.ndarray:
        """Same as :meth:`step` without ``info``."""
        return self.step(observation)

    __call__ = act


class EndToEndAgent:
    """A flat policy whose outputs are environment actions.

    Parameters
    ----------
    policy
        A trained algorithm (``act``) or a callable ``observation -> action``.
    action_low, action_high
        The action's natural bounds. When given, the policy's outputs are decoded by its
        :class:`ActionSupport` (``policy.action_support``; ``[-1, 1]`` for a policy
        without one): outputs in ``[-1, 1]`` are clipped and mapped to these bounds,
        outputs of a Beta or Dirichlet head are actions as they are.
    deterministic
        Ask the policy for its deterministic action.
    """

    def __init__(
        self,
        policy: Any,
        *,
        action_low: Any = None,
        action_high: Any = None,
        deterministic: bool = True,
    ) -> None:
        self._policy = _policy_fn(policy, _flag(deterministic, "deterministic"))
        self.action_bounds = _bounds(action_low, action_high, "action")
        self.policy_support = support_of(policy)

    def reset(self) -> None:
        """Nothing to reset; present so every agent can be reset."""

    def step(self, observation: np.ndarray, info: dict | None = None) -> np.ndarray:
        """The action for ``observation`` (or a batch of them)."""
        action = self._policy(observation)
        if self.action_bounds is not None and self.policy_support is not None:
            action = self.policy_support.decode(action, *self.action_bounds)
        return np.asarray(action)

    def act(self, observation: np.ndarray) -> np.ndarray:
        """Same as :meth:`step`."""
        return self.step(observation)

    __call__ = act
