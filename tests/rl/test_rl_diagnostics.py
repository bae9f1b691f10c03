"""head_statistics: log-probabilities of given actions and the head's parameters."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ohio_opt.errors import InputError
from ohio_opt.rl import BC, CQL, IQL, BCConfig, CQLConfig, IQLConfig, NetworkConfig
from ohio_opt.rl.base import check_device
from ohio_opt.rl.diagnostics import head_statistics

NET = NetworkConfig(hidden_dims=(16, 16))


def _data(rng, n=64):
    obs = rng.normal(size=(n, 3))
    actions = rng.dirichlet(np.ones(4), size=n)
    return obs, actions


def test_dirichlet_statistics_match_the_head_and_rise_with_fitting():
    rng = np.random.default_rng(0)
    obs, actions = _data(rng)
    bc = BC(BCConfig(head="dirichlet", loss="nll", network=NET, learning_rate=1e-2), 3, 4)
    bc.normalizer.fit(obs)
    before, mode = head_statistics(bc, obs, actions)
    with torch.no_grad():
        raw = bc.actor.raw(bc.normalizer(torch.as_tensor(obs, dtype=torch.float32)))
        lp = bc.actor.head.log_prob(raw, torch.as_tensor(actions, dtype=torch.float32))
        conc = torch.nn.functional.softplus(raw[..., 0]) + 1e-3
    assert before["log_prob"] == pytest.approx(float(lp.mean()), rel=1e-5)
    assert before["log_prob_per_entry"] == pytest.approx(before["log_prob"] / 4)
    assert before["concentration_sum"] == pytest.approx(float(conc.sum(-1).mean()), rel=1e-5)
    assert before["below_one"] == pytest.approx(float((conc < 1).float().mean()))
    np.testing.assert_allclose(mode.sum(-1), 1.0, atol=1e-5)
    n = len(obs)
    bc.fit({"observations": obs, "actions": actions, "rewards": np.zeros(n),
            "next_observations": obs, "terminals": np.zeros(n, bool),
            "timeouts": np.zeros(n, bool)}, 200, progress=False)
    after, _ = head_statistics(bc, obs, actions)
    assert after["log_prob"] > before["log_prob"]


def test_gaussian_and_tanh_gaussian_scales_are_reported():
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(32, 3))
    actions = rng.uniform(-0.9, 0.9, size=(32, 2))
    iql = IQL(IQLConfig(network=NET), 3, 2)
    stats, mode = head_statistics(iql, obs, actions)
    assert stats["std_mean"] == pytest.approx(1.0) and mode.shape == (32, 2)
    cql = CQL(CQLConfig(network=NET), 3, 2)
    stats, _ = head_statistics(cql, obs, actions)
    assert 0 < stats["std_min"] <= stats["std_mean"] and np.isfinite(stats["log_prob"])
    with pytest.raises(InputError, match="as many observations as actions"):
        head_statistics(cql, obs, actions[:5])


def test_device_names_are_checked_early():
    assert check_device("cpu").type == "cpu"
    with pytest.raises(InputError, match="torch device name"):
        BCConfig(device="gpu")
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="no CUDA GPU"):
            IQLConfig(device="cuda")
    else:
        assert check_device("cuda").type == "cuda"
