"""Ensemble layers, graph encoders, per-node critics and graph-structured training."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from rl_helpers import make_dataset

from ohio_opt.errors import InputError
from ohio_opt.rl import (
    BC,
    CQL,
    IQL,
    SAC,
    BCConfig,
    CQLConfig,
    Graph,
    IQLConfig,
    NetworkConfig,
    SACConfig,
    networks,
)
from ohio_opt.rl.networks import (
    EdgeConvLayer,
    EnsembleLinear,
    GCNLayer,
    MPNNLayer,
    make_critic,
    normalized_adjacency,
)
from ohio_opt.rl.policies import Actor

N_NODES, FEATURES = 5, 3


def ring_graph(edge_features: bool = True) -> Graph:
    adj = np.zeros((N_NODES, N_NODES))
    for i in range(N_NODES):
        adj[i, (i + 1) % N_NODES] = adj[(i + 1) % N_NODES, i] = 1.0
    ef = np.random.default_rng(0).uniform(size=(N_NODES, N_NODES, 2)) if edge_features else None
    return Graph(adj, ef)


def permuted(graph: Graph, perm: np.ndarray) -> Graph:
    ef = None if graph.edge_features is None else graph.edge_features[perm][:, perm]
    return Graph(graph.adjacency[perm][:, perm], ef)


def weights(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """Parameters only: graph buffers (adjacency, edge lists) stay each module's own."""
    return dict(module.named_parameters())


def test_ensemble_linear_equals_separate_layers():
    layer = EnsembleLinear(3, 4, 5)
    x = torch.randn(3, 7, 4)
    out = layer(x)
    for e in range(3):
        torch.testing.assert_close(out[e], x[e] @ layer.weight[e] + layer.bias[e])
    shared = torch.randn(7, 4)
    torch.testing.assert_close(layer.shared(shared), layer(shared.expand(3, 7, 4)))
    with pytest.raises(InputError, match="shared"):
        layer(torch.randn(2, 7, 4))


def _op_flops(fn) -> dict[str, int]:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return {str(op).split(".")[1]: n for op, n in counter.get_flop_counts()["Global"].items()}


@pytest.mark.parametrize("out_features", [1, 3, 9])
def test_narrow_ensemble_outputs_run_one_matmul_per_member(out_features):
    torch.manual_seed(0)
    layer = EnsembleLinear(2, 6, out_features)
    x = torch.randn(2, 11, 6, requires_grad=True)
    weight = torch.randn(2, 11, out_features)

    def loss():
        (layer(x) * weight).sum().backward()

    ops = _op_flops(loss)
    # Width 1 to NARROW_OUTPUT: addmm / mm per member (torch's bmm is slow there).
    narrow = out_features <= networks.NARROW_OUTPUT
    assert ("bmm" not in ops and "baddbmm" not in ops) == narrow, ops
    grads = (x.grad.clone(), layer.weight.grad.clone(), layer.bias.grad.clone())
    x.grad = layer.weight.grad = layer.bias.grad = None
    (torch.baddbmm(layer.bias, x, layer.weight) * weight).sum().backward()
    for got, want in zip(grads, (x.grad, layer.weight.grad, layer.bias.grad), strict=True):
        torch.testing.assert_close(got, want)
    # Under autocast a narrow layer runs in bfloat16 like every other layer.
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert layer(x).dtype == torch.bfloat16
    f64 = dict(dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        networks._MemberwiseLinear.apply,
        (torch.randn(2, 5, 4, **f64), torch.randn(2, 4, 2, **f64), torch.randn(2, 1, 2, **f64)),
    )
    # A bias per row (the edge convolution's degree-weighted bias) gets its own gradient.
    assert torch.autograd.gradcheck(
        networks._MemberwiseLinear.apply,
        (torch.randn(2, 5, 4, **f64), torch.randn(2, 4, 2, **f64), torch.randn(2, 5, 2, **f64)),
    )


