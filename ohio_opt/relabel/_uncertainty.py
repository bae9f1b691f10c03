"""The goals' uncertainty in a relabelling: one noise variance pooled over the dataset.

Without a known noise variance every chunk reports unit-variance spreads (Laplace standard
deviations and covariances of the goals); they are scaled here by the variance pooled over
the whole dataset, ``sum residual^2 / sum residual_dof`` over the converged windows (over
every finite one where none converged), as the inverse pools it within one call. Where
the inverse whitens the targets by their covariance the spreads are already in units of
the noise.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ..inverse import Inverse, InverseResult

__all__ = ["Uncertainty", "fields"]


@dataclasses.dataclass(frozen=True)
class Uncertainty:
    """How the goals' spreads are computed: given, pooled, or in the whitened units."""

    noise_variance: float | None
    whitened: bool
    covariance: bool

    @classmethod
    def of(cls, inverse: Inverse, noise_variance: float | None, covariance: bool
           ) -> Uncertainty:
        whitened = getattr(inverse.settings, "covariance", None) is not None
        return cls(noise_variance, whitened, bool(covariance))

    @property
    def pool(self) -> bool:
        """Whether the variance is pooled over the dataset (neither given nor whitened)."""
        return self.noise_variance is None and not self.whitened

    def solve_arguments(self, prior_weight: Any, with_prior: bool) -> dict[str, Any]:
        """The arguments of ``inverse.solve`` every chunk shares."""
        fixed: dict[str, Any] = {
            "prior_weight": prior_weight,
            "noise_variance": 1.0 if self.pool else self.noise_variance,
            "return_covariance": self.covariance,
        }
        if not with_prior:
            del fixed["prior_weight"]
        return fixed

    def pooled(self, result: InverseResult) -> tuple[InverseResult, dict[str, Any] | None]:
        """Scale unit-variance goal spreads by the noise variance pooled over the dataset;
        returns the result and the metadata record (None where no spread was reported)."""
        if result.goal_std is None:
            return result, None
        given = self.noise_variance
        sigma2 = 1.0 if self.whitened else (given if given is not None else float("nan"))
        source = "target covariance" if self.whitened else "given"
        if self.pool:
            res, dof = np.asarray(result.residual), np.asarray(result.residual_dof)
            fin = np.isfinite(res)
            # As the inverse pools it: over the converged windows (a goal that did not
            # converge leaves a residual that is not noise), over every finite one where
            # none converged.
            conv = fin & np.asarray(result.converged, dtype=bool)
            rows = conv if conv.any() else fin
            denom = float(np.sum(dof[rows]))
            sigma2 = (float(np.sum(res[rows] ** 2)) / denom if denom > 1e-9 * max(1, res.size)
                      else float("nan"))
            source = "estimated"
            std = result.goal_std * np.sqrt(sigma2)
            cov = None if result.goal_covariance is None else result.goal_covariance * sigma2
            # inf stays inf (undetermined); NaN where nothing can be estimated.
            std = np.where(np.isinf(result.goal_std), np.inf, std)
            result = dataclasses.replace(result, goal_std=std, goal_covariance=cov,
                                         noise_variance=np.full(len(result), sigma2))
        meta = {
            "method": "laplace",
            "noise_variance": None if not np.isfinite(sigma2) else float(sigma2),
            "noise_variance_source": source,
            "covariance": self.covariance,
        }
        return result, meta


def fields(result: InverseResult, keep: np.ndarray) -> dict[str, np.ndarray]:
    """The high-level dataset's ``goal_std`` / ``goal_covariance`` of the kept windows."""
    out: dict[str, np.ndarray] = {}
    if result.goal_std is not None:
        out["goal_std"] = result.goal_std[keep]
    if result.goal_covariance is not None:
        out["goal_covariance"] = result.goal_covariance[keep]
    return out
