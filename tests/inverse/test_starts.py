"""Gauss-Newton's default start: the batched multi-start, ``init=`` and what is reported.

The unicycle's goal is a target position; started at the goal zero (the old default) most
windows far from the origin saturate and the solver wanders off. The multi-start must
recover the true goals without help, never make a goal worse, and say apart a goal that
did not converge, one the data do not determine, a set-valued one and a non-unique one.
"""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np
import pytest

import ohio_opt as oo
from ohio_opt.errors import ConvergenceWarning, IdentifiabilityWarning, InputError
from ohio_opt.inverse import InverseResult, warn_if_unidentifiable
from ohio_opt.models import identifiable_windows, unicycle_tracker

HORIZON = 3  # the windows' length (steps per goal)


def _solve(inv, S, Y, **kw):
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        res = inv.solve(S, Y, **kw)
    return res, [w for w in record if issubclass(w.category, IdentifiabilityWarning)]


def test_unicycle_default_start_recovers_the_true_goals():
    """Clean windows, default settings: >= 99.5 % of goals within 1e-6 of the truth."""
    pol, dyn = unicycle_tracker()
    inv = oo.derive_inverse(pol, dyn, horizon=HORIZON)
    S, G = identifiable_windows(1000)
    Y = inv.forward(S, G)
    res, record = _solve(inv, S, Y)
    right = np.abs(res.goals - G).max(axis=1) <= 1e-6
    assert right.mean() >= 0.995
    assert np.abs(res.goals).max() < 20  # nothing wandered off
    assert res.converged.mean() >= 0.995 and not res.non_unique.any()
    assert not [w for w in record if issubclass(w.category, ConvergenceWarning)]
    # Every start comes from a row's own data and seed: chunks give the same bits.
    whole = inv.solve(S[:60], Y[:60])
    parts = [inv.solve(S[i:j], Y[i:j]) for i, j in ((0, 7), (7, 8), (8, 60))]
    np.testing.assert_array_equal(np.vstack([p.goals for p in parts]), whole.goals)
    np.testing.assert_array_equal(np.concatenate([p.iterations for p in parts]),
                                  whole.iterations)
    np.testing.assert_array_equal(whole.goals, res.goals[:60])
    # The single start alone (the old default) fails on the windows far from the origin.
    single = oo.derive_inverse(pol, dyn, horizon=HORIZON, multistart="off", fallback=None)
    alone, _ = _solve(single, S, Y)
    assert np.mean(np.abs(alone.goals - G).max(axis=1) <= 1e-6) < 0.9


def test_init_accepts_a_function_of_the_start_states():
    pol, dyn = unicycle_tracker()
    inv = oo.derive_inverse(pol, dyn, horizon=HORIZON)
    S, G = identifiable_windows(200, seed=1)
    Y = inv.forward(S, G)
    seen = []

    def ahead(states):
        seen.append(states.copy())
        return states[:, :2] + 0.5 * np.column_stack([np.cos(states[:, 2]),
                                                      np.sin(states[:, 2])])

    res = inv.solve(S, Y, init=ahead)
    np.testing.assert_array_equal(seen[0], S)
    np.testing.assert_array_equal(res.goals, inv.solve(S, Y, init=ahead(S)).goals)
    assert np.mean(np.abs(res.goals - G).max(axis=1) <= 1e-6) >= 0.99
    with pytest.raises(InputError, match=r"init was called with the start states.*\(200, 2\)"):
        inv.solve(S, Y, init=lambda states: states)


def test_restarts_never_make_a_converged_goal_worse():
    """More effort (restarts=5) keeps every goal the default already solved."""
    pol, dyn = unicycle_tracker()
    kw = dict(horizon=HORIZON, lower=-10, upper=10)
    S, G = identifiable_windows(1000, seed=1)
    inv0 = oo.derive_inverse(pol, dyn, **kw)
    Y = inv0.forward(S, G)
    r0, _ = _solve(inv0, S, Y)
    r5, _ = _solve(oo.derive_inverse(pol, dyn, restarts=5, **kw), S, Y)
    assert not np.any(r0.converged & ~r5.converged)
    assert np.all(r5.residual[r0.converged] <= np.maximum(1e-6, 2 * r0.residual[r0.converged]))


def _sign_policies():
    s, r, a = ca.SX.sym("s", 1), ca.SX.sym("r", 2), ca.SX.sym("a", 2)
    explicit = oo.ExplicitPolicy(state=s, goal=r, action=ca.vertcat(r[0] * r[0], r[1] + 0 * s[0]))
    implicit = oo.ImplicitPolicy(
        state=s, goal=r, action=a,
        objective=0.5 * ca.sumsqr(a) - (r[0] * r[0]) * a[0] - r[1] * a[1] + 0 * s[0],
        constraints=[a <= 10, a >= -10])
    return explicit, implicit


