"""Batched Adam with per-row early stopping, and the settings its two users share.

``regularised_analytic`` (Adam on the analytic least-squares objective, the paper's
research code) and ``adam`` (Adam on a nonlinear forward map) run ``batched_adam`` with
the fields of ``AdamFields``: every row (transition) stops on its own once its loss has
changed by less than ``loss_change_tol`` at ``patience`` consecutive checks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validation import positive_int, real
from ..errors import InputError
from .contract import MethodSettings

__all__ = ["AdamFields", "batched_adam", "ADAM_BETA1", "ADAM_BETA2", "ADAM_EPS"]

# Adam's moment decay rates and denominator guard (Kingma and Ba's defaults, as in torch).
ADAM_BETA1 = 0.9
ADAM_BETA2 = 0.999
ADAM_EPS = 1e-8


@dataclass(frozen=True)
class AdamFields(MethodSettings):
    """The settings every Adam-based inverse has (the research code's recipe)."""

    learning_rate: float = 0.01
    """Adam step size (the research code's 0.01)."""
    max_iterations: int = 1000
    """Adam steps at most."""
    check_every: int = 10
    """Steps between two checks of the loss for early stopping."""
    loss_change_tol: float = 1e-6
    """Stop when the loss changed by less than this at ``patience`` consecutive checks."""
    patience: int = 2
    """Consecutive stalled checks that stop a transition."""
    init: Any = "auto"
    """'auto' (the observed target where it has the goal's width, else zeros), 'zeros',
    'target', or an ``(N, nu)`` array passed to ``solve(init=...)``."""
    covariance: Any = None
    """Noise covariance of the target, ``(ny, ny)`` or its diagonal; weights the fit."""
    tolerance: float = 1e-6
    """Residual tolerance for ``converged``, relative to ``1 + |y|``."""

    def validate(self) -> None:
        real(self.learning_rate, "learning_rate", minimum=0.0)
        for name in ("max_iterations", "check_every", "patience"):
            positive_int(getattr(self, name), name)
        real(self.loss_change_tol, "loss_change_tol", minimum=0.0, strict=False)
        real(self.tolerance, "tolerance", minimum=0.0)
        if not isinstance(self.init, str) or self.init not in ("auto", "zeros", "target"):
            raise InputError(
                f"init must be 'auto', 'zeros' or 'target' (pass arrays to solve(init=...)), "
                f"got {self.init!r}."
            )


def batched_adam(
    grad_and_loss: Any,
    u0: np.ndarray,
    settings: AdamFields,
    lo: np.ndarray | None = None,
    hi: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Adam on every row of ``u0`` at once, each row stopping early on its own.

    ``grad_and_loss(u, active)`` returns the gradient ``(k, nu)`` and the loss ``(k,)`` of
    the rows ``active``; iterates are clipped to ``[lo, hi]`` when both are given.
    Returns the final goals and the iterations each row ran.
    """
    u = u0.copy()
    n = u.shape[0]
    m = np.zeros_like(u)
    v = np.zeros_like(u)
    iters = np.zeros(n, dtype=int)
    active = np.arange(n)
    last_loss = np.full(n, np.inf)
    stalled = np.zeros(n, dtype=int)
    for step in range(1, settings.max_iterations + 1):
        if active.size == 0:
            break
        g, loss = grad_and_loss(u[active], active)
        m[active] = ADAM_BETA1 * m[active] + (1 - ADAM_BETA1) * g
        v[active] = ADAM_BETA2 * v[active] + (1 - ADAM_BETA2) * g * g
        mhat = m[active] / (1 - ADAM_BETA1**step)
        vhat = v[active] / (1 - ADAM_BETA2**step)
        u[active] -= settings.learning_rate * mhat / (np.sqrt(vhat) + ADAM_EPS)
        if lo is not None and hi is not None:
            u[active] = np.clip(u[active], lo, hi)
        iters[active] = step
        if step % settings.check_every == 0:
            change = np.abs(last_loss[active] - loss)
            stalled[active] = np.where(change < settings.loss_change_tol, stalled[active] + 1, 0)
            last_loss[active] = loss
            active = active[stalled[active] < settings.patience]
    return u, iters
