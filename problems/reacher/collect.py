"""Rolling agents out on batches of episodes, into ``Trajectories``, and deploying them
through ``ohio_opt.evaluate``."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import numpy as np

from ohio_opt import Trajectories
from ohio_opt.errors import InputError
from ohio_opt.evaluate import EvaluationResult, evaluate

from .env import EPISODE_STEPS, ReacherBatch, ReacherVectorEnv

__all__ = ["episode_seeds", "rollout", "deploy", "collect", "episode_returns"]

log = logging.getLogger(__name__)

# Seeds of different purposes never overlap: episode i of stream s has seed s * this + i.
SEED_STRIDE = 1_000_003
# Episodes stepped in lock-step at once (bounds memory, keeps numpy batches useful).
BATCH_EPISODES = 50


def episode_seeds(episodes: int, seed: int) -> list[int]:
    """dm_control task seeds of ``episodes`` episodes of the stream ``seed``."""
    if episodes < 1:
        raise InputError(f"episodes must be a positive integer, got {episodes!r}.")
    return [seed * SEED_STRIDE + i for i in range(episodes)]


def rollout(agent: Any, seeds: Any, steps: int = EPISODE_STEPS) -> dict[str, np.ndarray]:
    """Run one episode per seed side by side; arrays are ``(K, steps, ...)``.

    ``agent`` is a batched agent (``reset()``, ``step(observations) -> (K, 2)`` actions):
    :func:`~.experts.lqr_agent`'s ``HierarchicalAgent`` or :func:`~.experts.flat_agent`'s
    ``EndToEndAgent``. The goal a hierarchical agent holds at each step (its ``goal``) is
    recorded as ``true_goals``.
    """
    batch = ReacherBatch(seeds)
    obs = batch.reset()
    k = len(batch)
    agent.reset()
    out: dict[str, list[np.ndarray]] = {"observations": [], "actions": [], "rewards": [],
                                         "next_observations": []}
    goals: list[np.ndarray] = []
    for _ in range(steps):
        a = np.asarray(agent.step(obs))
        if a.shape != (k, 2):
            raise InputError(f"the agent returned actions of shape {a.shape}, not ({k}, 2).")
        nxt, r, _ = batch.step(a)
        out["observations"].append(obs)
        out["actions"].append(a)
        out["rewards"].append(r)
        out["next_observations"].append(nxt)
        if getattr(agent, "goal", None) is not None:
            goals.append(np.array(agent.goal, dtype=float))
        obs = nxt
    if goals:
        out["true_goals"] = goals
    return {name: np.stack(v, axis=1) for name, v in out.items()}


def deploy(agent: Any, seeds: Sequence[int]) -> EvaluationResult:
    """``ohio_opt.evaluate`` of a batched agent on one episode per seed, side by side.

    ``seeds`` are consecutive task seeds (:func:`episode_seeds`' list); the result's
    ``returns`` are the episodes' in that order.
    """
    first = [int(s) for s in seeds]
    if not first or first != list(range(first[0], first[0] + len(first))):
        raise InputError(f"deploy runs consecutive task seeds, such as episode_seeds(n, "
                         f"stream); got {first[:5]}{'...' if len(first) > 5 else ''}.")
    n = len(first)
    return evaluate(agent, lambda: ReacherVectorEnv(n), n, first[0],
                    name=type(agent).__name__)


def collect(
    agent: Any,
    episodes: int,
    seed: int = 0,
    steps: int = EPISODE_STEPS,
    metadata: dict[str, Any] | None = None,
) -> Trajectories:
    """``episodes`` episodes of ``agent`` (see :func:`rollout`) as ``Trajectories`` in
    episode order (``Trajectories.from_rollout``).

    A hierarchical agent's goals (the hierarchical expert's ``true_goals``) become a
    field; the fields ``episode`` and ``step`` hold each row's episode and step index.
    """
    seeds = episode_seeds(episodes, seed)
    parts = [
        rollout(agent, seeds[i : i + BATCH_EPISODES], steps)
        for i in range(0, episodes, BATCH_EPISODES)
    ]
    arrays = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}
    returns = arrays["rewards"].sum(axis=1)
    log.info("collected %d episodes: return %.1f ± %.1f", episodes, returns.mean(), returns.std())
    return Trajectories.from_rollout(
        **arrays,
        metadata={"domain": "reacher/hard", "seed": seed, "episodes": episodes,
                  "steps": steps, **(metadata or {})},
    )


def episode_returns(trajectories: Trajectories) -> np.ndarray:
    """Undiscounted return of every episode."""
    return np.array([trajectories.rewards[sl].sum() for sl in trajectories.episodes()])
