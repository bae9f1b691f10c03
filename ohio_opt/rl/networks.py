"""Networks: batched ensemble layers, MLP and graph encoders, and the one critic factory.

Every layer carries a leading *ensemble* axis ``E``: twin critics are one module whose
weights are stacked ``(E, in, out)`` and evaluated with one batched matmul, so "both
critics" cost one kernel launch per layer and are identical in architecture by
construction. Actors and value functions use the same layers with ``E = 1``.

Graph encoders are written in dense torch. The GCN multiplies by the normalised adjacency
``Â = D^-1/2 (A + I) D^-1/2`` (sum aggregation, Kipf and Welling 2017) as one small GEMM;
the MPNN (Gilmer et al. 2017) gathers messages on the edge list and sums them with
``index_add_``; the edge convolution (the OHIO research code's supply-chain layer) sums a
two-layer message MLP over each node's edges and appends the sum to the node's features.
Its message MLP's second layer is linear, as is the layer of a critic, value function or
actor that reads the features per node or summed over nodes: the two are applied as one
product (``EdgeConvLayer.linear``), which cuts the FLOPs of a supply-chain IQL update at
width 256 by a quarter (the domain's default network) to two fifths (the research code's).
torch-geometric is not a dependency: for the 14-100-node graphs here the whole batch is
one dense matmul (GCN) or one gather/scatter (MPNN, edge convolution), which is what
torch-geometric's kernels would do, without its per-batch graph collation.

Per-node critics evaluate CQL's sampled actions through one fused trunk
(:data:`FUSED_BLOCK_ROWS` rows at a time): the state part is computed once per state,
the one-number-per-node action term is a multiply-add, the ReLUs run in place and the
backward pass runs block by block, so the ``samples x nodes``-expanded activations are
written once per layer and never copied. Per-node critics apply their (linear) output
layer once to the node sum of the last hidden layer, and narrow outputs of several
members run one matmul per member (torch's CPU ``bmm`` is slow at matrix-vector shapes).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, cast

import numpy as np
import torch
from torch import nn

from ohio_opt.errors import InputError

__all__ = [
    "NetworkConfig",
    "Graph",
    "EnsembleLinear",
    "EnsembleMLP",
    "GCNLayer",
    "MPNNLayer",
    "EdgeConvLayer",
    "Encoder",
    "Critic",
    "ValueFunction",
    "make_critic",
    "make_value_function",
    "normalized_adjacency",
]

EncoderKind = Literal["mlp", "gcn", "mpnn", "edgeconv"]


@dataclass(frozen=True)
class NetworkConfig:
    """Architecture of actors and critics (one config serves both, so twins match)."""

    # "mlp" flattens observations; "gcn" / "mpnn" / "edgeconv" read (n_nodes, features)
    # observations.
    encoder: EncoderKind = "mlp"
    # Hidden widths of the MLP (after the graph layers for graph encoders).
    hidden_dims: tuple[int, ...] = (256, 256)
    # Width of the node embeddings produced by graph layers ("edgeconv": of the messages
    # appended to the node's features).
    graph_hidden_dim: int = 256
    # Number of message-passing / graph-convolution layers (the paper uses one).
    graph_layers: int = 1
    # LayerNorm after each hidden linear layer (stabilises critics; off in the papers).
    layer_norm: bool = False
    # Activation between layers.
    activation: Literal["relu", "leaky_relu", "tanh", "elu", "silu"] = "relu"
    # Activation of the graph layers when it differs from ``activation`` (None: the same);
    # e.g. a ReLU graph convolution under leaky-ReLU MLPs.
    graph_activation: Literal["relu", "leaky_relu", "tanh", "elu", "silu"] | None = None
    # Symmetric normalisation of the GCN adjacency; False gives plain sum aggregation.
    normalize_adjacency: bool = True
    # The actor's hidden widths when they differ from ``hidden_dims``; ``()`` puts the head
    # straight on the encoder's features (the OHIO research code's supply-chain actor).
    actor_hidden_dims: tuple[int, ...] | None = None
    # Graph encoders: value functions (and critics whose actions are not per node) read
    # the sum of the node embeddings instead of their concatenation.
    pool_nodes: bool = False

    def __post_init__(self) -> None:
        if self.encoder not in ("mlp", "gcn", "mpnn", "edgeconv"):
            raise InputError(
                f"encoder must be 'mlp', 'gcn', 'mpnn' or 'edgeconv'; got {self.encoder!r}"
            )
        if not self.hidden_dims or any(int(h) <= 0 for h in self.hidden_dims):
            raise InputError(f"hidden_dims must be positive ints; got {self.hidden_dims}")
        if self.actor_hidden_dims is not None:
            dims = tuple(int(h) for h in self.actor_hidden_dims)
            if any(h <= 0 for h in dims):
                raise InputError(
                    f"actor_hidden_dims must be positive ints; got {self.actor_hidden_dims}")
            object.__setattr__(self, "actor_hidden_dims", dims)
        if self.graph_layers < 1 or self.graph_hidden_dim < 1:
            raise InputError("graph_layers and graph_hidden_dim must be at least 1")
        for name in ("activation", "graph_activation"):
            value = getattr(self, name)
            if value is not None and value not in _ACTIVATIONS:
                raise InputError(f"{name} must be one of {sorted(_ACTIVATIONS)}; got {value!r}")


@dataclass
class Graph:
    """A fixed graph over the observation's nodes.

    Parameters
    ----------
    adjacency
        ``(n_nodes, n_nodes)`` array; nonzero ``adjacency[i, j]`` is an edge from j to i.
    edge_features
        Optional ``(n_nodes, n_nodes, n_edge_features)`` array read by the MPNN on edges.
    """

    adjacency: np.ndarray
    edge_features: np.ndarray | None = field(default=None)

    def __post_init__(self) -> None:
        adj = np.asarray(self.adjacency, dtype=np.float64)
        if adj.ndim != 2 or adj.shape[0] != adj.shape[1]:
            raise InputError(f"adjacency must be square (n, n); got shape {adj.shape}")
        self.adjacency = adj
        if self.edge_features is not None:
            ef = np.asarray(self.edge_features, dtype=np.float64)
            if ef.ndim != 3 or ef.shape[:2] != adj.shape:
                raise InputError(
                    f"edge_features must have shape (n, n, f) = {adj.shape} + (f,); "
                    f"got {ef.shape}"
                )
            self.edge_features = ef

    @property
    def n_nodes(self) -> int:
        return int(self.adjacency.shape[0])


_ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "elu": nn.ELU,
    "silu": nn.SiLU,
    "leaky_relu": nn.LeakyReLU,  # slope 0.01
}


def normalized_adjacency(adjacency: np.ndarray, normalize: bool = True) -> torch.Tensor:
    """``D^-1/2 (A + I) D^-1/2`` (Kipf and Welling), or ``A + I`` when ``normalize`` is False."""
    a = torch.as_tensor(adjacency, dtype=torch.float32)
    a = (a != 0).float() + torch.eye(a.shape[0])
    if not normalize:
        return a
    d = a.sum(1).rsqrt()
    return d[:, None] * a * d[None, :]


#: Output widths up to this go through :class:`_MemberwiseLinear` when ``E > 1``: torch's
#: CPU ``bmm`` runs a matrix-vector shape (an output layer of width 1) 5-18x slower than
#: one ``mm`` per member, forward and backward.
NARROW_OUTPUT = 8


class _MemberwiseLinear(torch.autograd.Function):
    """``baddbmm(b, x, w)`` as one ``addmm`` per ensemble member, forward and backward
    (the same products; for the narrow outputs where ``bmm`` is slow)."""

    @staticmethod
    def forward(ctx, x, w, b):  # type: ignore[override]
        out = x.new_empty(x.shape[0], x.shape[1], w.shape[-1])
        for i in range(x.shape[0]):
            torch.addmm(b[i], x[i], w[i], out=out[i])
        ctx.save_for_backward(x, w)
        ctx.bias_rows = b.shape[1]
        return out

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        x, w = ctx.saved_tensors
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_x = x.new_empty(x.shape)
            for i in range(x.shape[0]):
                torch.mm(grad[i], w[i].t(), out=grad_x[i])
        if ctx.needs_input_grad[1]:
            grad_w = w.new_empty(w.shape)
            for i in range(x.shape[0]):
                torch.mm(x[i].t(), grad[i], out=grad_w[i])
        if ctx.needs_input_grad[2]:
            grad_b = grad.sum(1, keepdim=True) if ctx.bias_rows == 1 else grad
        return grad_x, grad_w, grad_b


def _ensemble_affine(b: torch.Tensor, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``b + x @ w`` per member: ``x (E, R, in)``, ``w (E, in, out)``, ``b (E, 1, out)`` or
    ``(E, R, out)``."""
    if (x.shape[0] > 1 and w.shape[-1] <= NARROW_OUTPUT and x.dtype == w.dtype == b.dtype
            and x.device.type == "cpu" and not torch.is_autocast_enabled("cpu")):
        return _MemberwiseLinear.apply(x, w, b)
    return torch.baddbmm(b, x, w)


