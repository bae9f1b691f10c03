"""A point mass that must reach the origin: a small task with a known optimal return.

The state is the position ``x ∈ [-1, 1]^2``; an action ``a ∈ [-1, 1]^2`` is projected onto
the unit disc and moves the mass by ``STEP · a``. The reward is ``-||x'||``. Because the
distance after ``t`` steps can never be below ``max(0, ||x_0|| - t · STEP)`` and the
straight-line policy attains that bound at every step at once, it is optimal, and the
optimal return from ``x_0`` is ``-Σ_{t=1..H} max(0, ||x_0|| - t · STEP)``.

Used by the learning tests and as a demonstration environment.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

__all__ = [
    "PointMassEnv",
    "STEP",
    "HORIZON",
    "expert_action",
    "optimal_return",
    "collect",
]

#: Distance covered by a full-length action.
STEP = 0.1
#: Steps per episode (a time-out, not a terminal state).
HORIZON = 20


def _project(action: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(action, axis=-1, keepdims=True)
    return action / np.maximum(1.0, norm)


def expert_action(observations: np.ndarray) -> np.ndarray:
    """The optimal action: straight at the origin, at full speed or exactly onto it."""
    obs = np.asarray(observations, dtype=np.float64)
    return _project(-obs / STEP).astype(np.float32)


def optimal_return(start: np.ndarray, horizon: int = HORIZON) -> np.ndarray:
    """Optimal undiscounted return from start positions ``(N, 2)`` (or one ``(2,)``)."""
    d0 = np.linalg.norm(np.asarray(start, dtype=np.float64), axis=-1)
    t = np.arange(1, horizon + 1)
    return -np.maximum(0.0, d0[..., None] - t * STEP).sum(-1)


class PointMassEnv(gym.Env):
    """Gymnasium environment of the point-mass task (see the module docstring)."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, horizon: int = HORIZON) -> None:
        self.horizon = horizon
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._x = np.zeros(2)
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._x = self.np_random.uniform(-1.0, 1.0, 2)
        self._t = 0
        return self._x.astype(np.float32), {"optimal_return": float(optimal_return(self._x))}

    def step(self, action):
        a = _project(np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0))
        self._x = np.clip(self._x + STEP * a, -1.0, 1.0)
        self._t += 1
        reward = -float(np.linalg.norm(self._x))
        truncated = self._t >= self.horizon
        return self._x.astype(np.float32), reward, False, truncated, {}


def collect(
    policy: Any, episodes: int, seed: int, horizon: int = HORIZON
) -> dict[str, np.ndarray]:
    """Roll out ``policy(observations (N, 2)) -> actions (N, 2)`` for ``episodes`` episodes.

    All episodes run in lockstep (vectorised). Returns a dataset mapping with
    ``observations, actions, rewards, next_observations, terminals, timeouts`` stored
    episode after episode, plus ``returns`` and ``optimal_returns`` per episode.
    """
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, (episodes, 2))
    start = x.copy()
    obs, acts, rews, nxt = [], [], [], []
    for _ in range(horizon):
        a = np.clip(np.asarray(policy(x.astype(np.float32)), dtype=np.float64), -1.0, 1.0)
        x_next = np.clip(x + STEP * _project(a), -1.0, 1.0)
        obs.append(x)
        acts.append(a)
        rews.append(-np.linalg.norm(x_next, axis=-1))
        nxt.append(x_next)
        x = x_next

    def stack(items: list[np.ndarray]) -> np.ndarray:
        arr = np.stack(items, axis=1)  # (episodes, horizon, ...)
        return arr.reshape(episodes * horizon, *arr.shape[2:]).astype(np.float32)

    timeouts = np.zeros((episodes, horizon), bool)
    timeouts[:, -1] = True
    rewards = stack(rews)
    return {
        "observations": stack(obs),
        "actions": stack(acts),
        "rewards": rewards,
        "next_observations": stack(nxt),
        "terminals": np.zeros(episodes * horizon, bool),
        "timeouts": timeouts.reshape(-1),
        "returns": rewards.reshape(episodes, horizon).sum(1),
        "optimal_returns": optimal_return(start, horizon),
    }


