"""Learners on an unbounded action support: the softplus-scale Gaussian head, CQL's
uniform proposal on a given box (and a given log-density), SAC's policy warm-up and
replay of the env's reported actions, and a separate gradient clip for the actor."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from rl_helpers import kept_replay_actions, make_dataset

from ohio_opt.errors import InputError
from ohio_opt.rl import CQL, SAC, CQLConfig, IQLConfig, NetworkConfig, SACConfig, make_head
from ohio_opt.rl.iql import IQL
from ohio_opt.rl.pointmass import PointMassEnv
from ohio_opt.rl.policies import MIN_SOFTPLUS_SCALE, SoftplusScaleGaussianHead

SMALL = NetworkConfig(hidden_dims=(16, 16))


def test_softplus_scale_gaussian_head_puts_a_softplus_on_the_scale():
    head = make_head("softplus_scale_gaussian", (5,))
    assert isinstance(head, SoftplusScaleGaussianHead) and head.support.kind == "real"
    raw = torch.randn(4, 5, 2)
    raw[0, :, 1] = 50.0  # no clamp: a scale of 50
    raw[1, :, 1] = -200.0  # the floor keeps the log-probability finite
    mean, scale = F.softplus(raw[..., 0]), F.softplus(raw[..., 1]) + MIN_SOFTPLUS_SCALE
    torch.testing.assert_close(head.mode(raw), mean)
    actions = torch.rand(4, 5) * 3
    expected = torch.distributions.Normal(mean, scale).log_prob(actions).sum(-1)
    torch.testing.assert_close(head.log_prob(raw, actions), expected)
    assert torch.isfinite(head.log_prob(raw, actions)).all()
    a, lp = head.sample(raw)
    torch.testing.assert_close(lp, head.log_prob(raw, a))
    # softplus(3) ~ 3.05: samples spread that far (a clamped log-std would stop at e^2).
    big = torch.zeros(20_000, 1, 2)
    big[..., 1] = 3.0
    std = (head.sample(big)[0] - head.mode(big)).std()
    assert float(std) == pytest.approx(float(F.softplus(torch.tensor(3.0))), rel=0.05)


def _counts_dataset():
    data = make_dataset(n=64)
    data.actions = np.abs(data.actions) * 4.0  # non-negative counts, beyond [-1, 1]
    return data


def _cql(**over) -> CQL:
    cfg = CQLConfig(network=SMALL, batch_size=16, head="softplus_scale_gaussian", **over)
    return CQL(cfg, (3,), (2,))


def test_cql_on_an_unbounded_head_draws_its_random_actions_from_the_given_box():
    with pytest.raises(InputError, match="random_action_low and random_action_high"):
        _cql()
    with pytest.raises(InputError, match="both"):
        CQLConfig(random_action_low=0.0)
    with pytest.raises(InputError, match="low < high"):
        CQLConfig(random_action_low=2.0, random_action_high=1.0)
    with pytest.raises(InputError, match="stochastic"):
        CQLConfig(head="deterministic")
    cql = _cql(random_action_low=2.0, random_action_high=7.0)
    assert cql.action_support.kind == "real"
    seen: list[torch.Tensor] = []

    def record(_module, args):
        if args[1].dim() == 3:  # the batched pass: data action, then the 3 N samples
            seen.append(args[1].detach().clone())

    handle = cql.critic.register_forward_pre_hook(record)
    torch.manual_seed(0)
    cql.fit(_counts_dataset(), 3, progress=False)
    handle.remove()
    assert len(seen) == 3
    n = cql.config.num_sampled_actions
    uniform = torch.cat([s[:, 1:1 + n] for s in seen])
    assert uniform.min() >= 2.0 and uniform.max() <= 7.0
    assert uniform.min() < 2.5 and uniform.max() > 6.5  # spread over the whole box
    # The uniform samples' log-density: the box's own, or the one given.
    assert cql._random_log_density == pytest.approx(-2 * math.log(5.0))
    given = _cql(random_action_low=2.0, random_action_high=7.0, random_log_density=-3.0)
    assert given._random_log_density == -3.0
    # The default proposal stays [-1, 1]^d for a tanh head.
    tanh = CQL(CQLConfig(network=SMALL, batch_size=16), (3,), (2,))
    assert tanh._random_low == -1.0 and tanh._random_width == 2.0


def test_the_given_log_density_changes_the_conservative_gap():
    data = _counts_dataset()

    def gap(density: float | None) -> float:
        torch.manual_seed(0)
        learner = _cql(random_action_low=0.0, random_action_high=10.0,
                       random_log_density=density, log_interval=1)
        rows = learner.fit(data, 1, progress=False)
        return float(rows[-1]["critic/cql_gap"])

    # Lowering the uniform samples' log-density by 50 raises their terms by 50, which
    # then dominate the logsumexp: the gap grows by about 50.
    base = gap(-2 * math.log(10.0))
    assert gap(None) == pytest.approx(base, abs=1e-5)
    assert gap(-2 * math.log(10.0) - 50.0) == pytest.approx(base + 50.0, abs=1.0)


def test_the_actor_has_its_own_gradient_clip():
    cfg = dict(network=SMALL, batch_size=16)
    both = CQL(CQLConfig(**cfg, grad_clip_norm=1e-3), (3,), (2,))
    assert [norm for _, norm in both._clip_groups] == [1e-3, 1e-3]
    own = CQL(CQLConfig(**cfg, grad_clip_norm=1e-3, actor_grad_clip_norm=math.inf),
              (3,), (2,))
    assert [norm for _, norm in own._clip_groups] == [1e-3, math.inf]
    iql = IQL(IQLConfig(**cfg, actor_grad_clip_norm=10.0), (3,), (2,))
    assert [norm for _, norm in iql._clip_groups] == [None, 10.0]
    with pytest.raises(InputError, match="actor_grad_clip_norm"):
        CQLConfig(actor_grad_clip_norm=0.0)
    # An infinite clip leaves the actor's gradient as it is; a tiny one shrinks it (the
    # gradients stay on the parameters after the update, clipped).
    data = _counts_dataset()
    grads = {}
    for name, clip in (("inf", math.inf), ("tiny", 1e-6), ("none", None)):
        torch.manual_seed(0)
        learner = CQL(CQLConfig(**cfg, seed=0, actor_grad_clip_norm=clip), (3,), (2,))
        learner.fit(data, 1, progress=False)
        grads[name] = torch.cat([p.grad.reshape(-1) for p in learner.actor.parameters()
                                 if p.grad is not None])
    torch.testing.assert_close(grads["inf"], grads["none"])
    assert float(grads["tiny"].norm()) <= 1.01e-6 < float(grads["none"].norm())


class _Unbounded(gym.ActionWrapper):
    """The point mass with an action space of [0, inf): actions pass clipped to [-1, 1]."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.action_space = gym.spaces.Box(0.0, np.inf, (2,), np.float64)

    def action(self, action):
        return np.clip(action, -1.0, 1.0)


