"""Gradient updates per second of the graph learners against the OHIO research code's.

Side by side in one process, single thread, batch 100, width 256, 10 sampled actions per
CQL proposal (20 on ``sc-ec-cql``, the research code's supply-chain CQL's), on the
vehicle-routing NYC (Brooklyn) scenario's real ``topology_graph`` (14 stations, 56 edges)
and the supply chain's 1W10S graph (a warehouse and 10 stores)::

    .venv/bin/python benchmarks/graph_learner_throughput.py [--steps 20] [--repeats 3] \
        [--rows vr-ohio-iql vr-ohio-cql ...]

**The research code, re-implemented.** Its learners needed torch-geometric; here they are
written in plain torch with torch-geometric's semantics and the research code's layer
shapes and update order, so they run without it:

- vehicle routing (``IQL.py``, ``CQL.py``, ``IQL_e2e.py``): ``GCNConv(13, 13)`` (self-loops,
  symmetric normalisation, sum aggregation, recomputed every call as ``cached=False`` does)
  plus its input, then per node ``Linear(13 [+1 action], 256)``, ``Linear(256, 256)`` and
  the output (the critic sums its nodes before ``Linear(256, 1)``); the value function sums
  the nodes first and has two layers of 64. E2E: per edge ``Linear(2 x 13 [+1], 256)``,
  ``Linear(256, 256)`` (leaky ReLU), Gaussian heads per edge over the 182 station pairs.
  Every network (actor, two critics, two target critics, value) has its own GCN; each
  loss has its own backward pass and Adam step; polyak averaging in a Python loop.
  CQL: Dirichlet policy, the batch's graphs repeated 10 times and collated again to
  evaluate 10 actions per proposal (uniform Dirichlet, π(s), π(s')), six critic calls.
- supply chain (``supply_chain_management/src/algos/IQL.py``): one edge convolution
  (``flow="target_to_source"``, sum aggregation; message MLP ``Linear(2 x 19 + 2, 256)``,
  ReLU, ``Linear(256, 256)``) over the 10 warehouse-store edges; critic per node
  ``Linear(19 + 256 + 2, 256)`` and ``Linear(256, 1)`` summed over nodes; value function on
  the node sum; Dirichlet (shipments) and Beta (production) heads. Its BC row is that
  actor's likelihood with one Adam step. Its CQL (``sac.py``'s
  ``SAC.update(conservative=True)``, what ``main_offline.py --algo CQL`` runs) has the same
  actor and critics, α 0.3, critics clipped at 10 and 20 sampled actions per proposal
  (the batch repeated 20 times and collated again, the actor on ``s`` and ``s'``, six
  critic calls on the 2,000 graphs); its ``compute_loss_q`` computes that penalty and
  returns the TD losses alone, so the penalty's forward passes run every update and none
  is back-propagated. The ``sc-ec-cql`` row re-implements exactly that and runs ours with
  the same 20 actions per proposal, α 0.3 (not tuned) and clipping at 10: ours
  back-propagates its penalty, so the ratio counts work the research code leaves out in
  the research code's favour.
- the batch is built per update as the research code does: ``random.sample`` of 100
  per-transition graph objects and a collation that concatenates node features, offsets
  the edge indices and builds the ``follow_batch`` vectors sample by sample
  (``Batch.from_data_list``). This re-implementation does less work per sample than
  torch-geometric's collation, so the research code's rates here are if anything high.

Observations have 13 (vehicle routing) and 19 (supply chain, ours; the research code's
has 18) features per node; the data are random with the right shapes and supports (the
timing does not depend on the values).

**Ours.** The learners as the domains build them: ``vehicle_routing.agents.make_learner``
with width 256 (GCN keeping the 13 features with a residual, as the research code), and
the supply-chain example's MPNN learners at width 256 (MPNN with message and update
networks, then two per-node layers: about three times the research code's FLOPs); the
``sc-ec-*`` rows build ours with the domain's default layer, the edge convolution
(``supply_chain.agents.offline_network(256, "edgeconv")``: one edge convolution whose
message sum is appended to the node features, one per-node layer; the value function
reads the concatenated nodes), and the ``sc-rc-*`` rows with exactly the research code's
networks (``actor_hidden_dims=()``: the actor's heads on the edge convolution's output;
``pool_nodes=True``: the value function on the node sum). Ours apply the message MLP's
second layer and the layer that reads the features per node or node-summed as one
product (``EdgeConvLayer.linear``; the value function on the concatenated nodes keeps
them apart, where folding would cost more). All are timed through ``fit`` (batch
sampling included).

A timed run is ``--steps`` updates; the two sides alternate ``--repeats`` times and the
best rate of each is kept. FLOPs per update are counted with
``torch.utils.flop_counter`` (matmuls, forward and backward) and shown as achieved GFLOP/s
beside the single-thread float32 matmul rate measured in the same run (at 2048^3 and at
the CQL critic's widest layer, 43,400 x 256 x 256). Rates are given per second of
wall-clock time and, as "cpu ratio", per second of each side's own CPU time, which other
processes on a shared machine disturb less; a target (IQL and BC 2x, CQL 1.8x the
research code; 1.5x for the supply chain's default layer, ``sc-ec-iql`` and
``sc-ec-cql``) counts as met when both ratios meet it. The table ends with one verdict
line per row: met, or not met with its ceiling, the ratio ours would reach if every FLOP
of its update ran at the 2048^3 matmul rate (below the target, only fewer FLOPs per
update could meet it).
"""

from __future__ import annotations

import argparse
import copy
import os
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.distributions import Beta, Dirichlet, Normal

BATCH = 100
HIDDEN = 256
SAMPLES = 10
VR_FEATURES = 13
SC_FEATURES = 19
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


# ============================================================ research code, re-implemented
@dataclass
class PairData:
    """One transition as the research code stores it (a torch-geometric ``PairData``)."""

    x_s: torch.Tensor
    edge_index_s: torch.Tensor
    x_t: torch.Tensor
    edge_index_t: torch.Tensor
    reward: torch.Tensor
    action: torch.Tensor
    edge_attr_s: torch.Tensor | None = None
    edge_attr_t: torch.Tensor | None = None
    done: torch.Tensor | None = None


