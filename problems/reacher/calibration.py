"""The LQR's cost weights calibrated from logged windows (``oo.calibrate``).

The E2E-10C and E2E-10S rows invert an LQR whose control (``R``) or state (``Q``) cost is
ten times the one deployed. :func:`calibrate_lqr` estimates the costs from logged windows
instead, together with every window's goal: ``oo.calibrate`` (variable projection) on
:func:`~ohio_opt.models.reacher_lqr.lqr_window_policy`, whose finite-horizon Riccati gains
are CasADi expressions of ``Q`` and ``R``, fitted to every logged action of the window
(the window's own states, its gains linearised at its first state as the controller
does). A window read from its start and end state only (as the rows' inverses read it)
carries no information on the costs: its goal fits the end state exactly under any.

What is identifiable. The gains do not change when ``Q`` and ``R`` are scaled by one
factor, so the common scale never is: calibrating all six weights (their logarithms)
reports that direction as unidentified, and the calibrated weights keep the starting
weights' geometric mean; the controller is the same whatever the scale. Fixing
one block (``parameters=("R",)`` with ``Q`` trusted, or ``("Q",)``) removes it.

Local minima. The fit is not convex in the weights: on a few dozen windows, from costs
far from the data's (E2E-10S's ten-fold state cost toward weights of very unequal
entries), it can settle where the actions are not reproduced; ``result.cost`` and
``result.noise_variance`` say so (clean logs of an LQR fit to round-off). A few hundred
windows (two episodes) reach the data's weights from either row's costs.

Which logs. The windows must come from the controller being calibrated: the
hierarchical data (HR: goals tracked by the paper's LQR) are its logs. The E2E rows'
dataset is the flat expert's, not an LQR's: no costs reproduce its actions (on one
episode of the scripted one, noise estimate 0.40 on actions of order 1 and weights at
their bounds), so a fit there says nothing of the controller deployed.
"""

from __future__ import annotations

from typing import Any

import numpy as np

import ohio_opt as oo
from ohio_opt import Trajectories
from ohio_opt.errors import InputError
from ohio_opt.models.reacher_lqr import ReacherLQR, lqr_window_policy
from ohio_opt.relabel import window_starts

from .env import controller_state

__all__ = ["COST_BLOCKS", "GOAL_OFFSET_BOX", "MAX_FACTOR", "RESTARTS", "lqr_windows",
           "calibrate_lqr"]

#: The cost blocks that can be calibrated: state (``Q``, also terminal) and control (``R``).
COST_BLOCKS = ("Q", "R")
#: The box of the goals' offsets from the window's first state in the inner inverse
#: (angles in rad, velocities in rad/s; the SAC expert's goals are within (π, π, 10, 10)
#: of it by construction, the scripted expert's up to (8.4, 5.1, 8.6, 4.9) on 5 episodes).
GOAL_OFFSET_BOX = np.array([4 * np.pi, 4 * np.pi, 40.0, 40.0])
#: Restarts of the inner Gauss-Newton from goals drawn in the box where it stalls: a
#: window whose actions partly saturate has flat regions (on 1,000 windows of the SAC
#: expert, 4 % stall from the first start at the true costs; 0.3 % after the restarts).
RESTARTS = 8
#: Calibrated weights stay within this factor of their starting values by default (the
#: rows' misspecification is a factor of 10).
MAX_FACTOR = 100.0


