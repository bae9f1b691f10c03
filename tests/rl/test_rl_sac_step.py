"""SAC's per-step fast paths give the numbers of the plain computation they replace."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ohio_opt.rl import SAC, NetworkConfig, SACConfig
from ohio_opt.rl.policies import Actor

NET = NetworkConfig(hidden_dims=(32, 32))


@pytest.mark.parametrize("head", ["tanh_gaussian", "gaussian", "softplus_gaussian", "beta",
                                  "dirichlet"])
def test_sample_action_is_the_sampled_action_with_the_same_draws(head):
    capacity = 3.0 if head == "beta" else None
    actor = Actor((5,), (4,), NET, head, capacity=capacity)
    obs = torch.randn(6, 5)
    torch.manual_seed(3)
    with torch.no_grad():
        expected, _ = actor.sample(obs)
    after_sample = torch.randn(3)
    torch.manual_seed(3)
    with torch.inference_mode():
        got = actor.sample_action(obs)
    assert torch.equal(got, expected)
    assert torch.equal(torch.randn(3), after_sample)  # the same draws consumed


def test_act_samples_what_the_actor_samples():
    sac = SAC(SACConfig(network=NET, normalize_observations=False), (5,), (3,))
    obs = np.random.default_rng(0).normal(size=5).astype(np.float32)
    torch.manual_seed(7)
    with torch.no_grad():
        expected = sac.actor.sample(torch.from_numpy(obs)[None])[0][0].numpy()
    torch.manual_seed(7)
    got = sac.act(obs, deterministic=False)
    assert got.dtype == np.float32 and np.array_equal(got, expected)


def _reference_update(sac: SAC, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """One update as written before the fast paths: zero_grad, backward, Adam, and the
    polyak average one tensor at a time."""
    loss, metrics = sac._losses(sac._prepare_sampled(batch))
    sac.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    sac.optimizer.step()
    with torch.no_grad():
        for target, source in zip(sac._target_params, sac._source_params, strict=True):
            target.lerp_(source, sac.config.target_update_rate)
    return metrics


def test_update_equals_the_reference_update():
    cfg = SACConfig(network=NET, batch_size=16, normalize_observations=False,
                    autotune_temperature=True, seed=4)
    fast, slow = SAC(cfg, (6,), (2,)), SAC(cfg, (6,), (2,))
    rng = np.random.default_rng(1)
    for _ in range(5):
        batch = {"observations": rng.normal(size=(16, 6)), "actions": rng.uniform(-1, 1, (16, 2)),
                 "rewards": rng.normal(size=16), "next_observations": rng.normal(size=(16, 6)),
                 "terminals": np.zeros(16)}
        tensors = [{k: torch.as_tensor(v, dtype=torch.float32) for k, v in batch.items()}
                   for _ in range(2)]
        state = torch.get_rng_state()
        got = fast.update_sampled(tensors[0])
        torch.set_rng_state(state)
        expected = _reference_update(slow, tensors[1])
        for key, value in expected.items():
            torch.testing.assert_close(got[key], value, rtol=0, atol=0)
    for name in ("actor", "critic", "critic_target", "temperature"):
        for (k, a), b in zip(getattr(fast, name).state_dict().items(),
                             getattr(slow, name).state_dict().values(), strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0, msg=f"{name}.{k}")
