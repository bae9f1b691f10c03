"""``converged`` and ``goal_std`` under target noise.

Noisy targets leave a residual the goal cannot remove: convergence is then judged by
stationarity, and the noise variance is pooled over the converged rows only, so rows no
goal explains (outliers) neither count as converged nor inflate ``goal_std``.
"""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np

import ohio_opt as oo
from ohio_opt.models import identifiable_windows, unicycle_tracker

SIGMA = 1e-3
HORIZON = 3  # the windows' length (steps per goal)


def _noisy_repeats(windows_n: int, repeats: int, outliers: float, seed: int):
    pol, dyn = unicycle_tracker()
    inv = oo.derive_inverse(pol, dyn, horizon=HORIZON)
    S, G = identifiable_windows(windows_n, seed=seed)
    Y = inv.forward(S, G)
    rng = np.random.default_rng(seed + 1)
    SS, GG = np.repeat(S, repeats, axis=0), np.repeat(G, repeats, axis=0)
    YY = np.repeat(Y, repeats, axis=0) + SIGMA * rng.standard_normal((len(SS), 3))
    bad = rng.random(len(SS)) < outliers
    YY[bad, 2] += 1.0  # a heading no goal reaches in three steps
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", oo.IdentifiabilityWarning)
        res = inv.solve(SS, YY)
    return res, GG, bad


def test_noisy_windows_converge_by_stationarity():
    res, G, bad = _noisy_repeats(100, 5, outliers=0.03, seed=0)
    good = ~bad
    assert res.converged[good].mean() >= 0.99
    assert not res.converged[bad].any()  # far above the batch's noise level
    # The converged goals are the least-squares ones: near the truth, at the noise's scale.
    err = np.abs(res.goals - G)[good & res.converged]
    assert np.median(err) < 20 * SIGMA


def test_goal_std_matches_the_spread_over_noise_draws():
    """Laplace goal_std against a Monte Carlo over 120 noise draws of 40 windows, with 3 %
    outlier rows in the batch: within 15 %, and the pooled variance near SIGMA^2."""
    windows_n, repeats = 40, 120
    res, _, bad = _noisy_repeats(windows_n, repeats, outliers=0.03, seed=3)
    assert abs(res.noise_variance[0] / SIGMA**2 - 1) < 0.15
    keep = (~bad & res.converged).reshape(windows_n, repeats)
    goals = res.goals.reshape(windows_n, repeats, 2)
    std = res.goal_std.reshape(windows_n, repeats, 2)
    empirical = np.array([goals[i][keep[i]].std(axis=0, ddof=1) for i in range(windows_n)])
    laplace = np.array([std[i][keep[i]].mean(axis=0) for i in range(windows_n)])
    ratio = laplace / empirical
    assert abs(np.mean(ratio) - 1) < 0.15
    assert np.all(np.abs(ratio - 1) < 0.4)  # 120 draws: each spread known to ~7 %


def test_analytic_least_squares_goals_converge_under_noise():
    """Three observed actions of a two-dimensional goal, noisy: the least-squares goal is
    converged (stationary), an outlier row is not, and sigma^2 is pooled without it."""
    s, u = ca.SX.sym("s", 1), ca.SX.sym("u", 2)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=ca.vertcat(u[0] - s[0], u[1], u[0] + u[1]))
    inv = oo.derive_inverse(pol)
    assert inv.method == "analytic"
    rng = np.random.default_rng(0)
    n = 2000
    S, U = rng.standard_normal((n, 1)), rng.standard_normal((n, 2))
    A = inv.forward(S, U) + SIGMA * rng.standard_normal((n, 3))
    A[:20] += 1.0  # rows far above the noise: no goal explains them
    res = inv.solve(S, actions=A)
    assert res.converged[20:].mean() >= 0.99 and not res.converged[:20].any()
    assert abs(res.noise_variance[0] / SIGMA**2 - 1) < 0.1


def _unicycle_episodes(n: int, seed: int, outliers: float):
    """One three-step episode per window (the controller's goal held), target noise on the
    last state and a heading no goal reaches on ``outliers`` of them."""
    S, G = identifiable_windows(n, seed=seed)
    obs = np.empty((n, HORIZON, 3))
    act = np.empty((n, HORIZON, 2))
    s = S.copy()
    for k in range(HORIZON):
        d = G - s[:, :2]
        err = np.arctan2(d[:, 1], d[:, 0]) - s[:, 2]
        err = np.arctan2(np.sin(err), np.cos(err))
        a = np.column_stack([np.tanh(np.hypot(d[:, 0], d[:, 1])),
                             np.clip(2.0 * err, -1.5, 1.5)])
        obs[:, k], act[:, k] = s, a
        s = s + 0.1 * np.column_stack([a[:, 0] * np.cos(s[:, 2]), a[:, 0] * np.sin(s[:, 2]),
                                       a[:, 1]])
    nxt = np.concatenate([obs[:, 1:], s[:, None]], axis=1)
    rng = np.random.default_rng(seed + 1)
    nxt[:, -1] += SIGMA * rng.standard_normal((n, 3))
    bad = rng.random(n) < outliers
    nxt[bad, -1, 2] += 1.0
    ends = np.zeros((n, HORIZON), bool)
    ends[:, -1] = True
    data = oo.Trajectories(
        observations=obs.reshape(-1, 3), actions=act.reshape(-1, 2),
        rewards=np.zeros(n * HORIZON), next_observations=nxt.reshape(-1, 3),
        terminals=np.zeros(n * HORIZON, bool), timeouts=ends.reshape(-1))
    return data, S, nxt[:, -1], bad


def test_relabel_pools_the_noise_over_the_converged_windows():
    """relabel pools the noise variance as the inverse does, over the converged windows:
    the outlier windows' residuals (about 1 rad against a noise of 1e-3) stay out of it
    (before, every finite residual entered and the variance came out 14,500 times too
    large)."""
    pol, dyn = unicycle_tracker()
    inv = oo.derive_inverse(pol, dyn, horizon=HORIZON)
    data, S, Y, bad = _unicycle_episodes(300, seed=5, outliers=0.05)
    assert bad.sum() >= 5
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", oo.IdentifiabilityWarning)
        direct = inv.solve(S, Y)
        high = oo.relabel(data, inv, progress=False)
    meta = high.metadata["uncertainty"]
    assert meta["noise_variance_source"] == "estimated"
    assert abs(meta["noise_variance"] / SIGMA**2 - 1) < 0.25
    # Within a few per cent of one call's estimate: the stationarity rule judges an
    # outlier against its chunk's median noise, so a row near the cut may fall either way.
    np.testing.assert_allclose(meta["noise_variance"], direct.noise_variance[0], rtol=0.05)
    assert not high["converged"][bad].any()