class Collated:
    """A collated batch (``Batch.from_data_list(data, follow_batch=["x_s", "x_t"])``)."""

    def __init__(self, samples: list[PairData]) -> None:
        keys = ("x_s", "x_t", "reward", "action", "edge_attr_s", "edge_attr_t", "done")
        parts: dict[str, list[torch.Tensor]] = {k: [] for k in keys}
        ei_s, ei_t, batch_s, batch_t = [], [], [], []
        off_s = off_t = 0
        for i, d in enumerate(samples):
            for k in keys:
                v = getattr(d, k)
                if v is not None:
                    parts[k].append(v.reshape(1) if v.dim() == 0 else v)
            ei_s.append(d.edge_index_s + off_s)
            ei_t.append(d.edge_index_t + off_t)
            batch_s.append(torch.full((d.x_s.shape[0],), i, dtype=torch.long))
            batch_t.append(torch.full((d.x_t.shape[0],), i, dtype=torch.long))
            off_s += d.x_s.shape[0]
            off_t += d.x_t.shape[0]
        for k, v in parts.items():
            setattr(self, k, torch.cat(v) if v else None)
        self.edge_index_s = torch.cat(ei_s, 1)
        self.edge_index_t = torch.cat(ei_t, 1)
        self.x_s_batch = torch.cat(batch_s)
        self.x_t_batch = torch.cat(batch_t)
        self.samples = samples


def collate(samples: list) -> Any:
    """The research code's ``Batch.from_data_list(samples, follow_batch=["x_s", "x_t"])``."""
    if PYG is None:
        return Collated(samples)
    batch = PYG.data.Batch.from_data_list(samples, follow_batch=["x_s", "x_t"])
    return batch


def split(batch: Any) -> list:
    """``batch.to_data_list()`` (the research CQL's first step toward repeated graphs)."""
    return batch.samples if PYG is None else batch.to_data_list()


class ReplayData:
    """The research code's list of transitions, sampled and collated per update."""

    def __init__(self, samples: list[PairData]) -> None:
        self.data_list = samples if PYG is None else [_pyg_pair(d) for d in samples]

    def sample_batch(self, batch_size: int) -> Any:
        return collate(random.sample(self.data_list, batch_size))


class GCNConv(nn.Module):
    """torch-geometric's ``GCNConv``: ``D^-1/2 (A + I) D^-1/2 X W + b``, not cached."""

    def __init__(self, i: int, o: int) -> None:
        super().__init__()
        self.lin = nn.Linear(i, o, bias=False)
        self.bias = nn.Parameter(torch.zeros(o))

    def forward(self, x: torch.Tensor, edge_index: torch.Tensor) -> torch.Tensor:
        n = x.shape[0]
        loop = torch.arange(n)
        row = torch.cat([edge_index[0], loop])
        col = torch.cat([edge_index[1], loop])
        deg = torch.zeros(n).index_add_(0, col, torch.ones(col.numel()))
        dis = deg.pow(-0.5)
        dis.masked_fill_(dis == float("inf"), 0.0)
        norm = dis[row] * dis[col]
        h = self.lin(x)
        return torch.zeros_like(h).index_add_(0, col, h[row] * norm[:, None]) + self.bias


class EdgeConv(nn.Module):
    """The research code's ``EdgeConv`` (``aggr="add"``, ``flow="target_to_source"``)."""

    def __init__(self, node: int, edge: int, out: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(2 * node + edge, out), nn.ReLU(),
                                 nn.Linear(out, out))

    def forward(self, x, edge_index, edge_attr):
        i, j = edge_index[0], edge_index[1]
        msg = self.mlp(torch.cat([x[i], x[j], edge_attr], 1))
        return torch.zeros(x.shape[0], msg.shape[1]).index_add_(0, i, msg)


#: torch_geometric when ``--pyg`` is given (the research code's own collation and layers).
PYG: Any = None


def _pyg_pair(d: PairData) -> Any:
    return _PYG_PAIR(d.edge_index_s, d.edge_attr_s, d.x_s, d.reward, d.action, d.done,
                     d.edge_index_t, d.edge_attr_t, d.x_t)


_PYG_PAIR: Any = None


def use_pyg(path: str) -> str:
    """Swap in torch_geometric's ``GCNConv``, ``MessagePassing`` and ``Batch`` (from
    ``path``, e.g. a ``pip install --target`` folder); returns its version."""
    import sys

    global PYG, GCNConv, EdgeConv, _PYG_PAIR
    sys.path.insert(0, path)
    import torch_geometric
    import torch_geometric.data
    import torch_geometric.nn

    class PygPairData(torch_geometric.data.Data):
        def __init__(self, edge_index_s=None, edge_attr_s=None, x_s=None, reward=None,
                     action=None, done=None, edge_index_t=None, edge_attr_t=None, x_t=None):
            super().__init__()
            self.edge_index_s, self.edge_attr_s, self.x_s = edge_index_s, edge_attr_s, x_s
            self.reward, self.action, self.done = reward, action, done
            self.edge_index_t, self.edge_attr_t, self.x_t = edge_index_t, edge_attr_t, x_t

        def __inc__(self, key, value, *args, **kwargs):
            if key == "edge_index_s":
                return self.x_s.size(0)
            if key == "edge_index_t":
                return self.x_t.size(0)
            return super().__inc__(key, value, *args, **kwargs)

    class PygEdgeConv(torch_geometric.nn.MessagePassing):
        def __init__(self, node: int, edge: int, out: int) -> None:
            super().__init__(aggr="add", flow="target_to_source")
            self.mlp = nn.Sequential(nn.Linear(2 * node + edge, out), nn.ReLU(),
                                     nn.Linear(out, out))

        def forward(self, x, edge_index, edge_attr):
            return self.propagate(edge_index, x=x, edge_attr=edge_attr)

        def message(self, x_i, x_j, edge_attr):
            return self.mlp(torch.cat([x_i, x_j, edge_attr], dim=1))

    PYG, _PYG_PAIR = torch_geometric, PygPairData
    GCNConv, EdgeConv = torch_geometric.nn.GCNConv, PygEdgeConv  # type: ignore[misc]
    return str(torch_geometric.__version__)


def _polyak(net: nn.Module, target: nn.Module, polyak: float = 0.995) -> None:
    with torch.no_grad():
        for p, p_targ in zip(net.parameters(), target.parameters(), strict=True):
            p_targ.data.mul_(polyak)
            p_targ.data.add_((1 - polyak) * p.data)


