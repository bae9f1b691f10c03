"""relabel: goal scaling from converged goals, init= per window, misaligned next states."""

from __future__ import annotations

import logging
import warnings

import casadi as ca
import numpy as np
import pytest

import ohio_opt as oo
from ohio_opt.errors import InputError


def tracker():
    """A saturated 2-D tracker: a step moves at most 0.5 per component."""
    s, g, a = ca.SX.sym("s", 2), ca.SX.sym("g", 2), ca.SX.sym("a", 2)
    dyn = oo.Dynamics(state=s, action=a, next_state=s + 0.5 * a)
    return oo.ExplicitPolicy(state=s, goal=g, action=ca.tanh(g - s)), dyn


def windows(n=300, unreachable=30, seed=0):
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1, 1, (n, 2))
    goals = s + rng.uniform(-1, 1, (n, 2))
    nxt = s + 0.5 * np.tanh(goals - s)
    bad = np.sort(rng.choice(n, unreachable, replace=False))
    nxt[bad] = s[bad] + 0.8  # beyond the saturation: no goal reaches it
    data = oo.Trajectories(observations=s, actions=np.tanh(goals - s), rewards=np.zeros(n),
                           terminals=np.zeros(n, bool), timeouts=np.ones(n, bool),
                           next_observations=nxt)
    return data, goals, bad


def test_wrong_goals_kept_do_not_squash_the_good_goals_scale(caplog):
    data, goals, bad = windows()
    inv = oo.derive_inverse(*tracker())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with caplog.at_level(logging.INFO, logger="ohio_opt.relabel"):
            high = oo.relabel(data, inv, progress=False)
    good = np.setdiff1d(np.arange(len(data)), bad)
    assert len(high) == 300  # the wrong goals are kept (no max_residual) ...
    assert not high["converged"][bad].any() and high["converged"][good].all()
    np.testing.assert_allclose(high["goals"][good], goals[good], atol=1e-8)
    # ... but set no scaling bound: the good goals' scaled actions keep their spread.
    assert np.all(high.actions[good].std(axis=0) > 0.3)
    assert np.all(np.abs(high.actions[good]) <= 1 + 1e-12)
    np.testing.assert_allclose(high.metadata["goal_low"], goals[good].min(axis=0))
    np.testing.assert_allclose(high.metadata["goal_high"], goals[good].max(axis=0))
    scaling = high.metadata["goal_scaling"]
    assert scaling["source"] == "converged" and scaling["windows"] == 270
    assert scaling["left_out_unconverged"] == 30 and scaling["left_out_outliers"] == 0
    assert "goal scaling (goal_low/goal_high) from 270 of 300 kept windows" in caplog.text
    assert "30 unconverged" in caplog.text


def test_without_converged_goals_gross_outliers_still_set_no_bound():
    rng = np.random.default_rng(1)
    goals = rng.uniform(-1, 1, (200, 2))
    goals[:5] = 1e6
    from ohio_opt.relabel import _scaling_bounds

    lo, hi, rec = _scaling_bounds(goals, np.zeros(200, bool), 2)
    assert rec["source"].startswith("kept") and rec["left_out_outliers"] == 5
    np.testing.assert_allclose(hi, goals[5:].max(axis=0))
    np.testing.assert_allclose(lo, goals[5:].min(axis=0))


def test_given_goal_bounds_are_recorded_as_such():
    data, _, _ = windows(n=60, unreachable=0)
    high = oo.relabel(data, oo.derive_inverse(*tracker()), progress=False,
                      goal_bounds=(-3, 3))
    assert high.metadata["goal_scaling"]["source"] == "goal_bounds"
    assert high.metadata["goal_low"] == [-3.0, -3.0]


@pytest.mark.parametrize("form", ["array", "per_row", "callable"])
def test_init_reaches_every_chunk(form, monkeypatch):
    data, goals, _ = windows(n=100, unreachable=0)
    inv = oo.derive_inverse(*tracker())
    seen = []
    real = oo.Inverse.solve

    def spy(self, *args, **kwargs):
        seen.append(np.array(kwargs["init"]))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(oo.Inverse, "solve", spy)
    init = {"array": np.array([0.25, -0.25]), "per_row": goals + 0.01,
            "callable": lambda s: s + 0.0}[form]
    high = oo.relabel(data, inv, progress=False, chunk_size=32, init=init)
    assert [len(x) for x in seen] == [32, 32, 32, 4]
    got = np.concatenate(seen)
    want = {"array": np.broadcast_to([0.25, -0.25], (100, 2)), "per_row": goals + 0.01,
            "callable": data.observations}[form]
    np.testing.assert_array_equal(got, want)
    assert high.metadata["init"] == {"array": "constant", "per_row": "per_row",
                                     "callable": "callable"}[form]
    if form == "per_row":  # started next to the answer
        np.testing.assert_allclose(high["goals"], goals, atol=1e-8)


def test_init_of_the_wrong_shape_is_refused():
    data, _, _ = windows(n=20, unreachable=0)
    inv = oo.derive_inverse(*tracker())
    with pytest.raises(InputError, match=r"init must be a \(2,\) goal, a \(20, 2\) array"):
        oo.relabel(data, inv, progress=False, init=np.zeros(3))
    with pytest.raises(InputError, match="init must return one starting goal per window"):
        oo.relabel(data, inv, progress=False, init=lambda s: np.zeros((3, 2)))
    with pytest.raises(InputError, match="non-finite starting goals"):
        oo.relabel(data, inv, progress=False, init=np.array([np.nan, 0.0]))


def test_misaligned_next_observations_are_named_not_blamed_on_identifiability():
    """next_observations shifted by one row (a common slip): relabel says so."""
    rng = np.random.default_rng(3)
    n = 60
    s = np.zeros((n + 1, 2))
    pol, dyn = tracker()
    goals = rng.uniform(-1, 1, (n, 2))
    for t in range(n):
        s[t + 1] = s[t] + 0.5 * np.tanh(goals[t] - s[t])
    shifted = np.vstack([s[2:], s[-1:]])  # next_observations[t] = s[t + 2]: off by one
    data = oo.Trajectories(observations=s[:-1], actions=np.tanh(goals - s[:-1]),
                           rewards=np.zeros(n), terminals=np.zeros(n, bool),
                           timeouts=np.r_[np.zeros(n - 1, bool), True],
                           next_observations=shifted)
    with pytest.warns(UserWarning, match=r"next_observations\[t\] differs from "
                                         r"observations\[t\+1\] at 59 rows"):
        high = oo.relabel(data, oo.derive_inverse(pol, dyn), progress=False)
    assert high.metadata["next_observation_breaks"] == 59
    # Aligned data: no such warning, and no breaks recorded.
    good = oo.Trajectories(observations=s[:-1], actions=np.tanh(goals - s[:-1]),
                           rewards=np.zeros(n), terminals=np.zeros(n, bool),
                           timeouts=np.r_[np.zeros(n - 1, bool), True],
                           next_observations=s[1:])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        high = oo.relabel(good, oo.derive_inverse(pol, dyn), progress=False)
    assert high.metadata["next_observation_breaks"] == 0
