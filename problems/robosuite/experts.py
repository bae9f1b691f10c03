"""Scripted experts for Lift and Door, with exploration noise.

Both track a target pose with the OSC: the position command is ``(target − p) / 0.05``
and the rotation command ``e_o / 0.5`` (``e_o`` robosuite's orientation error toward the
gripper-down orientation of the episode's start), clipped to ``[-1, 1]``; so each command
asks the OSC for the target itself where it lies within 5 cm / 0.5 rad.

Lift: above the cube, descend, close, lift 25 cm. Door: the hinge axis is read from the
simulator (a scripted behaviour policy may be privileged): reach above the handle, descend
onto it, close the gripper, press it down (turning the latch), then pull along the arc
around the hinge axis while holding the handle down. Status: the Lift expert succeeds; the
Door expert does not open the door yet (with the gripper pointing down the open fingers
stop about 2 cm short of the handle, against the door panel, so it never reaches the
grasp phase); its data still serve the inverse, not the learning tables.

Exploration noise: Gaussian noise of standard deviation ``noise`` on the six pose commands
(clipped back to ``[-1, 1]``), the way the paper's replay buffers span expert to poor
behaviour. These are scripted policies, not SAC replay buffers: online SAC to convergence
takes about 1M environment steps per task, hours per core on this machine.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ohio_opt.errors import InputError

from .env import EEF_POS_SLICE, EEF_QUAT_SLICE, OBJECT_START, RobosuiteEnv

__all__ = ["NOISE_LEVELS", "LiftExpert", "DoorExpert", "make_expert", "pose_command"]

#: Exploration-noise levels of the behaviour datasets (expert … poor).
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


class _Expert:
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

    def act(self, obs: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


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
    """Reach the handle, grasp, press it down, pull the door open along its arc."""

    def reset(self, observation: np.ndarray | None) -> None:
        super().reset(observation)
        self._scene: dict[str, Any] | None = None

    def _read_scene(self) -> dict[str, Any]:
        sim = self.env.robosuite_env.sim
        model, data = sim.model, sim.data
        hinge = model.joint_name2id("Door_hinge")
        base = self.env.robosuite_env.robots[0].part_controllers["right"].origin_pos
        return {
            "anchor": np.array(data.xanchor[hinge]) - base,
            "axis": np.array(data.xaxis[hinge]),
        }

    def act(self, obs: np.ndarray) -> np.ndarray:
        p = obs[EEF_POS_SLICE]
        base = self.env.robosuite_env.robots[0].part_controllers["right"].origin_pos
        handle = obs[OBJECT_START + 3 : OBJECT_START + 6] - base
        p = p - base
        if self._scene is None:
            self._scene = self._read_scene()
        anchor, axis = self._scene["anchor"], self._scene["axis"]
        # Unit vector from the hinge axis to the handle, horizontal; the door opens by
        # moving the handle around the axis toward the robot.
        radial = handle - anchor
        radial = radial - axis * (radial @ axis)
        radius = float(np.linalg.norm(radial))
        radial = radial / max(radius, 1e-9)
        tangent = np.cross(axis, radial)
        if tangent[0] > 0:  # open toward the robot (negative x in the base frame)
            tangent = -tangent
        if self.phase == 0:
            target = handle + np.array([0.0, 0.0, 0.06])
            if np.linalg.norm(target - p) < 0.015:
                self.phase = 1
            return self._command(obs, target + base, -1.0)
        if self.phase == 1:
            target = handle + np.array([0.0, 0.0, -0.005])
            if np.linalg.norm(target - p) < 0.012:
                self.phase, self.count = 2, 0
            return self._command(obs, target + base, -1.0)
        if self.phase == 2:
            self.count += 1
            if self.count >= 15:
                self.phase, self.count = 3, 0
            return self._command(obs, handle + base, 1.0)
        if self.phase == 3:
            self.count += 1
            if self.count >= 40:
                self.phase = 4
            return self._command(obs, handle + np.array([0.0, 0.0, -0.06]) + base, 1.0)
        # Pull: a point a few centimetres further along the arc, pressed down.
        target = handle + 0.04 * tangent + np.array([0.0, 0.0, -0.03])
        return self._command(obs, target + base, 1.0)


def make_expert(env: RobosuiteEnv, noise: float = 0.0, seed: int = 0) -> _Expert:
    """The scripted expert of ``env``'s task."""
    return (LiftExpert if env.task == "Lift" else DoorExpert)(env, noise=noise, seed=seed)
