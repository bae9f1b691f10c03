"""The OSC's inverse on logged torques, and relabelling datasets with it.

``osc_inverse(gains)`` is ``derive_inverse`` on ``osc_pose_policy(..., terms=True)``
without dynamics (the observed-action case, one control step per window): Gauss-Newton
(Levenberg-Marquardt) on the 35 torques of a control step, the goal boxed to robosuite's
command range ``[-1, 1]``. The policy reads the logged states through the OSC's
goal-independent terms (pose, twist, ``Jᵀ Λ`` blocks, bias and nullspace torques at every
substep), which :func:`window_params` evaluates once per window, so Gauss-Newton's
iterations evaluate a small expression instead of the rigid-body algorithms. Where most
torques clip, the gradient vanishes on large parts of the box and Gauss-Newton from the
zero command stalls (about one window in eight of noisy Lift data) although the true
command reproduces the torques: the inverse restarts those windows from seeded random
commands in the box (Gauss-Newton's ``restarts`` setting). Deriving it with other gains
than the data's gives the goals that would reproduce the logged torques under the
*deployed* controller: the relabelling that lets one dataset serve a modified controller.

Where the data's gains are not known, :func:`calibrate_osc` estimates the per-axis
stiffness and damping ratio from the logged torques together with every step's command
(``oo.calibrate`` on ``osc_pose_policy(..., gain_params=True)``); the inverse derived with
the estimate then relabels as with known gains.
"""

from __future__ import annotations

from typing import Any

import numpy as np

import ohio_opt as oo
from ohio_opt import HighLevelDataset, Trajectories
from ohio_opt.errors import InputError
from ohio_opt.models.osc import OSCGains, osc_pose_policy, policy_params

from .env import SUBSTEPS, controller_state

__all__ = [
    "GOAL_BOUNDS",
    "RESTARTS",
    "osc_inverse",
    "calibrate_osc",
    "window_params",
    "relabel_osc",
    "observed_state_goals",
]

#: robosuite's command range; goals are searched (and scaled) within it.
GOAL_BOUNDS = (-np.ones(6), np.ones(6))
#: Gauss-Newton restarts from random commands for the windows it leaves unconverged.
RESTARTS = 2


def osc_inverse(
    gains: OSCGains | None = None,
    substeps: int = SUBSTEPS,
    *,
    output_max: Any = None,
    **options: Any,
) -> oo.Inverse:
    """Gauss-Newton inverse of the OSC with ``gains``, :data:`RESTARTS` restarts, no CEM.

    ``output_max`` is the command range of the controller the goals are recovered for
    (``models.osc.command_range``: ``None`` for robosuite's ±0.05 m / ±0.5 rad, a number
    to scale it); the goals stay in :data:`GOAL_BOUNDS`, so a wider range admits larger
    pose offsets. ``options`` go to ``derive_inverse`` (``restarts=``, ``fallback="cem"``,
    ``max_iterations=``, ``tolerance=``, …). Its params are ``osc_terms``, from
    :func:`window_params` (or ``models.osc.policy_params(..., terms=True)``).
    """
    gains = gains or OSCGains.make()
    policy = osc_pose_policy(gains.kp, gains.damping_ratio, substeps=substeps, terms=True,
                             output_max=output_max)
    lo, hi = GOAL_BOUNDS
    options.setdefault("fallback", None)
    options.setdefault("restarts", RESTARTS)
    return oo.derive_inverse(policy, method="gauss_newton", lower=lo, upper=hi, **options)


