"""Table 3's HRL baselines: a learned high level over a *learned* low level.

Where OHIO deploys its goals through the known controller (robosuite's OSC), these
baselines learn the low level from the logged torques too, as the paper's HRL baselines
do. Per control step:

* the **goal** is a hindsight target ``k = 1`` control step (the paper's T = 5 physics
  substeps) ahead in the data (:func:`hindsight_goals`):

  - ``"joint"`` (the paper's "goal in joint space"): the arm's joint change
    ``q_{t+1} - q_t`` (7), i.e. the joint position one control step later;
  - ``"reduced"`` (the paper's "reduced goal"): the end-effector pose one control step
    later only, as the position change (3) and the rotation vector of
    ``R_{t+1} R_t^T`` (3), less than the full state;

* the **low level** (:class:`LearnedLowLevel`) maps the robot's state at the step's start
  (``q``, ``v``, end-effector pose: the first 25 observation entries) and the goal to the
  7 arm torques of each of the step's 5 substeps (35 outputs). The paper's low level is
  an LSTM that emits the T torques in sequence; here a two-layer MLP emits them at once
  (``ohio_opt.rl.BC`` with a deterministic ``tanh`` head, fitted by mean squared error
  on the logged torques over the whole dataset in minibatches,
  :func:`train_low_level`). Its held-out fit is reported by :func:`low_level_fit`.
* **deployment** (:class:`TorqueEnv`): robosuite's own ``JOINT_TORQUE`` arm controller
  (robosuite 1.5.2, ``controllers/parts/generic/joint_tor.py``) with identity input
  scaling and no gravity compensation (the logged torques already hold it), its goal set
  to the low level's torque of each substep; the gripper keeps robosuite's gripper
  controller and the logged gripper command, as in the other columns.

The high level is IQL with the paper's settings (``experiment.train_iql``) on the goals
scaled to ``[-1, 1]`` by their largest magnitude in the data (:func:`goal_scale`),
followed by the gripper command, and is deployed through ``ohio_opt.evaluate`` with a
:class:`~ohio_opt.agent.HierarchicalAgent` whose low level is the learned one
(:func:`deploy_hrl`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ohio_opt import Trajectories
from ohio_opt.agent import HierarchicalAgent
from ohio_opt.errors import InputError
from ohio_opt.evaluate import evaluate
from ohio_opt.models.osc import ARM_DOF, TORQUE_LIMITS

from .env import EEF_POS_SLICE, EEF_QUAT_SLICE, HORIZON, OBJECT_START, SUBSTEPS, RobosuiteEnv

__all__ = [
    "GOAL_KINDS",
    "GOAL_DIMS",
    "ROBOT_STATE",
    "JOINT_TORQUE_CONFIG",
    "hindsight_goals",
    "goal_scale",
    "hrl_targets",
    "LearnedLowLevel",
    "train_low_level",
    "low_level_fit",
    "track_episode",
    "TorqueEnv",
    "deploy_hrl",
]

#: The two goal spaces of Table 3's HRL columns.
GOAL_KINDS = ("joint", "reduced")
#: Goal entries per kind (before the gripper command).
GOAL_DIMS = {"joint": ARM_DOF, "reduced": 6}
#: Observation entries the low level sees: ``q``, ``v`` (9 each), eef position, quaternion.
ROBOT_STATE = slice(0, OBJECT_START)
#: robosuite's joint-torque arm controller, as the deployed low level drives it: inputs are
#: torques in Nm passed on unchanged (input and output ranges equal), clipped to the
#: actuator ranges, without robosuite's gravity compensation.
JOINT_TORQUE_CONFIG: dict[str, Any] = {
    "type": "JOINT_TORQUE", "input_max": 100.0, "input_min": -100.0, "output_max": 100.0,
    "output_min": -100.0, "torque_limits": None, "interpolation": None,
    "use_torque_compensation": False,
}
_LIMITS = np.tile(np.asarray(TORQUE_LIMITS, dtype=float), SUBSTEPS)


def _check_kind(kind: str) -> None:
    if kind not in GOAL_KINDS:
        raise InputError(f"goal kind must be one of {GOAL_KINDS}, got {kind!r}.")


def hindsight_goals(trajectories: Trajectories, kind: str) -> np.ndarray:
    """The goal each transition reached one control step later, ``(N, GOAL_DIMS[kind])``.

    ``"joint"``: ``q_{t+1} - q_t`` of the 7 arm joints; ``"reduced"``: the end-effector's
    position change and the rotation vector of ``R_{t+1} R_t^T`` (base frame).
    """
    _check_kind(kind)
    return _goals_between(trajectories.observations, trajectories.next_observations, kind)


def _goals_between(observations: Any, targets: Any, kind: str) -> np.ndarray:
    obs = np.atleast_2d(np.asarray(observations, dtype=float))
    nxt = np.atleast_2d(np.asarray(targets, dtype=float))
    if kind == "joint":
        return nxt[:, :ARM_DOF] - obs[:, :ARM_DOF]
    from scipy.spatial.transform import Rotation

    r0 = Rotation.from_quat(obs[:, EEF_QUAT_SLICE])
    r1 = Rotation.from_quat(nxt[:, EEF_QUAT_SLICE])
    return np.hstack([nxt[:, EEF_POS_SLICE] - obs[:, EEF_POS_SLICE], (r1 * r0.inv()).as_rotvec()])


def goal_scale(goals: np.ndarray) -> np.ndarray:
    """Per-entry largest magnitude of ``goals`` (floored at 1e-6): goals / scale lie in [-1, 1]."""
    goals = np.asarray(goals, dtype=float)
    if goals.ndim != 2 or len(goals) == 0 or not np.all(np.isfinite(goals)):
        raise InputError("goals must be a non-empty finite (N, d) array.")
    return np.maximum(np.abs(goals).max(axis=0), 1e-6)


def hrl_targets(trajectories: Trajectories, kind: str,
                scale: np.ndarray | None = None) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The high level's offline-RL transitions and the goal scale.

    Actions are the hindsight goals divided by ``scale`` (default :func:`goal_scale` of
    them) followed by the logged gripper command, all in ``[-1, 1]``.
    """
    goals = hindsight_goals(trajectories, kind)
    scale = goal_scale(goals) if scale is None else np.asarray(scale, dtype=float)
    data = {k: np.asarray(trajectories[k]) for k in (
        "observations", "rewards", "next_observations", "terminals", "timeouts")}
    data["actions"] = np.hstack([np.clip(goals / scale, -1.0, 1.0),
                                 np.clip(trajectories.commands[:, 6:7], -1.0, 1.0)])
    return data, scale


