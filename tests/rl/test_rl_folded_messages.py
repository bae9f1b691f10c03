"""Critics, value functions and actors on an edge convolution fold the message MLP's second
layer into the layer that reads the features (``EdgeConvLayer.linear``): the same values,
gradients and IQL / CQL updates as layer by layer, on a fixed seed."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from rl_helpers import star_graph

from ohio_opt.rl import CQL, IQL, CQLConfig, IQLConfig, NetworkConfig
from ohio_opt.rl.networks import EdgeConvLayer, make_critic, make_value_function
from ohio_opt.rl.policies import Actor

N_NODES, FEATURES, BATCH = 5, 3, 7




def network(pool_nodes: bool = False, hidden: tuple[int, ...] = (8,)) -> NetworkConfig:
    return NetworkConfig(encoder="edgeconv", hidden_dims=hidden, graph_hidden_dim=6,
                         pool_nodes=pool_nodes)


def _outputs_and_grads(module, fn):
    out = fn()
    grads = torch.autograd.grad(out.square().sum(), list(module.parameters()),
                                allow_unused=True)
    return out, grads


def _assert_same(module, fn):
    assert module.fold_messages
    folded, folded_grads = _outputs_and_grads(module, fn)
    module.fold_messages = False
    plain, plain_grads = _outputs_and_grads(module, fn)
    torch.testing.assert_close(folded, plain, rtol=1e-5, atol=1e-6)
    for got, want in zip(folded_grads, plain_grads, strict=True):
        if want is None:
            assert got is None
        else:
            torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("hidden", [(8,), (8, 8)])
def test_per_node_critic_folds_data_and_sampled_actions(hidden):
    torch.manual_seed(0)
    critic = make_critic((N_NODES, FEATURES), (N_NODES, 2), network(hidden=hidden), 2,
                         star_graph())
    obs = torch.randn(BATCH, N_NODES, FEATURES)
    actions = torch.randn(BATCH, N_NODES, 2)
    _assert_same(critic, lambda: critic(obs, actions))
    critic.fold_messages = True
    sampled = torch.randn(BATCH, 4, N_NODES, 2)
    _assert_same(critic, lambda: critic(obs, sampled))
    critic.fold_messages = True
    with torch.no_grad():
        _assert_no_grad_same(critic, lambda: critic(obs, sampled, detach_params=True))


def _assert_no_grad_same(module, fn):
    folded = fn()
    module.fold_messages = False
    torch.testing.assert_close(folded, fn(), rtol=1e-5, atol=1e-6)


def test_pooled_critic_and_value_fold_on_the_node_sum():
    torch.manual_seed(1)
    critic = make_critic((N_NODES, FEATURES), (3,), network(pool_nodes=True), 2,
                         star_graph())
    obs = torch.randn(BATCH, N_NODES, FEATURES)
    _assert_same(critic, lambda: critic(obs, torch.randn(BATCH, 3, generator=_gen())))
    critic.fold_messages = True
    _assert_same(critic, lambda: critic(obs, torch.randn(BATCH, 4, 3, generator=_gen())))
    value = make_value_function((N_NODES, FEATURES), network(pool_nodes=True), 1,
                                star_graph())
    _assert_same(value, lambda: value(obs))


def _gen() -> torch.Generator:
    return torch.Generator().manual_seed(3)


def test_value_on_concatenated_nodes_does_not_fold():
    value = make_value_function((N_NODES, FEATURES), network(), 1, star_graph())
    assert not value.fold_messages


@pytest.mark.parametrize("head", ["gaussian", "dirichlet"])
def test_actor_with_a_trunk_folds_into_its_first_layer(head):
    torch.manual_seed(2)
    actor = Actor((N_NODES, FEATURES), (N_NODES,), network(hidden=(8, 8)), head,
                  star_graph())
    obs = torch.randn(BATCH, N_NODES, FEATURES)
    _assert_same(actor, lambda: actor.raw(obs))


def test_wide_reading_layer_runs_layer_by_layer():
    """Above ``B n`` output columns folding costs more FLOPs: the layer-by-layer path."""
    torch.manual_seed(4)
    layer = EdgeConvLayer(1, FEATURES, 6, star_graph())
    h = torch.randn(1, 1, N_NODES, FEATURES)
    w = torch.randn(1, FEATURES + 6, 2 * N_NODES)
    b = torch.randn(1, 1, 2 * N_NODES)
    want = torch.baddbmm(b, layer(h).reshape(1, N_NODES, -1), w).view(1, 1, N_NODES, -1)
    torch.testing.assert_close(layer.linear(h, w, b), want)
    folded = layer.linear(torch.randn(1, 3, N_NODES, FEATURES), w, b)  # 15 rows: folded
    assert folded.shape == (1, 3, N_NODES, 2 * N_NODES)


def _dataset(rng: np.random.Generator, size: int, actions: np.ndarray) -> dict:
    obs = rng.normal(size=(size, N_NODES, FEATURES)).astype(np.float32)
    return dict(observations=obs, actions=actions.astype(np.float32),
                rewards=rng.normal(size=size).astype(np.float32),
                next_observations=rng.normal(size=obs.shape).astype(np.float32),
                terminals=np.zeros(size, bool), timeouts=np.zeros(size, bool))


def _set_fold(learner, fold: bool) -> None:
    for name in ("actor", "critic", "critic_target", "value"):
        module = getattr(learner, name, None)
        if module is not None and hasattr(module, "fold_messages"):
            module.fold_messages = fold and module.encoder.folds_messages and (
                name == "actor" or module.per_node or module.pool_nodes)


@pytest.mark.parametrize("algo", ["IQL", "CQL"])
def test_fixed_seed_fit_gives_the_same_losses_folded_or_not(algo):
    rng = np.random.default_rng(5)
    size = 64
    if algo == "IQL":
        config = IQLConfig(network=network(), batch_size=16, log_interval=1)
        actions = rng.normal(size=(size, N_NODES, 2))
        cls = IQL
    else:
        config = CQLConfig(network=network(), batch_size=16, log_interval=1,
                           num_sampled_actions=3)
        actions = rng.uniform(-0.9, 0.9, (size, N_NODES, 2))
        cls = CQL
    data = _dataset(rng, size, actions)
    histories, params = [], []
    for fold in (True, False):
        learner = cls(config, (N_NODES, FEATURES), (N_NODES, 2), graph=star_graph())
        _set_fold(learner, fold)
        assert learner.critic.fold_messages is fold
        histories.append(learner.fit(data, 4, progress=False))
        params.append([p.detach().clone() for p in learner.critic.parameters()])
    for got, want in zip(*histories, strict=True):
        assert got.keys() == want.keys()
        for key in got:
            assert got[key] == pytest.approx(want[key], rel=1e-4, abs=1e-5), key
    for got, want in zip(*params, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
