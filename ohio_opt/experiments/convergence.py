"""Whether a learner cell had converged, read off its validation curve.

A learner cell records its validation curve (:attr:`CellOutcome.validation_curve
<ohio_opt.experiments.CellOutcome.validation_curve>`): ``[step, score]`` pairs, the
learner's mean score on a few held-out validation episodes (never the evaluation ones)
before training and at fixed intervals of it, in the domain's raw score units (the units
of ``CellOutcome.scores``, not normalised); steps are gradient updates for offline
learners and episodes for online SAC. :func:`assess` reads it:

- fewer than :data:`MIN_POINTS` points: unknown (``None``);
- the **tail** is the last third of the points (at least two); the **margin** is the
  larger of :data:`MARGIN_FRACTION` of the curve's range (best − worst score, the worst
  usually the untrained policy's) and :data:`NOISE_MULTIPLE` times the curve's own
  point-to-point noise (estimated from its second differences, which a steady trend does
  not enter, leaving out the largest, at the curve's knee);
- converged when the tail's mean lies within the margin of the best score, does not
  exceed the best score before the tail by more than the margin (still rising), and the
  tail has no significant upward trend (least-squares slope, one-sided p below
  :data:`TREND_P`, rising by more than half the margin over the tail);
- a curve **flat** on the score's scale (``scale``, the normaliser's reference minus its
  random score) is converged whatever the tests above say: its whole range is at most
  :data:`FLAT_FRACTION` of the scale, so training moved it by no more than that (a policy
  that stays at zero, or one level from its first point); without a scale only a
  constant curve is flat;
- where the margin reaches the curve's whole range of a curve that is not flat, the tail
  could never lie outside it, so the level test cannot fail: such a curve is unknown
  (``None``, too noisy to judge: a collapse or a climb would hide in the noise) unless
  the trend test found it rising.

The validation episodes of one curve are the same at every point (fixed seeds), so the
point-to-point noise is the policy's own fluctuation during training, not episode
sampling: that is what the margin's noise term measures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ohio_opt._validation import positive_int
from ohio_opt.errors import InputError

__all__ = [
    "Convergence",
    "FLAT_FRACTION",
    "MARGIN_FRACTION",
    "MIN_POINTS",
    "NOISE_MULTIPLE",
    "TREND_P",
    "VALIDATION_POINTS",
    "assess",
    "validation_interval",
]

#: Fewest curve points that can be judged: with six the tail has two points and the
#: part before it four.
MIN_POINTS = 6
#: The tail may sit this fraction of the curve's range (best − worst) below its best: a
#: learner that recovered 90 % of what it gained over training has levelled off.
MARGIN_FRACTION = 0.10
#: ... or this many times the point-to-point noise of the curve, whichever is larger, so
#: that a curve already flat at its first point (range ~ its noise) is not called
#: unconverged for its noise: the tail's mean of a noise-only curve of 9 points lies ~1.5
#: noise standard deviations below its maximum, and the estimate of the noise from so few
#: points is itself uncertain (simulated, 4 calls about 9 in 10 noise-only curves
#: converged and still flags a curve rising at its end by several noise levels).
NOISE_MULTIPLE = 4.0
#: One-sided significance of an upward least-squares slope over the tail.
TREND_P = 0.05
#: A curve whose range is at most this fraction of the score's scale (5 points of a
#: normalised score) is flat, hence converged, however noisy.
FLAT_FRACTION = 0.05
#: Validation points per curve the domains aim for (plus the untrained point):
#: :func:`validation_interval` turns a budget into the interval between two.
VALIDATION_POINTS = 8


@dataclass(frozen=True)
class Convergence:
    """The verdict of :func:`assess`: ``converged`` (None: too few points to tell), why,
    and the margin it used (raw score units; None when not judged)."""

    converged: bool | None
    reason: str
    margin: float | None = None


def validation_interval(total: int, points: int = VALIDATION_POINTS) -> int:
    """Updates (or episodes) between two validations so that ``total`` gives ``points``
    of them (the last one at ``total``): ``ceil(total / points)``, at least 1."""
    positive_int(total, "total", hint=" (a number of updates or episodes)")
    positive_int(points, "points")
    return max(1, math.ceil(total / points))


def _as_curve(curve: Any) -> np.ndarray:
    arr = np.asarray(curve, dtype=float)
    if arr.size == 0:
        return arr.reshape(0, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InputError(f"a validation curve is a list of [step, score] pairs; got an array "
                         f"of shape {arr.shape}.")
    if not np.all(np.isfinite(arr)):
        raise InputError("a validation curve must hold finite steps and scores; it has "
                         "nan or inf.")
    if np.any(np.diff(arr[:, 0]) <= 0):
        raise InputError("a validation curve's steps must be strictly increasing; got "
                         f"{arr[:, 0].tolist()}.")
    return arr


def _noise(scores: np.ndarray) -> float:
    """Standard deviation of the point-to-point noise from the second differences (a
    linear trend cancels in them; a second difference of white noise has variance 6 σ²):
    their root mean square without the largest one (where the curve's knee sits)."""
    d2 = np.sort(np.abs(np.diff(scores, 2)))[:-1]
    if d2.size == 0:
        return 0.0
    return math.sqrt(float(np.mean(d2**2)) / 6.0)


def _slope_p(steps: np.ndarray, scores: np.ndarray) -> tuple[float, float]:
    """Least-squares slope of ``scores`` on ``steps`` and its one-sided p-value (slope > 0)."""
    from scipy import stats

    x = steps - steps.mean()
    sxx = float(np.sum(x**2))
    slope = float(np.sum(x * (scores - scores.mean())) / sxx)
    dof = len(scores) - 2
    resid = scores - scores.mean() - slope * x
    s2 = float(np.sum(resid**2)) / dof
    if s2 == 0.0:
        return slope, (0.0 if slope > 0 else 1.0)
    t = slope / math.sqrt(s2 / sxx)
    return slope, float(stats.t.sf(t, dof))


def assess(curve: Any, scale: float | None = None) -> Convergence:
    """Whether the learner behind ``curve`` (``[step, score]`` pairs) had converged.

    See the module docstring for the rule; ``scale`` is what 100 normalised points are in
    the curve's raw units (the normaliser's reference minus its random score; None when the
    scores are not normalised). ``None`` or an empty curve gives ``converged=None``
    (unknown), as does one of fewer than :data:`MIN_POINTS` points.
    """
    if scale is not None and not (math.isfinite(scale) and scale != 0):
        raise InputError(f"scale must be a finite non-zero number (reference minus random); "
                         f"got {scale!r}.")
    if curve is None:
        return Convergence(None, "no validation curve")
    arr = _as_curve(curve)
    n = len(arr)
    if n < MIN_POINTS:
        return Convergence(None, f"{n} validation points; at least {MIN_POINTS} are needed "
                                 "to judge convergence")
    steps, scores = arr[:, 0], arr[:, 1]
    k = max(2, math.ceil(n / 3))
    head, tail = scores[:-k], scores[-k:]
    best_i = int(np.argmax(scores))
    best = float(scores[best_i])
    spread = best - float(scores.min())
    noise = _noise(scores)
    margin = max(MARGIN_FRACTION * spread, NOISE_MULTIPLE * noise)
    tail_mean = float(tail.mean())
    span = f"the last {k} points (steps {steps[-k]:g}-{steps[-1]:g})"
    if spread == 0.0 or (scale is not None and spread <= FLAT_FRACTION * abs(scale)):
        return Convergence(True, f"flat: the whole curve spans {spread:.4g}, at most "
                                 f"{FLAT_FRACTION:.0%} of the score's scale", margin)
    head_best = float(head.max())
    if tail_mean > head_best + margin:
        return Convergence(False, f"still rising: {span} average {tail_mean:.4g}, "
                                  f"{tail_mean - head_best:.4g} above the best before them "
                                  f"({head_best:.4g}); margin {margin:.4g}", margin)
    if k >= 3:
        slope, p = _slope_p(steps[-k:], tail)
        rise = slope * float(steps[-1] - steps[-k])
        if slope > 0 and p < TREND_P and rise > margin / 2:
            return Convergence(False, f"still rising: {span} trend up by {rise:.4g} "
                                      f"(one-sided p = {p:.3g}); margin {margin:.4g}", margin)
    if margin >= spread:  # the level tests below cannot fail on this curve
        return Convergence(None, f"too noisy to judge: {NOISE_MULTIPLE:g} times the "
                                 f"point-to-point noise ({noise:.4g}) spans the curve's "
                                 f"whole range ({spread:.4g}), so no fall or plateau could "
                                 "show; more validation episodes would tell", margin)
    if tail_mean < best - margin:
        if best_i >= n - k:  # the best is in the tail itself: it has not settled
            return Convergence(False, f"unsettled: {span} average {tail_mean:.4g}, "
                                      f"{best - tail_mean:.4g} below their best {best:.4g} "
                                      f"(step {steps[best_i]:g}); margin {margin:.4g}", margin)
        return Convergence(False, f"{span} average {tail_mean:.4g}, {best - tail_mean:.4g} "
                                  f"below the best {best:.4g} (step {steps[best_i]:g}); "
                                  f"margin {margin:.4g}", margin)
    return Convergence(True, f"{span} average {tail_mean:.4g}, within {margin:.4g} of the "
                             f"best {best:.4g} (step {steps[best_i]:g}), with no upward "
                             "trend", margin)
