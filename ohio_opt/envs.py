"""Gymnasium wrappers that deploy a goal-conditioned controller and a learner's action set.

:class:`GoalConditionedEnv` turns an environment whose actions are low-level controls into
one whose actions are the controller's goals: every step the low-level policy (the same
object :class:`~ohio_opt.agent.HierarchicalAgent` deploys) maps the current state and the
goal to the environment's action. :class:`SupportActionEnv` lets a learner act in its own
:class:`~ohio_opt.agent.ActionSupport` (``[-1, 1]`` for tanh heads) on an environment whose
actions (or goals) have natural bounds. Stacked, they give online training (``SAC``) the
same path from policy output to environment action as the deployed agents. Torch is not
imported here.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from ohio_opt.agent import ActionSupport, LowLevelCall
from ohio_opt.errors import InputError

__all__ = ["GoalConditionedEnv", "SupportActionEnv"]


def _box_bounds(space: Any, what: str) -> tuple[np.ndarray, np.ndarray]:
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or high is None:
        raise InputError(f"{what} has no Box action space; pass low= and high=")
    return np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)


class GoalConditionedEnv(gym.Wrapper):
    """An environment whose action is the goal of a low-level controller.

    Each :meth:`step` clips the goal to ``[goal_low, goal_high]``, reads the controller's
    state from the latest observation with ``state_fn`` (and its parameters from the
    observation and info with ``params_fn``), asks the low-level policy for the action and
    steps the wrapped environment with it; ``info["low_level_action"]`` holds that action.

    Parameters
    ----------
    env
        The environment of low-level actions.
    low_level_policy
        An object with a batched ``evaluate(states, goals[, params])`` (called with a
        batch of one) or a callable ``(state, goal[, params]) -> action``.
    goal_low, goal_high
        The goal's natural bounds; the action space is ``Box(goal_low, goal_high)``.
    state_fn
        ``observation -> controller state`` (default: the observation).
    params_fn
        ``(observation, info) -> params`` for controllers with per-step parameters.
    """

    def __init__(
        self,
        env: gym.Env,
        low_level_policy: Any,
        goal_low: Any,
        goal_high: Any,
        *,
        state_fn: Callable[[Any], Any] | None = None,
        params_fn: Callable[[Any, dict], Any] | None = None,
    ) -> None:
        super().__init__(env)
        self._low = LowLevelCall(low_level_policy)
        lo = np.asarray(goal_low, dtype=np.float64)
        hi = np.asarray(goal_high, dtype=np.float64)
        if lo.shape != hi.shape or lo.ndim == 0 or not np.all(hi >= lo):
            raise InputError(
                "goal_low and goal_high must be arrays of one shape with goal_high >= "
                f"goal_low; got shapes {lo.shape} and {hi.shape}"
            )
        self.low_level_policy = low_level_policy
        self.goal_low, self.goal_high = lo, hi
        self.state_fn = state_fn
        self.params_fn = params_fn
        self.action_space = gym.spaces.Box(lo, hi, dtype=np.float64)
        self._obs: Any = None
        self._info: dict[str, Any] = {}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs, self._info = obs, info
        return obs, info

    def low_level_action(self, goal: Any) -> np.ndarray:
        """The controller's action for ``goal`` in the current state."""
        if self._obs is None:
            raise InputError("no episode is running; call reset() first")
        goal = np.asarray(goal, dtype=np.float64)
        if goal.shape[1:] == self.goal_low.shape and goal.shape[:1] == (1,):
            goal = goal[0]
        if goal.shape != self.goal_low.shape:
            raise InputError(
                f"a goal must have the goal space's shape {self.goal_low.shape}, got "
                f"{goal.shape}; pass one goal per step (goals are never reshaped)"
            )
        goal = np.clip(goal, self.goal_low, self.goal_high)
        state = np.asarray(self.state_fn(self._obs) if self.state_fn else self._obs,
                           dtype=np.float64)
        params = self.params_fn(self._obs, self._info) if self.params_fn else None
        return self._low.one(state, goal, params)

    def step(self, action: Any):
        low = self.low_level_action(action)
        obs, reward, terminated, truncated, info = self.env.step(low)
        info = dict(info)
        info["low_level_action"] = low
        self._obs, self._info = obs, info
        return obs, reward, terminated, truncated, info


class SupportActionEnv(gym.Wrapper):
    """An environment acting in a learner's :class:`~ohio_opt.agent.ActionSupport`.

    With an ``"interval"`` support the action space is ``Box(-1, 1)`` and actions are
    clipped and mapped affinely to ``[low, high]`` (by default the wrapped environment's
    action bounds: a :class:`GoalConditionedEnv`'s are the goal's); with any other support
    the learner's outputs are natural values and pass unchanged.

    Parameters
    ----------
    env
        The environment (of actions or of goals).
    support
        The learner's ``action_support``, or the learner itself.
    low, high
        Natural bounds (default: ``env.action_space``'s).
    """

    def __init__(self, env: gym.Env, support: Any, low: Any = None, high: Any = None) -> None:
        super().__init__(env)
        if not isinstance(support, ActionSupport):
            support = getattr(support, "action_support", None)
        if not isinstance(support, ActionSupport):
            raise InputError("support must be an ohio_opt.agent.ActionSupport or a learner "
                             "with action_support")
        if low is None and high is None:
            lo, hi = _box_bounds(env.action_space, type(env).__name__)
        elif low is None or high is None:
            raise InputError("give both low and high, or neither")
        else:
            lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        if env.action_space.shape is not None and lo.shape != env.action_space.shape:
            raise InputError(f"low and high must have the action shape "
                             f"{env.action_space.shape}, got {lo.shape}")
        self.support, self.low, self.high = support, lo, hi
        if support.scaled:
            self.action_space = gym.spaces.Box(-1.0, 1.0, lo.shape, np.float64)

    def step(self, action: Any):
        return self.env.step(self.support.decode(action, self.low, self.high))
