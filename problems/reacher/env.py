"""dm_control's ``reacher``/``hard`` behind the gymnasium API, and lock-step batches of it.

The observation is dm_control's, flattened in its own order: ``position`` (2 joint
angles), ``to_target`` (2, target minus fingertip in the plane), ``velocity`` (2). The
controller's state is ``x = (q_shoulder, q_wrist, v_shoulder, v_wrist)``, the observation's
indices 0, 1, 4, 5. Episodes last 1000 control steps of 0.02 s and end in a timeout,
never a terminal state; the reward is 1 while the fingertip touches the target, else 0.
"""

from __future__ import annotations

import os
import sys
from typing import Any

import gymnasium as gym
import numpy as np

from ohio_opt.errors import InputError

__all__ = [
    "EPISODE_STEPS",
    "STATE_INDICES",
    "LINK_LENGTH",
    "ReacherEnv",
    "ReacherBatch",
    "ReacherVectorEnv",
    "controller_state",
    "fingertip",
    "target_position",
]

#: Control steps per episode (dm_control's 20 s time limit at 0.02 s).
EPISODE_STEPS = 1000
#: Observation indices of the LQR state (angles, velocities).
STATE_INDICES = (0, 1, 4, 5)
#: Shoulder-to-wrist and wrist-to-fingertip distance of reacher.xml (m).
LINK_LENGTH = 0.12
OBS_DIM = 6
ACTION_DIM = 2


def controller_state(observations: Any) -> np.ndarray:
    """``(K, 6)`` observations -> ``(K, 4)`` LQR states ``(q1, q2, v1, v2)``."""
    obs = np.asarray(observations, dtype=float)
    if obs.shape[-1] != OBS_DIM:
        raise InputError(f"observations must have {OBS_DIM} columns, got shape {obs.shape}.")
    return obs[..., list(STATE_INDICES)]


def fingertip(q: Any) -> np.ndarray:
    """Planar fingertip position for joint angles ``(..., 2)``."""
    q = np.asarray(q, dtype=float)
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    return LINK_LENGTH * np.stack([np.cos(q1) + np.cos(q12), np.sin(q1) + np.sin(q12)], axis=-1)


def target_position(observations: Any) -> np.ndarray:
    """Planar target position: the fingertip (from the angles) plus ``to_target``."""
    obs = np.asarray(observations, dtype=float)
    return fingertip(obs[..., 0:2]) + obs[..., 2:4]


def _flatten(observation: Any) -> np.ndarray:
    return np.concatenate(
        [observation["position"], observation["to_target"], observation["velocity"]]
    ).astype(float)


def headless_gl() -> str | None:
    """Turn MuJoCo's renderers off on a machine without a display, unless a backend is set.

    With neither ``MUJOCO_GL`` nor ``DISPLAY``/``WAYLAND_DISPLAY`` set (a headless
    server), dm_control would try GLFW first and print "The DISPLAY environment variable is
    missing"; the reacher never renders, so ``MUJOCO_GL`` is set to ``disable`` instead
    (which never fails to import, unlike ``egl`` or ``osmesa`` without their libraries).
    Set ``MUJOCO_GL=egl`` (or ``osmesa``) yourself to render ``env.physics`` headless.
    Must run before dm_control is first imported. Returns the value it set, else None.
    """
    if "MUJOCO_GL" in os.environ or os.environ.get("DISPLAY") or os.environ.get(
            "WAYLAND_DISPLAY") or sys.platform != "linux":
        return None
    os.environ["MUJOCO_GL"] = "disable"
    return "disable"


def _load(seed: int) -> Any:
    headless_gl()
    from dm_control import suite

    return suite.load("reacher", "hard", task_kwargs={"random": int(seed)})


class ReacherEnv(gym.Env):
    """``reacher``/``hard`` with gymnasium's ``reset``/``step``.

    ``reset(seed=s)`` rebuilds the dm_control task with ``random=s``, so one seed gives
    one episode (initial angles and target); without a seed the task's own stream goes on.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, seed: int = 0) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float64)
        self._env = _load(seed)
        self._t = 0

    @property
    def physics(self) -> Any:
        """dm_control's physics of the current episode."""
        return self._env.physics

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env = _load(seed)
        self._t = 0
        return _flatten(self._env.reset().observation), {}

    def step(self, action: Any):
        a = np.asarray(action, dtype=float).reshape(ACTION_DIM)
        ts = self._env.step(a)
        self._t += 1
        truncated = bool(ts.last())
        return _flatten(ts.observation), float(ts.reward), False, truncated, {}


class ReacherBatch:
    """``K`` reacher episodes stepped in lock-step, one seed per episode.

    Parameters
    ----------
    seeds : sequence of int
        One dm_control task seed per episode.
    """

    def __init__(self, seeds: Any) -> None:
        self.seeds = [int(s) for s in seeds]
        if not self.seeds:
            raise InputError("ReacherBatch needs at least one seed.")
        self._envs = [ReacherEnv(seed=s) for s in self.seeds]

    def __len__(self) -> int:
        return len(self._envs)

    def reset(self) -> np.ndarray:
        """``(K, 6)`` first observations."""
        return np.stack([e.reset(seed=s)[0] for e, s in zip(self._envs, self.seeds, strict=True)])

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, bool]:
        """Step every episode: ``(K, 2)`` actions -> observations, rewards, whether done."""
        a = np.asarray(actions, dtype=float)
        if a.shape != (len(self), ACTION_DIM):
            raise InputError(f"actions must have shape ({len(self)}, {ACTION_DIM}), got {a.shape}.")
        out = [e.step(ai) for e, ai in zip(self._envs, a, strict=True)]
        obs = np.stack([o[0] for o in out])
        rew = np.array([o[1] for o in out])
        return obs, rew, bool(out[0][3])


class ReacherVectorEnv:
    """``num_envs`` reacher episodes side by side behind the batched API ``ohio_opt.evaluate``
    runs (``num_envs``, observations ``(num_envs, 6)``, rewards and flags ``(num_envs,)``).

    ``reset(seed=s)`` starts the episodes of the task seeds ``s .. s + num_envs - 1`` (a
    :class:`ReacherBatch`); they all end together, in a timeout after
    :data:`EPISODE_STEPS` steps.
    """

    def __init__(self, num_envs: int) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or \
                num_envs < 1:
            raise InputError(f"num_envs must be a positive integer, got {num_envs!r}.")
        self.num_envs = int(num_envs)
        self._batch: ReacherBatch | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is None:
            raise InputError("ReacherVectorEnv.reset needs the first episode's task seed "
                             "(seed=); ohio_opt.evaluate passes it.")
        self._batch = ReacherBatch(range(int(seed), int(seed) + self.num_envs))
        return self._batch.reset(), {}

    def step(self, actions: Any
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._batch is None:
            raise InputError("call reset(seed=...) before step().")
        obs, rewards, done = self._batch.step(actions)
        k = self.num_envs
        return obs, rewards, np.zeros(k, dtype=bool), np.full(k, done), {}