@pytest.mark.parametrize("kind", ["gcn", "edgeconv"])
def test_per_node_critic_applies_its_output_layer_once_per_state(kind):
    torch.manual_seed(0)
    config = NetworkConfig(encoder=kind, hidden_dims=(8, 7), graph_hidden_dim=6)
    critic = make_critic((N_NODES, FEATURES), (N_NODES,), config, 2, ring_graph())
    obs, act = torch.randn(4, N_NODES, FEATURES), torch.rand(4, N_NODES)
    q = critic(obs, act)
    # The per-node MLP written out node by node, its outputs summed.
    feats = critic.encoder(obs)
    expected = torch.zeros(2, 4)
    for node in range(N_NODES):
        x = torch.cat([feats[:, :, node], act[:, node].expand(2, 4)[..., None]], -1)
        x = torch.relu(critic.input_layer(x))
        for layer in critic.trunk.layers:
            x = torch.relu(layer(x))
        expected += critic.trunk.out(x)[..., 0]
    torch.testing.assert_close(q, expected)
    # The output layer (7 -> 1) runs on the node sum: 2 x members x states x 7 FLOPs, not
    # once per node.
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        critic(obs, act)
    out_flops = counter.get_flop_counts()["Critic.trunk.out"]
    assert sum(out_flops.values()) == 2 * 2 * 4 * 7


def test_ensemble_members_do_not_share_gradients():
    critic = make_critic((3,), (2,), NetworkConfig(hidden_dims=(8, 8)), ensemble_size=2)
    q = critic(torch.randn(6, 3), torch.randn(6, 2))
    q[0].sum().backward()
    for name, p in critic.named_parameters():
        assert p.grad[1].abs().max() == 0, name
        assert p.grad[0].abs().max() > 0, name


def test_sampled_actions_match_one_at_a_time():
    critic = make_critic((3,), (2,), NetworkConfig(hidden_dims=(8, 8)), ensemble_size=2)
    obs, actions = torch.randn(4, 3), torch.randn(4, 6, 2)
    batched = critic(obs, actions)
    assert batched.shape == (2, 4, 6)
    for s in range(6):
        torch.testing.assert_close(batched[..., s], critic(obs, actions[:, s]))


def test_gcn_layer_matches_the_formula():
    graph = ring_graph(False)
    adj = normalized_adjacency(graph.adjacency)
    # Kipf and Welling: D^-1/2 (A + I) D^-1/2 with degrees counted with self-loops (3 here).
    torch.testing.assert_close(adj[0, 1], torch.tensor(1 / 3))
    torch.testing.assert_close(adj[0, 0], torch.tensor(1 / 3))
    layer = GCNLayer(1, FEATURES, 4, adj)
    h = torch.randn(1, 2, N_NODES, FEATURES)
    expected = torch.relu(adj @ h[0] @ layer.linear.weight[0] + layer.linear.bias[0])
    torch.testing.assert_close(layer(h)[0], expected)
    unnormalised = normalized_adjacency(graph.adjacency, normalize=False)
    assert unnormalised.sum().item() == 2 * N_NODES + N_NODES  # edges + self-loops


@pytest.mark.parametrize("kind", ["gcn", "mpnn"])
def test_graph_layers_are_permutation_equivariant(kind):
    torch.manual_seed(0)
    graph = ring_graph()
    perm = np.array([2, 0, 4, 1, 3])
    h = torch.randn(1, 3, N_NODES, FEATURES)
    if kind == "gcn":
        a = GCNLayer(1, FEATURES, 4, normalized_adjacency(graph.adjacency))
        b = GCNLayer(1, FEATURES, 4, normalized_adjacency(permuted(graph, perm).adjacency))
    else:
        a = MPNNLayer(1, FEATURES, 4, graph)
        b = MPNNLayer(1, FEATURES, 4, permuted(graph, perm))
    b.load_state_dict(weights(a), strict=False)
    torch.testing.assert_close(b(h[:, :, perm]), a(h)[:, :, perm])


def test_mpnn_reads_edge_features():
    torch.manual_seed(0)
    graph = ring_graph()
    layer = MPNNLayer(1, FEATURES, 4, graph)
    other = MPNNLayer(1, FEATURES, 4, Graph(graph.adjacency, graph.edge_features * 3))
    other.load_state_dict(weights(layer), strict=False)
    h = torch.randn(1, 2, N_NODES, FEATURES)
    assert not torch.allclose(layer(h), other(h))


