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

On a head whose support is the simplex (``"dirichlet"``) the uniform proposal is the
uniform distribution on the simplex, a Dirichlet with all concentrations one, drawn as
normalised standard exponentials; its log-density is ``log Γ(k)`` per simplex of ``k``
entries (:func:`uniform_simplex_log_density`). The box settings do not apply there.

``sample_layout="tiled"`` reads the samples as some research code's batching does (the
OHIO vehicle-routing CQL): the batch repeated ``N`` times, each proposal's ``B N`` values
in that tiled order viewed as ``B`` rows of ``N``, so that one logsumexp pools (``N``
dividing ``B``) the ``j``-th sample of the three proposals at ``N`` different states of
the batch (:func:`tiled_rows`) rather than the ``3 N`` samples of one state (``"per_state"``, the
default and CQL's own).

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

__all__ = [
    "CQLConfig",
    "CQL",
    "cql_logsumexp",
    "uniform_log_density",
    "uniform_simplex_log_density",
    "tiled_rows",
    "SAMPLE_LAYOUTS",
    "MAX_LAGRANGE",
]

#: Upper clip of the Lagrange multiplier (CORL's value).
MAX_LAGRANGE = 1e6
#: How the sampled actions are grouped into logsumexp rows (see the module docstring).
SAMPLE_LAYOUTS = ("per_state", "tiled")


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
    # A simplex head ("dirichlet") draws its uniform proposal on the simplex instead.
    random_action_low: float | None = None
    random_action_high: float | None = None
    # Log-density given to the uniform samples in the logsumexp; None: the proposal's own
    # (-d log(high - low) on a box, log Γ(k) per k-entry simplex).
    random_log_density: float | None = None
    # Logsumexp rows: "per_state" (the 3 N samples of one state) or "tiled" (the
    # research vehicle-routing code's: sample j of each proposal at N states; tiled_rows).
    sample_layout: str = "per_state"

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
        if self.sample_layout not in SAMPLE_LAYOUTS:
            raise InputError(f"sample_layout must be one of {', '.join(SAMPLE_LAYOUTS)}; "
                             f"got {self.sample_layout!r}")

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


def uniform_simplex_log_density(action_shape: tuple[int, ...]) -> float:
    """Log-density of the uniform distribution on the simplex over the last axis of
    ``action_shape`` (a Dirichlet with all concentrations one, one per leading entry):
    ``log Γ(k)`` per simplex of ``k`` entries."""
    k = int(action_shape[-1])
    simplices = int(np.prod(action_shape[:-1], dtype=np.int64))
    return simplices * math.lgamma(k)


def tiled_rows(values: torch.Tensor) -> torch.Tensor:
    """``(..., B, N)`` per-state samples re-read as a tiled batch's ``B`` rows of ``N``.

    Some research code evaluates its ``N`` samples per state on the batch repeated ``N``
    times (``[s_0 .. s_{B-1}, s_0 .. s_{B-1}, ...]``) and views the ``B N`` results as
    ``(B, N)``: flat index ``f = r N + c`` of row ``r``, column ``c`` is sample
    ``f // B`` of state ``f % B``. Returns those rows, ``out[..., r, c] =
    values[..., f % B, f // B]``; applied alike to each proposal's Q-values and
    log-densities, it keeps every value beside its own density.
    """
    b, n = values.shape[-2], values.shape[-1]
    flat = torch.arange(b * n, device=values.device)
    return values[..., flat % b, flat // b].reshape(*values.shape[:-2], b, n)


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
        self._simplex = self.action_support.kind == "simplex"
        if self._simplex and cfg.random_action_low is not None:
            raise InputError(
                f"the {cfg.head!r} head's actions lie on the simplex, where CQL's uniform "
                "proposal is the uniform Dirichlet: leave random_action_low and "
                "random_action_high unset")
        if (not self._simplex and self.action_support.kind != "interval"
                and cfg.random_action_low is None):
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
        own = (uniform_simplex_log_density(self.action_shape) if self._simplex
               else uniform_log_density(self.action_dim, low, high))
        self._random_log_density = (own if cfg.random_log_density is None
                                    else float(cfg.random_log_density))
        self.actor_critic_optimizer(self.actor, self.critic, self.critic_target, [
            (self.temperature, cfg.autotune_temperature, cfg.temperature_learning_rate),
            (self.lagrange_multiplier, cfg.lagrange, cfg.lagrange_learning_rate),
        ])

    def _random_actions(self, b: int, n: int, device: torch.device) -> torch.Tensor:
        """``(B, N, *action_shape)`` draws of the uniform proposal: on the box, or on the
        simplex (normalised standard exponentials: a Dirichlet with concentrations one)."""
        shape = (b, n, *self.action_shape)
        if self._simplex:
            e = torch.empty(shape, device=device).exponential_()
            return e / e.sum(-1, keepdim=True)
        return torch.rand(shape, device=device) * self._random_width + self._random_low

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
            uniform = self._random_actions(b, n, obs.device)
            log_unif = torch.full((b, n), self._random_log_density, device=obs.device)
            proposals = [log_unif, pi_logp[0], pi_logp[1]]
            if cfg.sample_layout == "tiled":
                proposals = [tiled_rows(p) for p in proposals]
            log_dens = torch.cat(proposals, dim=1)  # (B, 3N)

        # Data action and the 3N sampled actions for every critic in one pass.
        all_actions = torch.cat([actions.unsqueeze(1), uniform, pi_a[0], pi_a[1]], dim=1)
        q_all = self.critic(obs, all_actions)  # (E, B, 1 + 3N)
        q_data, q_samples = q_all[..., 0], q_all[..., 1:]
        if cfg.cal_ql:
            bound = batch["mc_returns"].reshape(1, b, 1)
            q_samples = torch.cat(
                [q_samples[..., :n], torch.maximum(q_samples[..., n:], bound)], dim=-1
            )
        if cfg.sample_layout == "tiled":
            q_samples = torch.cat([tiled_rows(q) for q in q_samples.split(n, dim=-1)], -1)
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
