"""robosuite's Lift and Door under the operational-space controller (OSC_POSE).

- ``env``: headless gymnasium environments over robosuite 1.5.2 (Panda, 100 Hz control, 5
  substeps, horizon 500) with the OSC's gains as an argument; every step logs the joint
  states and torques of its substeps.
- ``experts``: scripted Lift and Door experts with exploration noise.
- ``collect``: rollouts into ``ohio_opt.Trajectories`` (torques as actions, commands and
  substep states as fields).
- ``inverses``: the OSC's inverse (``derive_inverse`` on ``models.osc``), relabelling,
  the Observed-State goals.
- ``hrl``: Table 3's HRL baselines, a learned low level (state and hindsight joint or
  end-effector goal to the substeps' torques) deployed on robosuite's ``JOINT_TORQUE``
  controller (``TorqueEnv``).
"""

from .collect import SEED_STRIDE, collect, episode_success
from .env import (
    CONTROL_FREQ,
    CONTROLLER_SETTINGS,
    HORIZON,
    SUBSTEPS,
    TASKS,
    RobosuiteEnv,
    controller_state,
)
from .experts import NOISE_LEVELS, DoorExpert, LiftExpert, make_expert, pose_command
from .inverses import (
    GOAL_BOUNDS,
    RESTARTS,
    calibrate_osc,
    observed_state_goals,
    osc_inverse,
    relabel_osc,
    window_params,
)

__all__ = [
    "CONTROL_FREQ",
    "CONTROLLER_SETTINGS",
    "HORIZON",
    "SUBSTEPS",
    "TASKS",
    "RobosuiteEnv",
    "controller_state",
    "NOISE_LEVELS",
    "LiftExpert",
    "DoorExpert",
    "make_expert",
    "pose_command",
    "SEED_STRIDE",
    "collect",
    "episode_success",
    "GOAL_BOUNDS",
    "RESTARTS",
    "osc_inverse",
    "calibrate_osc",
    "window_params",
    "relabel_osc",
    "observed_state_goals",
]
