"""Observation features that are constant in the training data still reach the network.

A store capacity that is 15 on every training row and 10 at deployment (the supply chain's
CAP row) must be seen by the learner: standardising it to 0 on the data gave its weights no
gradient, so the network never learnt a response to it. Constant features are scaled (by
``max(|value|, 1)``) but not centred; varying features are standardised as before.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from rl_helpers import TinyDataset

from ohio_opt.rl import BC, BCConfig, Graph, NetworkConfig
from ohio_opt.rl.utils import ObservationNormalizer

CAPACITY, CAP = 15.0, 10.0


def _observations(n: int = 400, seed: int = 0) -> np.ndarray:
    """Columns: varying, a capacity constant at 15, a constant 0, varying, a constant -0.25."""
    rng = np.random.default_rng(seed)
    return np.stack([rng.normal(3.0, 2.0, n), np.full(n, CAPACITY), np.zeros(n),
                     rng.normal(-1.0, 0.5, n), np.full(n, -0.25)], axis=1)


def _previous_statistics(obs: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """The statistics of the varying columns as they were always computed (float64 mean
    and unbiased std, stored as float32)."""
    x = torch.as_tensor(obs, dtype=torch.float64)
    return x.mean(0).float(), x.std(0).float()


def test_constant_columns_are_scaled_not_centred_varying_ones_as_before():
    obs = _observations()
    norm = ObservationNormalizer((5,))
    norm.fit(obs)
    mean, std = _previous_statistics(obs)
    varying = [0, 3]
    # Varying columns: byte-identical statistics.
    assert torch.equal(norm.mean[varying], mean[varying])
    assert torch.equal(norm.std[varying], std[varying])
    # Constant columns: mean 0, scale max(|value|, 1).
    assert torch.equal(norm.mean[[1, 2, 4]], torch.zeros(3))
    assert torch.equal(norm.std[[1, 2, 4]], torch.tensor([CAPACITY, 1.0, 1.0]))
    out = norm(torch.as_tensor(obs, dtype=torch.float32))
    # On the data the capacity is 1 (not 0), the constant 0 stays 0, -0.25 stays raw.
    assert torch.equal(out[:, 1], torch.ones(len(obs)))
    assert torch.equal(out[:, 2], torch.zeros(len(obs)))
    assert torch.equal(out[:, 4], torch.full((len(obs),), -0.25))
    # The reduced capacity keeps its ratio to the training value.
    shifted = norm(torch.tensor([[3.0, CAP, 0.0, -1.0, -0.25]]))
    torch.testing.assert_close(shifted[0, 1], torch.tensor(CAP / CAPACITY))


def test_pooled_node_statistics_keep_a_feature_constant_over_nodes_and_rows():
    rng = np.random.default_rng(1)
    obs = rng.normal([1.0, -2.0, 0.0], [0.5, 3.0, 1.0], (300, 4, 3))
    obs[..., 2] = CAPACITY  # every node, every row
    obs[:, 0, 0] = 7.0  # constant at one node only: the pooled feature still varies
    norm = ObservationNormalizer((4, 3), statistics="feature")
    norm.fit(obs)
    mean, std = _previous_statistics(obs.reshape(-1, 3))
    assert torch.equal(norm.mean[:2], mean[:2]) and torch.equal(norm.std[:2], std[:2])
    assert float(norm.mean[2]) == 0.0 and float(norm.std[2]) == CAPACITY
    out = norm(torch.as_tensor(obs, dtype=torch.float32))
    assert torch.equal(out[..., 2], torch.ones(300, 4))


def _dataset(obs: np.ndarray, seed: int = 0) -> TinyDataset:
    rng = np.random.default_rng(seed)
    n = len(obs)
    flat = obs.reshape(n, -1)
    actions = np.tanh(flat[:, :1] - 0.5 * flat[:, 3:4]) * np.ones((1, 2))
    if obs.ndim == 3:
        actions = np.tanh(obs[..., 0] - 0.5 * obs[..., 1])
    ends = np.zeros(n, bool)
    ends[19::20] = True
    return TinyDataset(
        observations=obs.astype(np.float32), actions=actions.astype(np.float32),
        rewards=rng.normal(size=n).astype(np.float32),
        next_observations=obs.astype(np.float32), terminals=np.zeros(n, bool),
        timeouts=ends)


def test_bc_learns_a_weight_for_a_constant_feature_and_responds_to_its_shift():
    obs = _observations(256)
    bc = BC(BCConfig(network=NetworkConfig(hidden_dims=(16, 16)), batch_size=32),
            (5,), (2,))
    first = bc.actor.trunk.layers[0]  # an ensemble of one: weight (1, inputs, width)
    assert first.weight.shape[:2] == (1, 5)
    before = first.weight.detach()[0].clone()
    bc.fit(_dataset(obs), 40, progress=False)
    after = first.weight.detach()[0]
    # The capacity's weights learnt (its normalised input is 1, not 0); the constant-0
    # column's did not (no input, no gradient): the check can tell the two apart.
    assert not torch.equal(after[1], before[1])
    assert torch.equal(after[2], before[2])
    # A reduced capacity at deployment changes the action.
    probe = obs[:8].astype(np.float32)
    cap = probe.copy()
    cap[:, 1] = CAP
    assert not np.allclose(bc.act(probe), bc.act(cap))


def _ring(n: int) -> Graph:
    adj = np.zeros((n, n))
    for i in range(n):
        adj[i, (i + 1) % n] = adj[(i + 1) % n, i] = 1.0
    return Graph(adj, np.ones((n, n, 2)))


@pytest.mark.parametrize("encoder", ["mlp", "mpnn", "edgeconv"])
def test_a_constant_node_feature_is_not_invisible_to_the_learner(encoder):
    """Trained with a capacity column of 15 everywhere, or with that column 0 everywhere,
    the same seed must give different networks: were the constant standardised to 0, the
    two datasets would be one to the learner (it could not know the feature exists)."""
    n_nodes = 4
    rng = np.random.default_rng(2)
    obs = rng.normal(size=(160, n_nodes, 3))
    with_capacity, blind = obs.copy(), obs.copy()
    with_capacity[..., 2] = CAPACITY
    blind[..., 2] = 0.0
    net = NetworkConfig(encoder=encoder, hidden_dims=(8, 8), graph_hidden_dim=8)
    graph = None if encoder == "mlp" else _ring(n_nodes)
    learners = []
    for data in (with_capacity, blind):
        bc = BC(BCConfig(network=net, batch_size=16, seed=3), (n_nodes, 3), (n_nodes,),
                graph=graph)
        bc.fit(_dataset(data), 30, progress=False)
        learners.append(bc)
    trained, untouched = learners
    differs = [not torch.equal(a, b) for a, b in zip(
        trained.actor.state_dict().values(), untouched.actor.state_dict().values(),
        strict=True)]
    assert any(differs)
    # A capacity that drops at deployment reaches the output.
    probe = with_capacity[:6].astype(np.float32)
    cap = probe.copy()
    cap[:, 1:, 2] = CAP
    assert not np.allclose(trained.act(probe), trained.act(cap))


def test_a_checkpoint_with_the_previous_statistics_loads_unchanged(tmp_path):
    """Checkpoints written before this change hold mean = the constant and std =
    max(|mean|, 1) for constant columns; they load as they are, so their networks see the
    inputs they were trained on, and a fresh fit gives the new statistics."""
    obs = _observations(128)
    bc = BC(BCConfig(network=NetworkConfig(hidden_dims=(8,)), batch_size=16), (5,), (2,))
    bc.fit(_dataset(obs), 5, progress=False)
    state = bc.state_dict()
    mean, std = _previous_statistics(obs)
    constant = torch.tensor([False, True, True, False, True])
    old_std = torch.where(constant, mean.abs().clamp_min(1.0), std)
    state["normalizer"] = {"mean": mean.clone(), "std": old_std.clone()}
    path = tmp_path / "previous.pt"
    torch.save(state, path)
    old = BC.from_checkpoint(path)
    assert torch.equal(old.normalizer.mean, mean) and torch.equal(old.normalizer.std, old_std)
    out = old.normalizer(torch.as_tensor(obs, dtype=torch.float32))
    assert torch.equal(out[:, 1], torch.zeros(len(obs)))  # as it was trained
    # The new fit differs from the stored one only in the constant columns' means.
    assert torch.equal(bc.normalizer.std, old_std)
    assert torch.equal(bc.normalizer.mean[~constant], mean[~constant])
    assert torch.equal(bc.normalizer.mean[constant], torch.zeros(3))
