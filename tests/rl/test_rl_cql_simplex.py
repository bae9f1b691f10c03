"""CQL on a simplex head: the uniform proposal on the simplex (a Dirichlet with
concentrations one) and its log-density, and the research code's tiled logsumexp rows."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from rl_helpers import make_dataset

from ohio_opt.errors import InputError
from ohio_opt.rl import CQL, CQLConfig, NetworkConfig
from ohio_opt.rl.cql import cql_logsumexp, tiled_rows, uniform_simplex_log_density

SMALL = NetworkConfig(hidden_dims=(16, 16))


def _dirichlet_cql(action_shape=(4,), **over) -> CQL:
    cfg = CQLConfig(network=SMALL, batch_size=20, head="dirichlet", num_sampled_actions=5,
                    **over)
    return CQL(cfg, (3,), action_shape)


def test_a_simplex_head_draws_its_random_actions_uniformly_on_the_simplex():
    cql = _dirichlet_cql()
    assert cql.action_support.kind == "simplex"
    torch.manual_seed(0)
    a = cql._random_actions(4000, 5, torch.device("cpu"))  # 20,000 draws of 4 shares
    assert a.shape == (4000, 5, 4)
    assert a.min() >= 0 and torch.allclose(a.sum(-1), torch.ones(4000, 5))
    # One share of a uniform point on the 4-simplex is Beta(1, 3): mean 1/4, variance
    # 3/80, P(share < 0.1) = 1 - 0.9^3. Normalised uniforms (not exponentials) would give
    # variance ~0.022 and P ~0.14.
    x = a[..., 0].reshape(-1)
    assert float(x.mean()) == pytest.approx(0.25, abs=0.005)
    assert float(x.var()) == pytest.approx(3 / 80, abs=0.002)
    assert float((x < 0.1).float().mean()) == pytest.approx(1 - 0.9**3, abs=0.01)
    # Its log-density: the uniform Dirichlet's, log Γ(4) = log 6 (per simplex).
    expected = torch.distributions.Dirichlet(torch.ones(4)).log_prob(a[0, 0])
    assert cql._random_log_density == pytest.approx(math.log(6.0))
    assert cql._random_log_density == pytest.approx(float(expected), abs=1e-5)
    assert uniform_simplex_log_density((2, 3)) == pytest.approx(2 * math.log(2.0))
    two = _dirichlet_cql(action_shape=(2, 3))
    assert two._random_log_density == pytest.approx(2 * math.log(2.0))
    b = two._random_actions(7, 5, torch.device("cpu"))
    assert b.shape == (7, 5, 2, 3) and torch.allclose(b.sum(-1), torch.ones(7, 5, 2))
    # A given log-density still replaces it; a box does not apply on the simplex.
    assert _dirichlet_cql(random_log_density=-1.5)._random_log_density == -1.5
    with pytest.raises(InputError, match="uniform Dirichlet"):
        _dirichlet_cql(random_action_low=0.0, random_action_high=1.0)
    with pytest.raises(InputError, match="sample_layout"):
        CQLConfig(sample_layout="grouped")


def test_tiled_rows_read_the_samples_as_a_tiled_batch_viewed_as_rows():
    b, n = 12, 4
    values = torch.arange(b * n, dtype=torch.float32).reshape(b, n)  # values[s, j]
    # The research code's batching: the batch repeated n times, pass j drawing sample j
    # of every state, the b * n results then viewed as (b, n).
    tiled = torch.stack([values[s, j] for j in range(n) for s in range(b)]).view(b, n)
    torch.testing.assert_close(tiled_rows(values), tiled)
    # Leading axes (the critics) are kept.
    both = torch.stack([values, -values])
    torch.testing.assert_close(tiled_rows(both), torch.stack([tiled, -tiled]))
    # With n dividing b, a row holds sample r // (b / n) of n consecutive states.
    states = tiled_rows(torch.arange(b).repeat_interleave(n).reshape(b, n))
    assert states[0].tolist() == [0, 1, 2, 3] and states[4].tolist() == [4, 5, 6, 7]
    sample = tiled_rows(torch.arange(n).repeat(b, 1))
    assert sample[0].tolist() == [0] * n and sample[11].tolist() == [3] * n


@pytest.mark.parametrize("layout", ["per_state", "tiled"])
def test_the_conservative_gap_pools_the_rows_of_its_layout(layout):
    cql = _dirichlet_cql(sample_layout=layout, initial_temperature=0.3,
                         autotune_temperature=False)
    data = make_dataset(n=20, act_shape=(4,), simplex_actions=True)
    batch = {
        "observations": torch.as_tensor(data.observations),
        "actions": torch.as_tensor(data.actions),
        "rewards": torch.as_tensor(data.rewards),
        "next_observations": torch.as_tensor(data.next_observations),
        "terminals": torch.as_tensor(data.terminals, dtype=torch.float32),
    }
    seen: dict[str, torch.Tensor] = {}
    sample = cql.actor.sample

    def recording(obs, samples=None):
        a, logp = sample(obs, samples)
        if samples is not None:
            seen["logp"] = logp.detach().clone()
        return a, logp

    def record_q(_module, _args, out):
        if out.dim() == 3:  # the batched pass: data action, then the 3 N samples
            seen["q"] = out.detach().clone()

    cql.actor.sample = recording  # type: ignore[method-assign]
    handle = cql.critic.register_forward_hook(record_q)
    torch.manual_seed(3)
    _, metrics = cql._losses(batch)
    handle.remove()
    n, b = 5, 20
    q_data, q = seen["q"][..., 0], seen["q"][..., 1:]
    logp = seen["logp"].reshape(2, b, n)
    dens = [torch.full((b, n), math.log(6.0)), logp[0], logp[1]]
    blocks = [q[..., :n], q[..., n:2 * n], q[..., 2 * n:]]
    if layout == "tiled":  # the same pairs (Q, density) regrouped into the tiled rows
        dens, blocks = [tiled_rows(d) for d in dens], [tiled_rows(x) for x in blocks]
    lse = cql_logsumexp(torch.cat(blocks, -1), torch.cat(dens, -1))
    expected = (lse.mean(-1) - q_data.mean(-1)).mean()
    assert float(metrics["critic/cql_gap"]) == pytest.approx(float(expected), rel=1e-5)
    # The other layout gives another gap on the same samples (states mixed or not).
    other = [tiled_rows(x) for x in [q[..., :n], q[..., n:2 * n], q[..., 2 * n:]]] \
        if layout == "per_state" else [q[..., :n], q[..., n:2 * n], q[..., 2 * n:]]
    other_dens = ([tiled_rows(d) for d in [torch.full((b, n), math.log(6.0)), logp[0],
                                           logp[1]]]
                  if layout == "per_state" else [torch.full((b, n), math.log(6.0)),
                                                 logp[0], logp[1]])
    lse_other = cql_logsumexp(torch.cat(other, -1), torch.cat(other_dens, -1))
    assert abs(float((lse_other.mean(-1) - q_data.mean(-1)).mean()) - float(expected)) > 1e-4


def test_cql_on_a_dirichlet_head_trains():
    torch.manual_seed(0)
    cql = _dirichlet_cql(sample_layout="tiled", log_interval=1)
    data = make_dataset(n=60, act_shape=(4,), simplex_actions=True)
    rows = cql.fit(data, 4, progress=False)
    assert all(np.isfinite(float(r["critic/cql_gap"])) for r in rows)
    a = cql.act(data.observations[:5])
    assert np.allclose(a.sum(-1), 1.0, atol=1e-5) and (a >= 0).all()