class _TwinCritics:
    """What the research code's learners share: an actor, twin critics with frozen copies
    as targets, Adam at 1e-4 for the actor and 3e-4 for the critics (and the value
    function, when given)."""

    def __init__(self, actor: nn.Module, critic: Callable[[], nn.Module],
                 value: nn.Module | None = None) -> None:
        self.actor = actor
        self.critic1, self.critic2 = critic(), critic()
        self.critic1_target = copy.deepcopy(self.critic1).requires_grad_(False)
        self.critic2_target = copy.deepcopy(self.critic2).requires_grad_(False)
        self.opt = {
            "a": torch.optim.Adam(self.actor.parameters(), lr=1e-4),
            "c1": torch.optim.Adam(self.critic1.parameters(), lr=3e-4),
            "c2": torch.optim.Adam(self.critic2.parameters(), lr=3e-4),
        }
        if value is not None:
            self.vf = value
            self.opt["v"] = torch.optim.Adam(self.vf.parameters(), lr=3e-4)

    def _critic_steps(self, loss_q1: torch.Tensor, loss_q2: torch.Tensor, clip: float,
                      retain_graph: bool = False) -> None:
        """One Adam step per critic, its gradient norm clipped at ``clip``."""
        for key, loss, net in (("c1", loss_q1, self.critic1), ("c2", loss_q2, self.critic2)):
            self.opt[key].zero_grad()
            loss.backward(retain_graph=retain_graph)
            nn.utils.clip_grad_norm_(net.parameters(), clip)
            self.opt[key].step()

    def _actor_step(self, loss: Callable[[], torch.Tensor]) -> None:
        """One actor step on ``loss()`` with the critics' parameters frozen."""
        critics = (*self.critic1.parameters(), *self.critic2.parameters())
        for p in critics:
            p.requires_grad = False
        self.opt["a"].zero_grad()
        loss().backward()
        self.opt["a"].step()
        for p in critics:
            p.requires_grad = True

    def _update_targets(self) -> None:
        _polyak(self.critic1, self.critic1_target)
        _polyak(self.critic2, self.critic2_target)


# -- vehicle routing, OHIO (Dirichlet over stations) -------------------------------------
class VRActor(nn.Module):
    def __init__(self, n: int, c: int = VR_FEATURES, h: int = HIDDEN) -> None:
        super().__init__()
        self.n, self.c = n, c
        self.conv1 = GCNConv(c, c)
        self.lin1, self.lin2, self.lin3 = nn.Linear(c, h), nn.Linear(h, h), nn.Linear(h, 1)

    def forward(self, state, edge_index):
        x = F.relu(self.conv1(state, edge_index)) + state
        x = x.reshape(-1, self.n, self.c)
        x = F.relu(self.lin2(F.relu(self.lin1(x))))
        return F.softplus(self.lin3(x)).squeeze(-1) + 1e-20


class VRCritic(nn.Module):
    def __init__(self, n: int, c: int = VR_FEATURES, h: int = HIDDEN) -> None:
        super().__init__()
        self.n, self.c = n, c
        self.conv1 = GCNConv(c, c)
        self.lin1, self.lin2, self.lin3 = nn.Linear(c + 1, h), nn.Linear(h, h), nn.Linear(h, 1)

    def forward(self, state, edge_index, action):
        x = F.relu(self.conv1(state, edge_index)) + state
        x = x.reshape(-1, self.n, self.c)
        x = torch.cat([x, action.unsqueeze(-1)], -1)
        x = F.relu(self.lin2(F.relu(self.lin1(x)))).sum(1)
        return self.lin3(x).squeeze(-1)


class VRValue(nn.Module):
    def __init__(self, n: int, c: int = VR_FEATURES, h: int = 64) -> None:
        super().__init__()
        self.n, self.c = n, c
        self.conv1 = GCNConv(c, c)
        self.lin1, self.lin2, self.lin3 = nn.Linear(c, h), nn.Linear(h, h), nn.Linear(h, 1)

    def forward(self, state, edge_index):
        x = F.relu(self.conv1(state, edge_index)) + state
        x = x.reshape(-1, self.n, self.c).sum(1)
        return self.lin3(F.relu(self.lin2(F.relu(self.lin1(x))))).squeeze(-1)


class ResearchIQL(_TwinCritics):
    """``IQL.py`` / ``IQL_e2e.py``: four Adam optimisers, four backward passes."""

    def __init__(self, actor, critic_factory, value, act_dim: int, e2e: bool = False) -> None:
        super().__init__(actor, critic_factory, value)
        self.act_dim, self.e2e = act_dim, e2e
        self.gamma, self.quantile, self.temperature, self.clip_score = 0.97, 0.9, 3.0, 100.0

    def _log_prob(self, state, edge_index, action):
        if self.e2e:
            return self.actor(state, edge_index, return_D=True).log_prob(action).sum(-1)
        return Dirichlet(self.actor(state, edge_index) + 1e-8).log_prob(action)

    def bc_update(self, data: Collated) -> None:
        action = data.action.reshape(-1, self.act_dim)
        loss = (-self._log_prob(data.x_s, data.edge_index_s, action)).mean()
        self.opt["a"].zero_grad()
        loss.backward()
        self.opt["a"].step()

    def update(self, data: Collated) -> None:
        s, ei, s2, ei2 = data.x_s, data.edge_index_s, data.x_t, data.edge_index_t
        reward, action = data.reward, data.action.reshape(-1, self.act_dim)
        q1 = self.critic1(s, ei, action)
        q2 = self.critic2(s, ei, action)
        target_v = self.vf(s2, ei2).detach()
        q_target = (reward + self.gamma * target_v).detach()
        loss_q1, loss_q2 = F.mse_loss(q1, q_target), F.mse_loss(q2, q_target)
        q_pred = torch.min(self.critic1_target(s, ei, action),
                           self.critic2_target(s, ei, action)).detach()
        vf_pred = self.vf(s, ei)
        err = q_pred - vf_pred
        vf_loss = (torch.where(err > 0, self.quantile, 1 - self.quantile) * err**2).mean()
        logp = self._log_prob(s, ei, action)
        weights = torch.exp(err.detach() * self.temperature).clamp(max=self.clip_score)
        loss_pi = -(logp * weights).mean()
        for key, loss in (("c1", loss_q1), ("c2", loss_q2), ("v", vf_loss), ("a", loss_pi)):
            self.opt[key].zero_grad()
            loss.backward()
            self.opt[key].step()
        self._update_targets()


class VRCQLActor(VRActor):
    def sample(self, state, edge_index):
        m = Dirichlet(self(state, edge_index))
        a = m.rsample()
        return a, m.log_prob(a)


