"""The CasADi OSC_POSE against robosuite's own torques on recorded states."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import ohio_opt as oo
from ohio_opt.errors import DeclarationError, InputError
from ohio_opt.models.osc import (
    ARM_DOF,
    OUTPUT_MAX,
    ROBOT_DOF,
    TERMS_PER_SUBSTEP,
    TORQUE_LIMITS,
    OSCGains,
    command_range,
    osc_pose_policy,
    policy_params,
)
from ohio_opt.problems.robosuite.env import CONTROLLER_SETTINGS, SUBSTEPS, RobosuiteEnv

TOLERANCE = 1e-9
STEPS = 12


def _float64_quat2mat(quaternion):
    return Rotation.from_quat(np.asarray(quaternion, dtype=float)).as_matrix()


def _record(env: RobosuiteEnv, commands: np.ndarray, seed: int):
    _, info = env.reset(seed=seed)
    states, torques = [], []
    for u in commands:
        _, _, _, _, step = env.step(np.append(u, 0.0))
        states.append(step["substep_states"])
        torques.append(step["torques"].reshape(-1))
    q0 = np.tile(info["initial_joints"], (len(commands), 1))
    return np.array(states), np.array(torques), q0


def _commands(seed: int, rotation: bool = True) -> np.ndarray:
    # Beyond ±1 on purpose: robosuite clips the command, and large ones clip torques.
    u = np.random.default_rng(seed).uniform(-1.3, 1.3, (STEPS, 6))
    if not rotation:
        u[:, 3:] = 0.0
    return u


@pytest.fixture(scope="module")
def envs():
    made = {name: RobosuiteEnv("Lift", gains, seed=0) for name, gains in
            CONTROLLER_SETTINGS.items()}
    yield made
    for env in made.values():
        env.close()


@pytest.mark.parametrize("setting", list(CONTROLLER_SETTINGS))
def test_osc_reproduces_robosuite_torques(envs, setting, monkeypatch):
    # robosuite rounds the rotation command's quaternion through float32 (quat2mat); with
    # that rounding removed the law must agree to rounding, clipped torques included.
    import robosuite.utils.transform_utils as transform

    monkeypatch.setattr(transform, "quat2mat", _float64_quat2mat)
    gains = CONTROLLER_SETTINGS[setting]
    commands = _commands(1)
    states, torques, q0 = _record(envs[setting], commands, seed=5)
    policy = osc_pose_policy(gains.kp, gains.damping_ratio, substeps=SUBSTEPS)
    x, params = policy_params(states, q0)
    predicted = policy.evaluate(x, commands, params=params)
    assert predicted.shape == (STEPS, SUBSTEPS * ARM_DOF)
    assert np.abs(predicted - torques).max() < TOLERANCE
    limits = np.tile(TORQUE_LIMITS, SUBSTEPS)
    assert np.any(np.isclose(np.abs(torques), limits)), "no clipped torque was exercised"
    assert np.any(np.abs(torques) < limits - 1.0), "every torque clipped"
    # The same law over the goal-independent terms (what the inverse iterates on).
    light = osc_pose_policy(gains.kp, gains.damping_ratio, substeps=SUBSTEPS, terms=True)
    x_t, params_t = policy_params(states, q0, terms=True)
    assert params_t["osc_terms"].shape == (STEPS, SUBSTEPS * TERMS_PER_SUBSTEP)
    assert np.abs(light.evaluate(x_t, commands, params=params_t) - torques).max() < TOLERANCE
    # Clipping only the torques logged at their limits reproduces the log as well.
    _, masked = policy_params(states, q0, terms=True, torques=torques)
    assert 0 < masked["clip_mask"].sum() < masked["clip_mask"].size
    assert np.abs(light.evaluate(x_t, commands, params=masked) - torques).max() < TOLERANCE
    # Evaluated in blocks of a few rows (as a replay of a million rows is), the same terms.
    import ohio_opt._batch as batch

    monkeypatch.setattr(batch, "MAX_BLOCK_COLUMNS", 7)
    _, blocked = policy_params(states, q0, terms=True, torques=torques)
    np.testing.assert_array_equal(blocked["osc_terms"], masked["osc_terms"])


def test_osc_other_gains_do_not_reproduce(envs, monkeypatch):
    import robosuite.utils.transform_utils as transform

    monkeypatch.setattr(transform, "quat2mat", _float64_quat2mat)
    commands = _commands(2) * 0.5
    states, torques, q0 = _record(envs["modified damping"], commands, seed=6)
    original = osc_pose_policy(substeps=SUBSTEPS)
    x, params = policy_params(states, q0)
    assert np.abs(original.evaluate(x, commands, params=params) - torques).max() > 1e-3


def test_unpatched_robosuite_matches_up_to_float32_rotation(envs):
    env = envs["original"]
    policy = osc_pose_policy(substeps=SUBSTEPS)
    # Position commands: the rotation is exactly the identity, no rounding anywhere.
    commands = _commands(3, rotation=False)
    states, torques, q0 = _record(env, commands, seed=7)
    x, params = policy_params(states, q0)
    assert np.abs(policy.evaluate(x, commands, params=params) - torques).max() < TOLERANCE
    # Rotation commands: robosuite's float32 quaternion costs about 1e-5 Nm.
    commands = _commands(4)
    states, torques, q0 = _record(env, commands, seed=8)
    x, params = policy_params(states, q0)
    assert np.abs(policy.evaluate(x, commands, params=params) - torques).max() < 1e-3


def test_output_max_scales_the_command_as_robosuite_does(monkeypatch):
    # robosuite's output_max / output_min set what a unit command moves the goal by.
    import robosuite.utils.transform_utils as transform

    monkeypatch.setattr(transform, "quat2mat", _float64_quat2mat)
    gains = CONTROLLER_SETTINGS["modified damping"]
    env = RobosuiteEnv("Lift", gains, seed=0, output_max=3.0)
    assert env.output_max == tuple(3.0 * np.array(OUTPUT_MAX))
    commands = _commands(9) * 0.6
    try:
        states, torques, q0 = _record(env, commands, seed=9)
    finally:
        env.close()
    x, params = policy_params(states, q0)
    for wide in (3.0, [0.15, 0.15, 0.15, 1.5, 1.5, 1.5]):
        law = osc_pose_policy(gains.kp, gains.damping_ratio, substeps=SUBSTEPS, output_max=wide)
        assert np.abs(law.evaluate(x, commands, params=params) - torques).max() < TOLERANCE
        light = osc_pose_policy(gains.kp, gains.damping_ratio, substeps=SUBSTEPS, terms=True,
                                output_max=wide)
        x_t, params_t = policy_params(states, q0, terms=True)
        assert np.abs(light.evaluate(x_t, commands, params=params_t) - torques).max() < TOLERANCE
    default = osc_pose_policy(gains.kp, gains.damping_ratio, substeps=SUBSTEPS)
    assert np.abs(default.evaluate(x, commands, params=params) - torques).max() > 1e-3


def test_command_range():
    assert command_range() == OUTPUT_MAX == (0.05, 0.05, 0.05, 0.5, 0.5, 0.5)
    assert command_range(2) == (0.1, 0.1, 0.1, 1.0, 1.0, 1.0)
    assert command_range([1, 2, 3, 4, 5, 6]) == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)


def test_policy_layout():
    policy = osc_pose_policy(substeps=3)
    assert (policy.n_state, policy.n_goal, policy.n_action) == (2 * ROBOT_DOF, 6, 3 * ARM_DOF)
    names = oo.derive_inverse(policy).param_names
    assert names == ("substep_joint_states", "initial_joints")
    single = osc_pose_policy(substeps=1)
    assert oo.derive_inverse(single).param_names == ("initial_joints",)
    light = osc_pose_policy(substeps=3, terms=True)
    assert (light.n_state, light.n_action) == (2 * ROBOT_DOF, 3 * ARM_DOF)
    assert oo.derive_inverse(light).param_names == ("osc_terms", "clip_mask")


@pytest.mark.parametrize(
    "kwargs",
    [{"kp": -1.0}, {"kp": [150, 150]}, {"damping_ratio": float("nan")}, {"kp": "stiff"},
     {"substeps": 0}, {"output_max": 0.0}, {"output_max": [0.1, 0.1]},
     {"output_max": -1.0}, {"output_max": "wide"}],
)
def test_bad_gains_refused(kwargs):
    with pytest.raises(DeclarationError):
        osc_pose_policy(**kwargs)


def test_policy_params_shapes():
    with pytest.raises(InputError, match="substeps"):
        policy_params(np.zeros((4, 18)), np.zeros((4, 7)))
    with pytest.raises(InputError, match="initial_joints"):
        policy_params(np.zeros((4, 5, 18)), np.zeros((3, 7)))
    with pytest.raises(InputError, match="torques"):
        policy_params(np.zeros((4, 5, 18)), np.zeros((4, 7)), terms=True, torques=np.zeros(4))


def test_gains_config():
    gains = OSCGains.make([150, 150, 150, 50, 50, 50], 1.0)
    assert gains.as_config() == {"kp": [150.0] * 3 + [50.0] * 3, "damping_ratio": [1.0] * 6}
    assert np.allclose(gains.kd, 2 * np.sqrt(gains.kp))