def test_sac_warms_up_with_its_policy_where_the_actions_have_no_bounds():
    cfg = dict(network=SMALL, batch_size=8, warmup_steps=8, head="softplus_scale_gaussian")
    uniform = SAC(SACConfig(**cfg), (2,), (2,))
    with pytest.raises(InputError, match="warmup_actions='policy'"):
        uniform.train_online(_Unbounded(PointMassEnv(horizon=8)), 1, seed=0, progress=False)
    with pytest.raises(InputError, match="warmup_actions"):
        SACConfig(warmup_actions="random")
    sac = SAC(SACConfig(**cfg, warmup_actions="policy"), (2,), (2,))
    acted: list[np.ndarray] = []
    env = _Unbounded(PointMassEnv(horizon=8))
    step = env.step

    def spy(action):
        acted.append(np.asarray(action, dtype=float).copy())
        return step(action)

    env.step = spy  # type: ignore[method-assign]
    torch.manual_seed(0)
    returns = sac.train_online(env, 2, seed=0, progress=False)
    assert len(returns) == 2 and np.all(np.isfinite(returns))
    assert sac.total_updates == 16 - 8 + 1  # one per step from the 8th of 16
    # Warm-up actions are the Gaussian policy's samples: some are negative, which a
    # uniform draw on the action space [0, inf) could not be.
    first = np.stack(acted[:8])
    assert (first < 0).any()


class _Rounding(gym.Wrapper):
    """Reports the action rounded to one decimal as info["replay_action"]."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {
            **info, "replay_action": np.round(np.asarray(action, dtype=float), 1)}


@pytest.mark.parametrize("num_envs", [1, 2])
def test_sac_keeps_the_actions_the_env_reports(monkeypatch, num_envs):
    from ohio_opt.rl import vector_env

    cfg = dict(network=SMALL, batch_size=8, warmup_steps=4)
    with pytest.raises(InputError, match="replay_actions"):
        SACConfig(replay_actions="decoded")
    plain = SAC(SACConfig(**cfg, replay_actions="env"), (2,), (2,))
    with pytest.raises(InputError, match="does not report"):
        plain.train_online(PointMassEnv(horizon=4), 1, seed=0, progress=False)
    kept = kept_replay_actions(monkeypatch)
    sac = SAC(SACConfig(**cfg, replay_actions="env"), (2,), (2,))
    make = lambda: _Rounding(PointMassEnv(horizon=4))  # noqa: E731
    env = make() if num_envs == 1 else vector_env(make, num_envs)
    sac.train_online(env, 2, seed=0, progress=False)
    actions = np.concatenate(kept)
    assert len(actions) == 2 * 4
    np.testing.assert_allclose(actions, np.round(actions, 1), atol=1e-6)
    assert len(np.unique(actions)) > 2  # the actions themselves, not a constant
    # The default keeps the policy's own actions (not rounded).
    kept.clear()
    SAC(SACConfig(**cfg), (2,), (2,)).train_online(make(), 1, seed=0, progress=False)
    assert not np.allclose(np.concatenate(kept), np.round(np.concatenate(kept), 1))
