"""robosuite's Lift and Door with the Panda under ``OSC_POSE``, as gymnasium environments.

Headless (no renderer, no offscreen renderer, no camera observations, ``MUJOCO_GL`` set to
``disable`` before robosuite is imported) and with nothing downloaded at run time.

Settings (stated once, used everywhere in this package):

* ``control_freq=100`` with robosuite's 0.002 s physics step: 5 substeps per ``step``, the
  paper's T = 5 between the high-level command and the low-level torques;
* horizon 500 control steps; shaped rewards (``reward_shaping=True``);
* ``lite_physics=True`` (robosuite 1.5's default: ``mj_step1`` before the controller,
  ``mj_step2`` after, so the controller reads the kinematics of the state it acts on);
* the OSC's ``kp`` and ``damping_ratio`` are arguments (robosuite's controller config), so
  the same task runs under the original and the modified controllers.

Every ``step`` records what the controller's inverse needs: ``(q, v)`` of the 9 robot dofs
read by the controller at each substep and the 7 arm torques it applied there (``ctrl``,
already clipped to the actuator range); ``reset`` reports the episode's initial arm joints
(the nullspace target). After ``reset`` the arm controller re-reads the simulator state
(robosuite leaves the first step with the mass matrix of the configuration before the
gripper's reset, so its first torques would not follow from the logged state).

Observation (flat ``float64``): ``q`` (9), ``v`` (9), end-effector position (3) and
quaternion ``(x, y, z, w)`` (4), then robosuite's ``object-state`` (Lift: cube position,
quaternion, gripper-to-cube vector; Door: door and handle positions, hinge angle, the
eef-to-door and eef-to-handle vectors, handle angle).
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np

from ohio_opt.errors import InputError
from ohio_opt.models.osc import ARM_DOF, ROBOT_DOF, OSCGains, command_range

__all__ = [
    "TASKS",
    "CONTROL_FREQ",
    "SUBSTEPS",
    "HORIZON",
    "CONTROLLER_SETTINGS",
    "STATE_SLICE",
    "EEF_POS_SLICE",
    "EEF_QUAT_SLICE",
    "OBJECT_START",
    "RobosuiteEnv",
    "controller_state",
]

TASKS = ("Lift", "Door")
#: Control steps per second; with the 0.002 s physics step, :data:`SUBSTEPS` per step.
CONTROL_FREQ = 100
SUBSTEPS = 5
HORIZON = 500
#: The three controller settings of the paper's Table 2 (name -> kp, damping_ratio).
CONTROLLER_SETTINGS: dict[str, OSCGains] = {
    "original": OSCGains.make(150.0, 1.0),
    "modified stiffness": OSCGains.make([150, 150, 150, 50, 50, 50], 1.0),
    "modified damping": OSCGains.make(150.0, [3, 3, 3, 1, 1, 1]),
}
#: Observation columns of the controller's state ``(q, v)`` at the step's first substep.
STATE_SLICE = slice(0, 2 * ROBOT_DOF)
EEF_POS_SLICE = slice(18, 21)
EEF_QUAT_SLICE = slice(21, 25)
OBJECT_START = 25
#: robosuite's robot observables the observation reads (besides the object's).
_READ_OBSERVABLES = ("robot0_eef_pos", "robot0_eef_quat")


def controller_state(observations: Any) -> np.ndarray:
    """The OSC policy's state ``(q, v)`` (18,) from observations ``(N, d)``."""
    return np.asarray(observations, dtype=float)[..., STATE_SLICE]


def _robosuite() -> Any:
    os.environ.setdefault("MUJOCO_GL", "disable")
    import robosuite

    return robosuite


