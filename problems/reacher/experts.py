"""Scripted experts and the controllers that drive a batch of reacher episodes.

The paper's experts are online SAC policies (``train_experts`` trains them); these
scripted ones are the alternative that needs no training:

- the hierarchical expert (HR data): every 5 steps a goal ``z = (q + g e, c e)`` with
  ``e = q* - q`` and ``q*`` the inverse-kinematics solution that puts the fingertip on the
  target (the elbow branch nearest the current wrist angle, the shoulder angle unwrapped
  toward the current one), tracked by the goal-conditioned LQR re-linearised at the
  window's start state. The LQR's 5-step horizon makes it sluggish toward a goal at rest
  (``g = 1, c = 0`` returns about 830); leading the goal (``g = c = 3``) returns about 975;
- the flat expert (E2E data): a joint-space PD controller toward the same IK solution,
  ``a = clip(kp (q* - q) - kd v, -1, 1)`` at every step. It is not an LQR, so inverting
  the LQR on its data is approximate: that is the paper's E2E setting.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ohio_opt.errors import InputError
from ohio_opt.models.reacher_lqr import ReacherLQR

from .env import LINK_LENGTH, controller_state, target_position

__all__ = [
    "WRIST_LIMIT",
    "HR_GOAL_NOISE",
    "E2E_ACTION_NOISE",
    "inverse_kinematics",
    "ik_goals",
    "expert_goals",
    "HierarchicalController",
    "FlatController",
    "pd_expert_actions",
    "hierarchical_expert",
    "flat_expert",
]

#: The wrist's joint range in reacher.xml (±160°).
WRIST_LIMIT = np.deg2rad(160.0)
#: Gains of the flat PD expert. The wrist's velocity gains about 3.8 rad/s per unit
#: control in one 0.02 s step, so ``kd`` above about 0.5 makes the discrete loop chatter
#: with period 2 at the target (still rewarded, but no behaviour to imitate); these gains
#: settle without chattering and return about 980.
PD_KP = 4.0
PD_KD = 0.2
#: Behaviour noise of the datasets: without it a scripted expert's data covers little
#: beyond its own path to the target, and BC trained on it drifts off that path and
#: circles (returns below 100); with it both experts still return about 970-980.
HR_GOAL_NOISE = (0.3, 0.3, 0.5, 0.5)
E2E_ACTION_NOISE = 0.5
#: Lead of the hierarchical expert's goal: angle gain ``g`` and velocity gain ``c`` on the
#: remaining IK error (a small search over returns on 10 episodes).
GOAL_ANGLE_LEAD = 3.0
GOAL_VELOCITY_LEAD = 3.0

HighLevel = Callable[[np.ndarray], np.ndarray]


def _wrap_near(angle: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``angle + 2πk`` nearest ``reference``."""
    return angle + 2 * np.pi * np.round((reference - angle) / (2 * np.pi))


def inverse_kinematics(target: Any, q_current: Any) -> np.ndarray:
    """Joint angles ``(K, 2)`` that put the fingertip on planar ``target`` points ``(K, 2)``.

    Of the two elbow branches the one nearest the current wrist angle is taken; targets out
    of reach give the stretched (or folded) arm toward them; the wrist is kept in its range.
    """
    p = np.asarray(target, dtype=float)
    q = np.asarray(q_current, dtype=float)
    r2 = np.sum(p * p, axis=-1)
    c2 = np.clip((r2 - 2 * LINK_LENGTH**2) / (2 * LINK_LENGTH**2), -1.0, 1.0)
    q2_abs = np.minimum(np.arccos(c2), WRIST_LIMIT)
    q2 = np.where(np.abs(q[..., 1] - q2_abs) <= np.abs(q[..., 1] + q2_abs), q2_abs, -q2_abs)
    q1 = np.arctan2(p[..., 1], p[..., 0]) - np.arctan2(
        LINK_LENGTH * np.sin(q2), LINK_LENGTH * (1 + np.cos(q2))
    )
    return np.stack([_wrap_near(q1, q[..., 0]), q2], axis=-1)


def ik_goals(observations: Any) -> np.ndarray:
    """The hierarchical expert's goals ``(K, 4)``: IK angles toward the target, zero velocity."""
    obs = np.asarray(observations, dtype=float)
    q_star = inverse_kinematics(target_position(obs), obs[..., 0:2])
    return np.concatenate([q_star, np.zeros_like(q_star)], axis=-1)