class EnsembleLinear(nn.Module):
    """``E`` independent linear layers evaluated with one batched matmul.

    Input ``(E, ..., in)`` or ``(..., in)`` (shared by all members); output ``(E, ..., out)``.
    Each member is initialised like ``nn.Linear``. Narrow outputs (at most
    :data:`NARROW_OUTPUT` wide) of several members run one matmul per member instead.
    """

    def __init__(self, ensemble_size: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.ensemble_size = ensemble_size
        self.in_features = in_features
        self.out_features = out_features
        self.weight = nn.Parameter(torch.empty(ensemble_size, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(ensemble_size, 1, out_features))
        bound = 1.0 / math.sqrt(in_features) if in_features > 0 else 0.0
        # nn.Linear's default (kaiming_uniform with a=sqrt(5)) is U(-1/sqrt(in), 1/sqrt(in)).
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def _params(self, detach_params: bool) -> tuple[torch.Tensor, torch.Tensor]:
        if detach_params:
            return self.weight.detach(), self.bias.detach()
        return self.weight, self.bias

    def forward(self, x: torch.Tensor, detach_params: bool = False,
                relu: bool = False) -> torch.Tensor:
        """``x (E, ..., in)`` with one slice per member -> ``(E, ..., out)``; ``relu``
        applies a ReLU in place to the fresh product (no second buffer)."""
        w, b = self._params(detach_params)
        e = self.ensemble_size
        if x.shape[0] != e:
            raise InputError(
                f"EnsembleLinear with {e} members got input with leading size {x.shape[0]}; "
                "use shared() for inputs common to all members"
            )
        lead = x.shape[1:-1]
        out = _ensemble_affine(b, x.reshape(e, -1, x.shape[-1]), w)
        if relu:
            out = out.relu_()  # before the reshape: in place on a view costs a copy later
        return out.reshape(e, *lead, self.out_features)

    def shared(self, x: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        """``x (..., in)`` common to every member -> ``(E, ..., out)`` without copying x."""
        w, b = self._params(detach_params)
        lead = x.shape[:-1]
        out = torch.matmul(x.reshape(1, -1, x.shape[-1]), w) + b
        return out.reshape(self.ensemble_size, *lead, self.out_features)


class EnsembleMLP(nn.Module):
    """An MLP with a leading ensemble axis; hidden layers optionally LayerNorm'd."""

    def __init__(
        self,
        ensemble_size: int,
        in_features: int,
        hidden_dims: Sequence[int],
        out_features: int | None,
        activation: str = "relu",
        layer_norm: bool = False,
    ) -> None:
        super().__init__()
        dims = [in_features, *hidden_dims]
        self.layers = nn.ModuleList(
            EnsembleLinear(ensemble_size, i, o) for i, o in zip(dims[:-1], dims[1:], strict=True)
        )
        self.norms = nn.ModuleList(
            nn.LayerNorm(o) if layer_norm else nn.Identity() for o in dims[1:]
        )
        self.act = _ACTIVATIONS[activation]()
        self.out = EnsembleLinear(ensemble_size, dims[-1], out_features) if out_features else None
        self.out_features = out_features or dims[-1]

    def hidden(self, x: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        """The hidden layers only (the input of the output layer)."""
        relu = isinstance(self.act, nn.ReLU)
        for layer, norm in zip(self.layers, self.norms, strict=True):
            if relu and isinstance(norm, nn.Identity):
                # A linear output is not needed by its own backward: ReLU in place.
                x = layer(x, detach_params, relu=True)
            else:
                x = self.act(norm(layer(x, detach_params)))
        return x

    def hidden_from_first(self, pre: torch.Tensor, detach_params: bool = False
                          ) -> torch.Tensor:
        """:meth:`hidden` from the first layer's output ``pre`` (before its norm and
        activation), e.g. computed by :meth:`EdgeConvLayer.linear`."""
        x = self.act(self.norms[0](pre))
        relu = isinstance(self.act, nn.ReLU)
        for layer, norm in zip(self.layers[1:], self.norms[1:], strict=True):
            if relu and isinstance(norm, nn.Identity):
                x = layer(x, detach_params, relu=True)
            else:
                x = self.act(norm(layer(x, detach_params)))
        return x

    def forward(self, x: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        x = self.hidden(x, detach_params)
        if self.out is not None:
            # The output layer stays in float32 under autocast: Q-values and action
            # parameters need more than bfloat16's 8 bits of mantissa.
            with torch.autocast(x.device.type, enabled=False):
                x = self.out(x.float(), detach_params)
        return x


class GCNLayer(nn.Module):
    """Graph convolution ``H' = act(Â H W + b) + H`` (residual when widths match)."""

    adjacency: torch.Tensor

    def __init__(
        self,
        ensemble_size: int,
        in_features: int,
        out_features: int,
        adjacency: torch.Tensor,
        activation: str = "relu",
    ) -> None:
        super().__init__()
        self.linear = EnsembleLinear(ensemble_size, in_features, out_features)
        self.register_buffer("adjacency", adjacency)
        self.act = _ACTIVATIONS[activation]()
        self.residual = in_features == out_features

    def forward(self, h: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        # h: (E, B, n, F). Aggregate first (n x n by n x F is cheaper than on the wider output).
        agg = torch.matmul(self.adjacency, h)
        out = self.act(self.linear(agg, detach_params))
        return out + h if self.residual else out


class MPNNLayer(nn.Module):
    """Message passing with edge features: ``m_ij = φ(h_i, h_j, e_ij)``, ``h_i' = ψ(h_i, Σ m_ij)``.

    Messages are computed only on the graph's edges (gathered by index), summed into the
    receiving nodes with ``index_add_``. The first layer of φ is split into its three
    input blocks so ``h_i`` and ``h_j`` are projected once per node, not once per edge.
    """

    src: torch.Tensor
    dst: torch.Tensor
    edge_attr: torch.Tensor

    def __init__(
        self,
        ensemble_size: int,
        in_features: int,
        out_features: int,
        graph: Graph,
        activation: str = "relu",
    ) -> None:
        super().__init__()
        src, dst, ef = _register_edges(self, graph)
        self.n_nodes = graph.n_nodes
        e = ensemble_size
        self.msg_dst = EnsembleLinear(e, in_features, out_features)
        self.msg_src = EnsembleLinear(e, in_features, out_features)
        self.msg_edge = EnsembleLinear(e, ef.shape[1], out_features) if ef.shape[1] else None
        self.msg_out = EnsembleLinear(e, out_features, out_features)
        self.update_self = EnsembleLinear(e, in_features, out_features)
        self.update_msg = EnsembleLinear(e, out_features, out_features)
        self.act = _ACTIVATIONS[activation]()
        self.residual = in_features == out_features

    def forward(self, h: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        # h: (E, B, n, F)
        pre = self.msg_dst(h, detach_params).index_select(2, self.dst)
        pre = pre + self.msg_src(h, detach_params).index_select(2, self.src)
        if self.msg_edge is not None:
            pre = pre + self.msg_edge.shared(self.edge_attr, detach_params)[:, None]
        msg = self.act(self.msg_out(self.act(pre), detach_params))  # (E, B, edges, F)
        agg = msg.new_zeros(*msg.shape[:2], self.n_nodes, msg.shape[-1])
        agg = agg.index_add(2, self.dst, msg)
        out = self.act(self.update_self(h, detach_params) + self.update_msg(agg, detach_params))
        return out + h if self.residual else out


def _register_edges(module: nn.Module, graph: Graph
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Register ``graph``'s edges on ``module`` as buffers ``src``, ``dst`` (edge j → i has
    ``src = j``, ``dst = i``) and ``edge_attr`` (``(edges, features)``, width 0 without
    edge features); returns the three tensors."""
    adj = torch.as_tensor(graph.adjacency)
    dst, src = torch.nonzero(adj != 0, as_tuple=True)
    if graph.edge_features is not None:
        ef = torch.as_tensor(graph.edge_features, dtype=torch.float32)[dst, src]
    else:
        ef = torch.zeros(len(src), 0)
    module.register_buffer("src", src)
    module.register_buffer("dst", dst)
    module.register_buffer("edge_attr", ef)
    return src, dst, ef


class EdgeConvLayer(nn.Module):
    """Edge convolution ``h_i' = [h_i, Σ_j W_2 act(W_1 [h_i, h_j, e_ij] + b_1) + b_2]``.

    The message MLP has no activation after its second layer, so that layer is applied
    once per receiving node to the summed hidden messages (``W_2 Σ_j m_ij + deg_i b_2``,
    the same numbers as on every edge): only the first layer runs per edge, split into
    its three input blocks so ``h_i`` and ``h_j`` are projected once per node. Output
    width ``in_features + out_features``. Nodes without incoming edges get ``[h_i, 0]``.
    """

    src: torch.Tensor
    dst: torch.Tensor
    edge_attr: torch.Tensor
    in_degree: torch.Tensor

    def __init__(
        self,
        ensemble_size: int,
        in_features: int,
        out_features: int,
        graph: Graph,
        activation: str = "relu",
    ) -> None:
        super().__init__()
        src, dst, ef = _register_edges(self, graph)
        degree = torch.zeros(graph.n_nodes).index_add_(0, dst, torch.ones(len(dst)))
        self.register_buffer("in_degree", degree[:, None])
        self.n_nodes = graph.n_nodes
        e = ensemble_size
        self.msg_dst = EnsembleLinear(e, in_features, out_features)
        self.msg_src = EnsembleLinear(e, in_features, out_features)
        self.msg_edge = EnsembleLinear(e, ef.shape[1], out_features) if ef.shape[1] else None
        self.msg_out = EnsembleLinear(e, out_features, out_features)
        self.act = _ACTIVATIONS[activation]()
        self.out_features = in_features + out_features

    def aggregate(self, h: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        """``Σ_j act(W_1 [h_i, h_j, e_ij] + b_1)`` per receiving node, ``(E, B, n, H)``:
        the summed hidden messages, before the message MLP's (linear) second layer."""
        # h: (E, B, n, F)
        # The gathers are fresh tensors their backward does not read: sums and a plain
        # ReLU run in place.
        pre = self.msg_dst(h, detach_params).index_select(2, self.dst)
        pre = pre.add_(self.msg_src(h, detach_params).index_select(2, self.src))
        if self.msg_edge is not None:
            pre = pre.add_(self.msg_edge.shared(self.edge_attr, detach_params)[:, None])
        hidden = pre.relu_() if isinstance(self.act, nn.ReLU) else self.act(pre)
        e, batch, _, width = hidden.shape  # (E, B, edges, H)
        return hidden.new_zeros(e, batch, self.n_nodes, width).index_add_(2, self.dst, hidden)

    def linear(
        self,
        h: torch.Tensor,
        weight: torch.Tensor,
        bias: torch.Tensor,
        detach_params: bool = False,
        pool: bool = False,
        extra: torch.Tensor | None = None,
        relu: bool = False,
    ) -> torch.Tensor:
        """This layer's output through the linear layer that reads it: ``[x, extra] W + b``.

        ``x = [h, msg]`` is :meth:`forward`'s output per node (``h (E, B, n, F)`` this
        layer's input), or with ``pool`` its node sum; ``extra`` (``(E, B, n, X)``, or
        ``(E, B, X)`` pooled) is appended to it, e.g. a critic's actions; ``weight`` is
        ``(E, F + H + X, O)`` and ``bias`` ``(E, 1, O)``. Returns ``(E, B, n, O)`` (``(E, B,
        O)`` pooled), ReLU'd in place with ``relu``.

        The message MLP's second layer ``W_2`` and the reading layer are both linear, so
        where that costs fewer FLOPs (``O`` below the ``B n`` rows ``W_2`` runs on) they
        are applied as one product: ``[h, a, extra] [W_h; W_2 W_m; W_x] + (d b_2 W_m + b)``
        with ``a`` the summed hidden messages and ``d`` the in-degree, the same numbers up
        to float rounding (sums over the nodes first when pooled). Otherwise layer by
        layer.
        """
        e, batch, n, f = h.shape
        out_features = weight.shape[-1]
        if out_features >= batch * n:
            x = self(h, detach_params)
            x = x.sum(2) if pool else x
            x = x if extra is None else torch.cat([x, extra], -1)
            out = _ensemble_affine(bias, x.reshape(e, -1, x.shape[-1]), weight)
        else:
            agg = self.aggregate(h, detach_params)
            w_2, b_2 = self.msg_out._params(detach_params)
            width = w_2.shape[-1]
            w_m = weight[:, f:f + width]
            folded = torch.cat([weight[:, :f], torch.bmm(w_2, w_m), weight[:, f + width:]], 1)
            message_bias = torch.bmm(b_2, w_m)  # (E, 1, O)
            parts = [h, agg] if extra is None else [h, agg, extra]
            if pool:
                # Σ_n d_n (b_2 W_m) + b, once per state.
                total = bias + self.in_degree.sum() * message_bias
                x = torch.cat([p.sum(2) for p in parts[:2]] + parts[2:], -1)
                out = _ensemble_affine(total.expand(e, batch, -1), x, folded)
            else:
                node_bias = self.in_degree * message_bias + bias  # (E, n, O)
                rows = batch * n
                full = node_bias.unsqueeze(1).expand(e, batch, n, -1).reshape(e, rows, -1)
                x = torch.cat(parts, -1).reshape(e, rows, -1)
                out = _ensemble_affine(full, x, folded)
        if relu:
            out = out.relu_()
        return out.view(e, batch, out_features) if pool else out.view(e, batch, n, out_features)

    def forward(self, h: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        agg = self.aggregate(h, detach_params)
        e, batch, _, width = agg.shape
        # W_2 Σ_j m_ij + deg_i b_2, the bias term entering the matmul's accumulator.
        w, b = self.msg_out._params(detach_params)
        bias = (self.in_degree * b.unsqueeze(1)).expand(e, batch, self.n_nodes, -1)
        msg = _ensemble_affine(bias.reshape(e, batch * self.n_nodes, -1),
                               agg.view(e, batch * self.n_nodes, width), w)
        return torch.cat([h, msg.view(e, batch, self.n_nodes, -1)], -1)


class Encoder(nn.Module):
    """Observation encoder with a leading ensemble axis.

    ``mlp``: returns the flattened observation ``(E, B, obs_size)`` (the MLP that follows
    does the work). ``gcn`` / ``mpnn``: returns node embeddings ``(E, B, n, H)``;
    ``edgeconv``: ``(E, B, n, F + H)`` (the observation's features and the messages).
    """

    def __init__(
        self,
        ensemble_size: int,
        observation_shape: tuple[int, ...],
        config: NetworkConfig,
        graph: Graph | None = None,
    ) -> None:
        super().__init__()
        self.kind = config.encoder
        self.observation_shape = observation_shape
        self.ensemble_size = ensemble_size
        if self.kind == "mlp":
            self.layers = nn.ModuleList()
            self.out_features = int(np.prod(observation_shape))
            self.node_wise = False
            return
        if len(observation_shape) != 2:
            raise InputError(
                f"a {self.kind} encoder reads (n_nodes, features) observations; "
                f"got observation shape {observation_shape}"
            )
        if graph is None:
            raise InputError(f"the {self.kind} encoder needs a Graph; pass graph=Graph(adj)")
        if graph.n_nodes != observation_shape[0]:
            raise InputError(
                f"graph has {graph.n_nodes} nodes, observations have {observation_shape[0]}"
            )
        width, o = observation_shape[1], config.graph_hidden_dim
        graph_act = config.graph_activation or config.activation
        layers: list[nn.Module] = []
        for _ in range(config.graph_layers):
            if self.kind == "gcn":
                adj = normalized_adjacency(graph.adjacency, config.normalize_adjacency)
                layers.append(GCNLayer(ensemble_size, width, o, adj, graph_act))
                width = o
            elif self.kind == "mpnn":
                layers.append(MPNNLayer(ensemble_size, width, o, graph, graph_act))
                width = o
            else:
                layers.append(EdgeConvLayer(ensemble_size, width, o, graph, graph_act))
                width += o
        self.layers = nn.ModuleList(layers)
        self.out_features = width
        self.node_wise = True

    @property
    def folds_messages(self) -> bool:
        """True when the last layer is an edge convolution, whose message MLP's second
        layer a linear layer reading the features can absorb (:meth:`EdgeConvLayer.linear`)."""
        return bool(self.node_wise and isinstance(self.layers[-1], EdgeConvLayer))

    def last_input(self, obs: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        """The input ``(E, B, n, F)`` of the last graph layer (the observations for one)."""
        h = obs.unsqueeze(0).expand(self.ensemble_size, *obs.shape)
        for layer in self.layers[:-1]:
            h = layer(h, detach_params)
        return h

    def forward(self, obs: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        """``obs (B, *observation_shape)`` -> features.

        ``mlp``: the flattened observations ``(B, F)``, shared by every member.
        Graph encoders: node embeddings ``(E, B, n, out_features)``.
        """
        batch = obs.shape[0]
        if self.kind == "mlp":
            return obs.reshape(batch, -1)
        h = obs.unsqueeze(0).expand(self.ensemble_size, *obs.shape)
        for layer in self.layers:
            h = layer(h, detach_params)
        return h


#: Rows (per ensemble member) of one block of the fused sampled-action trunk: small enough
#: that a block's activations stay in cache between its elementwise steps and its matmuls.
FUSED_BLOCK_ROWS = 4096


class _SampledNodeTrunk(torch.autograd.Function):
    """Per-node critic trunk over sampled actions, fused and evaluated block by block.

    Computes ``q[e, b, s] = Σ_n out(relu(... relu(W_1 relu(x_0) + b_1) ...))`` with the
    first pre-activation ``x_0[e, b, s, n] = state[e, b, n] + actions[b, s, n] @ wa[e]``.
    The state part is read once per state and broadcast over the sampled actions inside
    each block; a one-number-per-node action term is one in-place multiply-add
    (``addcmul``) instead of a matmul with inner dimension 1; the ReLUs run in place. Only
    the post-activation of every hidden layer is kept for the backward pass, which runs
    block by block as well (each block's gradient products accumulate into the weight
    gradients), so no expanded intermediate other than those activations is ever
    materialised. Gradients flow to ``state``, ``wa`` and the layer parameters, not to
    ``actions``.
    """

    @staticmethod
    def forward(ctx, state, actions, wa, *params):  # type: ignore[override]
        # state (E, B, n, H0) with the first layer's bias; actions (B, S, n, k);
        # wa (E, k, H0); params: (W_l (E, in, out), b_l (E, 1, out)) per layer, the last
        # one the output layer (out = 1).
        e, batch, n, h0 = state.shape
        samples, k = actions.shape[1], actions.shape[3]
        per_state = samples * n
        step = max(1, FUSED_BLOCK_ROWS // per_state)
        layers = [(params[i], params[i + 1]) for i in range(0, len(params), 2)]
        q = state.new_empty(e, batch, samples)
        blocks: list[list[torch.Tensor]] = []
        for start in range(0, batch, step):
            stop = min(batch, start + step)
            c = stop - start
            act = actions[start:stop]
            if k == 1:
                x = torch.addcmul(state[:, start:stop].unsqueeze(2), act.unsqueeze(0),
                                  wa.reshape(e, 1, 1, 1, h0))
            else:
                x = torch.matmul(act.reshape(1, -1, k), wa).view(e, c, samples, n, h0)
                x.add_(state[:, start:stop].unsqueeze(2))
            x = x.view(e, c * per_state, h0).relu_()
            kept = [x]
            for w, b in layers[:-1]:
                x = torch.baddbmm(b, x, w).relu_()
                kept.append(x)
            # The output layer is linear: once on the node sum (w · Σ_n x_n + n b).
            w, b = layers[-1]
            pooled = x.view(e, c * samples, n, -1).sum(2)
            kept.append(pooled)
            q[:, start:stop] = _ensemble_affine(b * n, pooled, w).view(e, c, samples)
            blocks.append(kept)
        ctx.blocks, ctx.step, ctx.n_layers = blocks, step, len(layers)
        ctx.save_for_backward(actions, wa, *params)
        return q

    @staticmethod
    def backward(ctx, grad_q):  # type: ignore[override]
        actions, wa, *params = ctx.saved_tensors
        layers = [(params[i], params[i + 1]) for i in range(0, len(params), 2)]
        e, batch, samples = grad_q.shape
        n, k = actions.shape[2], actions.shape[3]
        h0 = wa.shape[-1]
        need_state, need_wa = ctx.needs_input_grad[0], ctx.needs_input_grad[2]
        need_params = any(ctx.needs_input_grad[3:])
        grad_state = grad_q.new_zeros(e, batch, n, h0) if need_state else None
        grad_wa = torch.zeros_like(wa) if need_wa else None
        grads = [torch.zeros_like(p) for p in params] if need_params else []
        grad_q = grad_q.contiguous()
        for i, kept in enumerate(ctx.blocks):
            start = i * ctx.step
            stop = min(batch, start + ctx.step)
            c = stop - start
            rows = c * samples * n
            g_q = grad_q[:, start:stop].reshape(e, c * samples, 1)
            w_out = layers[-1][0]
            pooled = kept[-1]
            if need_params:
                gw, gb = grads[-2], grads[-1]
                # One matmul per member (bmm is slow at this narrow shape), then add (a
                # 256 x 1 temporary): FLOP counters see the product.
                for m in range(e):
                    gw[m].add_(torch.mm(pooled[m].t(), g_q[m]))
                gb.add_(n * g_q.sum(1, keepdim=True))
            # Every node's last hidden layer gets the same gradient g_q · w_out.
            gx = (g_q * w_out.transpose(1, 2)).view(e, c * samples, 1, -1)
            gx = gx.expand(e, c * samples, n, gx.shape[-1]).reshape(e, rows, -1)
            for layer in range(ctx.n_layers - 2, -1, -1):
                gx = torch.ops.aten.threshold_backward(gx, kept[layer + 1], 0)
                w = layers[layer][0]
                if need_params:
                    grads[2 * layer].add_(torch.bmm(kept[layer].transpose(1, 2), gx))
                    grads[2 * layer + 1].add_(gx.sum(1, keepdim=True))
                gx = torch.bmm(gx, w.transpose(1, 2))
            gx = torch.ops.aten.threshold_backward(gx, kept[0], 0)
            if grad_state is not None:
                grad_state[:, start:stop] = gx.view(e, c, samples, n, h0).sum(2)
            if grad_wa is not None:
                act = actions[start:stop].reshape(1, rows, k).transpose(1, 2)
                grad_wa.add_(torch.matmul(act, gx))
        out = [grad_state, None, grad_wa]
        out += [grads[i] if ctx.needs_input_grad[3 + i] else None for i in range(len(params))]
        return tuple(out)


class Critic(nn.Module):
    """An ensemble of ``Q(s, a)`` networks returning ``(E, B)`` or ``(E, B, S)`` values.

    ``actions`` may carry a sample axis, ``(B, S, *action_shape)``: the state part is then
    computed once per state and broadcast over the ``S`` actions (CQL's sampled actions are
    one batched pass without repeating the observations).

    With an MLP encoder the first layer is split into a state block and an action block.
    With a graph encoder and per-node actions (``action_shape[0] == n_nodes``) each node's
    embedding is concatenated with its own action, passed through a per-node MLP and
    sum-pooled over nodes; other action shapes are concatenated to the flattened embedding.
    """

    def __init__(
        self,
        ensemble_size: int,
        observation_shape: tuple[int, ...],
        action_shape: tuple[int, ...],
        config: NetworkConfig,
        graph: Graph | None = None,
    ) -> None:
        super().__init__()
        self.ensemble_size = ensemble_size
        self.observation_shape = observation_shape
        self.action_shape = action_shape
        self.encoder = Encoder(ensemble_size, observation_shape, config, graph)
        n_act = int(np.prod(action_shape)) if action_shape else 0
        self.per_node = bool(
            self.encoder.node_wise and action_shape and action_shape[0] == observation_shape[0]
        )
        self.pool_nodes = config.pool_nodes and self.encoder.node_wise and not self.per_node
        if self.per_node:
            state_in = self.encoder.out_features
            action_in = n_act // observation_shape[0]
        elif self.encoder.node_wise:
            pooled = config.pool_nodes
            state_in = self.encoder.out_features * (1 if pooled else observation_shape[0])
            action_in = n_act
        else:
            state_in = self.encoder.out_features
            action_in = n_act
        h0 = config.hidden_dims[0]
        self.state_features = state_in
        self.action_features = action_in
        # One first layer over [state features, action]; the sampled-action path uses its
        # two column blocks separately so the state block runs once per state.
        self.input_layer = EnsembleLinear(ensemble_size, state_in + action_in, h0)
        self.norm0 = nn.LayerNorm(h0) if config.layer_norm else nn.Identity()
        self.act = _ACTIVATIONS[config.activation]()
        self.trunk = EnsembleMLP(
            ensemble_size, h0, config.hidden_dims[1:], 1, config.activation, config.layer_norm
        )
        # Sampled actions on a per-node critic go through the fused trunk (ReLU, no norms).
        self.fused = self.per_node and config.activation == "relu" and not config.layer_norm
        # The first layer absorbs an edge convolution's second message layer where it reads
        # per-node or node-summed features (EdgeConvLayer.linear); False: layer by layer.
        self.fold_messages = self.encoder.folds_messages and (self.per_node or self.pool_nodes)

    @property
    def _plain_relu(self) -> bool:
        return isinstance(self.act, nn.ReLU) and isinstance(self.norm0, nn.Identity)

    def _first_activation(self, h: torch.Tensor) -> torch.Tensor:
        # A fresh first-layer output that is no view: a ReLU without a norm runs in place.
        if self._plain_relu and not h._is_view():
            return h.relu_()
        return self.act(self.norm0(h))

    def _node_sum(self, h: torch.Tensor, detach_params: bool,
                  activated: bool = False) -> torch.Tensor:
        """``Σ_n Q_n`` from first-layer outputs ``h (E, ..., n, H0)`` (``activated``: after
        their activation): the output layer is linear, so it runs once on the node sum of
        the last hidden layer (``w · Σ_n x_n + n b``) instead of once per node."""
        x = self.trunk.hidden(h if activated else self._first_activation(h), detach_params)
        out = self.trunk.out
        if out is None:  # every per-node critic ends in its output layer
            raise RuntimeError("a per-node critic's trunk has no output layer")
        b = out._params(detach_params)[1]
        with torch.autocast(x.device.type, enabled=False):
            pooled = x.float().sum(-2)
            q = out(pooled, detach_params) + (x.shape[-2] - 1) * b.reshape(
                b.shape[0], *([1] * (pooled.dim() - 2)), 1)
        return q.squeeze(-1)

    def _blocks(self, detach_params: bool):
        w, b = self.input_layer._params(detach_params)
        return w[:, : self.state_features], w[:, self.state_features :], b

    def forward(
        self,
        observations: torch.Tensor,
        actions: torch.Tensor | None = None,
        detach_params: bool = False,
    ) -> torch.Tensor:
        """Values ``(E, B)``, or ``(E, B, S)`` when ``actions`` is ``(B, S, *action_shape)``."""
        batch, e = observations.shape[0], self.ensemble_size
        if self.action_features and actions is None:
            raise InputError("this critic needs actions")
        sampled = actions is not None and actions.dim() == len(self.action_shape) + 2
        if self.fold_messages:
            return self._folded(observations, actions, detach_params, sampled)
        feats = self.encoder(observations, detach_params)
        if self.per_node:
            # feats (E, B, n, H); actions per node (B, [S,] n, k)
            n, k = self.observation_shape[0], self.action_features
            if actions is None:
                raise InputError("a per-node critic needs actions")
            if not sampled:
                act = actions.reshape(1, batch, n, k).expand(e, -1, -1, -1)
                x = torch.cat([feats, act], -1)
                if self._plain_relu:
                    h = self.input_layer(x, detach_params, relu=True)
                    return self._node_sum(h, detach_params, activated=True)
                return self._node_sum(self.input_layer(x, detach_params), detach_params)
            ws, wa, b = self._blocks(detach_params)
            # One batched matmul per member over all B * n nodes (a broadcast matmul would
            # copy the weights per state).
            state = torch.baddbmm(b, feats.reshape(e, -1, feats.shape[-1]), ws)
            state = state.view(e, batch, n, -1)  # (E, B, n, H)
            return self._sampled_nodes(state, actions, wa, detach_params)
        if self.pool_nodes:
            flat = feats.sum(2)  # (E, B, H): the node sum
        else:
            flat = feats.reshape(e, batch, -1) if self.encoder.node_wise else feats
        if not sampled:
            if actions is None:
                x = flat
            else:
                act = actions.reshape(batch, -1)
                if self.encoder.node_wise:
                    act = act.unsqueeze(0).expand(e, -1, -1)
                x = torch.cat([flat, act], -1)
            h = self.input_layer(x, detach_params) if self.encoder.node_wise else (
                self.input_layer.shared(x, detach_params))
            return self.trunk(self._first_activation(h), detach_params).squeeze(-1)
        if actions is None:
            raise InputError("sampled actions need an action input")
        ws, wa, b = self._blocks(detach_params)
        state = torch.matmul(flat, ws) + b  # (E, B, H), flat shared or per member
        act = actions.reshape(1, -1, self.action_features)  # (1, B*S, A)
        h = state.unsqueeze(2) + torch.matmul(act, wa).reshape(e, batch, -1, wa.shape[-1])
        return self.trunk(self._first_activation(h), detach_params).squeeze(-1)  # (E, B, S)


    def _folded(self, observations: torch.Tensor, actions: torch.Tensor | None,
                detach_params: bool, sampled: bool) -> torch.Tensor:
        """:meth:`forward` with the first layer applied by the edge convolution
        (:meth:`EdgeConvLayer.linear`), per node or on the node sum."""
        batch, e = observations.shape[0], self.ensemble_size
        last = cast(EdgeConvLayer, self.encoder.layers[-1])  # fold_messages checked it
        h = self.encoder.last_input(observations, detach_params)
        if sampled:
            if actions is None:
                raise InputError("sampled actions need an action input")
            ws, wa, b = self._blocks(detach_params)
            state = last.linear(h, ws, b, detach_params, pool=self.pool_nodes)
            if self.per_node:
                return self._sampled_nodes(state, actions, wa, detach_params)
            act = actions.reshape(1, -1, self.action_features)  # (1, B*S, A)
            pre = state.unsqueeze(2) + torch.matmul(act, wa).reshape(e, batch, -1, wa.shape[-1])
            return self.trunk(self._first_activation(pre), detach_params).squeeze(-1)
        w, b = self.input_layer._params(detach_params)
        extra = None
        if self.per_node:
            if actions is None:
                raise InputError("a per-node critic needs actions")
            n, k = self.observation_shape[0], self.action_features
            extra = actions.reshape(1, batch, n, k).expand(e, -1, -1, -1)
        elif actions is not None:
            extra = actions.reshape(1, batch, -1).expand(e, -1, -1)
        if self.per_node:
            relu = self._plain_relu
            pre = last.linear(h, w, b, detach_params, extra=extra, relu=relu)
            return self._node_sum(pre, detach_params, activated=relu)
        pre = last.linear(h, w, b, detach_params, pool=True, extra=extra)
        return self.trunk(self._first_activation(pre), detach_params).squeeze(-1)

    def _sampled_nodes(self, state: torch.Tensor, actions: torch.Tensor, wa: torch.Tensor,
                       detach_params: bool) -> torch.Tensor:
        """A per-node critic's values ``(E, B, S)`` of sampled actions ``(B, S, n, k)``
        from the first layer's state part ``state (E, B, n, H)`` (bias included)."""
        batch = state.shape[1]
        n, k = self.observation_shape[0], self.action_features
        if self.fused and not actions.requires_grad and not torch.is_autocast_enabled():
            params: list[torch.Tensor] = []
            for layer in [*self.trunk.layers, self.trunk.out]:
                params.extend(layer._params(detach_params))
            act = actions.reshape(batch, -1, n, k)
            return _SampledNodeTrunk.apply(state, act, wa, *params)
        act = actions.reshape(1, batch, -1, n, k)
        h = state.unsqueeze(2) + torch.matmul(act, wa[:, None, None])  # (E, B, S, n, H)
        return self._node_sum(h, detach_params)


class ValueFunction(Critic):
    """An ensemble of ``V(s)`` networks (a critic without an action input)."""

    def __init__(
        self,
        ensemble_size: int,
        observation_shape: tuple[int, ...],
        config: NetworkConfig,
        graph: Graph | None = None,
    ) -> None:
        super().__init__(ensemble_size, observation_shape, (), config, graph)

    def forward(  # type: ignore[override]
        self, observations: torch.Tensor, detach_params: bool = False
    ) -> torch.Tensor:
        """Values ``(E, B)``."""
        return super().forward(observations, None, detach_params)


def make_critic(
    observation_shape: tuple[int, ...],
    action_shape: tuple[int, ...],
    config: NetworkConfig,
    ensemble_size: int = 2,
    graph: Graph | None = None,
) -> Critic:
    """The one place critics are built: ``ensemble_size`` identical Q-networks in one module."""
    if ensemble_size < 1:
        raise InputError(f"ensemble_size must be at least 1; got {ensemble_size}")
    return Critic(ensemble_size, observation_shape, action_shape, config, graph)


def make_value_function(
    observation_shape: tuple[int, ...],
    config: NetworkConfig,
    ensemble_size: int = 1,
    graph: Graph | None = None,
) -> ValueFunction:
    """Build ``V(s)`` networks with the same encoder and widths as the critics."""
    return ValueFunction(ensemble_size, observation_shape, config, graph)
