"""The saturated unicycle tracker: its controller saturates where the module says, and the
windows it offers are the identifiable ones."""

from __future__ import annotations

import numpy as np
import pytest

from ohio_opt.errors import InputError
from ohio_opt.models import identifiable_windows, unicycle_tracker


def test_speed_and_turn_rate_saturate_far_from_and_off_the_heading():
    policy, dynamics = unicycle_tracker(vmax=2.0, wmax=0.5)
    state = np.array([[0.0, 0.0, 0.0]])
    near_ahead = policy.evaluate(state, np.array([[0.1, 0.0]]))
    far_behind = policy.evaluate(state, np.array([[-100.0, 1.0]]))
    np.testing.assert_allclose(near_ahead, [[2.0 * np.tanh(0.1), 0.0]], atol=1e-12)
    np.testing.assert_allclose(far_behind, [[2.0, 0.5]], atol=1e-9)
    step = dynamics.step(state, np.array([[1.0, 0.5]]))
    np.testing.assert_allclose(step, [[0.1, 0.0, 0.05]], atol=1e-12)


def test_identifiable_windows_keep_the_turn_rate_unsaturated():
    S, G = identifiable_windows(500, seed=3)
    policy, _ = unicycle_tracker()
    heading = np.arctan2(G[:, 1] - S[:, 1], G[:, 0] - S[:, 0]) - S[:, 2]
    err = np.arctan2(np.sin(heading), np.cos(heading))
    assert np.abs(err).max() <= 0.7 + 1e-12
    assert np.abs(policy.evaluate(S, G)[:, 1]).max() < 1.5  # below wmax
    # Before: 2.0 passed the check and failed inside numpy, True gave one window, and a
    # string dt a TypeError from np.isfinite.
    for n in (0, 2.0, True, "3"):
        with pytest.raises(InputError, match="n must be a positive integer"):
            identifiable_windows(n)
    for dt in (-0.1, "0.1", np.inf, None):
        with pytest.raises(InputError, match="dt must be a positive number"):
            unicycle_tracker(dt=dt)