class RobosuiteEnv(gym.Env):  # type: ignore[misc]
    """One robosuite task under the OSC with given gains, gymnasium API.

    Parameters
    ----------
    task : {"Lift", "Door"}
    gains : OSCGains, optional
        The OSC's stiffness and damping ratio (default the original ``kp=150``, ``ζ=1``);
        see :data:`CONTROLLER_SETTINGS`.
    horizon : int
        Control steps per episode (``truncated`` after that many).
    control_freq : int
        Control steps per second (100: 5 substeps).
    seed : int, optional
        Seed of robosuite's initialisation noise and object placement.
    arm_controller : dict, optional
        A robosuite part-controller config that replaces the OSC for the arm (e.g.
        ``{"type": "JOINT_TORQUE", ...}``; ``gains`` are then unused); the action is then
        that controller's input followed by the gripper command.
    output_max : float or 6 floats, optional
        The OSC's command range (robosuite's ``output_max``, ``output_min`` its negative):
        ``None`` for robosuite's ±0.05 m / ±0.5 rad (the same default in robosuite 1.4.1
        and 1.5.2, what every table uses), a number to scale it, or six values
        (``models.osc.command_range``).

    ``step`` returns ``info`` with ``success`` (robosuite's ``_check_success``),
    ``substep_states`` ``(substeps, 18)`` and ``torques`` ``(substeps, 7)``; ``reset``
    returns ``info`` with ``initial_joints`` (7,).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        task: str = "Lift",
        gains: OSCGains | None = None,
        *,
        horizon: int = HORIZON,
        control_freq: int = CONTROL_FREQ,
        seed: int | None = None,
        arm_controller: dict[str, Any] | None = None,
        output_max: Any = None,
    ) -> None:
        if task not in TASKS:
            raise InputError(f"task must be one of {TASKS}, got {task!r}.")
        if not isinstance(horizon, int) or horizon < 1:
            raise InputError(f"horizon must be a positive integer, got {horizon!r}.")
        suite = _robosuite()
        from robosuite.controllers import load_composite_controller_config

        self.task = task
        self.gains = gains or CONTROLLER_SETTINGS["original"]
        config = load_composite_controller_config(robot="Panda")
        right = config["body_parts"]["right"]
        #: The OSC's command range per axis (what a unit command moves the goal by).
        self.output_max = command_range(output_max)
        if arm_controller is None:
            right.update(self.gains.as_config())
            right.update(output_max=list(self.output_max),
                         output_min=[-x for x in self.output_max])
        else:
            config["body_parts"]["right"] = {**arm_controller, "gripper": right["gripper"]}
        self._env = suite.make(
            task,
            robots="Panda",
            controller_configs=config,
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            control_freq=control_freq,
            horizon=horizon,
            reward_shaping=True,
            ignore_done=True,
            lite_physics=True,
            hard_reset=False,
            seed=seed,
        )
        model = self._env.sim.model
        ratio = self._env.control_timestep / self._env.model_timestep
        self.substeps = round(ratio)
        if abs(ratio - self.substeps) > 1e-9:
            raise InputError(
                f"control_freq={control_freq} does not give a whole number of physics steps "
                f"({ratio:.3f})."
            )
        self.horizon = horizon
        self._robot = self._env.robots[0]
        self._arm = self._robot.part_controllers["right"]
        if list(self._arm.qvel_index) != list(range(ARM_DOF)) or model.nu < ARM_DOF:
            raise InputError("unexpected robosuite layout: the Panda's arm is not dofs 0-6.")
        if not np.allclose(self._arm.origin_ori if self._arm.origin_ori is not None
                           else np.eye(3), np.eye(3)):
            raise InputError("the OSC's base frame is rotated; the symbolic OSC assumes not.")
        # robosuite computes every enabled observable at each control step; the ones the
        # observation does not read (joint positions and their cos / sin, velocities,
        # accelerations, the site quaternion, gripper joints: the state comes from the
        # simulator instead) are switched off, which leaves the others' values as they are.
        for name, observable in self._env._observables.items():
            if observable.modality != "object" and name not in _READ_OBSERVABLES:
                self._env.modify_observable(name, "enabled", False)
        # The controller's state and torques at each substep of the current step.
        self._step_states = np.zeros((self.substeps, 2 * ROBOT_DOF))
        self._step_torques = np.zeros((self.substeps, ARM_DOF))
        self._recorded = 0
        self._t = 0
        obs, _ = self.reset()
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, obs.shape, np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self._env.action_dim,), np.float64)

    # -- gymnasium API ------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            # robosuite shares one Generator between placement sampler and robots.
            self._env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        raw = self._env.reset()
        self._record_controls()
        self._arm.update(force=True)
        self._t = 0
        return self._observe(raw), {"initial_joints": np.array(self._arm.initial_joint)}

    def step(
        self, action: Any
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=float)
        n = self._env.action_dim
        if a.shape != (n,):
            raise InputError(f"action must have shape ({n},) (the arm controller's input, then "
                             f"the gripper), got {a.shape}.")
        # Fresh arrays each step (the info's arrays are the caller's to keep).
        self._step_states = np.empty((self.substeps, 2 * ROBOT_DOF))
        self._step_torques = np.empty((self.substeps, ARM_DOF))
        self._recorded = 0
        raw, reward, _, _ = self._env.step(a)
        self._t += 1
        if self._recorded != self.substeps:
            raise RuntimeError(f"robosuite ran the controller {self._recorded} times in a "
                               f"step, not the {self.substeps} substeps")
        info = {
            "success": bool(self._env._check_success()),
            "substep_states": self._step_states,
            "torques": self._step_torques,
        }
        return self._observe(raw), float(reward), False, self._t >= self.horizon, info

    def close(self) -> None:
        self._env.close()

    # -- helpers ------------------------------------------------------------------------

    @property
    def robosuite_env(self) -> Any:
        """The wrapped robosuite environment."""
        return self._env

    @property
    def initial_joints(self) -> np.ndarray:
        """The episode's arm joints after reset (the OSC's nullspace target)."""
        return np.array(self._arm.initial_joint)

    def _record_controls(self) -> None:
        """Wrap the robot's ``control`` so every substep logs its state and torques."""
        self._robot = self._env.robots[0]
        self._arm = self._robot.part_controllers["right"]
        if getattr(self._robot.control, "_ohio_recorder", False):
            return
        original = self._robot.control
        sim = self._env.sim

        def control(action: Any, policy_step: bool = False) -> None:
            data, k = sim.data, self._recorded
            if k < len(self._step_states):  # outside step() (robosuite's reset) not recorded
                row = self._step_states[k]
                row[:ROBOT_DOF], row[ROBOT_DOF:] = data.qpos[:ROBOT_DOF], data.qvel[:ROBOT_DOF]
            original(action, policy_step)
            if k < len(self._step_torques):
                self._step_torques[k] = data.ctrl[:ARM_DOF]
            self._recorded = k + 1

        control._ohio_recorder = True  # type: ignore[attr-defined]
        self._robot.control = control

    def _observe(self, raw: dict[str, np.ndarray]) -> np.ndarray:
        data = self._env.sim.data
        return np.concatenate(
            [
                data.qpos[:ROBOT_DOF],
                data.qvel[:ROBOT_DOF],
                raw["robot0_eef_pos"],
                raw["robot0_eef_quat"],
                raw["object-state"],
            ],
            dtype=np.float64,
        )
