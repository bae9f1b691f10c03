"""How well a learner's action head explains given actions (training diagnostics).

:func:`head_statistics` evaluates the actor on observations and actions encoded in the
learner's ``action_support`` (as it is trained on them) and returns the mean
log-probability of the actions, the head's deterministic actions and a summary of the
head's parameters: Dirichlet concentrations, Beta concentrations, Gaussian scales.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from ohio_opt.errors import InputError
from ohio_opt.rl.policies import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    MIN_CONCENTRATION,
    BetaHead,
    DirichletHead,
    GaussianHead,
    SoftplusGaussianHead,
    TanhGaussianHead,
)

__all__ = ["head_statistics", "FLOOR_MARGIN"]

FLOOR_MARGIN = 1e-2
"""A concentration within this of the numerical floor counts as ``at_floor``."""


def _concentrations(prefix: str, conc: np.ndarray, floor: float) -> dict[str, float]:
    return {f"{prefix}_min": float(conc.min()), f"{prefix}_median": float(np.median(conc)),
            f"{prefix}_max": float(conc.max()), "below_one": float(np.mean(conc < 1.0)),
            "at_floor": float(np.mean(conc < floor + FLOOR_MARGIN))}


def head_statistics(learner: Any, observations: Any, actions: Any
                    ) -> tuple[dict[str, float], np.ndarray]:
    """Diagnostics of ``learner``'s action head on ``(observations, actions)``.

    Parameters
    ----------
    learner
        An ``ohio_opt.rl`` algorithm (its ``actor``, ``normalizer`` and ``device``).
    observations : (B, *observation_shape)
        Raw observations (the learner's normaliser is applied).
    actions : (B, *action_shape)
        Actions as the learner is trained on them (in its ``action_support``).

    Returns
    -------
    stats : dict
        ``log_prob`` (mean over the batch) and ``log_prob_per_entry`` (divided by the
        action's entries) for a stochastic head; Dirichlet: ``concentration_sum`` (mean
        over states of ``sum_i alpha_i``), ``concentration_min`` / ``_median`` / ``_max``
        over all entries, ``below_one`` (share of ``alpha_i < 1``, mass on the faces of
        the simplex), ``at_floor`` (share within ``FLOOR_MARGIN`` of the numerical
        floor); Beta: the same of ``alpha`` and ``beta`` pooled; Gaussian:
        ``std_mean`` / ``std_min`` of the state-independent scale; tanh-Gaussian and
        softplus-Gaussian: the same of the state-dependent scale over the states.
    mode : ndarray (B, *action_shape)
        The head's deterministic actions (in the action support).
    """
    obs = torch.as_tensor(np.asarray(observations), dtype=torch.float32, device=learner.device)
    act = torch.as_tensor(np.asarray(actions), dtype=torch.float32, device=learner.device)
    if obs.shape[0] != act.shape[0] or obs.shape[0] == 0:
        raise InputError(f"head_statistics needs as many observations as actions (at least "
                         f"one); got {obs.shape[0]} and {act.shape[0]}")
    actor = learner.actor
    head = actor.head
    out: dict[str, float] = {}
    with torch.no_grad():
        raw = actor.raw(learner.normalizer(obs))
        if head.stochastic:
            lp = head.log_prob(raw, act)
            out["log_prob"] = float(lp.mean())
            out["log_prob_per_entry"] = out["log_prob"] / float(np.prod(act.shape[1:]))
        mode = head.mode(raw).float().cpu().numpy().astype(np.float64)
        if isinstance(head, DirichletHead):
            conc = (F.softplus(raw[..., 0]) + MIN_CONCENTRATION).float().cpu().numpy()
            out["concentration_sum"] = float(conc.sum(-1).mean())
            out.update(_concentrations("concentration", conc, MIN_CONCENTRATION))
        elif isinstance(head, BetaHead):
            conc = (F.softplus(raw) + head.floor).float().cpu().numpy()
            out.update(_concentrations("concentration", conc, head.floor))
        elif isinstance(head, GaussianHead):
            std = head.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp().float().cpu().numpy()
            out.update(std_mean=float(std.mean()), std_min=float(std.min()))
        elif isinstance(head, TanhGaussianHead):
            std = raw[..., 1].clamp(LOG_STD_MIN, LOG_STD_MAX).exp().float().cpu().numpy()
            out.update(std_mean=float(std.mean()), std_min=float(std.min()))
        elif isinstance(head, SoftplusGaussianHead):
            std = raw[..., 1].clamp(*head.log_std_bounds).exp().float().cpu().numpy()
            out.update(std_mean=float(std.mean()), std_min=float(std.min()))
    return out, mode
