"""Action heads and the actor network.

A head turns raw network outputs of shape ``(B, *action_shape, n_params)`` into actions:

- ``tanh_gaussian``: ``tanh`` of a Gaussian with state-dependent scale (SAC, CQL); actions in
  (-1, 1), log-probabilities with the change-of-variables correction.
- ``gaussian``: a Gaussian with state-independent scale on targets scaled to [-1, 1] (IQL,
  BC by likelihood); the mean is squashed by ``tanh`` so it stays in the target range.
- ``softplus_gaussian``: a Gaussian with mean ``softplus(μ(s))`` and state-dependent scale,
  ``log σ(s)`` clamped to ``[-20, 2]``, over unbounded real targets (non-negative
  quantities such as vehicle counts; support ``"real"``).
- ``softplus_scale_gaussian``: the same mean, with the scale itself ``softplus(σ(s))``
  (floored at ``MIN_SOFTPLUS_SCALE``) in place of a clamped log-std.
- ``deterministic``: ``tanh`` of the output (BC by mean squared error).
- ``dirichlet``: a distribution over the last action axis (goals that split a quantity over
  nodes: vehicles, inventory); concentrations by softplus.
- ``beta``: a Beta per action entry scaled to ``[0, capacity]`` (production quantities).

Each head declares that set as its ``support`` (an :class:`ohio_opt.agent.ActionSupport`):
agents and datasets read it there to map goals and actions between their natural bounds
and the head's outputs.
"""

from __future__ import annotations

import math
from typing import Literal, cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ohio_opt.agent import ActionSupport
from ohio_opt.errors import InputError
from ohio_opt.rl.networks import (
    _ACTIVATIONS,
    EdgeConvLayer,
    Encoder,
    EnsembleLinear,
    EnsembleMLP,
    Graph,
    NetworkConfig,
)

__all__ = [
    "HeadKind",
    "ActionHead",
    "TanhGaussianHead",
    "GaussianHead",
    "SoftplusGaussianHead",
    "SoftplusScaleGaussianHead",
    "DeterministicHead",
    "DirichletHead",
    "BetaHead",
    "make_head",
    "Actor",
]

HeadKind = Literal["tanh_gaussian", "gaussian", "softplus_gaussian",
                   "softplus_scale_gaussian", "deterministic", "dirichlet", "beta"]

#: Bounds on log standard deviations (cleanrl/CORL use the same order of magnitude).
LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
#: Default log-std bounds of the softplus-Gaussian head (wider below: counts that a
#: behaviour policy logs exactly may pull the scale far down).
SOFTPLUS_GAUSSIAN_LOG_STD = (-20.0, 2.0)
#: Floor of the softplus-scale Gaussian's scale (keeps log-probabilities finite).
MIN_SOFTPLUS_SCALE = 1e-6
#: Keeps Dirichlet / Beta parameters away from zero.
MIN_CONCENTRATION = 1e-3
#: Actions are pulled this far inside open supports before taking log-probabilities.
SUPPORT_EPS = 1e-6
_LOG_2 = math.log(2.0)


def _sum_event(x: torch.Tensor, event_dims: int) -> torch.Tensor:
    return x.flatten(start_dim=x.dim() - event_dims).sum(-1) if event_dims else x


