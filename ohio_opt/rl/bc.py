"""Behaviour cloning: regress the dataset's actions (high-level goals) from observations.

``loss="mse"`` fits the deterministic action (the head's mode) by mean squared error;
``loss="nll"`` maximises the log-likelihood of a stochastic head. The research code's
"IQL" on Reacher is this algorithm (only its BC update is called).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import torch

from ohio_opt.errors import InputError
from ohio_opt.rl.base import CommonConfig, OfflineAlgorithm
from ohio_opt.rl.policies import Actor

__all__ = ["BCConfig", "BC", "mse_loss", "nll_loss"]


@dataclasses.dataclass(frozen=True)
class BCConfig(CommonConfig):
    """Behaviour cloning settings (CORL's BC defaults)."""

    # Adam learning rate.
    learning_rate: float = 3e-4
    # "mse" on the head's mode, or "nll" (negative log-likelihood of a stochastic head).
    loss: Literal["mse", "nll"] = "mse"
    # Action head: "deterministic", "gaussian", "tanh_gaussian", "dirichlet" or "beta".
    head: str = "deterministic"
    # L2 weight decay of Adam.
    weight_decay: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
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

    def _losses(
        self, batch: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        raw = self.actor.raw(batch["observations"])
        if self.config.loss == "mse":
            loss = mse_loss(self.actor.head.mode(raw), batch["actions"])
        else:
            loss = nll_loss(self.actor.head.log_prob(raw, batch["actions"]))
        return loss, {"actor/bc_loss": loss.detach()}