def test_edge_conv_matches_the_per_edge_formula():
    torch.manual_seed(0)
    graph = ring_graph()
    graph.adjacency[0, 2] = 1.0  # node 0 receives three messages, the others two
    layer = EdgeConvLayer(2, FEATURES, 4, graph)
    h = torch.randn(2, 3, N_NODES, FEATURES)
    out = layer(h)
    assert out.shape == (2, 3, N_NODES, FEATURES + 4)
    for e in range(2):
        w1 = torch.cat([layer.msg_dst.weight[e], layer.msg_src.weight[e],
                        layer.msg_edge.weight[e]])
        b1 = layer.msg_dst.bias[e, 0] + layer.msg_src.bias[e, 0] + layer.msg_edge.bias[e, 0]
        w2, b2 = layer.msg_out.weight[e], layer.msg_out.bias[e, 0]
        for i in range(N_NODES):
            expected = torch.zeros(3, 4)
            for j in np.nonzero(graph.adjacency[i])[0]:
                edge = torch.as_tensor(graph.edge_features[i, j], dtype=torch.float32)
                x = torch.cat([h[e, :, i], h[e, :, j], edge.expand(3, -1)], -1)
                expected += torch.relu(x @ w1 + b1) @ w2 + b2  # second layer on every edge
            torch.testing.assert_close(out[e, :, i], torch.cat([h[e, :, i], expected], -1))


@pytest.mark.parametrize("kind", ["gcn", "mpnn", "edgeconv"])
def test_per_node_critic_sum_pools_over_nodes(kind):
    torch.manual_seed(0)
    config = NetworkConfig(encoder=kind, hidden_dims=(8, 8), graph_hidden_dim=6)
    graph = ring_graph()
    perm = np.array([2, 0, 4, 1, 3])
    critic = make_critic((N_NODES, FEATURES), (N_NODES,), config, 2, graph)
    twin = make_critic((N_NODES, FEATURES), (N_NODES,), config, 2, permuted(graph, perm))
    twin.load_state_dict(weights(critic), strict=False)
    assert critic.per_node
    obs, act = torch.randn(4, N_NODES, FEATURES), torch.rand(4, N_NODES)
    torch.testing.assert_close(twin(obs[:, perm], act[:, perm]), critic(obs, act))
    assert critic(obs, torch.rand(4, 7, N_NODES)).shape == (2, 4, 7)


def _sampled_q_and_grads(critic, obs, actions, fused: bool):
    critic.fused = fused
    q = critic(obs, actions)
    # A loss that weights every sample and member differently.
    weight = torch.arange(q.numel(), dtype=q.dtype).reshape(q.shape).sin()
    grads = torch.autograd.grad((q * weight).sum(), list(critic.parameters()))
    return q.detach(), grads


@pytest.mark.parametrize("kind", ["gcn", "mpnn", "edgeconv"])
@pytest.mark.parametrize("per_node_actions", [1, 2])
def test_fused_sampled_critic_matches_the_layer_by_layer_pass(kind, per_node_actions,
                                                              monkeypatch):
    # Small blocks so that the states are split over several blocks (the last one short).
    monkeypatch.setattr(networks, "FUSED_BLOCK_ROWS", 3 * 4 * N_NODES)
    torch.manual_seed(0)
    config = NetworkConfig(encoder=kind, hidden_dims=(8, 7, 6), graph_hidden_dim=5)
    shape = (N_NODES,) if per_node_actions == 1 else (N_NODES, per_node_actions)
    critic = make_critic((N_NODES, FEATURES), shape, config, 2, ring_graph())
    assert critic.fused
    obs = torch.randn(7, N_NODES, FEATURES)
    actions = torch.rand(7, 4, *shape) * 2 - 1
    q_fused, g_fused = _sampled_q_and_grads(critic, obs, actions, True)
    q_plain, g_plain = _sampled_q_and_grads(critic, obs, actions, False)
    torch.testing.assert_close(q_fused, q_plain)
    for (name, _), a, b in zip(critic.named_parameters(), g_fused, g_plain, strict=True):
        torch.testing.assert_close(a, b, msg=name)
    # detach_params: values unchanged, no gradient reaches the parameters.
    critic.fused = True
    q = critic(obs, actions, detach_params=True)
    torch.testing.assert_close(q, q_plain)
    assert not q.requires_grad


def test_fused_sampled_trunk_gradients_match_finite_differences(monkeypatch):
    monkeypatch.setattr(networks, "FUSED_BLOCK_ROWS", 20)
    torch.manual_seed(0)
    e, b, s, n, h = 2, 5, 3, 4, 6
    f64 = dict(dtype=torch.float64, requires_grad=True)
    state = torch.randn(e, b, n, h, **f64)
    wa = torch.randn(e, 1, h, **f64)
    params = [torch.randn(e, h, 7, **f64), torch.randn(e, 1, 7, **f64),
              torch.randn(e, 7, 1, **f64), torch.randn(e, 1, 1, **f64)]
    actions = torch.rand(b, s, n, 1, dtype=torch.float64)
    assert torch.autograd.gradcheck(
        lambda st, w, *p: networks._SampledNodeTrunk.apply(st, actions, w, *p),
        (state, wa, *params),
    )