class ResearchCQL(_TwinCritics):
    """``CQL.py`` (its ``SAC`` class, ``update(conservative=True)``, importance-sampled) at
    ``width``; ``min_q_weight`` 0.3 as the paper's text (``main_CQL.py``'s default is 1;
    the timing does not depend on it)."""

    def __init__(self, n: int, width: int = HIDDEN, min_q_weight: float = 0.3) -> None:
        self.n = n
        super().__init__(VRCQLActor(n, h=width), lambda: VRCritic(n, h=width))
        self.alpha, self.gamma, self.min_q_weight, self.clip = 0.3, 0.97, min_q_weight, 200.0

    def _sampled(self, data: Collated, b: int):
        d = Dirichlet(torch.ones(self.n))
        random_actions = d.sample((b * SAMPLES,))
        random_log = d.log_prob(random_actions).view(b, SAMPLES, 1)
        temp = collate(split(data) * SAMPLES)
        cur_a, cur_log = self.actor.sample(temp.x_s, temp.edge_index_s)
        next_a, next_log = self.actor.sample(temp.x_t, temp.edge_index_t)
        out = [random_log, cur_log.view(b, SAMPLES, 1), next_log.view(b, SAMPLES, 1)]
        for critic in (self.critic1, self.critic2):
            out += [critic(temp.x_s, temp.edge_index_s, a).view(b, SAMPLES, 1)
                    for a in (random_actions, cur_a, next_a)]
        return out

    def update(self, data: Collated) -> None:
        s, ei, s2, ei2 = data.x_s, data.edge_index_s, data.x_t, data.edge_index_t
        action = data.action.reshape(-1, self.n)
        b = action.shape[0]
        q1, q2 = self.critic1(s, ei, action), self.critic2(s, ei, action)
        with torch.no_grad():
            a2, _ = self.actor.sample(s2, ei2)
            backup = data.reward + self.gamma * torch.min(
                self.critic1_target(s2, ei2, a2), self.critic2_target(s2, ei2, a2))
        loss_q1, loss_q2 = F.mse_loss(q1, backup), F.mse_loss(q2, backup)
        r_log, c_log, n_log, q1r, q1c, q1n, q2r, q2c, q2n = self._sampled(data, b)
        cat1 = torch.cat([q1r - r_log.detach(), q1n - n_log.detach(), q1c - c_log.detach()], 1)
        cat2 = torch.cat([q2r - r_log.detach(), q2n - n_log.detach(), q2c - c_log.detach()], 1)
        loss_q1 = loss_q1 + (torch.logsumexp(cat1, 1).mean() - q1.mean()) * self.min_q_weight
        loss_q2 = loss_q2 + (torch.logsumexp(cat2, 1).mean() - q2.mean()) * self.min_q_weight
        self._critic_steps(loss_q1, loss_q2, self.clip, retain_graph=True)

        def actor_loss() -> torch.Tensor:
            a, logp = self.actor.sample(s, ei)
            q = torch.min(self.critic1(s, ei, a), self.critic2(s, ei, a))
            return (self.alpha * logp - q).mean()

        self._actor_step(actor_loss)
        self._update_targets()


# -- vehicle routing, E2E (a Gaussian per station pair) ----------------------------------
class E2EActor(nn.Module):
    def __init__(self, n: int, edges: list[tuple[int, int]], c: int = VR_FEATURES,
                 h: int = HIDDEN) -> None:
        super().__init__()
        self.n, self.c, self.edges = n, c, edges
        self.conv1 = GCNConv(c, c)
        self.lin1, self.lin2 = nn.Linear(2 * c, h), nn.Linear(h, h)
        self.h_to_mu, self.h_to_sigma = nn.Linear(h, 1), nn.Linear(h, 1)

    def forward(self, state, edge_index, return_D=False):
        x = (F.relu(self.conv1(state, edge_index)) + state).reshape(-1, self.n, self.c)
        edges = torch.tensor(self.edges)
        x = torch.cat([x[:, edges[:, 0], :], x[:, edges[:, 1], :]], 2)
        x = F.leaky_relu(self.lin2(F.leaky_relu(self.lin1(x))))
        std = self.h_to_sigma(x).clamp(LOG_STD_MIN, LOG_STD_MAX).exp().squeeze(-1)
        mu = F.softplus(self.h_to_mu(x) + 1e-10).squeeze(-1)
        return Normal(mu, std)


class E2ECritic(nn.Module):
    def __init__(self, n: int, edges: list[tuple[int, int]], c: int = VR_FEATURES,
                 h: int = HIDDEN) -> None:
        super().__init__()
        self.n, self.c, self.edges = n, c, edges
        self.conv1 = GCNConv(c, c)
        self.lin1, self.lin2 = nn.Linear(2 * c + 1, h), nn.Linear(h, h)
        self.lin3 = nn.Linear(h, 1)

    def forward(self, state, edge_index, action):
        x = (F.relu(self.conv1(state, edge_index)) + state).reshape(-1, self.n, self.c)
        edges = torch.tensor(self.edges)
        x = torch.cat([x[:, edges[:, 0], :], x[:, edges[:, 1], :], action.unsqueeze(-1)], 2)
        x = F.leaky_relu(self.lin2(F.leaky_relu(self.lin1(x)))).sum(1)
        return self.lin3(x).squeeze(-1)


# -- supply chain (edge convolution, Dirichlet + Beta) -----------------------------------
class SCActor(nn.Module):
    def __init__(self, n: int, c: int = SC_FEATURES, h: int = HIDDEN, edge: int = 2) -> None:
        super().__init__()
        self.n, self.c, self.h = n, c, h
        self.conv1 = EdgeConv(c, edge, h)
        self.h_to_concentration = nn.Linear(c + h, 1)
        self.h_to_mu, self.h_to_sigma = nn.Linear(c + h, 1), nn.Linear(c + h, 1)

    def distributions(self, x, edge_index, edge_attr):
        x_pp = torch.cat([x, self.conv1(x, edge_index, edge_attr)], 1)
        x_pp = x_pp.reshape(-1, self.n, self.c + self.h)
        alpha = F.softplus(self.h_to_mu(x_pp[:, -1:]).reshape(-1) + 1e-20)
        beta = F.softplus(self.h_to_sigma(x_pp[:, -1:]).reshape(-1) + 1e-20)
        conc = F.softplus(self.h_to_concentration(x_pp) + 1e-10).squeeze(-1)
        return Dirichlet(conc + 1e-20), Beta(alpha + 1e-20, beta + 1e-20)


class SCCritic(nn.Module):
    def __init__(self, n: int, c: int = SC_FEATURES, h: int = HIDDEN, edge: int = 2) -> None:
        super().__init__()
        self.n, self.c, self.h = n, c, h
        self.conv1 = EdgeConv(c, edge, h)
        self.lin1, self.g_to_v = nn.Linear(c + h + 2, h), nn.Linear(h, 1)

    def forward(self, x, edge_index, edge_attr, action):
        x_pp = torch.cat([x, self.conv1(x, edge_index, edge_attr)], 1)
        x_pp = x_pp.reshape(-1, self.n, self.c + self.h)
        v = self.g_to_v(F.relu(self.lin1(torch.cat([x_pp, action], -1))))
        return v.sum(1).squeeze(-1)


