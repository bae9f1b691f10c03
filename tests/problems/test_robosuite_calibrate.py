"""The OSC's gains calibrated from robosuite's own logs (robosuite simulates, the
calibration never sees the gains it ran with)."""

from __future__ import annotations

import numpy as np
import pytest

from ohio_opt import Trajectories
from ohio_opt.errors import ConvergenceWarning, DeclarationError, InputError
from ohio_opt.models.osc import OSCGains, osc_pose_policy
from ohio_opt.problems.robosuite import (
    CONTROLLER_SETTINGS,
    RobosuiteEnv,
    calibrate_osc,
    collect,
    osc_inverse,
    relabel_osc,
)

# Gains no other test or table uses: every axis its own stiffness and damping ratio.
HIDDEN = OSCGains.make([120, 175, 140, 60, 42, 85], [2.0, 1.5, 0.8, 1.0, 1.3, 0.7])


@pytest.fixture(scope="module")
def hidden_lift():
    env = RobosuiteEnv("Lift", HIDDEN, seed=0)
    try:
        yield collect(env, 1, noise=0.1, seed=3, steps=40)
    finally:
        env.close()


def test_calibrate_osc_recovers_hidden_per_axis_gains_and_relabels_as_the_known_ones(
        hidden_lift):
    gains, result = calibrate_osc(hidden_lift)  # starts from robosuite's kp 150, zeta 1
    assert result.converged and result.rank == 12 and not result.unidentified
    np.testing.assert_allclose(gains.kp, HIDDEN.kp, rtol=1e-3)
    np.testing.assert_allclose(gains.damping_ratio, HIDDEN.damping_ratio, rtol=1e-3)
    calibrated = relabel_osc(hidden_lift, osc_inverse(gains)).actions
    known = relabel_osc(hidden_lift, osc_inverse(HIDDEN)).actions
    np.testing.assert_allclose(calibrated, known, atol=1e-5)
    # Without calibration (robosuite's default gains assumed) most torques cannot be
    # reproduced, which the inverse says, and the commands are wrong.
    with pytest.warns(ConvergenceWarning, match="did not converge"):
        assumed = relabel_osc(hidden_lift,
                              osc_inverse(CONTROLLER_SETTINGS["original"])).actions
    assert np.abs(assumed - known).max() > 0.05


def test_gain_params_are_refused_where_they_would_be_ignored(hidden_lift):
    with pytest.raises(DeclarationError, match="terms=True"):
        osc_pose_policy(gain_params=True)
    with pytest.raises(DeclarationError, match="drop kp="):
        osc_pose_policy(kp=100.0, terms=True, gain_params=True)
    with pytest.raises(InputError, match="empty"):
        calibrate_osc(Trajectories(**{k: v[:0] for k, v in hidden_lift.as_dict().items()}))