@pytest.mark.parametrize("kind", ["explicit", "implicit"])
def test_sign_of_a_squared_goal_is_reported_non_unique(kind):
    """The action sees r0 only through r0^2: both signs fit, so the goal is non-unique."""
    pol = dict(zip(("explicit", "implicit"), _sign_policies(), strict=True))[kind]
    inv = oo.derive_inverse(pol)
    assert inv.method == ("gauss_newton" if kind == "explicit" else "kkt")
    rng = np.random.default_rng(0)
    n = 40
    S = rng.uniform(-1, 1, (n, 1))
    R = np.column_stack([rng.choice([-1, 1], n) * rng.uniform(0.3, 1.5, n),
                         rng.uniform(-1, 1, n)])
    res, record = _solve(inv, S, None, actions=inv.forward(S, R))
    assert res.converged.all()
    np.testing.assert_allclose(np.abs(res.goals), np.abs(R), atol=1e-6)
    assert res.non_unique.all() and not res.determined.any()
    msgs = [str(w.message) for w in record]
    assert any(f"{n} of {n} transitions is not unique" in m and "prior" in m for m in msgs)
    # A prior chooses: toward the true sign every goal is recovered and none is flagged.
    chosen, _ = _solve(inv, S, None, actions=inv.forward(S, R), prior=R, prior_weight=1e-6)
    assert np.all(np.sign(chosen.goals[:, 0]) == np.sign(R[:, 0]))


def test_a_squared_goal_beside_a_saturated_one_is_non_unique_whichever_start_solved_it():
    """The sign of u1 is seen only through u1^2, u0 through a saturating offset from the
    state: rows are solved by the later starts (the state in u0's place, the draws, CEM),
    and every solved row must still be found non-unique, none reported determined."""
    s, u = ca.SX.sym("s", 1), ca.SX.sym("u", 2)
    action = ca.vertcat(ca.fmin(ca.fmax(2.0 * (u[0] - s[0]), -1), 1), u[1] ** 2 * s[0])
    inv = oo.derive_inverse(oo.ExplicitPolicy(state=s, goal=u, action=action))
    rng = np.random.default_rng(0)
    S = rng.uniform(0.5, 1.5, (200, 1))
    G = np.column_stack([S[:, 0] + rng.uniform(-0.4, 0.4, 200), rng.uniform(0.5, 1.5, 200)])
    res, _ = _solve(inv, S, None, actions=inv.forward(S, G))
    assert res.converged.mean() >= 0.9
    assert res.non_unique[res.converged].all()
    assert not res.determined.any()
    np.testing.assert_allclose(np.abs(res.goals[res.converged]), G[res.converged], atol=1e-6)


def test_identified_goals_are_not_flagged_non_unique():
    pol, dyn = unicycle_tracker()
    inv = oo.derive_inverse(pol, dyn, horizon=HORIZON)
    S, G = identifiable_windows(200, seed=5)
    res, record = _solve(inv, S, inv.forward(S, G))
    assert not res.non_unique.any() and res.determined.mean() >= 0.995
    assert not record


def test_a_goal_that_did_not_converge_is_not_called_unidentifiable():
    """Stopped far in saturation the goal is no solution: "did not converge", said with
    what to do; a rank deficiency at converged goals is said apart."""
    pol, dyn = unicycle_tracker()
    inv = oo.derive_inverse(pol, dyn, horizon=HORIZON, fallback=None, max_iterations=2)
    S, G = identifiable_windows(100, seed=6)
    res, record = _solve(inv, S, inv.forward(S, G), init=np.full((100, 2), 40.0))
    failed = int((~res.converged).sum())
    assert failed > 10
    assert [type(w.message) for w in record] == [ConvergenceWarning]
    msg = str(record[0].message)
    assert f"did not converge on {failed} of 100 transitions" in msg
    assert "init=" in msg and "restarts=" in msg and "do not determine" not in msg
    # Converged, but only u0 + u1 is seen: the identifiability warning alone.
    s, u = ca.SX.sym("s", 1), ca.SX.sym("u", 2)
    sum_pol = oo.ExplicitPolicy(state=s, goal=u, action=ca.tanh(u[0] + u[1] - s[0]))
    inv = oo.derive_inverse(sum_pol)
    rng = np.random.default_rng(1)
    S, U = rng.uniform(-1, 1, (20, 1)), rng.uniform(-1, 1, (20, 2))
    res, record = _solve(inv, S, None, actions=inv.forward(S, U))
    assert res.converged.all()
    assert [type(w.message) for w in record] == [IdentifiabilityWarning]
    assert "do not determine the goal of 20 of 20 transitions" in str(record[0].message)


def test_set_valued_goals_name_the_range():
    goals = np.array([[0.5, 1.0], [0.2, 0.3], [0.0, 0.0]])
    goal_range = np.stack([goals, goals], axis=-1)
    goal_range[0, 1] = [0.7, 1.9]  # widest
    goal_range[1, 0] = [0.1, 0.25]
    goal_range[2, 0] = [-5.0, 5.0]  # not converged: not counted
    res = InverseResult(goals=goals, residual=np.array([0.0, 0.0, 1.0]),
                        converged=np.array([True, True, False]), iterations=np.zeros(3, int),
                        method="kkt", fallback_used=np.zeros(3, bool), rank=np.full(3, 2),
                        goal_range=goal_range)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        warn_if_unidentifiable(res, 2)
    kinds = [type(w.message) for w in record]
    assert kinds.count(ConvergenceWarning) == 1 and kinds.count(IdentifiabilityWarning) == 1
    msg = next(str(w.message) for w in record if type(w.message) is IdentifiabilityWarning)
    assert "2 of 3 transitions is set-valued" in msg
    assert "any goal in [0.7, 1.9] along component 1 gives this action" in msg
    assert "prior" in msg
