"""The goal scaling of a relabelling: the bounds that map goals to ``[-1, 1]``.

Given bounds are checked against the goal's width; by default the bounds are the range of
the converged goals, gross outliers left out (and counted).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from .._validation import bounds
from ..errors import InputError

__all__ = ["SCALE_FENCE_IQR", "check_goal_bounds", "goal_scaling", "scaling_bounds"]

# The logger of relabel, whose messages these are.
log = logging.getLogger("ohio_opt.relabel")

# Goals beyond this many interquartile ranges outside the quartiles set no scaling bound.
SCALE_FENCE_IQR = 10.0


def check_goal_bounds(goal_bounds: Any, n_goal: int) -> tuple[np.ndarray, np.ndarray]:
    """``goal_bounds`` as ``(low, high)`` arrays of length ``n_goal``, or an InputError."""
    if not (isinstance(goal_bounds, tuple | list) and len(goal_bounds) == 2):
        raise InputError(
            f"goal_bounds must be a pair (low, high) of scalars or arrays of length {n_goal}, "
            f"got {type(goal_bounds).__name__}"
            + (f" of length {len(goal_bounds)}." if isinstance(goal_bounds, tuple | list)
               else ".")
        )
    return bounds(goal_bounds[0], goal_bounds[1], n_goal, owner="goal_bounds",
                  label="goal_bounds")


def scaling_bounds(goals: np.ndarray, converged: np.ndarray, n_goal: int
                   ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """``relabel``'s default goal scaling: the range of the converged, non-outlying goals.

    Returns ``(low, high, record)``; the record (``metadata["goal_scaling"]``) says which
    goals set the range and how many kept windows were left out, and why.
    """
    n = goals.shape[0]
    use = np.asarray(converged, dtype=bool).copy()
    source = "converged"
    if not use.any():  # nothing converged (for instance noisy targets): all kept goals
        use = np.ones(n, dtype=bool)
        source = "kept (no kept window converged)"
    unconverged = int(n - use.sum())
    cand = goals[use]
    outliers = 0
    if cand.shape[0]:
        q1, q3 = np.quantile(cand, [0.25, 0.75], axis=0)
        iqr = q3 - q1
        fence_lo = np.where(iqr > 0, q1 - SCALE_FENCE_IQR * iqr, -np.inf)
        fence_hi = np.where(iqr > 0, q3 + SCALE_FENCE_IQR * iqr, np.inf)
        inside = np.all((cand >= fence_lo) & (cand <= fence_hi), axis=1)
        outliers = int((~inside).sum())
        cand = cand[inside]
    if cand.shape[0]:
        lo, hi = cand.min(axis=0), cand.max(axis=0)
    else:
        lo = hi = np.zeros(n_goal)
    record = {"source": source, "windows": int(cand.shape[0]),
              "left_out_unconverged": unconverged, "left_out_outliers": outliers,
              "outlier_fence_iqr": SCALE_FENCE_IQR}
    return lo, hi, record


def goal_scaling(goals: np.ndarray, converged: np.ndarray, n_goal: int,
                 bounds: tuple[np.ndarray, np.ndarray] | None
                 ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """The kept goals' scaling bounds (the given ``bounds``, else :func:`scaling_bounds`)
    and its record; the windows left out of the default scaling are logged at INFO."""
    if bounds is not None:
        lo, hi = bounds
        return lo, hi, {"source": "goal_bounds", "windows": int(goals.shape[0]),
                        "left_out_unconverged": 0, "left_out_outliers": 0}
    lo, hi, scaling = scaling_bounds(goals, converged, n_goal)
    if scaling["left_out_unconverged"] + scaling["left_out_outliers"]:
        log.info(
            "relabel: goal scaling (goal_low/goal_high) from %d of %d kept windows; left "
            "out: %d unconverged, %d outlying (beyond %g interquartile ranges); their "
            "scaled goals may fall outside [-1, 1]",
            scaling["windows"], goals.shape[0], scaling["left_out_unconverged"],
            scaling["left_out_outliers"], SCALE_FENCE_IQR,
        )
    return lo, hi, scaling