def lqr_windows(
    trajectories: Trajectories,
    lqr: ReacherLQR | None = None,
    max_windows: int | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """The logged windows (``lqr.horizon`` steps, stride ``lqr.horizon``) as
    :func:`lqr_window_policy` reads them.

    Returns ``(window states (N, T*4), actions (N, T*2), params {"A", "B", "clip_mask"},
    start rows (N,))``; ``max_windows`` keeps that many, evenly spaced over the data.
    """
    lqr = lqr or ReacherLQR()
    starts, _ = window_starts(trajectories.episode_ends, lqr.horizon, lqr.horizon)
    if max_windows is not None:
        if isinstance(max_windows, bool) or not isinstance(max_windows, int) or max_windows < 1:
            raise InputError(f"max_windows must be a positive integer, got {max_windows!r}.")
        if starts.size > max_windows:
            starts = starts[np.linspace(0, starts.size - 1, max_windows).round().astype(int)]
    if starts.size == 0:
        raise InputError(f"calibrate_lqr needs windows of {lqr.horizon} logged steps inside "
                         "an episode; the trajectories have none.")
    steps = starts[:, None] + np.arange(lqr.horizon)[None, :]
    states = controller_state(trajectories.observations[steps])
    actions = np.asarray(trajectories.actions, dtype=float)[steps]
    flat, params = lqr.window_params(states, actions)
    return flat, actions.reshape(starts.size, -1), params, starts


def calibrate_lqr(
    trajectories: Trajectories,
    initial: ReacherLQR | None = None,
    *,
    parameters: tuple[str, ...] = COST_BLOCKS,
    max_windows: int | None = None,
    max_factor: float = MAX_FACTOR,
    **options: Any,
) -> tuple[ReacherLQR, oo.CalibrationResult]:
    """The LQR's cost diagonals estimated from logged windows, starting from ``initial``.

    Parameters
    ----------
    trajectories
        Logs of the controller: every step's observation and action.
    initial
        The starting costs (default the paper's LQR; the E2E-10C / E2E-10S rows' is
        ``experiment.controller_for_row(row)``). Blocks not in ``parameters`` stay at
        its values.
    parameters
        The blocks calibrated, of :data:`COST_BLOCKS`. Both (the default): their common
        scale is unidentified (reported in ``result.unidentified``) and held at
        ``initial``'s (see Returns).
    max_windows
        Calibrate on this many windows, evenly spaced (default all).
    max_factor
        Each weight stays within this factor of its starting value (bounds on the
        log-weights): a weight that falls toward 0 makes the gains flat in it, where an
        overshooting step would stall.
    options
        Go to ``oo.calibrate`` (``max_iterations=``, ``loss=``, ``prior=`` with one block,
        ...); ``options=`` to the inner Gauss-Newton inverse, over its defaults (the goal
        offsets boxed to :data:`GOAL_OFFSET_BOX`, :data:`RESTARTS` restarts, no CEM).

    Returns
    -------
    (ReacherLQR, CalibrationResult)
        The calibrated controller (horizon as ``initial``) and the calibration. The fit
        runs on the natural logarithms of the weights (``lqr_window_policy(...,
        log_costs=True)``): ``result.theta`` holds ``log_Q[0] … log_Q[3]`` then
        ``log_R[0]``, ``log_R[1]`` for the blocks calibrated (``result.names``), so
        ``result.theta_std`` is each weight's relative standard deviation. With both
        blocks the common scale is unidentified (``result.rank`` 5 of 6,
        ``result.unidentified`` names the direction of equal log-weights) and is held at
        the geometric mean of ``initial``'s weights by a penalty on the mean log-weight
        (``prior`` and ``prior_weight`` are taken; the gains do not depend on the
        scale), so ``theta_std`` is that of the weights normalised so.
        The windows are read relative to their first state: ``result.goals`` holds each
        window's ``z - x_0``, and ``result.inverse`` inverts the calibrated controller on
        :func:`lqr_windows`'s states less the first state's (tiled).
    """
    initial = initial or ReacherLQR()
    blocks = tuple(parameters)
    if not blocks or any(b not in COST_BLOCKS for b in blocks) or len(set(blocks)) < len(blocks):
        raise InputError(f"parameters must be distinct blocks of {COST_BLOCKS}, got "
                         f"{parameters!r}.")
    blocks = tuple(b for b in COST_BLOCKS if b in blocks)
    if not (isinstance(max_factor, int | float) and max_factor > 1 and np.isfinite(max_factor)):
        raise InputError(f"max_factor must be a finite number above 1, got {max_factor!r}.")
    weights = np.asarray(initial.Q + initial.R, dtype=float)
    if not np.all(np.isfinite(weights) & (weights > 0)):
        raise InputError(f"the initial costs must be positive and finite (the fit runs on "
                         f"their logarithms), got Q={initial.Q}, R={initial.R}.")
    states, actions, params, _ = lqr_windows(trajectories, initial, max_windows)
    # The law sees x_t - z only (A, B are read at the absolute x_0 above): relative to x_0
    # the goals lie in one box whatever the shoulder's winding, where restarts can draw.
    ns = len(initial.Q)
    states = states - np.tile(states[:, :ns], (1, initial.horizon))
    known = initial.cost_params(states.shape[0])
    for b in COST_BLOCKS:
        if b not in blocks:
            params[f"log_{b}"] = np.log(known[b])
    start = {"Q": np.log(np.asarray(initial.Q, dtype=float)),
             "R": np.log(np.asarray(initial.R, dtype=float))}
    policy = lqr_window_policy(initial.horizon, log_costs=True)
    inner = {"lower": -GOAL_OFFSET_BOX, "upper": GOAL_OFFSET_BOX, "restarts": RESTARTS,
             "fallback": None, **options.pop("options", {})}
    theta0 = np.concatenate([start[b] for b in blocks])
    if len(blocks) == len(COST_BLOCKS):
        if "prior" in options or "prior_weight" in options:
            raise InputError("calibrate_lqr fixes the common scale of Q and R with a prior on "
                             "their mean log-weight; calibrate one block (parameters=('Q',) "
                             "or ('R',)) to give a prior of your own.")
        # The scale the data leave free, held at the starting weights' geometric mean: a
        # penalty on the mean log-weight alone, which the fit does not otherwise see.
        n = theta0.size
        options["prior"] = theta0
        options["prior_weight"] = np.sqrt(actions.size) * np.full((n, n), 1.0 / n)
    result = oo.calibrate(
        policy, None, {"states": states, "actions": actions, "params": params},
        parameters=[f"log_{b}" for b in blocks],
        initial={f"log_{b}": start[b] for b in blocks},
        lower={f"log_{b}": start[b] - np.log(max_factor) for b in blocks},
        upper={f"log_{b}": start[b] + np.log(max_factor) for b in blocks},
        method="gauss_newton", options=inner, **options)
    values = dict(start)
    offset = 0
    for b in blocks:
        values[b] = result.theta[offset:offset + start[b].size]
        offset += start[b].size
    lqr = ReacherLQR(Q=tuple(float(v) for v in np.exp(values["Q"])),
                     R=tuple(float(v) for v in np.exp(values["R"])), horizon=initial.horizon)
    return lqr, result
