"""Implicit Q-learning (Kostrikov, Nair and Levine, ICLR 2022).

``V`` is fitted by expectile regression to the (target) twin-critic minimum, ``Q`` by TD to
``V(s')`` and the policy by advantage-weighted regression with weights
``exp(temperature · (Q - V))`` clipped at 100. Defaults follow the OHIO paper's network
problems (expectile 0.9, temperature 3, actor 1e-4, critics 3e-4; research code agrees);
its robotics settings are expectile 0.9 / temperature 0.1 (Door) and 0.7 / 3 (Lift), and
discount 0.97 on vehicle routing.

Speed: the three losses touch disjoint parameters through detached targets, so one
backward pass and one foreach Adam step (two parameter groups) replace three; the twin
critics are one batched ensemble; the polyak update is one ``_foreach_lerp_``. The values
entering the losses are those of the networks before this update, as in CORL.
"""

from __future__ import annotations

import dataclasses

import torch

from ohio_opt.errors import InputError
from ohio_opt.rl.base import OfflineAlgorithm, TDConfig
from ohio_opt.rl.networks import make_value_function

__all__ = [
    "IQLConfig",
    "IQL",
    "MAX_ADVANTAGE_WEIGHT",
    "VALUE_TARGETS",
    "expectile_loss",
    "advantage_weights",
    "awr_loss",
    "td_targets",
]

#: Advantage weights are clipped here (IQL paper, CORL, the OHIO research code).
MAX_ADVANTAGE_WEIGHT = 100.0


#: :attr:`IQLConfig.value_target` choices.
VALUE_TARGETS = ("state", "next_state")


@dataclasses.dataclass(frozen=True)
class IQLConfig(TDConfig):
    """IQL settings (OHIO paper defaults for network problems)."""

    # Expectile of the V regression; 0.5 is the mean, toward 1 the maximum of Q.
    expectile: float = 0.9
    # Inverse temperature multiplying the advantage in exp(temperature * A).
    temperature: float = 3.0
    # Upper clip of the advantage weights.
    max_weight: float = MAX_ADVANTAGE_WEIGHT
    # Learning rate of the policy.
    actor_learning_rate: float = 1e-4
    # Learning rate of Q and V.
    critic_learning_rate: float = 3e-4
    # Policy head ("gaussian" as in IQL; "tanh_gaussian", "softplus_gaussian", "dirichlet",
    # "beta" also work).
    head: str = "gaussian"
    # Where the target critics are read for V's expectile regression and the advantages:
    # "state", min Q̄(s, a) as IQL; "next_state", min Q̄(s', a) with the logged action, as
    # the OHIO research code's robosuite IQL does (robotic_manipulation/IQL.py).
    value_target: str = "state"

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 < self.expectile < 1.0:
            raise InputError(f"expectile must lie in (0, 1); got {self.expectile}")
        if self.value_target not in VALUE_TARGETS:
            raise InputError(f"value_target must be one of {VALUE_TARGETS}; got "
                             f"{self.value_target!r}")
        if self.head == "deterministic":
            raise InputError("IQL's policy extraction needs a stochastic head, e.g. 'gaussian'")


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """Asymmetric squared loss ``|τ - 1(diff < 0)| · diff²`` averaged; ``diff = Q - V``."""
    weight = torch.where(diff < 0, 1.0 - expectile, expectile)
    return (weight * diff.pow(2)).mean()


def advantage_weights(
    advantages: torch.Tensor, temperature: float, max_weight: float = MAX_ADVANTAGE_WEIGHT
) -> torch.Tensor:
    """``min(exp(temperature · A), max_weight)``."""
    return torch.exp(temperature * advantages).clamp(max=max_weight)


def awr_loss(log_prob: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Advantage-weighted regression: ``-mean(w · log π(a|s))`` with ``w`` held fixed."""
    return -(weights.detach() * log_prob).mean()


def td_targets(
    rewards: torch.Tensor, terminals: torch.Tensor, next_values: torch.Tensor, discount: float
) -> torch.Tensor:
    """``r + γ (1 - terminal) V(s')``; time-outs are not terminal and still bootstrap."""
    return rewards + discount * (1.0 - terminals) * next_values


class IQL(OfflineAlgorithm):
    """Implicit Q-learning; see :class:`IQLConfig`."""

    config_class = IQLConfig
    config: IQLConfig
    module_names = ("actor", "critic", "critic_target", "value")

    def _build(self) -> None:
        cfg = self.config
        obs, net = self.observation_shape, cfg.network
        self.build_actor_critic(cfg.head)
        self.value = make_value_function(obs, net, 1, self.graph)
        critic_params = [*self.critic.parameters(), *self.value.parameters()]
        actor_params = list(self.actor.parameters())
        optimizer = torch.optim.Adam(
            [
                {"params": critic_params, "lr": cfg.critic_learning_rate},
                {"params": actor_params, "lr": cfg.actor_learning_rate},
            ],
            fused=True,
        )
        self.configure_optimizer(
            optimizer, [critic_params, actor_params],
            (list(self.critic_target.parameters()), list(self.critic.parameters())),
            clip_norms=self.critic_actor_clip_norms(),
        )

    def _losses(
        self, batch: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        cfg = self.config
        obs, actions = batch["observations"], batch["actions"]
        with torch.no_grad():
            at = obs if cfg.value_target == "state" else batch["next_observations"]
            target_q = self.critic_target(at, actions).min(0).values
            next_v = self.value(batch["next_observations"])[0]
        v = self.value(obs)[0]

        advantage = target_q - v
        value_loss = expectile_loss(advantage, cfg.expectile)

        targets = td_targets(batch["rewards"], batch["terminals"], next_v, cfg.discount)
        q = self.critic(obs, actions)  # (E, B)
        q_loss = (q - targets).pow(2).mean(1).sum()

        weights = advantage_weights(advantage.detach(), cfg.temperature, cfg.max_weight)
        log_prob = self.actor.log_prob(obs, actions)
        actor_loss = awr_loss(log_prob, weights)

        return value_loss + q_loss + actor_loss, {
            "critic/q_loss": q_loss.detach(),
            "critic/value_loss": value_loss.detach(),
            "critic/q_mean": q.detach().mean(),
            "critic/value_mean": v.detach().mean(),
            "actor/loss": actor_loss.detach(),
            "actor/adv_weight_mean": weights.mean(),
            "actor/log_prob_mean": log_prob.detach().mean(),
        }
