"""The OSC's inverse on logged torques, and relabelling datasets with it.

``osc_inverse(gains)`` is ``derive_inverse`` on :func:`~ohio_opt.models.osc.osc_pose_policy`
without dynamics (the observed-action case, one control step per window): Gauss-Newton
(Levenberg-Marquardt) on the 35 torques of a control step, the goal boxed to robosuite's
command range ``[-1, 1]``. Where most torques clip, the gradient vanishes on large parts of
the box and Gauss-Newton from the zero command stalls (about one window in eight of noisy
Lift data) although the true command reproduces the torques; :func:`solve_osc` restarts
those windows from seeded random commands (and can hand what is still unconverged to a
CEM inverse). Deriving it with other gains than the data's gives the goals that would
reproduce the logged torques under the *deployed* controller: the relabelling
that lets one dataset serve a modified controller.
"""

from __future__ import annotations

from typing import Any

import numpy as np

import ohio_opt as oo
from ohio_opt import HighLevelDataset, Trajectories
from ohio_opt.models.osc import OSCGains, osc_pose_policy

from .env import SUBSTEPS, controller_state

__all__ = [
    "GOAL_BOUNDS",
    "osc_inverse",
    "window_params",
    "solve_osc",
    "relabel_osc",
    "observed_state_goals",
]

#: robosuite's command range; goals are searched (and scaled) within it.
GOAL_BOUNDS = (-np.ones(6), np.ones(6))


def osc_inverse(
    gains: OSCGains | None = None, substeps: int = SUBSTEPS, **options: Any
) -> oo.Inverse:
    """Gauss-Newton (CEM fallback) inverse of the OSC with ``gains``; ``options`` go to
    ``derive_inverse`` (``max_iterations=``, ``tolerance=``, …)."""
    gains = gains or OSCGains.make()
    policy = osc_pose_policy(gains.kp, gains.damping_ratio, substeps=substeps)
    lo, hi = GOAL_BOUNDS
    options.setdefault("fallback", None)
    return oo.derive_inverse(policy, method="gauss_newton", lower=lo, upper=hi, **options)


def solve_osc(
    inverse: oo.Inverse,
    states: Any,
    actions: Any,
    params: dict[str, np.ndarray],
    *,
    restarts: int = 4,
    cem: oo.Inverse | None = None,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Goals of a batch: Gauss-Newton from zero, seeded random restarts, then ``cem``.

    Returns ``goals`` (N, 6), ``residual`` (N,) (torque-residual norm, Nm) and
    ``converged`` (N,) of the best attempt per window.
    """
    res = inverse.solve(states, actions=actions, params=params)
    goals, residual = np.array(res.goals), np.array(res.residual)
    converged = np.array(res.converged, dtype=bool)
    rng = np.random.default_rng(seed)
    x, a = np.asarray(states), np.asarray(actions)
    for attempt in range(restarts + (cem is not None)):
        bad = np.flatnonzero(~converged)
        if bad.size == 0:
            break
        sub = {k: v[bad] for k, v in params.items()}
        if attempt < restarts:
            init = rng.uniform(-1.0, 1.0, (bad.size, 6))
            r = inverse.solve(x[bad], actions=a[bad], params=sub, init=init)
        else:
            assert cem is not None
            r = cem.solve(x[bad], actions=a[bad], params=sub, init=goals[bad])
        better = np.asarray(r.residual) < residual[bad]
        goals[bad[better]] = np.asarray(r.goals)[better]
        residual[bad[better]] = np.asarray(r.residual)[better]
        converged[bad] |= np.asarray(r.converged, dtype=bool)
    return {"goals": goals, "residual": residual, "converged": converged}


def window_params(trajectories: Trajectories, starts: np.ndarray) -> dict[str, np.ndarray]:
    """The inverse's params at rows ``starts``: later substeps' states, initial joints."""
    states = trajectories.substep_states[starts]
    out = {"initial_joints": trajectories.initial_joints[starts]}
    if states.shape[1] > 1:
        out["substep_joint_states"] = states[:, 1:, :].reshape(len(starts), -1)
    return out


def relabel_osc(
    trajectories: Trajectories,
    inverse: oo.Inverse,
    *,
    restarts: int = 4,
    repair_above: float = 1e-3,
    max_residual: float | None = None,
    **options: Any,
) -> HighLevelDataset:
    """Every control step relabelled with the recovered pose command.

    ``oo.relabel`` solves all windows (Gauss-Newton from the zero command); the windows
    whose torque residual exceeds ``repair_above`` (Nm; the true command leaves about 1e-5,
    robosuite's float32 rotation) are solved again by :func:`solve_osc` with ``restarts``
    random restarts and kept where that lowers the residual. The high-level action is the
    6-D command scaled within :data:`GOAL_BOUNDS` (so equal to it); append
    ``trajectories.commands[:, 6]`` for the gripper. ``options`` go to ``oo.relabel``
    (``chunk_size=``, ``checkpoint=``, ``progress=``).
    """
    ds = oo.relabel(
        trajectories,
        inverse,
        max_residual=max_residual,
        goal_bounds=GOAL_BOUNDS,
        state_fn=controller_state,
        params_fn=window_params,
        **options,
    )
    fields = ds.as_dict()
    bad = np.flatnonzero(fields["residual"] > repair_above)
    if bad.size and restarts:
        rows = ds.start_index[bad]
        fixed = solve_osc(
            inverse,
            controller_state(trajectories.observations[rows]),
            trajectories.actions[rows],
            window_params(trajectories, rows),
            restarts=restarts,
        )
        better = fixed["residual"] < fields["residual"][bad]
        keep = bad[better]
        fields["goals"][keep] = fixed["goals"][better]
        fields["actions"][keep] = ds.scale_goals(fixed["goals"][better])
        fields["residual"][keep] = fixed["residual"][better]
    meta = dict(ds.metadata)
    meta["repair"] = {"restarts": restarts, "above": repair_above, "windows": int(bad.size)}
    core = {k: fields.pop(k) for k in ("observations", "actions", "rewards", "terminals",
                                       "timeouts", "next_observations")}
    return HighLevelDataset(**core, **fields, metadata=meta)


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