class SCValue(nn.Module):
    def __init__(self, n: int, c: int = SC_FEATURES, h: int = HIDDEN, edge: int = 2) -> None:
        super().__init__()
        self.n, self.c, self.h = n, c, h
        self.conv1 = EdgeConv(c, edge, h)
        self.lin1, self.g_to_v = nn.Linear(c + h, h), nn.Linear(h, 1)

    def forward(self, x, edge_index, edge_attr):
        x_pp = torch.cat([x, self.conv1(x, edge_index, edge_attr)], 1)
        v = x_pp.reshape(-1, self.n, self.c + self.h).sum(1)
        return self.g_to_v(F.relu(self.lin1(v))).squeeze(-1)


class ResearchSupplyChainIQL(_TwinCritics):
    """``supply_chain_management/src/algos/IQL.py``'s update (and its actor's likelihood)."""

    def __init__(self, n: int, high: float) -> None:
        self.n, self.high = n, torch.tensor([high])
        super().__init__(SCActor(n), lambda: SCCritic(n), SCValue(n))
        self.gamma, self.quantile, self.temperature, self.clip_score = 0.99, 0.9, 3.0, 100.0

    def _log_prob(self, s, ei, ea, action):
        dist, beta = self.actor.distributions(s, ei, ea)
        order = (action[:, -1:, 1].squeeze(-1) / self.high).clamp(1e-6, 1 - 1e-6)
        return beta.log_prob(order) + dist.log_prob(action[:, :, 0])

    def bc_update(self, data: Collated) -> None:
        action = data.action.reshape(-1, self.n, 2)
        loss = -self._log_prob(data.x_s, data.edge_index_s, data.edge_attr_s, action).mean()
        self.opt["a"].zero_grad()
        loss.backward()
        self.opt["a"].step()

    def update(self, data: Collated) -> None:
        s, ei, ea = data.x_s, data.edge_index_s, data.edge_attr_s
        s2, ei2, ea2 = data.x_t, data.edge_index_t, data.edge_attr_t
        action = data.action.reshape(-1, self.n, 2)
        q1, q2 = self.critic1(s, ei, ea, action), self.critic2(s, ei, ea, action)
        target_v = self.vf(s2, ei2, ea2).detach()
        q_target = (data.reward + (1 - data.done) * self.gamma * target_v).detach()
        loss_q1, loss_q2 = F.mse_loss(q1, q_target), F.mse_loss(q2, q_target)
        q_targ = torch.min(self.critic1_target(s2, ei2, ea2, action),
                           self.critic2_target(s2, ei2, ea2, action)).detach()
        vf_pred = self.vf(s, ei, ea)
        err = q_targ - vf_pred
        vf_loss = (torch.where(err > 0, self.quantile, 1 - self.quantile) * err**2).mean()
        logp = self._log_prob(s, ei, ea, action)
        weights = torch.exp(err * self.temperature).clamp(max=self.clip_score).detach()
        loss_pi = -(logp * weights).mean()
        for key, loss in (("c1", loss_q1), ("c2", loss_q2), ("v", vf_loss)):
            self.opt[key].zero_grad()
            loss.backward()
            self.opt[key].step()
        self._update_targets()
        self._actor_step(lambda: loss_pi)


#: Actions sampled per proposal by the research code's supply-chain CQL (``num_random``).
SC_CQL_SAMPLES = 20


class ResearchSupplyChainCQL(_TwinCritics):
    """``supply_chain_management/src/algos/sac.py``'s ``SAC.update(conservative=True)``, the
    research code's supply-chain CQL (``main_offline.py --algo CQL``): α 0.3, critics
    clipped at 10, 20 sampled actions per proposal. Its ``compute_loss_q`` evaluates the
    conservative penalty (the batch repeated 20 times and collated again, the actor on
    ``s`` and ``s'``, six critic calls) but returns the TD losses alone, so the penalty's
    forward passes run every update and nothing is back-propagated through them; this
    re-implementation does the same."""

    def __init__(self, n: int, high: float) -> None:
        self.n, self.high = n, torch.tensor([high])
        super().__init__(SCActor(n), lambda: SCCritic(n))
        self.alpha, self.gamma, self.clip = 0.3, 0.99, 10.0

    def _act(self, x, edge_index, edge_attr):
        """The actor's reparameterised ``(shipments, production)`` action per node
        (``preprocess_act``: production on the warehouse, the last node) and its
        log-probability."""
        dist, beta = self.actor.distributions(x, edge_index, edge_attr)
        shares, order = dist.rsample(), beta.rsample()
        logp = beta.log_prob(order) + dist.log_prob(shares)
        production = torch.cat([torch.zeros(order.shape[0], self.n - 1),
                                (order * self.high).unsqueeze(-1)], -1)
        return torch.stack([shares, production], -1), logp

    def _penalty(self, data: Any, b: int) -> torch.Tensor:
        s = SC_CQL_SAMPLES
        d = Dirichlet(torch.ones(self.n))
        shares = d.sample((b * s,))
        random_log = d.log_prob(shares).view(b, s, 1)  # + log 1 for the uniform production
        production = torch.cat([torch.zeros(b * s, self.n - 1),
                                torch.rand(b * s, 1) * self.high], -1)
        random_a = torch.stack([shares, production], -1)
        temp = collate(split(data) * s)
        cur_a, cur_log = self._act(temp.x_s, temp.edge_index_s, temp.edge_attr_s)
        next_a, next_log = self._act(temp.x_t, temp.edge_index_t, temp.edge_attr_t)
        logs = (random_log, next_log.view(b, s, 1).detach(), cur_log.view(b, s, 1).detach())
        gaps = []
        for critic in (self.critic1, self.critic2):
            q = [critic(temp.x_s, temp.edge_index_s, temp.edge_attr_s, a).view(b, s, 1)
                 for a in (random_a, next_a, cur_a)]
            cat = torch.cat([qi - li for qi, li in zip(q, logs, strict=True)], 1)
            gaps.append(torch.logsumexp(cat, 1).mean())
        return torch.stack(gaps)

    def update(self, data: Any) -> None:
        s, ei, ea = data.x_s, data.edge_index_s, data.edge_attr_s
        s2, ei2, ea2 = data.x_t, data.edge_index_t, data.edge_attr_t
        action = data.action.reshape(-1, self.n, 2)
        b = action.shape[0]
        q1, q2 = self.critic1(s, ei, ea, action), self.critic2(s, ei, ea, action)
        with torch.no_grad():
            a2, logp2 = self._act(s2, ei2, ea2)
            q_targ = torch.min(self.critic1_target(s2, ei2, ea2, a2),
                               self.critic2_target(s2, ei2, ea2, a2))
            backup = data.reward + self.gamma * (1 - data.done) * (q_targ - self.alpha * logp2)
        loss_q1, loss_q2 = F.mse_loss(q1, backup), F.mse_loss(q2, backup)
        self._penalty(data, b)  # computed, never part of the returned losses
        self._critic_steps(loss_q1, loss_q2, self.clip)
        self._update_targets()

        def actor_loss() -> torch.Tensor:
            a, logp = self._act(s, ei, ea)
            q = torch.min(self.critic1(s, ei, ea, a), self.critic2(s, ei, ea, a))
            return (self.alpha * logp - q).mean()

        self._actor_step(actor_loss)