def test_critic_without_relu_or_with_layer_norm_is_not_fused():
    for config in (NetworkConfig(encoder="gcn", hidden_dims=(8, 8), activation="tanh"),
                   NetworkConfig(encoder="gcn", hidden_dims=(8, 8), layer_norm=True)):
        critic = make_critic((N_NODES, FEATURES), (N_NODES,), config, 2, ring_graph())
        assert not critic.fused
    mlp = make_critic((3,), (2,), NetworkConfig(hidden_dims=(8, 8)), 2)
    assert not mlp.fused


def test_graph_actor_dirichlet_and_beta():
    config = NetworkConfig(encoder="gcn", hidden_dims=(8,), graph_hidden_dim=6)
    graph = ring_graph(False)
    obs = torch.randn(4, N_NODES, FEATURES)
    dirichlet = Actor((N_NODES, FEATURES), (N_NODES,), config, "dirichlet", graph)
    goals = dirichlet(obs)
    assert goals.shape == (4, N_NODES)
    torch.testing.assert_close(goals.sum(-1), torch.ones(4))
    beta = Actor((N_NODES, FEATURES), (N_NODES,), config, "beta", graph, capacity=25.0)
    production, logp = beta.sample(obs)
    assert torch.all((production >= 0) & (production <= 25.0)) and logp.shape == (4,)
    flat = Actor((N_NODES, FEATURES), (3,), config, "tanh_gaussian", graph)
    assert flat(obs).shape == (4, 3) and not flat.per_node


def test_edge_wise_actor_reads_each_edge_from_its_endpoints():
    config = NetworkConfig(encoder="gcn", hidden_dims=(8, 8), graph_hidden_dim=6)
    origins, destinations = np.meshgrid(np.arange(N_NODES), np.arange(N_NODES), indexing="ij")
    edges = (origins.ravel(), destinations.ravel())  # complete digraph, not the ring
    actor = Actor((N_NODES, FEATURES), (N_NODES**2,), config, "gaussian", ring_graph(False),
                  action_edges=edges)
    assert actor.edge_wise and not actor.per_node
    obs = torch.randn(4, N_NODES, FEATURES)
    raw = actor.raw(obs)
    assert raw.shape == (4, N_NODES**2, actor.head.n_params)
    # Listing the edges in another order permutes the outputs the same way.
    perm = np.random.default_rng(1).permutation(N_NODES**2)
    other = Actor((N_NODES, FEATURES), (N_NODES**2,), config, "gaussian", ring_graph(False),
                  action_edges=(edges[0][perm], edges[1][perm]))
    other.load_state_dict({k: v for k, v in actor.state_dict().items()
                           if k not in ("origins", "destinations")}, strict=False)
    torch.testing.assert_close(other.raw(obs), raw[:, perm])
    # Origin and destination have their own weights: edges (0, 1) and (1, 0) differ.
    assert not torch.allclose(raw[:, 1], raw[:, N_NODES])
    with pytest.raises(InputError, match="one action per edge"):
        Actor((N_NODES, FEATURES), (3,), config, "gaussian", ring_graph(False),
              action_edges=edges)
    with pytest.raises(InputError, match="node indices"):
        Actor((N_NODES, FEATURES), (1,), config, "gaussian", ring_graph(False),
              action_edges=(np.array([0]), np.array([N_NODES])))
    with pytest.raises(InputError, match="graph encoder"):
        Actor((N_NODES, FEATURES), (1,), NetworkConfig(), "gaussian",
              action_edges=(np.array([0]), np.array([1])))


def test_algorithms_train_edge_wise_actors():
    net = NetworkConfig(encoder="gcn", hidden_dims=(8,), graph_hidden_dim=6)
    edges = (np.array([0, 1, 2, 3]), np.array([1, 2, 3, 4]))
    data = make_dataset(n=64, obs_shape=(N_NODES, FEATURES), act_shape=(4,))
    for cls, config in ((BC, BCConfig(network=net, batch_size=8, head="gaussian")),
                        (CQL, CQLConfig(network=net, batch_size=8))):
        algo = cls(config, (N_NODES, FEATURES), (4,), graph=ring_graph(False),
                   action_edges=edges)
        algo.fit(data, 3, progress=False)
        assert algo.act(data.observations[:2]).shape == (2, 4)


