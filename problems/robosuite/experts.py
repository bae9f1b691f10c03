"""Scripted experts for Lift and Door, with exploration noise.

Both track a target pose with the OSC: the position command is ``(target − p) / 0.05``
and the rotation command ``e_o / 0.5`` (``e_o`` robosuite's orientation error toward the
wanted orientation: Lift's gripper-down orientation of the episode's start, Door's
sideways grasp), clipped to ``[-1, 1]``; so each command asks the OSC for the target
itself where it lies within 5 cm / 0.5 rad.

Lift: above the cube, descend, close, lift 25 cm. Door (``use_latch``: the lever must be
turned before the door moves): the hinge axis and the latch's pivot are read from the
simulator (a scripted behaviour policy may be privileged); the gripper turns to point at
the door with its fingers across the lever bar (a grasp from above fails: the hand, long
along the fingers' axis, hits the door panel 8 cm behind the bar), grasps the bar at the
handle site, presses it down until the latch has turned 1.1 rad, then pulls along the
arc around the hinge axis. Under the original controller and the modified stiffness the
Door expert opens the door in about 320 / 360 control steps. Under the modified damping
(ζ = 3) a saturated command (the goal 5 cm away) moves the hand at about 0.1 m/s instead
of 0.3 (measured: 1 mm per control step on the approach), so the script reads the
controller's position damping ratio ``ζ`` and adapts to it: it stands off ``0.1 / √ζ`` m
in front of the lever instead of 0.1, leads its approach commands ``ζ`` times more, presses
the lever for up to ``150 ζ`` steps and pulls ``min(5, 3.5 ζ)`` cm ahead along the arc
(at ζ = 1 all as before). Without this the press ran out at 150 steps with the latch at
0.21 rad and every episode ended unopened (0/5); with it 2 of 5 episodes open the door, at
steps 464 and 481 of 500: the approach (about 110 steps at the 0.1 m/s limit), the press
(about 195 steps until the latch has turned 1.1 rad) and the pull (about 80) leave no
margin in the horizon. Starting the pull at 0.8 rad with the lever still pressed opened
none (0/5). Measured on ``collect(env, 5, seed=100)`` under each setting: original 5/5
(steps 316-327), modified stiffness 5/5 (357-363), modified damping 2/5.

Exploration noise: Gaussian noise of standard deviation ``noise`` on the six pose commands
(clipped back to ``[-1, 1]``), the way the paper's replay buffers span expert to poor
behaviour. These are scripted policies, not SAC replay buffers: online SAC to convergence
takes about 1M environment steps per task, hours per core on this machine.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ohio_opt.errors import InputError

from .env import EEF_POS_SLICE, EEF_QUAT_SLICE, OBJECT_START, RobosuiteEnv

__all__ = ["NOISE_LEVELS", "LiftExpert", "DoorExpert", "make_expert", "pose_command"]

#: Exploration-noise levels of the behaviour datasets (expert … poor). Episodes that
#: succeeded under the original controller (resets 200-203, one noise seed each): Lift
#: 0.3: 4/4, 0.6: 3/4, 1.0: 1/4; Door 0.1 and 0.3: 4/4, 0.6: 2/4, 1.0: 0/4 (noise-free:
#: Lift in every episode tried, Door 5/5 on resets 100-104).
NOISE_LEVELS = (0.0, 0.3, 0.6, 1.0)

_POS_SCALE = 0.05
_ORI_SCALE = 0.5


def _orientation_error(desired: np.ndarray, current: np.ndarray) -> np.ndarray:
    return np.asarray(0.5 * np.cross(current.T, desired.T).sum(axis=0))


def pose_command(
    position: np.ndarray, rotation: np.ndarray, target: np.ndarray, target_rotation: np.ndarray
) -> np.ndarray:
    """The 6-D OSC command that asks for ``target`` (clipped to one command's reach)."""
    cmd = np.concatenate(
        [
            (target - position) / _POS_SCALE,
            _orientation_error(target_rotation, rotation) / _ORI_SCALE,
        ]
    )
    return np.clip(cmd, -1.0, 1.0)


class _Expert(ABC):
    def __init__(self, env: RobosuiteEnv, noise: float = 0.0, seed: int = 0) -> None:
        if not np.isfinite(noise) or noise < 0:
            raise InputError(f"noise must be a non-negative number, got {noise!r}.")
        self.env = env
        self.noise = float(noise)
        self.rng = np.random.default_rng(seed)
        self.reset(None)

    def reset(self, observation: np.ndarray | None) -> None:
        self.phase = 0
        self.count = 0
        self.down: np.ndarray | None = None
        if observation is not None:
            self.down = self._rotation(observation)

    @staticmethod
    def _rotation(obs: np.ndarray) -> np.ndarray:
        return np.asarray(Rotation.from_quat(obs[EEF_QUAT_SLICE]).as_matrix())

    def _command(self, obs: np.ndarray, target: np.ndarray, grip: float,
                 rotation: np.ndarray | None = None) -> np.ndarray:
        if self.down is None:
            self.down = self._rotation(obs)
        want = self.down if rotation is None else rotation
        pose = pose_command(obs[EEF_POS_SLICE], self._rotation(obs), target, want)
        if self.noise:
            pose = np.clip(pose + self.noise * self.rng.standard_normal(6), -1.0, 1.0)
        return np.append(pose, grip)

    @abstractmethod
    def act(self, obs: np.ndarray) -> np.ndarray:
        """The 7-D robosuite action (pose command and gripper) for ``obs``."""


class LiftExpert(_Expert):
    """Above the cube, descend, grasp, lift."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        p = obs[EEF_POS_SLICE]
        cube = obs[OBJECT_START : OBJECT_START + 3]
        if self.phase == 0:
            target = cube + np.array([0.0, 0.0, 0.08])
            if np.linalg.norm(target - p) < 0.015:
                self.phase = 1
            return self._command(obs, target, -1.0)
        if self.phase == 1:
            target = cube + np.array([0.0, 0.0, -0.005])
            if np.linalg.norm(target - p) < 0.01:
                self.phase, self.count = 2, 0
            if np.linalg.norm((cube - p)[:2]) > 0.03:
                self.phase = 0
            return self._command(obs, target, -1.0)
        if self.phase == 2:
            self.count += 1
            if self.count >= 15:
                self.phase, self.lift_from = 3, cube.copy()
            return self._command(obs, cube + np.array([0.0, 0.0, -0.005]), 1.0)
        target = self.lift_from + np.array([0.0, 0.0, 0.25])
        return self._command(obs, target, 1.0)


class DoorExpert(_Expert):
    """Grasp the lever handle from the side, press it down, pull the door along its arc.

    Privileged: the hinge's anchor and axis are read from the simulator, the OSC's
    position damping ratio from the environment (the module docstring). The lever is a
    horizontal bar about 8 cm in front of the door, too close to the panel for a grasp
    from above (the hand, long along the fingers' axis, hits the door). The gripper
    instead points at the door (along minus the arc's tangent at the handle) with its
    fingers vertical, grasps the bar at robosuite's handle site, presses it down until
    the latch has turned, then pulls along the circle around the hinge axis (toward the
    robot), holding the lever down and turning with the door.
    """

    #: Position commands ask for this multiple (times the damping ratio) of the way to the
    #: target while reaching (the approach stays brisk under the overdamped controller).
    LEAD = 2.0
    #: Latch angle (rad) after which the expert starts pulling.
    TURNED = 1.1

    def reset(self, observation: np.ndarray | None) -> None:
        super().reset(observation)
        self._scene: dict[str, Any] | None = None
        # The controller's position damping ratio: an overdamped OSC moves the hand
        # ``zeta`` times slower per command, so the script leads and waits that much more.
        self.zeta = float(np.mean(self.env.gains.damping_ratio[:3]))

    def _read_scene(self) -> dict[str, Any]:
        sim = self.env.robosuite_env.sim
        model, data = sim.model, sim.data
        hinge = model.joint_name2id("Door_hinge")
        base = self.env.robosuite_env.robots[0].part_controllers["right"].origin_pos
        return {
            "anchor": np.array(data.xanchor[hinge]) - base,
            "axis": np.array(data.xaxis[hinge]),
            "base": np.array(base),
        }

    def _side_rotation(self, tangent: np.ndarray, lever: np.ndarray) -> np.ndarray:
        """Approach axis into the door (``-tangent``), fingers across the lever bar
        (perpendicular to ``lever``, the bar's direction from its pivot), the upper one
        of the two finger directions (the fingers are symmetric)."""
        z = -tangent / max(float(np.linalg.norm(tangent)), 1e-9)
        y = np.cross(z, lever)
        y = y / max(float(np.linalg.norm(y)), 1e-9)
        if y[2] < 0:
            y = -y
        return np.column_stack([np.cross(y, z), y, z])

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self._scene is None:
            self._scene = self._read_scene()
        base, anchor, axis = self._scene["base"], self._scene["anchor"], self._scene["axis"]
        p = obs[EEF_POS_SLICE] - base
        handle = obs[OBJECT_START + 3 : OBJECT_START + 6] - base
        latch = float(obs[OBJECT_START + 13])
        radial = handle - anchor
        radial = radial - axis * (radial @ axis)
        radial = radial / max(float(np.linalg.norm(radial)), 1e-9)
        tangent = np.cross(axis, radial)
        if tangent[1] < 0:  # the door opens toward the robot (positive y in the base frame)
            tangent = -tangent
        sim = self.env.robosuite_env.sim
        pivot = np.array(sim.data.body_xpos[sim.model.body_name2id("Door_latch")]) - base
        grip = self._side_rotation(tangent, handle - pivot)
        if self.phase == 0:  # in front of the lever, fingers open and vertical
            target = handle + 0.1 / np.sqrt(self.zeta) * tangent
            turned = np.linalg.norm(_orientation_error(grip, self._rotation(obs)))
            if np.linalg.norm(target - p) < 0.015 and turned < 0.05:
                self.phase = 1
            return self._command(obs, p + self.LEAD * self.zeta * (target - p) + base, -1.0, grip)
        if self.phase == 1:  # onto the bar
            target = handle - 0.005 * tangent
            if np.linalg.norm(target - p) < 0.008:
                self.phase, self.count = 2, 0
            return self._command(obs, p + self.LEAD * self.zeta * (target - p) + base, -1.0, grip)
        if self.phase == 2:  # close
            self.count += 1
            if self.count >= 12:
                self.phase, self.count = 3, 0
            return self._command(obs, handle - 0.005 * tangent + base, 1.0, grip)
        if self.phase == 3:  # press the lever down (turning the latch)
            self.count += 1
            if abs(latch) >= self.TURNED or self.count >= 150 * self.zeta:
                self.phase = 4
            return self._command(obs, p + np.array([0.0, 0.0, -0.05]) + base, 1.0, grip)
        # Pull along the arc from the grasp point, pressing again if the lever rises.
        press = -0.03 if abs(latch) < self.TURNED - 0.2 else 0.0
        target = handle + min(0.05, 0.035 * self.zeta) * tangent + np.array([0.0, 0.0, press])
        return self._command(obs, target + base, 1.0, grip)


def make_expert(env: RobosuiteEnv, noise: float = 0.0, seed: int = 0) -> _Expert:
    """The scripted expert of ``env``'s task."""
    return (LiftExpert if env.task == "Lift" else DoorExpert)(env, noise=noise, seed=seed)