# ================================================================================ shapes
@dataclass
class Shape:
    """One row: both sides' learners and data."""

    name: str
    label: str
    research: Any
    research_step: Any
    ours: Any
    ours_data: dict[str, np.ndarray]
    replay: ReplayData | None


def _rng_data(size: int, n: int, features: int, actions: np.ndarray, seed: int = 0):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(size, n, features)).astype(np.float32)
    next_obs = rng.normal(size=(size, n, features)).astype(np.float32)
    rewards = rng.normal(size=size).astype(np.float32)
    terminals = np.zeros(size, bool)
    timeouts = np.zeros(size, bool)
    timeouts[19::20] = True
    return dict(observations=obs, next_observations=next_obs, actions=actions,
                rewards=rewards, terminals=terminals, timeouts=timeouts)


def _replay(data: dict[str, np.ndarray], edge_index: torch.Tensor, action: np.ndarray,
            edge_attr: torch.Tensor | None = None) -> ReplayData:
    samples = []
    for i in range(len(data["rewards"])):
        samples.append(PairData(
            torch.as_tensor(data["observations"][i]), edge_index,
            torch.as_tensor(data["next_observations"][i]), edge_index,
            torch.as_tensor(data["rewards"][i] * 0.01), torch.as_tensor(action[i]).reshape(-1),
            edge_attr, edge_attr, torch.as_tensor(float(data["terminals"][i])),
        ))
    return ReplayData(samples)


def vehicle_routing_shapes(rows: list[str]) -> list[Shape]:
    from ohio_opt.problems.vehicle_routing import agents as vra
    from ohio_opt.problems.vehicle_routing.scenario import load_scenario

    scenario = load_scenario("nyc_brooklyn")
    n = scenario.n_regions
    edge_index = torch.as_tensor(scenario.topology, dtype=torch.long)
    origins, destinations = scenario.edges
    pairs = [(int(o), int(d)) for o, d in zip(origins, destinations, strict=True)]
    settings = vra.AgentSettings(hidden=HIDDEN)
    size = 10_000
    rng = np.random.default_rng(1)
    shares = rng.dirichlet(np.ones(n), size).astype(np.float32)
    edge_shares = rng.uniform(0, 1, (size, len(pairs))).astype(np.float32)
    out = []

    def ours(kind: str, algo: str):
        learner = vra.make_learner(kind, algo, scenario, 0, settings)
        learner.config = _quiet(learner.config)
        return learner

    def shape(name: str, label: str, kind: str, algo: str, research, step: str, acts):
        if name not in rows:
            return
        learner = ours(kind, algo)
        encoded = learner.action_support.encode(acts, 0.0, 1.0).astype(np.float32)
        data = _rng_data(size, n, VR_FEATURES, encoded)
        replay = _replay(data, edge_index, acts)
        r = research()
        out.append(Shape(name, label, r, getattr(r, step), learner, data, replay))

    shape("vr-ohio-iql", "vehicle routing NYC, OHIO IQL (GCN, Dirichlet)", "OHIO", "IQL",
          lambda: ResearchIQL(VRActor(n), lambda: VRCritic(n), VRValue(n), n), "update",
          shares)
    shape("vr-ohio-bc", "vehicle routing NYC, OHIO BC (GCN, Dirichlet)", "OHIO", "BC",
          lambda: ResearchIQL(VRActor(n), lambda: VRCritic(n), VRValue(n), n), "bc_update",
          shares)
    shape("vr-ohio-cql", "vehicle routing NYC, OHIO CQL (α 0.3)", "OHIO", "CQL",
          lambda: ResearchCQL(n), "update", shares)
    shape("vr-e2e-iql", "vehicle routing NYC, E2E IQL (per-edge Gaussian)", "E2E", "IQL",
          lambda: ResearchIQL(E2EActor(n, pairs), lambda: E2ECritic(n, pairs), VRValue(n),
                              len(pairs), e2e=True), "update", edge_shares)
    shape("vr-e2e-bc", "vehicle routing NYC, E2E BC (per-edge Gaussian)", "E2E", "BC",
          lambda: ResearchIQL(E2EActor(n, pairs), lambda: E2ECritic(n, pairs), VRValue(n),
                              len(pairs), e2e=True), "bc_update", edge_shares)
    return out