class ActionHead(nn.Module):
    """Base class: ``n_params`` raw outputs per action entry."""

    n_params: int = 1
    #: Whether ``log_prob`` is defined (a deterministic head has none).
    stochastic: bool = True

    def __init__(self, action_shape: tuple[int, ...]) -> None:
        super().__init__()
        self.action_shape = action_shape
        self.event_dims = len(action_shape)

    @property
    def support(self) -> ActionSupport:
        """The set the head's actions live in (``[-1, 1]`` unless a head says otherwise)."""
        return ActionSupport("interval")

    def mode(self, raw: torch.Tensor) -> torch.Tensor:
        """The deterministic action."""
        raise InputError(f"{type(self).__name__} has no mode")

    def sample(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised sample and its log-probability ``(B,)``."""
        raise InputError(f"{type(self).__name__} cannot sample")

    def sample_action(self, raw: torch.Tensor) -> torch.Tensor:
        """The action of :meth:`sample` alone (the same random draws and values), for
        acting; a head whose log-probability costs extra work skips it here."""
        return self.sample(raw)[0]

    def log_prob(self, raw: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Log-probability ``(B,)`` of given actions."""
        raise InputError(
            f"{type(self).__name__} has no log-probability; use a stochastic head "
            "('gaussian', 'tanh_gaussian', 'dirichlet', 'beta') or the MSE loss"
        )


class TanhGaussianHead(ActionHead):
    """``a = tanh(u)``, ``u ~ N(μ(s), σ(s))``."""

    n_params = 2

    def _split(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = raw.unbind(-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def mode(self, raw: torch.Tensor) -> torch.Tensor:
        return torch.tanh(raw[..., 0])

    def _log_prob_u(self, u: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor):
        normal = -0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        # log(1 - tanh(u)^2) written stably: 2 (log 2 - u - softplus(-2u)).
        correction = 2.0 * (_LOG_2 - u - F.softplus(-2.0 * u))
        return _sum_event(normal - correction, self.event_dims)

    def sample(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self._split(raw)
        u = mean + log_std.exp() * torch.randn_like(mean)
        return torch.tanh(u), self._log_prob_u(u, mean, log_std)

    def sample_action(self, raw: torch.Tensor) -> torch.Tensor:
        mean, log_std = self._split(raw)
        return torch.tanh(mean + log_std.exp() * torch.randn_like(mean))

    def log_prob(self, raw: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        mean, log_std = self._split(raw)
        u = torch.atanh(actions.clamp(-1 + SUPPORT_EPS, 1 - SUPPORT_EPS))
        return self._log_prob_u(u, mean, log_std)


class GaussianHead(ActionHead):
    """``a ~ N(tanh(μ(s)), σ)`` with a learned state-independent ``σ`` (as in IQL)."""

    n_params = 1

    def __init__(self, action_shape: tuple[int, ...], tanh_mean: bool = True) -> None:
        super().__init__(action_shape)
        self.tanh_mean = tanh_mean
        self.log_std = nn.Parameter(torch.zeros(action_shape))

    @property
    def support(self) -> ActionSupport:
        """``[-1, 1]`` targets with the tanh mean; unbounded without it."""
        return ActionSupport("interval" if self.tanh_mean else "real")

    def mode(self, raw: torch.Tensor) -> torch.Tensor:
        mean = raw[..., 0]
        return torch.tanh(mean) if self.tanh_mean else mean

    def _std(self) -> tuple[torch.Tensor, torch.Tensor]:
        log_std = self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        return log_std, log_std.exp()

    def sample(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean = self.mode(raw)
        _, std = self._std()
        a = mean + std * torch.randn_like(mean)
        return a, self.log_prob(raw, a)

    def log_prob(self, raw: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        mean = self.mode(raw)
        log_std, std = self._std()
        lp = -0.5 * ((actions - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        return _sum_event(lp, self.event_dims)


class SoftplusGaussianHead(ActionHead):
    """``a ~ N(softplus(μ(s)), σ(s))`` with ``log σ(s)`` clamped to ``log_std_bounds``.

    A Gaussian over quantities whose mean is non-negative (vehicles sent along an edge,
    units shipped), on unbounded real targets: the support is ``"real"``, so datasets
    hold the quantities as they are and agents get the raw mean or sample (rounding and
    clipping to a feasible action is the deployment's business). Two outputs per entry:
    the mean's pre-activation and the log-std.
    """

    n_params = 2

    def __init__(self, action_shape: tuple[int, ...],
                 log_std_bounds: tuple[float, float] = SOFTPLUS_GAUSSIAN_LOG_STD) -> None:
        super().__init__(action_shape)
        low, high = (float(b) for b in log_std_bounds)
        if not (np.isfinite(low) and np.isfinite(high) and low < high):
            raise InputError(f"log_std_bounds must be finite with low < high; got "
                             f"{log_std_bounds}")
        self.log_std_bounds = (low, high)

    @property
    def support(self) -> ActionSupport:
        """Unbounded reals (the quantities themselves)."""
        return ActionSupport("real")

    def _split(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = raw.unbind(-1)
        return F.softplus(mean), log_std.clamp(*self.log_std_bounds)

    def mode(self, raw: torch.Tensor) -> torch.Tensor:
        return F.softplus(raw[..., 0])

    def sample(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self._split(raw)
        a = mean + log_std.exp() * torch.randn_like(mean)
        return a, self._log_prob(a, mean, log_std)

    def _log_prob(self, actions: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor
                  ) -> torch.Tensor:
        z = (actions - mean) / log_std.exp()
        lp = -0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)
        return _sum_event(lp, self.event_dims)

    def log_prob(self, raw: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        mean, log_std = self._split(raw)
        return self._log_prob(actions, mean, log_std)


class SoftplusScaleGaussianHead(SoftplusGaussianHead):
    """``a ~ N(softplus(μ(s)), softplus(σ(s)))``: the softplus-Gaussian with the scale
    itself a softplus of the second output (floored at :data:`MIN_SOFTPLUS_SCALE`)
    instead of the exponential of a clamped log-std. Same support (``"real"``) and mode."""

    def __init__(self, action_shape: tuple[int, ...]) -> None:
        super().__init__(action_shape)

    def _split(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, scale = raw.unbind(-1)
        return F.softplus(mean), torch.log(F.softplus(scale) + MIN_SOFTPLUS_SCALE)


class DeterministicHead(ActionHead):
    """``a = tanh(f(s))``: no distribution, trained by mean squared error."""

    n_params = 1
    stochastic = False

    def mode(self, raw: torch.Tensor) -> torch.Tensor:
        return torch.tanh(raw[..., 0])

    def sample(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        a = self.mode(raw)
        return a, a.new_zeros(a.shape[0])


class DirichletHead(ActionHead):
    """A Dirichlet over the last action axis; the mode returned is the mean."""

    n_params = 1

    @property
    def support(self) -> ActionSupport:
        """The simplex over the last action axis."""
        return ActionSupport("simplex")

    def _dist(self, raw: torch.Tensor) -> torch.distributions.Dirichlet:
        conc = F.softplus(raw[..., 0]) + MIN_CONCENTRATION
        return torch.distributions.Dirichlet(conc, validate_args=False)

    def mode(self, raw: torch.Tensor) -> torch.Tensor:
        return self._dist(raw).mean

    def sample(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dist = self._dist(raw)
        a = dist.rsample()
        return a, _sum_event(dist.log_prob(a), self.event_dims - 1)

    def log_prob(self, raw: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        a = actions.clamp_min(SUPPORT_EPS)
        a = a / a.sum(-1, keepdim=True)
        return _sum_event(self._dist(raw).log_prob(a), self.event_dims - 1)


class BetaHead(ActionHead):
    """``a = capacity · x``, ``x ~ Beta(α, β)`` with ``α = softplus(raw_α) + floor`` and
    ``β = softplus(raw_β) + floor``.

    The default ``floor`` 0 lets the concentrations fall below 1, as in the research code's
    end-to-end actor: logged actions that sit at a bound (a production at capacity, a
    shipment of zero) then have a bounded likelihood with a finite maximiser (α or β
    below 1, mass piled near the bound). With ``floor=1`` the density is unimodal, and a
    bound action's likelihood keeps rising as the other concentration grows without limit.
    A numerical ``MIN_CONCENTRATION`` keeps both strictly positive.
    """

    n_params = 2
    capacity: torch.Tensor

    def __init__(self, action_shape: tuple[int, ...], capacity: float | np.ndarray,
                 floor: float = 0.0) -> None:
        super().__init__(action_shape)
        cap = torch.tensor(np.broadcast_to(capacity, action_shape), dtype=torch.float32)
        if not torch.all(cap > 0):
            raise InputError(f"Beta head capacity must be positive; got {capacity}")
        if not (np.isfinite(floor) and floor >= 0):
            raise InputError(f"Beta head floor must be a finite number >= 0; got {floor}")
        self.register_buffer("capacity", cap.clone())
        self.floor = float(floor) + MIN_CONCENTRATION

    @property
    def support(self) -> ActionSupport:
        """``[0, capacity]`` per entry."""
        return ActionSupport("box", self.capacity.detach().cpu().numpy().astype(np.float64))

    def _dist(self, raw: torch.Tensor) -> torch.distributions.Beta:
        alpha = F.softplus(raw[..., 0]) + self.floor
        beta = F.softplus(raw[..., 1]) + self.floor
        return torch.distributions.Beta(alpha, beta, validate_args=False)

    def mode(self, raw: torch.Tensor) -> torch.Tensor:
        return self._dist(raw).mean * self.capacity

    def sample(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dist = self._dist(raw)
        x = dist.rsample().clamp(SUPPORT_EPS, 1 - SUPPORT_EPS)
        lp = dist.log_prob(x) - torch.log(self.capacity)
        return x * self.capacity, _sum_event(lp, self.event_dims)

    def log_prob(self, raw: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        x = (actions / self.capacity).clamp(SUPPORT_EPS, 1 - SUPPORT_EPS)
        lp = self._dist(raw).log_prob(x) - torch.log(self.capacity)
        return _sum_event(lp, self.event_dims)


def make_head(
    kind: str, action_shape: tuple[int, ...], capacity: float | np.ndarray | None = None
) -> ActionHead:
    """Build an action head by name."""
    if kind == "tanh_gaussian":
        return TanhGaussianHead(action_shape)
    if kind == "gaussian":
        return GaussianHead(action_shape)
    if kind == "softplus_gaussian":
        return SoftplusGaussianHead(action_shape)
    if kind == "softplus_scale_gaussian":
        return SoftplusScaleGaussianHead(action_shape)
    if kind == "deterministic":
        return DeterministicHead(action_shape)
    if kind == "dirichlet":
        return DirichletHead(action_shape)
    if kind == "beta":
        if capacity is None:
            raise InputError("the 'beta' head needs a capacity (the action's upper bound)")
        return BetaHead(action_shape, capacity)
    raise InputError(
        f"unknown head {kind!r}; choose 'tanh_gaussian', 'gaussian', 'softplus_gaussian', "
        "'softplus_scale_gaussian', 'deterministic', 'dirichlet' or 'beta'"
    )


class Actor(nn.Module):
    """Encoder, MLP trunk and action head.

    The trunk's widths are ``config.actor_hidden_dims`` where given (``()``: the head on
    the encoder's features), else ``config.hidden_dims``. With a graph encoder and
    per-node actions (``action_shape[0] == n_nodes``) the trunk and the head run on each
    node's embedding; otherwise the features are flattened.

    With ``action_edges = (origins, destinations)`` (a graph encoder and one action per
    listed edge, ``action_shape == (n_edges,)``), each edge's action comes from its two
    endpoint embeddings: the first layer is ``W_o h_i + W_d h_j + b`` (split by endpoint,
    so each node's products are computed once), then the rest of the trunk's widths and
    the head, shared over edges (end-to-end flows on a network). The edges need not be
    the encoder's graph.

    With per-node actions on an edge convolution, the message MLP's second layer and the
    layer reading the features (the trunk's first, or the head's with
    ``actor_hidden_dims=()``) are both linear, so they are applied as one product: the
    summed hidden messages times ``W_2 W`` (``H x O`` per node instead of ``H x H`` and
    then ``H x O``; :meth:`~ohio_opt.rl.networks.EdgeConvLayer.linear`). The same numbers
    up to float rounding (``fold_messages``; set it False for the layer-by-layer
    evaluation).
    """

    def __init__(
        self,
        observation_shape: tuple[int, ...],
        action_shape: tuple[int, ...],
        config: NetworkConfig,
        head: str = "tanh_gaussian",
        graph: Graph | None = None,
        capacity: float | np.ndarray | None = None,
        action_edges: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        super().__init__()
        self.observation_shape = observation_shape
        self.action_shape = action_shape
        self.encoder = Encoder(1, observation_shape, config, graph)
        self.edge_wise = action_edges is not None
        hidden = tuple(config.hidden_dims if config.actor_hidden_dims is None
                       else config.actor_hidden_dims)
        self.per_node = bool(
            self.encoder.node_wise and not self.edge_wise
            and action_shape[0] == observation_shape[0]
        )
        if action_edges is not None:
            origins, destinations = _edge_endpoints(
                action_edges, observation_shape, action_shape, self.encoder.node_wise
            )
            self.register_buffer("origins", origins)
            self.register_buffer("destinations", destinations)
            if not hidden:
                raise InputError("an edge-wise actor needs a hidden layer: give "
                                 "actor_hidden_dims at least one width")
            width = hidden[0]
            self.from_origin = EnsembleLinear(1, self.encoder.out_features, width)
            self.from_destination = EnsembleLinear(1, self.encoder.out_features, width)
            self.edge_norm = nn.LayerNorm(width) if config.layer_norm else nn.Identity()
            self.edge_act = _ACTIVATIONS[config.activation]()
            in_features, per_entry, hidden = width, 1, hidden[1:]
        elif self.per_node:
            in_features = self.encoder.out_features
            per_entry = int(np.prod(action_shape[1:])) if len(action_shape) > 1 else 1
        elif self.encoder.node_wise:
            in_features = self.encoder.out_features * observation_shape[0]
            per_entry = int(np.prod(action_shape))
        else:
            in_features = self.encoder.out_features
            per_entry = int(np.prod(action_shape))
        self.trunk = EnsembleMLP(
            1, in_features, hidden, None, config.activation, config.layer_norm
        )
        self.head = make_head(head, action_shape, capacity)
        self.out = EnsembleLinear(1, self.trunk.out_features, per_entry * self.head.n_params)
        last = self.encoder.layers[-1] if self.encoder.node_wise else None
        self.fold_messages = bool(self.per_node and isinstance(last, EdgeConvLayer))

    def raw(self, observations: torch.Tensor) -> torch.Tensor:
        """Raw head inputs ``(B, *action_shape, n_params)``."""
        batch = observations.shape[0]
        if self.fold_messages:
            return self._folded_raw(observations)
        feats = self.encoder(observations)
        if self.edge_wise:  # (1, B, n, H) -> (1, B, n_edges, width)
            pre = self.from_origin(feats).index_select(2, self.origins)
            # The gathers are fresh tensors that their backward does not read: the sum
            # and a plain ReLU run in place on the widest activation of the actor.
            pre = pre.add_(self.from_destination(feats).index_select(2, self.destinations))
            if isinstance(self.edge_act, nn.ReLU) and isinstance(self.edge_norm, nn.Identity):
                feats = pre.relu_()
            else:
                feats = self.edge_act(self.edge_norm(pre))
        elif not self.encoder.node_wise:
            feats = feats.unsqueeze(0)
        elif not self.per_node:
            feats = feats.reshape(1, batch, -1)
        hidden = self.trunk(feats)
        with torch.autocast(hidden.device.type, enabled=False):  # float32 head parameters
            out = self.out(hidden.float()).squeeze(0)
        return out.reshape(batch, *self.action_shape, self.head.n_params)

    def _folded_raw(self, observations: torch.Tensor) -> torch.Tensor:
        """:meth:`raw` of a per-node actor on an edge convolution, with the message MLP's
        second layer folded into the layer that reads it (the trunk's first, or the
        head's without a trunk): :meth:`~ohio_opt.rl.networks.EdgeConvLayer.linear`."""
        batch = observations.shape[0]
        last = cast(EdgeConvLayer, self.encoder.layers[-1])  # fold_messages checked its type
        h = self.encoder.last_input(observations)
        if not self.trunk.layers:
            with torch.autocast(h.device.type, enabled=False):  # float32 head parameters
                out = last.linear(h.float(), self.out.weight, self.out.bias)
            return out.reshape(batch, *self.action_shape, self.head.n_params)
        first = cast(EnsembleLinear, self.trunk.layers[0])
        hidden = self.trunk.hidden_from_first(last.linear(h, first.weight, first.bias))
        with torch.autocast(hidden.device.type, enabled=False):  # float32 head parameters
            out = self.out(hidden.float()).squeeze(0)
        return out.reshape(batch, *self.action_shape, self.head.n_params)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        """The deterministic action."""
        return self.head.mode(self.raw(observations))

    def sample(
        self, observations: torch.Tensor, samples: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised action and its log-probability.

        With ``samples`` the network runs once per observation and the head draws
        ``samples`` actions from it: ``(B, samples, *action_shape)`` and ``(B, samples)``.
        """
        raw = self.raw(observations)
        if samples is None:
            return self.head.sample(raw)
        if samples < 1:
            raise InputError(f"samples must be a positive int; got {samples}")
        batch = raw.shape[0]
        actions, logp = self.head.sample(raw.repeat_interleave(samples, 0))
        return (actions.reshape(batch, samples, *self.action_shape),
                logp.reshape(batch, samples))

    def sample_action(self, observations: torch.Tensor) -> torch.Tensor:
        """The action of :meth:`sample` without its log-probability (acting)."""
        return self.head.sample_action(self.raw(observations))

    def log_prob(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Log-probability of ``actions``."""
        return self.head.log_prob(self.raw(observations), actions)


def _edge_endpoints(
    edges: tuple[np.ndarray, np.ndarray],
    observation_shape: tuple[int, ...],
    action_shape: tuple[int, ...],
    node_wise: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Validated ``(origins, destinations)`` index tensors of an edge-wise actor."""
    if not node_wise:
        raise InputError(
            "action_edges need a graph encoder "
            "(NetworkConfig(encoder='gcn', 'mpnn' or 'edgeconv'))"
        )
    try:
        origins, destinations = (np.asarray(e) for e in edges)
    except (TypeError, ValueError) as exc:
        raise InputError(
            "action_edges must be a pair (origins, destinations) of node-index arrays"
        ) from exc
    n_nodes = observation_shape[0]
    if (origins.shape != destinations.shape or origins.ndim != 1
            or tuple(action_shape) != (origins.size,)):
        raise InputError(
            f"action_edges need one action per edge: action_shape {action_shape} with "
            f"{origins.size} origins and {destinations.size} destinations"
        )
    for name, idx in (("origins", origins), ("destinations", destinations)):
        if not np.issubdtype(idx.dtype, np.integer) or idx.min() < 0 or idx.max() >= n_nodes:
            raise InputError(f"action_edges {name} must be node indices in [0, {n_nodes})")
    return (torch.as_tensor(origins, dtype=torch.long),
            torch.as_tensor(destinations, dtype=torch.long))
