"""An actor whose head sits straight on an edge convolution folds the message MLP's
second layer into the head: the same outputs, gradients and BC updates as layer by layer."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from rl_helpers import star_graph

from ohio_opt.rl import BC, BCConfig, NetworkConfig
from ohio_opt.rl.policies import Actor

N_NODES, FEATURES = 5, 3




def research_network(actor_hidden_dims: tuple[int, ...] = ()) -> NetworkConfig:
    return NetworkConfig(encoder="edgeconv", hidden_dims=(8,), graph_hidden_dim=6,
                         actor_hidden_dims=actor_hidden_dims)


@pytest.mark.parametrize("head", ["deterministic", "dirichlet", "beta"])
def test_folded_head_equals_the_layer_by_layer_actor(head):
    torch.manual_seed(0)
    actor = Actor((N_NODES, FEATURES), (N_NODES,), research_network(), head,
                  star_graph(), capacity=3.0)
    assert actor.fold_messages
    obs = torch.randn(7, N_NODES, FEATURES)
    folded = actor.raw(obs)
    grads = torch.autograd.grad(folded.square().sum(), list(actor.parameters()))
    actor.fold_messages = False
    plain = actor.raw(obs)
    plain_grads = torch.autograd.grad(plain.square().sum(), list(actor.parameters()))
    assert folded.shape == plain.shape == (7, N_NODES, actor.head.n_params)
    torch.testing.assert_close(folded, plain, rtol=1e-5, atol=1e-6)
    for got, want in zip(grads, plain_grads, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)


def test_actor_without_an_edge_convolution_does_not_fold():
    network = NetworkConfig(encoder="mpnn", hidden_dims=(8,), graph_hidden_dim=6,
                            actor_hidden_dims=())
    actor = Actor((N_NODES, FEATURES), (N_NODES,), network, "deterministic", star_graph())
    assert not actor.fold_messages
    # With a trunk it folds into the trunk's first layer (test_rl_folded_messages.py).
    assert Actor((N_NODES, FEATURES), (N_NODES,), research_network((8,)), "deterministic",
                 star_graph()).fold_messages


@pytest.mark.parametrize(("loss", "head"), [("mse", "deterministic"), ("nll", "dirichlet")])
def test_bc_update_with_the_folded_head_equals_the_layer_by_layer_update(loss, head):
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(64, N_NODES, FEATURES)).astype(np.float32)
    actions = (rng.dirichlet(np.ones(N_NODES), 64) if head == "dirichlet"
               else rng.uniform(-0.9, 0.9, (64, N_NODES))).astype(np.float32)
    batch = dict(observations=obs, actions=actions, rewards=np.zeros(64, np.float32),
                 next_observations=obs, terminals=np.zeros(64, np.float32))
    config = BCConfig(network=research_network(), batch_size=64, loss=loss, head=head,
                      normalize_observations=False)
    learners = [BC(config, (N_NODES, FEATURES), (N_NODES,), graph=star_graph())
                for _ in range(2)]
    learners[1].actor.fold_messages = False
    assert learners[0].actor.fold_messages
    for _ in range(3):
        metrics = [learner.update(batch) for learner in learners]
        assert metrics[0]["actor/bc_loss"] == pytest.approx(metrics[1]["actor/bc_loss"],
                                                            rel=1e-5)
    for (name, got), want in zip(learners[0].actor.named_parameters(),
                                 learners[1].actor.parameters(), strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6, msg=name)
