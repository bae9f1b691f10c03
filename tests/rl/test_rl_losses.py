"""Loss functions and shared pieces as pure functions on hand-made tensors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from rl_helpers import make_dataset

from ohio_opt.errors import InputError
from ohio_opt.rl import SAC, FineTuneSchedule, NetworkConfig, SACConfig
from ohio_opt.rl.cql import cql_logsumexp, uniform_log_density
from ohio_opt.rl.iql import (
    MAX_ADVANTAGE_WEIGHT,
    advantage_weights,
    awr_loss,
    expectile_loss,
    td_targets,
)
from ohio_opt.rl.pointmass import PointMassEnv
from ohio_opt.rl.policies import BetaHead, DirichletHead, TanhGaussianHead
from ohio_opt.rl.sac import soft_td_targets, temperature_loss
from ohio_opt.rl.utils import (
    atomic_torch_save,
    clip_grad_norm,
    discounted_returns_to_go,
    polyak_update,
)


def test_expectile_loss_by_hand():
    diff = torch.tensor([1.0, -2.0])
    # 0.9 on the positive residual, 0.1 on the negative one.
    assert expectile_loss(diff, 0.9).item() == pytest.approx((0.9 * 1 + 0.1 * 4) / 2)
    assert expectile_loss(diff, 0.5).item() == pytest.approx(0.5 * (1 + 4) / 2)


def test_expectile_minimiser_is_above_the_mean_for_high_expectile():
    samples = torch.tensor([0.0, 0.0, 0.0, 1.0])
    grid = torch.linspace(-1, 2, 3001)
    losses = torch.stack([expectile_loss(samples - v, 0.9) for v in grid])
    best = grid[losses.argmin()].item()
    # The 0.9-expectile of {0,0,0,1} solves 0.9 (1 - v) = 0.1 * 3 v: v = 0.75.
    assert best == pytest.approx(0.75, abs=2e-3)


def test_advantage_weights_are_clipped_at_100():
    adv = torch.tensor([0.0, 1.0, 10.0, -1.0])
    w = advantage_weights(adv, temperature=3.0)
    expected = torch.tensor([1.0, math.exp(3.0), MAX_ADVANTAGE_WEIGHT, math.exp(-3.0)])
    torch.testing.assert_close(w, expected)
    assert MAX_ADVANTAGE_WEIGHT == 100.0


def test_awr_loss_does_not_train_the_weights():
    weights = torch.tensor([2.0, 0.5], requires_grad=True)
    log_prob = torch.tensor([-1.0, -3.0], requires_grad=True)
    loss = awr_loss(log_prob, weights)
    assert loss.item() == pytest.approx(-(2 * -1 + 0.5 * -3) / 2)
    loss.backward()
    assert weights.grad is None
    torch.testing.assert_close(log_prob.grad, torch.tensor([-1.0, -0.25]))


def test_td_targets_stop_only_at_terminals():
    r = torch.tensor([1.0, 1.0])
    v = torch.tensor([10.0, 10.0])
    out = td_targets(r, torch.tensor([0.0, 1.0]), v, 0.9)
    torch.testing.assert_close(out, torch.tensor([10.0, 1.0]))
    soft = soft_td_targets(r, torch.tensor([0.0, 0.0]), v, torch.tensor([1.0, -1.0]), 0.5, 0.9)
    torch.testing.assert_close(soft, torch.tensor([1 + 0.9 * 9.5, 1 + 0.9 * 10.5]))


def test_temperature_loss_sign():
    log_alpha = torch.tensor(0.0, requires_grad=True)
    # Entropy below target (log_prob high): gradient must increase alpha.
    temperature_loss(log_alpha, torch.tensor([1.0]), target_entropy=0.0).backward()
    assert log_alpha.grad.item() < 0


def _q(a: torch.Tensor) -> torch.Tensor:
    return 3.0 * torch.sin(2.0 * a[..., 0]) + a[..., 0] ** 2


def test_cql_logsumexp_matches_brute_force_integral():
    """The importance-sampled estimator against a quadrature of log ∫ exp Q(a) da."""
    grid = torch.linspace(-1.0, 1.0, 200_001, dtype=torch.float64)
    brute = math.log(torch.trapezoid(torch.exp(_q(grid[:, None])), grid).item())

    torch.manual_seed(0)
    n = 100_000
    head = TanhGaussianHead((1,))
    uniform = torch.rand(n, 1) * 2 - 1
    # Two policy proposals (as at s and s'), with their own log-densities; both cover
    # the peak of Q, as importance sampling needs (a narrow one far from it underestimates).
    raw_a = torch.tensor([[[0.3, -0.5]]]).expand(n, 1, 2)
    raw_b = torch.tensor([[[0.5, 0.0]]]).expand(n, 1, 2)
    a_pi, logp_a = head.sample(raw_a)
    b_pi, logp_b = head.sample(raw_b)
    actions = torch.cat([uniform, a_pi, b_pi])
    log_dens = torch.cat([torch.full((n,), uniform_log_density(1)), logp_a, logp_b])
    estimate = cql_logsumexp(_q(actions)[None], log_dens[None]).item()
    assert estimate == pytest.approx(brute, abs=0.02)

    # Each proposal alone is also a consistent estimator (checks the densities).
    for acts, lp in ((uniform, log_dens[:n]), (a_pi, logp_a)):
        assert cql_logsumexp(_q(acts)[None], lp[None]).item() == pytest.approx(brute, abs=0.05)


def test_cql_logsumexp_without_density_correction_is_biased():
    # The estimator must be wrong if the proposal density is ignored: guards the test above.
    torch.manual_seed(0)
    a = torch.rand(50_000, 1) * 2 - 1
    grid = torch.linspace(-1.0, 1.0, 20_001, dtype=torch.float64)
    brute = math.log(torch.trapezoid(torch.exp(_q(grid[:, None])), grid).item())
    wrong = cql_logsumexp(_q(a)[None], torch.zeros(1, 50_000)).item()
    assert abs(wrong - brute) > 0.5


def test_tanh_gaussian_log_prob_matches_torch():
    head = TanhGaussianHead((3,))
    raw = torch.randn(5, 3, 2)
    a, logp = head.sample(raw)
    mean, log_std = raw[..., 0], raw[..., 1].clamp(-5, 2)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()),
        [torch.distributions.TanhTransform(cache_size=1)],
    )
    torch.testing.assert_close(logp, dist.log_prob(a).sum(-1), atol=1e-3, rtol=1e-4)
    torch.testing.assert_close(head.log_prob(raw, a), logp, atol=1e-3, rtol=1e-4)


@pytest.mark.parametrize("floor", [0.0, 1.0])
def test_beta_head_scaled_to_capacity(floor):
    cap = np.array([5.0, 20.0])
    head = BetaHead((2,), cap, floor=floor)
    raw = torch.randn(1000, 2, 2)
    a, logp = head.sample(raw)
    assert torch.all(a >= 0) and torch.all(a <= torch.tensor(cap, dtype=torch.float32))
    x = a / torch.tensor(cap, dtype=torch.float32)
    sp = torch.nn.functional.softplus
    beta = torch.distributions.Beta(sp(raw[..., 0]) + floor + 1e-3, sp(raw[..., 1]) + floor + 1e-3)
    expected = (beta.log_prob(x.clamp(1e-6, 1 - 1e-6)) - torch.log(torch.tensor(cap))).sum(-1)
    # Concentrations below 1 put draws within float32 rounding of a bound, where a/cap does
    # not give back x exactly and the density is steep: compare the draws inside.
    inside = ((x > 1e-3) & (x < 1 - 1e-3)).all(-1)
    assert inside.float().mean() > 0.5
    torch.testing.assert_close(logp[inside], expected.float()[inside], atol=1e-4, rtol=1e-4)
    assert torch.all(head.mode(raw) <= torch.tensor(cap, dtype=torch.float32))


def _fit_beta_to_bound_actions(floor, steps=800):
    """Maximum likelihood of one Beta head on actions 90 % at the upper bound (as a
    production at capacity in a logged dataset), 10 % inside: the concentrations reached,
    the mean log-likelihood and the mean log-likelihood of the inside actions."""
    head = BetaHead((1,), 10.0, floor=floor)
    raw = torch.zeros(1, 1, 2, requires_grad=True)
    x = torch.cat([torch.full((90, 1), 10.0), torch.linspace(1.0, 9.0, 10)[:, None]])
    opt = torch.optim.Adam([raw], lr=0.1)
    for _ in range(steps):
        opt.zero_grad()
        (-head.log_prob(raw.expand(100, 1, 2), x).mean()).backward()
        opt.step()
    lp = head.log_prob(raw.detach().expand(100, 1, 2), x)
    conc = torch.nn.functional.softplus(raw.detach()).flatten() + floor
    return conc, float(lp.mean()), float(lp[90:].mean())


def test_beta_head_fits_bound_actions_without_crushing_the_rest():
    """Floor 0 (the research code's softplus, the default): a concentration below 1 piles
    mass at the bound and the inside actions keep their likelihood. Floor 1 (unimodal):
    the bound can only be reached by a large concentration, which crushes them."""
    free, free_ll, free_inside = _fit_beta_to_bound_actions(0.0)
    unimodal, uni_ll, uni_inside = _fit_beta_to_bound_actions(1.0)
    assert free.max() < 3 and free.min() < 1 and unimodal.max() > 8
    assert free_ll > uni_ll + 5 and free_inside > -5 > -8 > uni_inside
    with pytest.raises(InputError, match="floor"):
        BetaHead((1,), 1.0, floor=-1.0)


def test_dirichlet_head_on_the_simplex():
    head = DirichletHead((6,))
    raw = torch.randn(10, 6, 1)
    a, logp = head.sample(raw)
    torch.testing.assert_close(a.sum(-1), torch.ones(10))
    assert torch.all(a >= 0) and logp.shape == (10,)
    torch.testing.assert_close(head.mode(raw).sum(-1), torch.ones(10))


def test_polyak_update():
    target = [torch.zeros(3), torch.ones(2)]
    source = [torch.ones(3), torch.zeros(2)]
    polyak_update(target, source, 0.1)
    torch.testing.assert_close(target[0], torch.full((3,), 0.1))
    torch.testing.assert_close(target[1], torch.full((2,), 0.9))


def test_clip_grad_norm():
    p = torch.zeros(4, requires_grad=True)
    p.grad = torch.full((4,), 3.0)
    clip_grad_norm([p], 1.0)
    assert p.grad.norm().item() == pytest.approx(1.0, rel=1e-5)
    p.grad = torch.full((4,), 3.0)
    clip_grad_norm([p], None)
    assert p.grad.norm().item() == pytest.approx(6.0)


def test_discounted_returns_to_go_respect_episode_ends():
    rewards = np.array([1.0, 1.0, 1.0, 2.0, 2.0])
    terminals = np.array([False, False, True, False, False])
    timeouts = np.array([False, False, False, False, True])
    out = discounted_returns_to_go(rewards, terminals, timeouts, 0.5)
    np.testing.assert_allclose(out, [1.75, 1.5, 1.0, 3.0, 2.0])


def test_atomic_save_keeps_the_old_checkpoint_on_failure(tmp_path):
    path = tmp_path / "ckpt.pt"
    atomic_torch_save({"a": torch.ones(2)}, path)
    with pytest.raises(Exception):  # noqa: B017 - pickling error type varies
        atomic_torch_save({"bad": lambda: None}, path)
    assert torch.load(path, weights_only=True)["a"].tolist() == [1.0, 1.0]
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]


def test_fine_tune_schedule():
    s = FineTuneSchedule()
    assert s.offline_ratio(0) == 0.5
    assert s.offline_ratio(1500) == pytest.approx(0.25)
    assert s.offline_ratio(3000) == 0.0 and s.offline_ratio(10_000) == 0.0
    assert not s.update_actor(199) and s.update_actor(200)


def test_sac_fine_tuning_updates_critics_only_at_first():
    config = SACConfig(
        network=NetworkConfig(hidden_dims=(16, 16)), batch_size=8,
        schedule=FineTuneSchedule(critic_only_episodes=2, offline_decay_episodes=4),
    )
    sac = SAC(config, (2,), (2,))
    offline = make_dataset(n=64, obs_shape=(2,))
    actor_before = [p.detach().clone() for p in sac.actor.parameters()]
    critic_before = [p.detach().clone() for p in sac.critic.parameters()]
    returns = sac.train_online(PointMassEnv(horizon=10), 2, offline_dataset=offline,
                               progress=False)
    assert len(returns) == 2
    assert all(torch.equal(a, b) for a, b in zip(actor_before, sac.actor.parameters(),
                                                   strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(critic_before, sac.critic.parameters(),
                                                       strict=True))
    sac.train_online(PointMassEnv(horizon=10), 3, offline_dataset=offline, progress=False)
    # train_online counts episodes from 0 again: still critic-only for 2 episodes, then both.
    assert not all(torch.equal(a, b) for a, b in zip(actor_before, sac.actor.parameters(),
                                                       strict=True))


def test_sac_train_online_calls_back_after_every_episode():
    sac = SAC(SACConfig(network=NetworkConfig(hidden_dims=(8, 8)), batch_size=8,
                        warmup_steps=5), (2,), (2,))
    seen: list[tuple[int, float, int]] = []
    returns = sac.train_online(
        PointMassEnv(horizon=6), 3, seed=0, progress=False,
        callback=lambda episode, ret: seen.append((episode, ret, sac.total_updates)),
    )
    assert [e for e, _, _ in seen] == [0, 1, 2]
    assert [r for _, r, _ in seen] == returns
    # Called after the episode's updates: the update count grows between calls.
    assert seen[0][2] < seen[1][2] < seen[2][2]