@dataclass
class LearnedLowLevel:
    """The learned low level: (robot state, goal) -> the step's 35 torques and the gripper.

    ``net`` is a fitted ``ohio_opt.rl.BC`` whose inputs are the first 25 observation
    entries and the goal divided by ``scale``, and whose ``[-1, 1]`` outputs are the 5
    substeps' torques divided by the actuator limits. :meth:`evaluate` takes batches of
    observations and goals (natural units, the gripper command last) and returns
    :class:`TorqueEnv` actions: 35 torques in Nm, then the gripper command.
    """

    kind: str
    scale: np.ndarray
    net: Any

    def features(self, observations: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """The network's inputs for observations ``(B, d)`` and goals ``(B, dim)``."""
        obs = np.asarray(observations, dtype=float)
        return np.hstack([obs[:, ROBOT_STATE], np.asarray(goals, dtype=float) / self.scale])

    def torques(self, observations: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """The 5 substeps' torques ``(B, 35)`` in Nm for goals without the gripper."""
        out = np.asarray(self.net.act(self.features(observations, goals)), dtype=float)
        return np.clip(out, -1.0, 1.0) * _LIMITS

    def evaluate(self, states: np.ndarray, goals: np.ndarray, params: Any = None) -> np.ndarray:
        goals = np.asarray(goals, dtype=float)
        dim = GOAL_DIMS[self.kind]
        if goals.ndim != 2 or goals.shape[1] != dim + 1:
            raise InputError(f"{self.kind} goals must have shape (B, {dim + 1}) (the goal, "
                             f"then the gripper), got {goals.shape}.")
        tau = self.torques(states, goals[:, :dim])
        return np.hstack([tau, np.clip(goals[:, dim:], -1.0, 1.0)])


def train_low_level(trajectories: Trajectories, kind: str, seed: int, steps: int, *,
                    hidden: int = 256, holdout: float = 0.1,
                    scale: np.ndarray | None = None) -> tuple[LearnedLowLevel, dict[str, float]]:
    """Fit the low level on the logged torques; returns it and :func:`low_level_fit`.

    ``holdout`` of the transitions (drawn with ``seed``) is kept out of training and
    measures the fit; the rest trains ``steps`` minibatch updates of mean squared error
    (batch 256, Adam at 1e-3, two hidden layers of ``hidden`` units).
    """
    from ohio_opt.rl import BC, BCConfig
    from ohio_opt.rl.networks import NetworkConfig

    _check_kind(kind)
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise InputError(f"steps must be a positive integer, got {steps!r}.")
    if not 0.0 <= holdout < 1.0:
        raise InputError(f"holdout must lie in [0, 1), got {holdout!r}.")
    goals = hindsight_goals(trajectories, kind)
    scale = goal_scale(goals) if scale is None else np.asarray(scale, dtype=float)
    torques = np.asarray(trajectories.actions, dtype=float)
    if torques.shape[1:] != (SUBSTEPS * ARM_DOF,):
        raise InputError(f"actions must be the {SUBSTEPS} substeps' arm torques flattened "
                         f"({SUBSTEPS * ARM_DOF},), got {torques.shape[1:]}.")
    n = len(torques)
    test = np.random.default_rng(seed).random(n) < holdout
    if test.all():
        raise InputError("holdout leaves no transition to train on; lower it.")
    config = BCConfig(head="deterministic", loss="mse", learning_rate=1e-3, seed=seed,
                      batch_size=256, log_interval=steps,
                      network=NetworkConfig(hidden_dims=(hidden, hidden)))
    low = LearnedLowLevel(kind, scale, None)
    x = low.features(trajectories.observations, goals)
    y = np.clip(torques / _LIMITS, -1.0, 1.0)
    train = ~test
    net = BC(config, x.shape[1:], y.shape[1:])
    net.fit({"observations": x[train], "actions": y[train]}, steps, progress=False)
    low.net = net
    rows = test if test.any() else train
    return low, low_level_fit(low, trajectories.observations[rows], goals[rows], torques[rows])


def low_level_fit(low: LearnedLowLevel, observations: np.ndarray, goals: np.ndarray,
                  torques: np.ndarray) -> dict[str, float]:
    """Torque errors of ``low`` on a batch: RMSE in Nm, and relative to predicting zero."""
    pred = low.torques(observations, goals)
    rmse = float(np.sqrt(np.mean((pred - torques) ** 2)))
    zero = float(np.sqrt(np.mean(np.asarray(torques) ** 2)))
    return {"rmse": rmse, "rmse_zero": zero, "ratio": rmse / zero if zero > 0 else np.nan}


def track_episode(low: LearnedLowLevel, trajectories: Trajectories, episode: int, *,
                  env_seed: int | None, reset_seed: int) -> dict[str, Any]:
    """The learned low level alone, following a logged episode's path in a :class:`TorqueEnv`.

    At every step the goal is the one from the *current* state to the logged next state
    (joint or end-effector, per ``low.kind``; clipped to ``± low.scale``) with the logged
    gripper command, so a low level that executes its goals retraces the episode.
    ``env_seed`` / ``reset_seed`` must be the episode's (the environment's build seed and
    its reset seed). Returns the return and success of the retrace and of the logged
    episode, and the largest arm-joint gap to the logged path.
    """
    task = str(trajectories.metadata.get("domain", "")).rsplit("/", 1)[-1]
    sl = list(trajectories.episodes())[episode]
    path = np.asarray(trajectories.next_observations[sl], dtype=float)
    grip = np.asarray(trajectories.commands[sl, 6:7], dtype=float)
    env = TorqueEnv(task, horizon=len(path), seed=env_seed)
    obs, _ = env.reset(seed=reset_seed)
    total, success, gap = 0.0, False, 0.0
    for t in range(len(path)):
        goal = np.clip(_goals_between(obs, path[t], low.kind)[0], -low.scale, low.scale)
        action = low.evaluate(obs[None], np.hstack([goal, grip[t]])[None])[0]
        obs, reward, _, _, info = env.step(action)
        total += reward
        success = success or bool(info["success"])
        gap = max(gap, float(np.abs(obs[:ARM_DOF] - path[t, :ARM_DOF]).max()))
    env.close()
    return {"return": total, "success": success, "max_joint_gap": gap,
            "logged_return": float(np.sum(trajectories.rewards[sl])),
            "logged_success": bool(np.any(trajectories.success[sl]))}


class TorqueEnv(RobosuiteEnv):
    """A robosuite task driven by joint torques, one torque vector per physics substep.

    robosuite's ``JOINT_TORQUE`` controller (:data:`JOINT_TORQUE_CONFIG`) replaces the OSC.
    The action ``(36,)`` is the 5 substeps' arm torques (Nm, flattened substep-major) and
    the gripper command; substep ``i`` applies torque ``i`` (clipped to the actuator range).
    Observations and ``info`` are :class:`RobosuiteEnv`'s.
    """

    def __init__(self, task: str = "Lift", *, horizon: int = HORIZON,
                 seed: int | None = None) -> None:
        self._torques = np.zeros((SUBSTEPS, ARM_DOF))
        self._substep = 0
        super().__init__(task, horizon=horizon, seed=seed, arm_controller=JOINT_TORQUE_CONFIG)
        if self.substeps != SUBSTEPS:
            raise InputError(f"TorqueEnv needs {SUBSTEPS} substeps per step, got "
                             f"{self.substeps}.")
        self.action_space = _box(SUBSTEPS * ARM_DOF + 1)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=float)
        if a.shape != (SUBSTEPS * ARM_DOF + 1,):
            raise InputError(f"action must have shape ({SUBSTEPS * ARM_DOF + 1},) (the "
                             f"{SUBSTEPS} substeps' {ARM_DOF} torques, then the gripper), "
                             f"got {a.shape}.")
        self._torques = a[:-1].reshape(SUBSTEPS, ARM_DOF)
        self._substep = 0
        return super().step(np.concatenate([self._torques[0], a[-1:]]))

    def _record_controls(self) -> None:
        super()._record_controls()
        robot = self._robot
        if getattr(robot.control, "_ohio_torques", False):
            return
        inner = robot.control

        def control(action: Any, policy_step: bool = False) -> None:
            tau = self._torques[min(self._substep, SUBSTEPS - 1)]
            self._substep += 1
            if not policy_step:
                # robosuite sets the arm's goal at the step's first substep only.
                self._arm.set_goal(tau)
            inner(np.concatenate([tau, np.asarray(action)[ARM_DOF:]]), policy_step)

        control._ohio_recorder = True  # type: ignore[attr-defined]
        control._ohio_torques = True  # type: ignore[attr-defined]
        robot.control = control


def _box(n: int) -> Any:
    import gymnasium as gym

    return gym.spaces.Box(-np.inf, np.inf, (n,), np.float64)


def deploy_hrl(policy: Any, low: LearnedLowLevel, task: str, episodes: int, seed: int,
               horizon: int = HORIZON) -> Any:
    """``oo.evaluate`` of ``policy``'s goals through the learned low level in a :class:`TorqueEnv`.

    ``policy`` outputs ``[-1, 1]`` goals and the gripper command; they are decoded to
    ``± low.scale`` (the gripper to ``± 1``) and turned into torques by ``low``.
    """
    bound = np.concatenate([low.scale, [1.0]])
    agent = HierarchicalAgent(policy, low, 1, goal_low=-bound, goal_high=bound)
    return evaluate(agent, lambda: TorqueEnv(task, horizon=horizon, seed=seed), episodes, seed,
                    record_infos=True, max_steps=horizon)
