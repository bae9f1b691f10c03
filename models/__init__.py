"""Dynamics and low-level controllers declared in CasADi.

- ``linear``: linear time-invariant systems (zero-order hold, the double integrator).
- ``lqr``: finite-horizon and stationary goal-conditioned LQR (``a_t = K_t (s_t - u)``).
- ``rigid_body``: pinocchio models turned into CasADi kinematics, Jacobians, mass matrix,
  inverse and forward dynamics (pinocchio's PyPI wheel has no ``pinocchio.casadi``).
- ``reacher``: dm_control's reacher arm as a discrete-time ``Dynamics`` matching MuJoCo.
- ``reacher_lqr``: the paper's goal-conditioned finite-horizon LQR on the reacher, its
  gains linearised at each window's start, batched over windows (``ReacherLQR``;
  imported from ``ohio_opt.models.reacher_lqr``).
- ``osc``: robosuite's operational-space pose controller (``OSC_POSE``) on the Franka
  Panda as an ``ExplicitPolicy`` (imported from ``ohio_opt.models.osc``; building the
  Panda's model needs robosuite).
- ``unicycle``: a saturated unicycle tracking controller, where the goal is not always
  identifiable from the data.
"""

from .linear import double_integrator, zero_order_hold
from .lqr import goal_conditioned_lqr, riccati_gains, stationary_gain
from .reacher import (
    REACHER_CONTROL_TIMESTEP,
    SimulatorSettings,
    reacher_dynamics,
    reacher_rigid_body,
    reacher_xml_path,
    simulator_settings,
)
from .rigid_body import JACOBIAN_REFERENCES, SUPPORTED_JOINT_TYPES, RigidBodyModel
from .unicycle import identifiable_windows, unicycle_tracker

__all__ = [
    "double_integrator",
    "zero_order_hold",
    "goal_conditioned_lqr",
    "riccati_gains",
    "stationary_gain",
    "RigidBodyModel",
    "JACOBIAN_REFERENCES",
    "SUPPORTED_JOINT_TYPES",
    "REACHER_CONTROL_TIMESTEP",
    "SimulatorSettings",
    "reacher_dynamics",
    "reacher_rigid_body",
    "reacher_xml_path",
    "simulator_settings",
    "unicycle_tracker",
    "identifiable_windows",
]