def supply_chain_shapes(rows: list[str]) -> list[Shape]:
    from ohio_opt.problems.supply_chain import agents as sca
    from ohio_opt.problems.supply_chain.config import get_config
    from ohio_opt.rl import BC, CQL, IQL, BCConfig, CQLConfig, IQLConfig, NetworkConfig

    config = get_config("1W10S")
    n = config.n_nodes
    # The research code's graph: one edge warehouse -> store per store, features (travel
    # time, transport cost); node 0 (the warehouse) aggregates (flow="target_to_source").
    edge_index = torch.tensor([[i for i, _ in config.edges], [j for _, j in config.edges]])
    edge_attr = torch.tensor([[config.travel_time, config.transport_cost]] * len(config.edges),
                             dtype=torch.float32)
    size = 20_000
    rng = np.random.default_rng(2)
    goals = rng.uniform(-1, 1, (size, n)).astype(np.float32)
    research_act = np.stack([rng.dirichlet(np.ones(n), size),
                             rng.uniform(0, config.production_capacity, (size, n))], -1)
    research_act = research_act.astype(np.float32)
    net = NetworkConfig(encoder="mpnn", hidden_dims=(HIDDEN, HIDDEN), graph_hidden_dim=HIDDEN)
    out = []
    specs = [
        ("sc-iql", "supply chain 1W10S, OHIO IQL (MPNN + 2 × 256, the example's)", IQL, net,
         "update"),
        ("sc-bc", "supply chain 1W10S, OHIO BC (MPNN + 2 × 256, the example's)", BC, net,
         "bc_update"),
        ("sc-cql", "supply chain 1W10S, OHIO CQL (MPNN + 2 × 256, the example's; no peer "
         "here: sc-ec-cql times the research code's CQL)", CQL, net, None),
        ("sc-ec-iql", "supply chain 1W10S, OHIO IQL (edge conv + 1 × 256, the domain's "
         "edgeconv option)", IQL, "edgeconv", "update"),
        ("sc-ec-bc", "supply chain 1W10S, OHIO BC (edge conv + 1 × 256, the domain's "
         "edgeconv option)", BC, "edgeconv", "bc_update"),
        ("sc-ec-cql", "supply chain 1W10S, OHIO CQL (edge conv + 1 × 256, the domain's "
         f"edgeconv option; {SC_CQL_SAMPLES} sampled actions per proposal and critics clipped "
         "at 10 on both sides; the research code's penalty is not back-propagated, ours is)",
         CQL, "edgeconv", "update"),
        ("sc-rc-iql", "supply chain 1W10S, OHIO IQL (the research code's networks: heads on "
         "the edge conv, value on the node sum)", IQL, "research", "update"),
        ("sc-rc-bc", "supply chain 1W10S, OHIO BC (the research code's actor: heads on the "
         "edge conv)", BC, "research", "bc_update"),
    ]
    for name, label, cls, network, step in specs:
        if name not in rows:
            continue
        if network == "edgeconv":
            # The supply chain's edge-convolution option (agents.offline_network): one
            # edge convolution of 2 x 256 whose sum is appended to the node's features,
            # then one per-node layer of 256 (actor, critic) or the concatenated nodes
            # into 256 (value function).
            network = sca.offline_network(HIDDEN, "edgeconv")
        elif network == "research":
            # Exactly the research code's networks: the actor's heads straight on the
            # edge convolution's output, the value function on the node sum.
            network = NetworkConfig(encoder="edgeconv", hidden_dims=(HIDDEN,),
                                    graph_hidden_dim=HIDDEN, actor_hidden_dims=(),
                                    pool_nodes=True)
        if cls is IQL:
            cfg = IQLConfig(network=network, batch_size=BATCH, reward_scale=0.1,
                            discount=0.99, head="gaussian")
        elif cls is CQL and step is not None:
            # The research code's supply-chain CQL: α 0.3, critics clipped at 10, 20 actions
            # per proposal.
            cfg = CQLConfig(network=network, batch_size=BATCH, reward_scale=0.1,
                            discount=0.99, num_sampled_actions=SC_CQL_SAMPLES,
                            conservative_weight=1.0, initial_temperature=0.3,
                            autotune_temperature=False, grad_clip_norm=10.0)
        elif cls is CQL:
            cfg = CQLConfig(network=network, batch_size=BATCH, reward_scale=0.1,
                            discount=0.99, num_sampled_actions=SAMPLES)
        else:
            cfg = BCConfig(network=network, batch_size=BATCH, loss="mse", head="deterministic")
        learner = cls(_quiet(cfg), (n, SC_FEATURES), (n,), graph=sca.rl_graph(config))
        data = _rng_data(size, n, SC_FEATURES, goals)
        if step is None:
            out.append(Shape(name, label, None, None, learner, data, None))
            continue
        replay = _replay(data, edge_index, research_act, edge_attr)
        research = ResearchSupplyChainCQL if cls is CQL else ResearchSupplyChainIQL
        r = research(n, float(config.production_capacity))
        out.append(Shape(name, label, r, getattr(r, step), learner, data, replay))
    return out


def _quiet(config):
    import dataclasses

    return dataclasses.replace(config, log_interval=10**9)


# ================================================================================ timing
def matmul_gflops(rows: int, n: int, k: int, repeats: int) -> float:
    """Best float32 ``(rows x k) @ (k x n)`` rate per second of this process's CPU time."""
    a, b = torch.randn(rows, k), torch.randn(k, n)
    for _ in range(2):
        a @ b
    best = float("inf")
    for _ in range(5):
        t = time.process_time()
        for _ in range(repeats):
            a @ b
        best = min(best, (time.process_time() - t) / repeats)
    return 2.0 * rows * n * k / best / 1e9


def time_research(shape: Shape, steps: int) -> tuple[float, float]:
    """Updates per second of wall-clock time and of this process's CPU time."""
    t, c = time.perf_counter(), time.process_time()
    for _ in range(steps):
        shape.research_step(shape.replay.sample_batch(BATCH))
    return steps / (time.perf_counter() - t), steps / (time.process_time() - c)


def time_ours(shape: Shape, steps: int) -> tuple[float, float]:
    t, c = time.perf_counter(), time.process_time()
    shape.ours.fit(shape.ours_data, steps, progress=False)
    return steps / (time.perf_counter() - t), steps / (time.process_time() - c)


def count_flops(fn) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return float(counter.get_total_flops())


ROWS = ("vr-ohio-iql", "vr-ohio-bc", "vr-ohio-cql", "vr-e2e-iql", "vr-e2e-bc", "sc-iql",
        "sc-bc", "sc-cql", "sc-ec-iql", "sc-ec-bc", "sc-ec-cql", "sc-rc-iql", "sc-rc-bc")