def calibrate_osc(
    trajectories: Trajectories,
    initial: OSCGains | None = None,
    substeps: int = SUBSTEPS,
    *,
    output_max: Any = None,
    **options: Any,
) -> tuple[OSCGains, oo.CalibrationResult]:
    """The OSC's stiffness ``kp`` and damping ratio per axis, estimated from the logs.

    ``oo.calibrate`` (variable projection) on every control step of ``trajectories``:
    the 12 gains shared by all steps, each step's command its own, from the logged
    torques of every substep (the command boxed to :data:`GOAL_BOUNDS`, :data:`RESTARTS`
    restarts), starting from ``initial`` (default robosuite's ``kp=150``, ``ζ=1``) and
    bounded below by ``kp >= 1``, ``ζ >= 0.01``. ``options`` go to ``oo.calibrate``
    (``max_iterations=``, ``loss=``, ``prior=``, ...).

    Returns the gains (:class:`OSCGains`) and the calibration (standard deviations,
    rank, the goals under the estimate); ``osc_inverse(gains)`` then inverts the
    calibrated controller.
    """
    if len(trajectories) == 0:
        raise InputError("calibrate_osc needs logged control steps; the trajectories are "
                         "empty.")
    initial = initial or OSCGains.make()
    states, params = policy_params(trajectories.substep_states,
                                   trajectories.initial_joints, terms=True,
                                   torques=trajectories.actions)
    lo, hi = GOAL_BOUNDS
    inner = {"lower": lo, "upper": hi, "restarts": RESTARTS, "fallback": None,
             **options.pop("options", {})}
    policy = osc_pose_policy(substeps=substeps, terms=True, output_max=output_max,
                             gain_params=True)
    result = oo.calibrate(
        policy, None, {"states": states, "actions": trajectories.actions, "params": params},
        parameters=["kp", "damping_ratio"],
        initial={"kp": np.array(initial.kp), "damping_ratio": np.array(initial.damping_ratio)},
        lower={"kp": np.full(6, 1.0), "damping_ratio": np.full(6, 0.01)},
        options=inner, **options)
    gains = OSCGains.make(result.theta[:6], result.theta[6:])
    return gains, result


def window_params(trajectories: Trajectories, starts: np.ndarray) -> dict[str, np.ndarray]:
    """The inverse's params at rows ``starts``: the OSC's terms of every substep's state."""
    _, params = policy_params(
        trajectories.substep_states[starts],
        trajectories.initial_joints[starts],
        terms=True,
        torques=trajectories.actions[starts],
    )
    return params


def relabel_osc(
    trajectories: Trajectories,
    inverse: oo.Inverse,
    *,
    max_residual: float | None = None,
    **options: Any,
) -> HighLevelDataset:
    """Every control step relabelled with the recovered pose command (``oo.relabel``).

    The high-level action is the 6-D command scaled within :data:`GOAL_BOUNDS` (so equal
    to it); append ``trajectories.commands[:, 6]`` for the gripper. ``options`` go to
    ``oo.relabel`` (``chunk_size=``, ``checkpoint=``, ``progress=``, ``threads=``).
    """
    return oo.relabel(
        trajectories,
        inverse,
        max_residual=max_residual,
        goal_bounds=GOAL_BOUNDS,
        state_fn=controller_state,
        params_fn=window_params,
        **options,
    )


def observed_state_goals(trajectories: Trajectories) -> np.ndarray:
    """The Observed-State baseline's goals: the command toward the observed next pose."""
    from scipy.spatial.transform import Rotation

    from .env import EEF_POS_SLICE, EEF_QUAT_SLICE

    obs, nxt = trajectories.observations, trajectories.next_observations
    out = np.empty((len(obs), 6))
    r0 = Rotation.from_quat(obs[:, EEF_QUAT_SLICE]).as_matrix()
    r1 = Rotation.from_quat(nxt[:, EEF_QUAT_SLICE]).as_matrix()
    d_pos = (nxt[:, EEF_POS_SLICE] - obs[:, EEF_POS_SLICE]) / 0.05
    e_o = 0.5 * np.cross(r0.transpose(0, 2, 1), r1.transpose(0, 2, 1)).sum(axis=1) / 0.5
    out[:, :3], out[:, 3:] = d_pos, e_o
    return np.clip(out, -1.0, 1.0)
