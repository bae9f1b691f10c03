"""Rolling experts out into ``ohio_opt.Trajectories`` with what the OSC's inverse needs.

One row per control step. ``actions`` are the low-level actions, the arm torques at the 5
substeps flattened to ``(35,)`` (what the inverse matches); the fields hold the rest:

``commands`` (7,)
    What the behaviour policy sent: the 6-D pose command and the gripper command (the
    raw actions of the paper's "IQL" baseline).
``substep_states`` (5, 18)
    ``(q, v)`` of the 9 robot dofs at every substep, as the controller read them.
``initial_joints`` (7,)
    The episode's arm joints after reset (the OSC's nullspace target).
``success`` (bool as 0/1), ``episode`` (int)
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from ohio_opt import Trajectories
from ohio_opt.errors import InputError

from .env import RobosuiteEnv
from .experts import make_expert

__all__ = ["SEED_STRIDE", "collect", "episode_success"]

log = logging.getLogger(__name__)

#: Episode ``i`` of seed stream ``s`` resets robosuite with seed ``s * SEED_STRIDE + i``.
SEED_STRIDE = 1_000_003


def collect(
    env: RobosuiteEnv,
    episodes: int,
    *,
    noise: float = 0.0,
    seed: int = 0,
    steps: int | None = None,
    policy: Any = None,
) -> Trajectories:
    """``episodes`` episodes of the task's scripted expert (or ``policy``) in ``env``.

    Parameters
    ----------
    env : RobosuiteEnv
    episodes : int
    noise : float
        Exploration noise of the expert (standard deviation on the pose command).
    seed : int
        Seed stream of the resets and of the noise.
    steps : int, optional
        Control steps per episode (default the env's horizon).
    policy : object with ``reset(obs)`` and ``act(obs) -> (7,)``, optional
        Replaces the expert.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise InputError(f"episodes must be a positive integer, got {episodes!r}.")
    steps = env.horizon if steps is None else steps
    if isinstance(steps, bool) or not isinstance(steps, int) or not 1 <= steps <= env.horizon:
        raise InputError(f"steps must be an integer in [1, {env.horizon}], got {steps!r}.")
    actor = policy if policy is not None else make_expert(env, noise=noise, seed=seed)
    rows: dict[str, list[Any]] = {k: [] for k in (
        "observations", "actions", "rewards", "next_observations", "commands",
        "substep_states", "initial_joints", "success")}
    for ep in range(episodes):
        obs, info = env.reset(seed=seed * SEED_STRIDE + ep)
        actor.reset(obs)
        for _ in range(steps):
            command = np.asarray(actor.act(obs), dtype=float)
            nxt, reward, _, _, step = env.step(command)
            rows["observations"].append(obs)
            rows["actions"].append(step["torques"].reshape(-1))
            rows["rewards"].append(reward)
            rows["next_observations"].append(nxt)
            rows["commands"].append(command)
            rows["substep_states"].append(step["substep_states"])
            rows["initial_joints"].append(info["initial_joints"])
            rows["success"].append(step["success"])
            obs = nxt
    n = episodes * steps
    timeouts = np.zeros(n, dtype=bool)
    timeouts[steps - 1 :: steps] = True
    arrays = {k: np.asarray(v) for k, v in rows.items()}
    arrays["success"] = arrays["success"].astype(np.int8)
    traj = Trajectories(
        **arrays,
        terminals=np.zeros(n, dtype=bool),
        timeouts=timeouts,
        episode=np.repeat(np.arange(episodes), steps),
        metadata={
            "domain": f"robosuite/{env.task}",
            "controller": {"type": "OSC_POSE", **env.gains.as_config(),
                           "substeps": env.substeps},
            "noise": float(noise),
            "seed": seed,
            "episodes": episodes,
            "steps": steps,
        },
    )
    log.info("collected %d %s episodes, success %.2f", episodes, env.task,
             episode_success(traj).mean())
    return traj


def episode_success(trajectories: Trajectories) -> np.ndarray:
    """Whether each episode succeeded at any step."""
    return np.array([bool(trajectories.success[sl].any()) for sl in trajectories.episodes()])
