"""dm_control's reacher (``hard``) under the goal-conditioned finite-horizon LQR.

- ``env``: the gymnasium wrapper over dm_control, lock-step batches of episodes, the
  observation layout (the LQR state is observation indices 0, 1, 4, 5) and kinematics.
- ``experts``: scripted hierarchical (IK goals + LQR) and flat (PD) experts, and the
  agents every policy acts through: ``lqr_agent`` (``ohio_opt.HierarchicalAgent``, goals
  tracked by the LQR) and ``flat_agent`` (``ohio_opt.EndToEndAgent``).
- ``collect``: rollouts into ``ohio_opt.Trajectories``; ``deploy``, ``ohio_opt.evaluate``
  of an agent on a batch of episodes side by side.
- ``inverses``: the analytic, regularised analytic and numerical inverses of the LQR
  through ``derive_inverse``, with the true or a learned model; relabelling; the
  Observed-State baseline.
- ``calibration``: the LQR's cost weights estimated from logged windows with every
  window's goal (``oo.calibrate`` on the window's actions; the common scale unidentified).
- ``learned_model``: ``ohio_opt.rl.dynamics``'s MLP ``x -> (A(x), B(x))`` fitted on
  reacher data (imports torch through ``ohio_opt.rl``; imported on demand).
- ``experiment``: the paper's Table 1 (BC per column, evaluation, normalised scores), from
  the scripted or the SAC experts.
- ``train_experts``: the paper's online SAC experts, flat and hierarchical (goal -> LQR),
  resumable (``python -m ohio_opt.problems.reacher.train_experts``; imports torch through
  ``ohio_opt.rl`` on demand).
- ``diagnostics``: measurements of the Observed-State baseline (its goal, what the LQR
  does with it, deployment).
"""

from .calibration import calibrate_lqr, lqr_windows
from .collect import collect, deploy, episode_returns, episode_seeds, rollout
from .env import (
    EPISODE_STEPS,
    STATE_INDICES,
    ReacherBatch,
    ReacherEnv,
    ReacherVectorEnv,
    controller_state,
    fingertip,
    target_position,
)
from .experts import (
    expert_goals,
    flat_agent,
    flat_expert,
    hierarchical_expert,
    ik_goals,
    inverse_kinematics,
    lqr_agent,
)
from .inverses import (
    GOAL_BOUNDS,
    MAX_RESIDUAL,
    METHODS,
    ReacherInverse,
    closed_loop_residual,
    observed_state_dataset,
    reacher_inverse,
    relabel_reacher,
)

__all__ = [
    "EPISODE_STEPS",
    "STATE_INDICES",
    "ReacherEnv",
    "ReacherBatch",
    "ReacherVectorEnv",
    "controller_state",
    "fingertip",
    "target_position",
    "expert_goals",
    "flat_agent",
    "flat_expert",
    "hierarchical_expert",
    "ik_goals",
    "inverse_kinematics",
    "lqr_agent",
    "collect",
    "deploy",
    "episode_returns",
    "episode_seeds",
    "rollout",
    "GOAL_BOUNDS",
    "MAX_RESIDUAL",
    "METHODS",
    "ReacherInverse",
    "closed_loop_residual",
    "observed_state_dataset",
    "reacher_inverse",
    "relabel_reacher",
    "calibrate_lqr",
    "lqr_windows",
]
