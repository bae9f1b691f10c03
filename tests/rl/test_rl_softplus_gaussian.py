"""The softplus-Gaussian head (non-negative means, state-dependent clamped scale) and BC's
cosine learning-rate schedule."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from ohio_opt.errors import InputError
from ohio_opt.rl import BC, BCConfig, NetworkConfig, make_head
from ohio_opt.rl.policies import SoftplusGaussianHead


def test_softplus_gaussian_head_shapes_clamps_and_likelihood():
    head = make_head("softplus_gaussian", (5,))
    assert isinstance(head, SoftplusGaussianHead) and head.support.kind == "real"
    raw = torch.randn(4, 5, 2)
    raw[0, :, 1] = 50.0  # log-std clamped to 2
    raw[1, :, 1] = -50.0  # and to -20
    raw[2, :, 0] = -30.0  # softplus keeps the mean above 0
    mean = head.mode(raw)
    assert mean.shape == (4, 5) and torch.all(mean >= 0)
    torch.testing.assert_close(mean, F.softplus(raw[..., 0]))
    actions = torch.rand(4, 5) * 3
    log_std = raw[..., 1].clamp(-20.0, 2.0)
    assert float(log_std[0, 0]) == 2.0 and float(log_std[1, 0]) == -20.0
    expected = torch.distributions.Normal(mean, log_std.exp()).log_prob(actions).sum(-1)
    torch.testing.assert_close(head.log_prob(raw, actions), expected)
    a, lp = head.sample(raw)
    assert a.shape == (4, 5) and lp.shape == (4,)
    torch.testing.assert_close(lp, head.log_prob(raw, a))
    # A clamped scale of e^2: samples spread that far around the mean.
    big = torch.zeros(20_000, 1, 2)
    big[..., 1] = 10.0
    std = (head.sample(big)[0] - head.mode(big)).std()
    assert float(std) == pytest.approx(math.exp(2.0), rel=0.05)
    with pytest.raises(InputError, match="log_std_bounds"):
        SoftplusGaussianHead((5,), log_std_bounds=(2.0, -20.0))


def _bc(period: int | None, lr: float = 1e-2) -> BC:
    cfg = BCConfig(head="softplus_gaussian", loss="nll", learning_rate=lr, batch_size=8,
                   cosine_period=period, network=NetworkConfig(hidden_dims=(8, 8)))
    return BC(cfg, (3,), (2,))


def test_bc_cosine_schedule_follows_torchs_cosine_annealing(tmp_path):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(64, 3))
    data = {"observations": obs, "actions": rng.uniform(0, 4, size=(64, 2)),
            "rewards": np.zeros(64), "next_observations": obs, "terminals": np.zeros(64),
            "timeouts": np.zeros(64)}
    bc = _bc(4)
    reference = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1e-2)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(reference, 4)
    rates, torch_rates = [], []
    for u in range(10):
        bc.fit(data, 1, progress=False)  # one more update
        assert bc.total_updates == u + 1
        rates.append(bc.optimizer.param_groups[0]["lr"])
        torch_rates.append(reference.param_groups[0]["lr"])
        reference.step()
        sched.step()
    # Update u runs at base (1 + cos(pi u / 4)) / 2, as torch's scheduler stepped u times
    # (down to 0 at 4, back up by 8).
    np.testing.assert_allclose(rates, torch_rates, atol=1e-12)
    assert rates[4] == pytest.approx(0.0, abs=1e-12) and rates[8] == pytest.approx(1e-2)
    # A resumed learner continues the schedule from its update count.
    bc.save(tmp_path / "bc.pt")
    again = _bc(4)
    again.load(tmp_path / "bc.pt")
    again.update(data)
    assert again.optimizer.param_groups[0]["lr"] == pytest.approx(
        1e-2 * 0.5 * (1 + math.cos(math.pi * 10 / 4)))
    constant = _bc(None)
    constant.fit(data, 3, progress=False)
    assert constant.optimizer.param_groups[0]["lr"] == 1e-2
    with pytest.raises(InputError, match="cosine_period"):
        _bc(0)