#: Ratios the benchmark checks: IQL and BC at least 2x the research code, CQL 1.8x.
TARGET_RATIO = {"iql": 2.0, "bc": 2.0, "cql": 1.8}
#: Rows with their own target: the supply chain's default layer, IQL and CQL at 1.5x.
ROW_TARGET = {"sc-ec-iql": 1.5, "sc-ec-cql": 1.5}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20, help="timed updates per run "
                        "(CQL rows run a quarter of them)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed updates first")
    parser.add_argument("--repeats", type=int, default=3, help="alternations; best kept")
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=ROWS)
    parser.add_argument("--pyg", default=None, metavar="PATH",
                        help="run the research side on torch_geometric installed under PATH "
                             "(pip install --target PATH torch-geometric)")
    args = parser.parse_args()
    research_impl = "plain-torch re-implementation"
    if args.pyg:
        research_impl = f"torch_geometric {use_pyg(args.pyg)}"
    torch.set_num_threads(1)
    random.seed(0)
    torch.manual_seed(0)
    peak = matmul_gflops(2048, 2048, 2048, 3)
    layer = matmul_gflops(43_400, HIDDEN, HIDDEN, 3)
    small = matmul_gflops(1400, HIDDEN, HIDDEN, 20)
    print(f"torch {torch.__version__}, 1 thread, batch {BATCH}, width {HIDDEN}, {SAMPLES} "
          f"sampled actions per CQL proposal, load average {os.getloadavg()[0]:.2f}")
    print(f"float32 matmul per CPU second: {peak:.1f} GFLOP/s at 2048^3, {layer:.1f} at "
          f"43,400 x 256 x 256 (the CQL critic's widest layer, one critic), {small:.1f} at "
          f"1,400 x 256 x 256 (one per-node layer of one network at batch 100)")
    print(f"research code: {research_impl}\n")
    print("rates: updates per second of wall-clock time, best of the alternations; cpu "
          "ratio: the same per second of each side's CPU time (less disturbed by other load "
          "on the machine); GFLOP/s: ours per CPU second; ceiling: the ratio ours would "
          "reach if every FLOP of its update ran at the 2048^3 matmul rate\n")
    header = ("| shape / algorithm | research code /s | ohio-opt /s | ratio | research cpu /s "
              "| ohio-opt cpu /s | cpu ratio | target | research GFLOP/upd | ours GFLOP/upd | "
              "ours GFLOP/s | % of 2048^3 rate | ceiling |")
    print(header)
    print("|---" * 13 + "|")
    shapes = vehicle_routing_shapes(args.rows) + supply_chain_shapes(args.rows)
    verdicts: list[str] = []
    for shape in sorted(shapes, key=lambda s: args.rows.index(s.name)):
        steps = max(2, args.steps // 4) if shape.name.endswith("cql") else args.steps
        has_research = shape.research is not None
        research_flops = count_flops(
            lambda s=shape: s.research_step(s.replay.sample_batch(BATCH))
        ) if has_research else float("nan")
        shape.ours.fit(shape.ours_data, args.warmup, progress=False)
        buffer = shape.ours.make_buffer(shape.ours_data)
        sampled = buffer.sample(BATCH, shape.ours.generator)
        ours_flops = count_flops(
            lambda s=shape, b=sampled: s.ours._update(s.ours._prepare_sampled(b)))
        for _ in range(args.warmup * has_research):
            shape.research_step(shape.replay.sample_batch(BATCH))
        theirs = theirs_cpu = 0.0 if has_research else float("nan")
        ours = ours_cpu = 0.0
        for _ in range(args.repeats):
            if has_research:
                wall, cpu = time_research(shape, steps)
                theirs, theirs_cpu = max(theirs, wall), max(theirs_cpu, cpu)
            wall, cpu = time_ours(shape, steps)
            ours, ours_cpu = max(ours, wall), max(ours_cpu, cpu)
        ratio, cpu_ratio = ours / theirs, ours_cpu / theirs_cpu
        target = ROW_TARGET.get(shape.name, TARGET_RATIO.get(shape.name.rsplit("-", 1)[-1]))
        target = target if has_research else None
        met = "–" if target is None else (
            f"≥ {target:g}× {'met' if min(ratio, cpu_ratio) >= target else 'NOT met'}")
        achieved = ours_flops * ours_cpu / 1e9
        ceiling = peak * 1e9 / ours_flops / theirs_cpu
        kernels = None
        if target is not None and min(ratio, cpu_ratio) < target <= ceiling:
            kernels = matmul_kernel_ms(shape, steps)
        verdicts.append(_verdict(shape, target, ratio, cpu_ratio, ceiling,
                                 100 * achieved / peak, kernels, 1e3 / theirs_cpu))
        print(f"| {shape.label} | {_num(theirs)} | {_num(ours)} | {_num(ratio, '×')} | "
              f"{_num(theirs_cpu)} | {_num(ours_cpu)} | {_num(cpu_ratio, '×')} | {met} | "
              f"{_num(research_flops / 1e9)} | {ours_flops / 1e9:.2f} | {achieved:.1f} | "
              f"{100 * achieved / peak:.0f} % | "
              f"{_num(ceiling, '×')} |", flush=True)
    print("\nverdicts (the lower of the wall and cpu ratios against the target; ceiling: "
          "the ratio at the 2048^3 matmul rate for every FLOP of ours):")
    for line in verdicts:
        print(line)


def matmul_kernel_ms(shape: Shape, steps: int) -> tuple[float, float]:
    """Milliseconds per update of ours spent in matmul kernels, and in all operators
    (``torch.profiler`` self times over ``steps`` updates through ``fit``)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        shape.ours.fit(shape.ours_data, steps, progress=False)
    events = prof.key_averages()
    matmuls = {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::baddbmm_"}
    kernel = sum(e.self_cpu_time_total for e in events if e.key in matmuls)
    total = sum(e.self_cpu_time_total for e in events)
    return kernel / steps / 1e3, total / steps / 1e3


def _verdict(shape: Shape, target: float | None, ratio: float, cpu_ratio: float,
             ceiling: float, percent: float, kernels: tuple[float, float] | None = None,
             research_ms: float = float("nan")) -> str:
    """One line per row: target met, or not met with the measured ceiling (and, where
    that ceiling allows the target, the ratio at which ours' own matmul kernels alone
    would run, measured with the profiler)."""
    name = shape.name
    if target is None:
        return (f"- {name}: no target (no comparable research-code update); ours at "
                f"{percent:.0f} % of the 2048^3 matmul rate")
    got = min(ratio, cpu_ratio)
    if got >= target:
        return f"- {name}: ≥ {target:g}× met ({got:.2f}×)"
    why = (f"the FLOP ceiling is {ceiling:.3f}×, below the target: ours needs fewer "
           "FLOPs, not faster kernels" if ceiling < target else
           f"ceiling {ceiling:.2f}× at the matmul rate; ours runs at {percent:.0f} % of it")
    if kernels is not None:
        bound = research_ms / kernels[0]
        why += (f"; its matmul kernels alone take {kernels[0]:.2f} of its {kernels[1]:.2f} "
                f"ms per update (profiled), {bound:.2f}× with no other work"
                + (" (below the target: the layers' shapes, narrow or cache-cold, keep the "
                   "kernels under the 2048^3 rate)" if bound < target else ""))
    return f"- {name}: ≥ {target:g}× NOT met ({got:.2f}×): {why}"


def _num(value: float, unit: str = "") -> str:
    return "–" if value != value else f"{value:.3g}{unit}"


if __name__ == "__main__":
    main()
