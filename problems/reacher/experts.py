"""Scripted experts and the agents that drive a batch of reacher episodes.

:func:`lqr_agent` (a high-level goal tracked by the LQR) and :func:`flat_agent` (a flat
policy) are ``ohio_opt``'s ``HierarchicalAgent`` and ``EndToEndAgent`` over a batch of
episodes side by side; every rollout and evaluation of the package acts through them.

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
from typing import Any

import numpy as np

from ohio_opt.agent import EndToEndAgent, HierarchicalAgent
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
    "LQRStep",
    "lqr_agent",
    "flat_agent",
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


class LQRStep:
    """Step ``t`` of a window of the LQR: ``clip(K_t (x - z), -1, 1)`` with the gains
    ``(K, T, 2, 4)`` of the window as params (one of :func:`lqr_agent`'s low-level
    policies)."""

    def __init__(self, step: int) -> None:
        self.step = int(step)

    def evaluate(self, states: np.ndarray, goals: np.ndarray, gains: np.ndarray) -> np.ndarray:
        return ReacherLQR.act(states, goals, np.asarray(gains)[:, self.step])


def _checked(high_level: HighLevel, goal_noise: Any, seed: int) -> HighLevel:
    """``high_level`` with its goals' shape checked and, with ``goal_noise``, Gaussian noise
    of that standard deviation added (from a generator seeded with ``seed``)."""
    rng = np.random.default_rng(seed)

    def goals_of(observations: np.ndarray) -> np.ndarray:
        shape = controller_state(observations).shape
        goals = np.asarray(high_level(observations), dtype=float)
        if goals.shape != shape:
            raise InputError(
                f"the high-level policy must return goals of shape {shape}, got "
                f"{goals.shape}."
            )
        if goal_noise is not None:
            goals = goals + rng.standard_normal(goals.shape) * np.asarray(goal_noise,
                                                                          dtype=float)
        return goals

    return goals_of


def lqr_agent(
    high_level: HighLevel, lqr: ReacherLQR | None = None, *, goal_noise: Any = None,
    seed: int = 0, model: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
) -> HierarchicalAgent:
    """A high-level goal every ``lqr.horizon`` steps, tracked by the LQR in between, for a
    batch of episodes side by side: an ``ohio_opt.HierarchicalAgent`` (``batched``).

    Parameters
    ----------
    high_level : callable ``(K, 6) observations -> (K, 4) goals``
    lqr : ReacherLQR
        The low-level controller (default the paper's); its gains come from the
        linearisation at the window's start state (re-linearised at every high-level step:
        ``params_fn`` held for the window), step ``t`` of the window applying ``K_t``.
    goal_noise : array (4,) or scalar, optional
        Standard deviation of Gaussian noise added to each goal (None: none); the agent's
        ``goal`` is the noisy goal the LQR tracks.
    seed : int
        Seed of the goal noise.
    model : callable ``(N, 4) -> (A, B)``, optional
        A (learned) linear model the gains are computed from; None: the true
        linearisation of the reacher.
    """
    lqr = lqr or ReacherLQR()

    def gains(observations: np.ndarray, info: Any) -> np.ndarray:
        x = controller_state(observations)
        return lqr.gains_at(x) if model is None else lqr.gains(*model(x))

    return HierarchicalAgent(_checked(high_level, goal_noise, seed),
                             [LQRStep(t) for t in range(lqr.horizon)], lqr.horizon,
                             state_fn=controller_state, params_fn=gains, hold_params=True,
                             batched=True)


def flat_agent(policy: Callable[[np.ndarray], np.ndarray], action_noise: float = 0.0,
               seed: int = 0) -> EndToEndAgent:
    """A flat policy ``(K, 6) observations -> (K, 2) actions`` for a batch of episodes, as
    an ``ohio_opt.EndToEndAgent``: ``action_noise`` (standard deviation of Gaussian noise
    from a generator seeded with ``seed``) is added before the actions are clipped to
    ``[-1, 1]``."""
    rng = np.random.default_rng(seed)

    def act(observations: np.ndarray) -> np.ndarray:
        a = np.asarray(policy(observations), dtype=float)
        if action_noise > 0:
            a = a + action_noise * rng.standard_normal(a.shape)
        return np.clip(a, -1.0, 1.0)

    return EndToEndAgent(act)


def hierarchical_expert(
    lqr: ReacherLQR | None = None, goal_noise: Any = None, seed: int = 0
) -> HierarchicalAgent:
    """The scripted hierarchical expert (leading IK goals, LQR low level).

    ``goal_noise`` (std of Gaussian noise on each goal) widens the states the data covers;
    the recorded ``true_goals`` are the noisy goals the LQR tracked.
    """
    return lqr_agent(expert_goals, lqr, goal_noise=goal_noise, seed=seed)


def flat_expert(
    kp: float = PD_KP, kd: float = PD_KD, action_noise: float = 0.0, seed: int = 0
) -> EndToEndAgent:
    """The scripted flat expert (joint-space PD toward the IK solution), optionally noisy."""
    return flat_agent(lambda obs: pd_expert_actions(obs, kp, kd), action_noise, seed)
