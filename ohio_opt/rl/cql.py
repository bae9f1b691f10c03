"""Conservative Q-learning, CQL(H) (Kumar et al. 2020), with Cal-QL as an option.

SAC's critic loss plus ``α · (log ∫ exp Q(s, a) da - Q(s, a_data))``. The integral is
estimated by importance sampling from three proposals, ``num_sampled_actions`` actions
each: uniform on [-1, 1]^d (the tanh-Gaussian policy's support; ``random_action_low`` /
``random_action_high`` set another box, which a policy on an unbounded support, such as
the ``"softplus_gaussian"`` heads over counts, must give), the policy at ``s`` and the
policy at ``s'``. Each sample's
Q-value is divided by its proposal density, and the logsumexp is corrected by
``log(3 · num_sampled_actions)``, so the estimate is the log of an unbiased estimate of the
integral (CORL and d3rlpy omit the constant; it does not change gradients but matters for
the Lagrange threshold). With ``lagrange=True`` the weight is tuned so the penalty gap
stays near ``target_action_gap`` (CQL's α' dual variable).

``random_log_density`` replaces that density by a given constant (a setting of some
research code, whose uniform samples are not weighted by their box's density).

Cal-QL (Nakamoto et al. 2023): with ``cal_ql=True`` the Q-values of the policy's actions
inside the logsumexp are lower-bounded by the Monte-Carlo return of the dataset's
behaviour policy (computed from the dataset's episodes at ``fit``), so values are not
pushed below a reference and fine-tuning starts calibrated.

One batched critic pass evaluates the data action and all ``3 N`` sampled actions for
both critics; one actor pass samples the policy actions for ``s`` and ``s'`` together. Defaults:
α = 1, 10 samples, actor 1e-4 and critic 3e-4 (CQL paper); the OHIO paper
uses α = 0.3 without Lagrange on vehicle routing.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import torch

from ohio_opt.errors import InputError
from ohio_opt.rl.base import OfflineAlgorithm, TDConfig
from ohio_opt.rl.sac import Temperature, sac_actor_loss, soft_td_targets, temperature_loss
from ohio_opt.rl.utils import discounted_returns_to_go

__all__ = ["CQLConfig", "CQL", "cql_logsumexp", "uniform_log_density", "MAX_LAGRANGE"]

#: Upper clip of the Lagrange multiplier (CORL's value).
MAX_LAGRANGE = 1e6


@dataclasses.dataclass(frozen=True)
class CQLConfig(TDConfig):
    """CQL(H) settings."""

    # Learning rate of the policy.
    actor_learning_rate: float = 1e-4
    # Learning rate of the critics.
    critic_learning_rate: float = 3e-4
    # Learning rate of the entropy temperature.
    temperature_learning_rate: float = 1e-4
    # Learning rate of the Lagrange multiplier.
    lagrange_learning_rate: float = 3e-4
    # Trade-off α of the conservative penalty.
    conservative_weight: float = 1.0
    # Actions sampled per proposal (uniform, π(s), π(s')) for the logsumexp.
    num_sampled_actions: int = 10
    # Tune the penalty weight by dual ascent toward target_action_gap.
    lagrange: bool = False
    # Threshold τ of the Lagrange variant.
    target_action_gap: float = 10.0
    # Lower-bound policy-action Q-values by Monte-Carlo returns (Cal-QL).
    cal_ql: bool = False
    # Initial entropy temperature.
    initial_temperature: float = 1.0
    # Tune the temperature toward -prod(action_shape) (SAC's automatic tuning).
    autotune_temperature: bool = True
    # Subtract the entropy term in the TD target (CORL's backup_entropy; off by default).
    backup_entropy: bool = False
    # Policy head: "tanh_gaussian" (actions in [-1, 1], the uniform proposal's default
    # box) or another stochastic head of ohio_opt.rl.policies (e.g. "softplus_gaussian"
    # on unbounded counts, which needs random_action_low / _high).
    head: str = "tanh_gaussian"
    # Box [low, high]^d of the uniform proposal; None: [-1, 1] (a tanh head's support).
    random_action_low: float | None = None
    random_action_high: float | None = None
    # Log-density given to the uniform samples in the logsumexp; None: the box's own,
    # -d log(high - low).
    random_log_density: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.num_sampled_actions < 1:
            raise InputError(
                f"num_sampled_actions must be at least 1; got {self.num_sampled_actions}"
            )
        if self.conservative_weight < 0:
            raise InputError(
                f"conservative_weight must be >= 0; got {self.conservative_weight}"
            )
        if self.head == "deterministic":
            raise InputError("CQL needs a stochastic head; 'deterministic' has no "
                             "log-probabilities")
        low, high = self.random_action_low, self.random_action_high
        if (low is None) != (high is None):
            raise InputError("give both random_action_low and random_action_high, or "
                             "neither ([-1, 1])")
        if low is not None and high is not None and not (
                math.isfinite(low) and math.isfinite(high) and low < high):
            raise InputError("random_action_low and random_action_high must be finite "
                             f"with low < high; got {(low, high)}")
        if self.random_log_density is not None and not math.isfinite(
                self.random_log_density):
            raise InputError(f"random_log_density must be finite or None; got "
                             f"{self.random_log_density}")

    @property
    def random_action_box(self) -> tuple[float, float]:
        """``(low, high)`` of the uniform proposal."""
        if self.random_action_low is None or self.random_action_high is None:
            return -1.0, 1.0
        return float(self.random_action_low), float(self.random_action_high)


def uniform_log_density(action_dim: int, low: float = -1.0, high: float = 1.0) -> float:
    """Log-density of the uniform distribution on ``[low, high]^d``: ``-d log(high - low)``
    (``-d log 2`` on [-1, 1]^d)."""
    return -action_dim * math.log(high - low)


def cql_logsumexp(q_samples: torch.Tensor, log_densities: torch.Tensor) -> torch.Tensor:
    """Importance-sampled ``log ∫ exp Q(s, a) da`` over the last axis.

    Parameters
    ----------
    q_samples
        ``(..., S)`` Q-values of actions drawn from proposals.
    log_densities
        ``(..., S)`` (broadcastable) log-density of each action under its proposal.

    Returns
    -------
    Tensor
        ``log((1/S) Σ exp(Q_i - log p_i))``, shape ``(...)``.
    """
    return torch.logsumexp(q_samples - log_densities, dim=-1) - math.log(q_samples.shape[-1])


class CQL(OfflineAlgorithm):
    """Conservative Q-learning; see :class:`CQLConfig`."""

    config_class = CQLConfig
    config: CQLConfig
    module_names = ("actor", "critic", "critic_target", "temperature", "lagrange_multiplier")

    def _build(self) -> None:
        cfg = self.config
        self.build_actor_critic(cfg.head)
        if self.action_support.kind != "interval" and cfg.random_action_low is None:
            raise InputError(
                f"CQL's uniform proposal defaults to [-1, 1]^d, the tanh head's support; the "
                f"{cfg.head!r} head's support is {self.action_support.kind!r}: give "
                "random_action_low and random_action_high (the box the random actions are "
                "drawn from)")
        self.temperature = Temperature(cfg.initial_temperature)
        self.lagrange_multiplier = Temperature(1.0)
        self.action_dim = int(np.prod(self.action_shape))
        self.target_entropy = -float(self.action_dim)
        low, high = cfg.random_action_box
        self._random_low, self._random_width = low, high - low
        self._random_log_density = (uniform_log_density(self.action_dim, low, high)
                                    if cfg.random_log_density is None
                                    else float(cfg.random_log_density))
        self.actor_critic_optimizer(self.actor, self.critic, self.critic_target, [
            (self.temperature, cfg.autotune_temperature, cfg.temperature_learning_rate),
            (self.lagrange_multiplier, cfg.lagrange, cfg.lagrange_learning_rate),
        ])

    def _buffer_extras(self, dataset: Any, arrays: dict[str, np.ndarray]):
        if not self.config.cal_ql:
            return {}
        rewards = arrays["rewards"].astype(np.float64) * self.config.reward_scale
        mc = discounted_returns_to_go(
            rewards, arrays["terminals"], arrays["timeouts"], self.config.discount
        )
        return {"mc_returns": mc}

    def _losses(
        self, batch: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        cfg = self.config
        obs, actions = batch["observations"], batch["actions"]
        next_obs = batch["next_observations"]
        b, n = obs.shape[0], cfg.num_sampled_actions
        alpha = self.temperature().detach()
        if cfg.cal_ql and "mc_returns" not in batch:
            raise InputError(
                "cal_ql=True needs 'mc_returns' (Monte-Carlo returns) in the batch; fit() "
                "computes them from the dataset's episodes"
            )
        with torch.no_grad():
            # One actor pass over s and s' (each encoded once) draws N policy actions each.
            pi_a, pi_logp = self.actor.sample(torch.cat([obs, next_obs]), samples=n)
            pi_a = pi_a.reshape(2, b, n, *self.action_shape)
            pi_logp = pi_logp.reshape(2, b, n)
            next_q = self.critic_target(next_obs, pi_a[1, :, 0]).min(0).values
            targets = soft_td_targets(
                batch["rewards"], batch["terminals"], next_q,
                pi_logp[1, :, 0] if cfg.backup_entropy else None, alpha, cfg.discount,
            )
            uniform = (torch.rand(b, n, *self.action_shape, device=obs.device)
                       * self._random_width + self._random_low)
            log_unif = torch.full((b, n), self._random_log_density, device=obs.device)
            log_dens = torch.cat([log_unif, pi_logp[0], pi_logp[1]], dim=1)  # (B, 3N)

        # Data action and the 3N sampled actions for every critic in one pass.
        all_actions = torch.cat([actions.unsqueeze(1), uniform, pi_a[0], pi_a[1]], dim=1)
        q_all = self.critic(obs, all_actions)  # (E, B, 1 + 3N)
        q_data, q_samples = q_all[..., 0], q_all[..., 1:]
        if cfg.cal_ql:
            bound = batch["mc_returns"].reshape(1, b, 1)
            q_samples = torch.cat(
                [q_samples[..., :n], torch.maximum(q_samples[..., n:], bound)], dim=-1
            )
        td_loss = (q_data - targets).pow(2).mean(1).sum()
        gap = (cql_logsumexp(q_samples, log_dens) - q_data).mean(1)  # (E,)
        if cfg.lagrange:
            multiplier = self.lagrange_multiplier().clamp(0.0, MAX_LAGRANGE)
            weight = cfg.conservative_weight * multiplier.detach()
            penalty = (weight * (gap - cfg.target_action_gap)).sum()
            lagrange_loss = -(multiplier * (gap.detach() - cfg.target_action_gap)).sum()
        else:
            multiplier = torch.ones((), device=obs.device)
            penalty = cfg.conservative_weight * gap.sum()
            lagrange_loss = torch.zeros((), device=obs.device)

        new_a, logp = self.actor.sample(obs)
        q_new = self.critic(obs, new_a, detach_params=True).min(0).values
        actor_loss = sac_actor_loss(q_new, logp, alpha)
        loss = td_loss + penalty + actor_loss + lagrange_loss
        if cfg.autotune_temperature:
            loss = loss + temperature_loss(self.temperature.log_value, logp, self.target_entropy)

        return loss, {
            "critic/td_loss": td_loss.detach(),
            "critic/cql_gap": gap.detach().mean(),
            "critic/q_data_mean": q_data.detach().mean(),
            "critic/lagrange_multiplier": multiplier.detach(),
            "actor/loss": actor_loss.detach(),
            "actor/entropy": -logp.detach().mean(),
            "actor/temperature": alpha,
        }