def test_actor_draws_several_samples_from_one_pass():
    config = NetworkConfig(encoder="mpnn", hidden_dims=(8,), graph_hidden_dim=6)
    actor = Actor((N_NODES, FEATURES), (N_NODES,), config, "tanh_gaussian", ring_graph())
    obs = torch.randn(3, N_NODES, FEATURES)
    torch.manual_seed(0)
    actions, logp = actor.sample(obs, samples=5)
    assert actions.shape == (3, 5, N_NODES) and logp.shape == (3, 5)
    # Same draws as sampling the repeated observations (the network is deterministic).
    torch.manual_seed(0)
    ref_a, ref_logp = actor.sample(obs.repeat_interleave(5, 0))
    torch.testing.assert_close(actions, ref_a.reshape(3, 5, N_NODES))
    torch.testing.assert_close(logp, ref_logp.reshape(3, 5))
    assert not torch.allclose(actions[:, 0], actions[:, 1])
    with pytest.raises(InputError, match="samples"):
        actor.sample(obs, samples=0)


@pytest.mark.parametrize(
    ("cls", "config_cls", "kind", "head"),
    [(IQL, IQLConfig, "gcn", "dirichlet"), (CQL, CQLConfig, "mpnn", None),
     (SAC, SACConfig, "gcn", "beta"), (IQL, IQLConfig, "edgeconv", "gaussian"),
     (BC, BCConfig, "edgeconv", None)],
)
def test_training_with_graph_encoders(cls, config_cls, kind, head):
    net = NetworkConfig(encoder=kind, hidden_dims=(8, 8), graph_hidden_dim=8)
    extra = {"head": head} if head else {}
    config = config_cls(network=net, batch_size=8, **extra)
    algo = cls(config, (N_NODES, FEATURES), (N_NODES,), graph=ring_graph(), capacity=2.0)
    data = make_dataset(n=64, obs_shape=(N_NODES, FEATURES), act_shape=(N_NODES,),
                        simplex_actions=head == "dirichlet")
    before = [p.detach().clone() for p in algo.actor.parameters()]
    algo.fit(data, 3, progress=False)
    assert any(not torch.equal(a, b) for a, b in zip(before, algo.actor.parameters(),
                                                        strict=True))
    actions = algo.act(data.observations[:5])
    assert actions.shape == (5, N_NODES) and np.all(np.isfinite(actions))


def test_graph_encoder_errors():
    net = NetworkConfig(encoder="gcn")
    with pytest.raises(InputError, match="needs a Graph"):
        IQL(IQLConfig(network=net), (N_NODES, FEATURES), (N_NODES,))
    with pytest.raises(InputError, match="n_nodes, features"):
        IQL(IQLConfig(network=net), (N_NODES * FEATURES,), (N_NODES,), graph=ring_graph())
    with pytest.raises(InputError, match="graph has 5 nodes"):
        IQL(IQLConfig(network=net), (4, FEATURES), (4,), graph=ring_graph())
    with pytest.raises(InputError, match="square"):
        Graph(np.zeros((3, 4)))
    with pytest.raises(InputError, match="encoder must be"):
        NetworkConfig(encoder="transformer")


def _ring(n: int) -> Graph:
    adj = np.zeros((n, n))
    for i in range(n):
        adj[i, (i + 1) % n] = adj[(i + 1) % n, i] = 1.0
    return Graph(adj, np.ones((n, n, 2)))