def expert_goals(
    observations: Any, angle_lead: float = GOAL_ANGLE_LEAD,
    velocity_lead: float = GOAL_VELOCITY_LEAD,
) -> np.ndarray:
    """The hierarchical expert's goals ``(K, 4)``: ``(q + g e, c e)`` with ``e = q* - q``."""
    obs = np.asarray(observations, dtype=float)
    q = obs[..., 0:2]
    e = ik_goals(obs)[..., 0:2] - q
    return np.concatenate([q + angle_lead * e, velocity_lead * e], axis=-1)


def pd_expert_actions(observations: Any, kp: float = PD_KP, kd: float = PD_KD) -> np.ndarray:
    """The flat expert's actions ``(K, 2)``."""
    obs = np.asarray(observations, dtype=float)
    q_star = ik_goals(obs)[..., 0:2]
    return np.clip(kp * (q_star - obs[..., 0:2]) - kd * obs[..., 4:6], -1.0, 1.0)


@dataclass
class HierarchicalController:
    """A high-level goal every ``lqr.horizon`` steps, tracked by the LQR in between.

    Parameters
    ----------
    high_level : callable ``(K, 6) observations -> (K, 4) goals``
    lqr : ReacherLQR
        The low-level controller; its gains come from the linearisation at the window's
        start state (re-linearised at every high-level step, as in deployment).
    """

    high_level: HighLevel
    lqr: ReacherLQR = field(default_factory=ReacherLQR)
    goal_noise: Any = None
    """Standard deviation of Gaussian noise added to each goal ``(4,)`` or scalar; None: none."""
    seed: int = 0
    """Seed of the goal noise."""
    model: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None
    """A (learned) linear model ``(N, 4) -> (A, B)`` the gains are computed from; None: the
    true linearisation of the reacher."""
    _rng: np.random.Generator = field(init=False, repr=False)
    _goals: np.ndarray | None = field(default=None, init=False, repr=False)
    _gains: np.ndarray | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def act(self, observations: np.ndarray, t: int) -> np.ndarray:
        x = controller_state(observations)
        step = t % self.lqr.horizon
        if step == 0 or self._goals is None or self._gains is None:
            goals = np.asarray(self.high_level(observations), dtype=float)
            if goals.shape != x.shape:
                raise InputError(
                    f"the high-level policy must return goals of shape {x.shape}, got "
                    f"{goals.shape}."
                )
            if self.goal_noise is not None:
                goals = goals + self._rng.standard_normal(goals.shape) * np.asarray(
                    self.goal_noise, dtype=float)
            self._goals = goals
            self._gains = (self.lqr.gains_at(x) if self.model is None
                           else self.lqr.gains(*self.model(x)))
        return self.lqr.act(x, self._goals, self._gains[:, step])

    def extras(self) -> dict[str, np.ndarray]:
        """The goal in force at the last step (recorded as ``true_goals`` in the data)."""
        return {} if self._goals is None else {"true_goals": self._goals.copy()}


@dataclass
class FlatController:
    """A flat policy ``(K, 6) observations -> (K, 2) actions``."""

    policy: Callable[[np.ndarray], np.ndarray]
    action_noise: float = 0.0
    """Standard deviation of Gaussian noise added to the action before the clip."""
    seed: int = 0
    """Seed of the action noise."""
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def act(self, observations: np.ndarray, t: int) -> np.ndarray:
        a = np.asarray(self.policy(observations), dtype=float)
        if self.action_noise > 0:
            a = a + self.action_noise * self._rng.standard_normal(a.shape)
        return np.clip(a, -1.0, 1.0)

    def extras(self) -> dict[str, np.ndarray]:
        return {}


def hierarchical_expert(
    lqr: ReacherLQR | None = None, goal_noise: Any = None, seed: int = 0
) -> HierarchicalController:
    """The scripted hierarchical expert (leading IK goals, LQR low level).

    ``goal_noise`` (std of Gaussian noise on each goal) widens the states the data covers;
    the recorded ``true_goals`` are the noisy goals the LQR tracked.
    """
    return HierarchicalController(expert_goals, lqr or ReacherLQR(), goal_noise, seed)


def flat_expert(
    kp: float = PD_KP, kd: float = PD_KD, action_noise: float = 0.0, seed: int = 0
) -> FlatController:
    """The scripted flat expert (joint-space PD toward the IK solution), optionally noisy."""
    return FlatController(lambda obs: pd_expert_actions(obs, kp, kd), action_noise, seed)
