"""Behaviour cloning: regress the dataset's actions (high-level goals) from observations.

``loss="mse"`` fits the deterministic action (the head's mode) by mean squared error;
``loss="nll"`` maximises the log-likelihood of a stochastic head. ``cosine_period``
anneals the learning rate on a cosine (torch's ``CosineAnnealingLR`` without a floor).
The research code's "IQL" on Reacher is this algorithm (only its BC update is called).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import torch

from ohio_opt.errors import InputError
from ohio_opt.rl.base import CommonConfig, OfflineAlgorithm
from ohio_opt.rl.policies import Actor

__all__ = ["BCConfig", "BC", "mse_loss", "nll_loss", "cosine_rate"]


@dataclasses.dataclass(frozen=True)
class BCConfig(CommonConfig):
    """Behaviour cloning settings (CORL's BC defaults)."""

    # Adam learning rate.
    learning_rate: float = 3e-4
    # "mse" on the head's mode, or "nll" (negative log-likelihood of a stochastic head).
    loss: Literal["mse", "nll"] = "mse"
    # Action head: "deterministic", "gaussian", "tanh_gaussian", "softplus_gaussian",
    # "dirichlet" or "beta".
    head: str = "deterministic"
    # L2 weight decay of Adam.
    weight_decay: float = 0.0
    # Cosine learning-rate schedule: update u (counted from 0) runs at
    # learning_rate * (1 + cos(pi * u / cosine_period)) / 2, torch's CosineAnnealingLR with
    # T_max = cosine_period and no floor (the rate reaches 0 at cosine_period and climbs
    # back by 2 * cosine_period, as that scheduler does when stepped past T_max); None
    # keeps the rate constant.
    cosine_period: int | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.cosine_period is not None and not (
                isinstance(self.cosine_period, int) and self.cosine_period >= 1):
            raise InputError(f"cosine_period must be a positive int or None; got "
                             f"{self.cosine_period!r}")
        if self.loss not in ("mse", "nll"):
            raise InputError(f"BC loss must be 'mse' or 'nll'; got {self.loss!r}")
        if self.loss == "nll" and self.head == "deterministic":
            raise InputError(
                "BC with loss='nll' needs a stochastic head; set head='gaussian' "
                "(or 'tanh_gaussian', 'dirichlet', 'beta'), or use loss='mse'"
            )


def mse_loss(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of the squared error summed over action entries."""
    return (predicted - target).pow(2).flatten(1).sum(-1).mean()


def cosine_rate(base: float, update: int, period: int) -> float:
    """``base * (1 + cos(pi * update / period)) / 2``: the rate of update ``update``
    (from 0) under a cosine schedule of half-period ``period``."""
    return base * 0.5 * (1.0 + math.cos(math.pi * update / period))


def nll_loss(log_prob: torch.Tensor) -> torch.Tensor:
    """Negative mean log-likelihood."""
    return -log_prob.mean()


class BC(OfflineAlgorithm):
    """Behaviour cloning; see :class:`BCConfig`."""

    config_class = BCConfig
    config: BCConfig
    batch_fields = ("observations", "actions")

    def _build(self) -> None:
        cfg = self.config
        self.actor = Actor(
            self.observation_shape, self.action_shape, cfg.network, cfg.head,
            self.graph, self.capacity, self.action_edges,
        )
        self.configure_optimizer(
            torch.optim.Adam(self.actor.parameters(), lr=cfg.learning_rate,
                             weight_decay=cfg.weight_decay, fused=True),
            [list(self.actor.parameters())],
        )

    def _update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        period = self.config.cosine_period
        if period is not None:
            # From the update count, so that a resumed fit continues the schedule.
            lr = cosine_rate(self.config.learning_rate, self.total_updates, period)
            for group in self._optimizer.param_groups:
                group["lr"] = lr
        return super()._update(batch)

    def _losses(
        self, batch: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        raw = self.actor.raw(batch["observations"])
        if self.config.loss == "mse":
            loss = mse_loss(self.actor.head.mode(raw), batch["actions"])
        else:
            loss = nll_loss(self.actor.head.log_prob(raw, batch["actions"]))
        return loss, {"actor/bc_loss": loss.detach()}