@pytest.mark.parametrize("kind", ["gcn", "mpnn"])
def test_sac_initialises_from_cql_trained_on_another_graph(kind):
    net = NetworkConfig(encoder=kind, hidden_dims=(8, 8), graph_hidden_dim=6)
    cql = CQL(CQLConfig(network=net, batch_size=8, normalize_observations=False),
              (N_NODES, FEATURES), (N_NODES,), graph=_ring(N_NODES))
    cql.fit(make_dataset(n=32, obs_shape=(N_NODES, FEATURES), act_shape=(N_NODES,)), 2,
            progress=False)
    n = N_NODES + 2
    sac = SAC(SACConfig(network=net, batch_size=8, normalize_observations=False),
              (n, FEATURES), (n,), graph=_ring(n))
    graph_before = {k: v.clone() for k, v in sac.actor.state_dict().items()
                    if k.rsplit(".", 1)[-1] in ("adjacency", "src", "dst", "edge_attr")}
    assert graph_before
    sac.initialize_from(cql)
    own, src = sac.actor.state_dict(), cql.actor.state_dict()
    for k, v in own.items():
        if k in graph_before:
            torch.testing.assert_close(v, graph_before[k])  # the new graph stays
        else:
            torch.testing.assert_close(v, src[k])
    torch.testing.assert_close(sac.critic.state_dict()["trunk.out.weight"],
                               cql.critic.state_dict()["trunk.out.weight"])
    assert sac.act(np.zeros((2, n, FEATURES), dtype=np.float32)).shape == (2, n)
    # Per-entry statistics cannot move between graphs of different sizes ...
    fitted = CQL(CQLConfig(network=net, batch_size=8), (N_NODES, FEATURES), (N_NODES,),
                 graph=_ring(N_NODES))
    with pytest.raises(InputError, match="observation_statistics='feature'"):
        sac.initialize_from(fitted)
    # ... per-feature statistics do.
    pooled = CQL(CQLConfig(network=net, batch_size=8, observation_statistics="feature"),
                 (N_NODES, FEATURES), (N_NODES,), graph=_ring(N_NODES))
    pooled.fit(make_dataset(n=32, obs_shape=(N_NODES, FEATURES), act_shape=(N_NODES,)), 1,
               progress=False)
    target = SAC(SACConfig(network=net, batch_size=8, observation_statistics="feature"),
                 (n, FEATURES), (n,), graph=_ring(n))
    target.initialize_from(pooled)
    assert target.normalizer.mean.shape == (FEATURES,)
    torch.testing.assert_close(target.normalizer.mean, pooled.normalizer.mean)
    torch.testing.assert_close(target.normalizer.std, pooled.normalizer.std)
    wider = SAC(SACConfig(network=NetworkConfig(encoder=kind, hidden_dims=(16, 16),
                                                graph_hidden_dim=6),
                          normalize_observations=False), (n, FEATURES), (n,), graph=_ring(n))
    with pytest.raises(InputError, match="shapes differ"):
        wider.initialize_from(cql)


def test_actor_hidden_dims_and_node_pooled_value_functions():
    from ohio_opt.rl.networks import make_value_function

    torch.manual_seed(0)
    config = NetworkConfig(encoder="edgeconv", hidden_dims=(8,), graph_hidden_dim=6,
                           actor_hidden_dims=[], pool_nodes=True)
    assert config.actor_hidden_dims == ()
    graph = ring_graph()
    actor = Actor((N_NODES, FEATURES), (N_NODES,), config, "dirichlet", graph)
    # The head reads the encoder's features (3 + 6 per node) directly: no hidden layer.
    assert len(actor.trunk.layers) == 0 and actor.out.in_features == FEATURES + 6
    obs = torch.randn(4, N_NODES, FEATURES)
    action = actor(obs)
    torch.testing.assert_close(action.sum(-1), torch.ones(4))
    value = make_value_function((N_NODES, FEATURES), config, 1, graph)
    assert value.input_layer.in_features == FEATURES + 6  # the node sum, not 5 x 9
    feats = value.encoder(obs)
    expected = value.trunk(torch.relu(value.input_layer(feats.sum(2))))[..., 0]
    torch.testing.assert_close(value(obs), expected)
    # Node sums make the value function invariant to a relabelling of the nodes.
    perm = np.array([2, 0, 4, 1, 3])
    twin = make_value_function((N_NODES, FEATURES), config, 1, permuted(graph, perm))
    twin.load_state_dict(weights(value), strict=False)
    torch.testing.assert_close(twin(obs[:, perm]), value(obs))
    # The per-node critic is unaffected (per-node actions are never pooled away).
    assert make_critic((N_NODES, FEATURES), (N_NODES,), config, 2, graph).per_node
    with pytest.raises(InputError, match="actor_hidden_dims"):
        NetworkConfig(actor_hidden_dims=(0,))
    with pytest.raises(InputError, match="edge-wise actor needs a hidden layer"):
        Actor((N_NODES, FEATURES), (2,), config, "gaussian", graph,
              action_edges=(np.array([0, 1]), np.array([1, 2])))
    learner = IQL(IQLConfig(network=config, batch_size=16, head="dirichlet"),
                  (N_NODES, FEATURES), (N_NODES,), graph=graph)
    rng = np.random.default_rng(0)
    data = {"observations": rng.normal(size=(64, N_NODES, FEATURES)),
            "next_observations": rng.normal(size=(64, N_NODES, FEATURES)),
            "actions": rng.dirichlet(np.ones(N_NODES), 64), "rewards": rng.normal(size=64),
            "terminals": np.zeros(64), "timeouts": np.zeros(64)}
    history = learner.fit(data, 5, progress=False)
    assert np.isfinite(history[-1]["critic/q_loss"])
