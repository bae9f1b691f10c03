"""robosuite's operational-space pose controller (``OSC_POSE``) as a CasADi ``ExplicitPolicy``.

The Franka Panda with its parallel gripper is built from robosuite's own model classes
(``Panda`` with ``PandaGripper``, their MJCF written to a temporary file), parsed by
pinocchio and turned into CasADi by :class:`~ohio_opt.models.rigid_body.RigidBodyModel`:
9 degrees of freedom (7 arm joints, 2 finger slides), armature included, matching MuJoCo's
mass matrix, bias torques and end-effector Jacobian to rounding. The end-effector frame is
the body ``gripper0_eef``, where robosuite's reference site ``grip_site`` sits (pinocchio
misplaces MJCF sites inside bodies without joints, so the body frame is used).

The law, as robosuite 1.5.2 computes it with ``input_type="delta"``,
``input_ref_frame="base"`` and ``uncouple_pos_ori=True`` (the Panda's default config):

* the command ``u`` (6,) is clipped to ``[-1, 1]`` and scaled to ``±0.05 m`` and
  ``±0.5 rad`` (robosuite's default ``output_max``, the same in robosuite 1.4.1; the
  ``output_max`` argument sets another, see :func:`command_range`); at the control step's
  first substep the goal is set relative to the pose
  achieved there: ``p_g = p + 0.05 u[:3]``, ``R_g = Exp(0.5 u[3:]) R``;
* at every substep ``k`` (state ``q_k``, ``v_k``), with ``J`` the arm's 6 × 7 Jacobian
  (linear rows first, world axes), ``M`` the arm's 7 × 7 mass matrix and ``h`` its bias
  torques (MuJoCo's ``qfrc_bias``)::

      e_p = p_g − p,   e_o = ½ Σ_i r_i × r_g,i          (r_i: columns of R)
      F = kp[:3] e_p − kd[:3] J_p v,   T = kp[3:] e_o − kd[3:] J_o v,   kd = 2 √kp ζ
      Λ_p = (J_p M⁻¹ J_pᵀ)⁻¹,   Λ_o = (J_o M⁻¹ J_oᵀ)⁻¹,   Λ = (J M⁻¹ Jᵀ)⁻¹
      z = k_n (q₀ − q) − 2 √k_n v                         (k_n = 10, q₀: the episode's
                                                            joints after reset)
      τ = J_pᵀ Λ_p F + J_oᵀ Λ_o T + h + M z − Jᵀ Λ J z     (the last two: Nᵀ M z)

  and ``τ`` is clipped to the actuators' range (±80 Nm on joints 1–5, ±12 Nm on 6–7).

Everything but the goal's pose and the errors depends on the logged state alone:
:func:`osc_terms` computes it (``p``, ``R``, ``J v``, ``J_pᵀ Λ_p``, ``J_oᵀ Λ_o`` and
``h + Nᵀ M z`` at every substep), and ``osc_pose_policy(..., terms=True)`` is the law over
those terms, the form an inverse iterates on (the rigid-body algorithms run once per
transition, not once per Gauss-Newton iteration).

Goals and poses are in the robot's base frame; robosuite's base orientation is the identity
in Lift and Door and the gains are equal within the position and within the orientation
block, so world and base axes give the same torques.
"""

from __future__ import annotations

import functools
import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from ohio_opt import ExplicitPolicy
from ohio_opt._batch import BatchedFunction
from ohio_opt.errors import DeclarationError, InputError

from .rigid_body import RigidBodyModel

__all__ = [
    "ARM_DOF",
    "ROBOT_DOF",
    "EEF_FRAME",
    "TORQUE_LIMITS",
    "OUTPUT_MAX",
    "NULLSPACE_KP",
    "TERMS_PER_SUBSTEP",
    "OSCGains",
    "command_range",
    "osc_terms",
    "panda_xml_path",
    "panda_rigid_body",
    "osc_pose_policy",
    "osc_torques",
    "policy_params",
]

#: Arm joints the OSC drives (robosuite's ``joint1`` … ``joint7``).
ARM_DOF = 7
#: Robot dofs in the symbolic model: the arm and the gripper's two finger slides.
ROBOT_DOF = 9
#: The pinocchio frame of robosuite's ``grip_site`` (the site sits at the body origin).
EEF_FRAME = "gripper0_eef"
#: The Panda's actuator ranges (``ctrlrange`` of ``torq_j1`` … ``torq_j7``), Nm.
TORQUE_LIMITS = (80.0, 80.0, 80.0, 80.0, 80.0, 12.0, 12.0)
#: robosuite's scaling of a unit command: metres for position, radians for orientation.
OUTPUT_MAX = (0.05, 0.05, 0.05, 0.5, 0.5, 0.5)
#: Gain of the nullspace pull toward the episode's initial joints (``nullspace_torques``).
NULLSPACE_KP = 10.0


@dataclass(frozen=True)
class OSCGains:
    """Stiffness and damping ratio per task-space axis ``(x, y, z, rx, ry, rz)``."""

    kp: tuple[float, ...] = (150.0,) * 6
    damping_ratio: tuple[float, ...] = (1.0,) * 6

    @classmethod
    def make(cls, kp: Any = 150.0, damping_ratio: Any = 1.0) -> OSCGains:
        """Gains from scalars or 6-sequences, as robosuite's controller config takes them."""
        return cls(_six("kp", kp, positive=True), _six("damping_ratio", damping_ratio))

    @property
    def kd(self) -> np.ndarray:
        """Velocity gains ``2 √kp ζ``."""
        return 2.0 * np.sqrt(np.array(self.kp)) * np.array(self.damping_ratio)

    def as_config(self) -> dict[str, list[float]]:
        """The ``kp`` and ``damping_ratio`` entries of robosuite's controller config."""
        return {"kp": list(self.kp), "damping_ratio": list(self.damping_ratio)}


def _six(name: str, value: Any, positive: bool = False) -> tuple[float, ...]:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        arr = np.full(0, np.nan)
    if arr.ndim == 0:
        arr = np.full(6, float(arr))
    if arr.shape != (6,) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise DeclarationError(
            f"{name} must be a number or 6 finite non-negative numbers (x, y, z, rx, ry, rz), "
            f"got {value!r}."
        )
    if positive and np.any(arr <= 0):
        raise DeclarationError(f"{name} must be positive, got {value!r}.")
    return tuple(float(x) for x in arr)


@functools.cache
def panda_xml_path() -> Path:
    """MJCF of robosuite's Panda with its gripper (robot only, base at the origin).

    Written once per process into a temporary directory from robosuite's model classes,
    so the inertias, armature and frames are exactly those of the installed robosuite.
    """
    os.environ.setdefault("MUJOCO_GL", "disable")
    try:
        from robosuite.models.grippers import PandaGripper
        from robosuite.models.robots import Panda
    except ImportError as exc:  # pragma: no cover - robosuite is a project dependency
        raise DeclarationError(
            "robosuite is not installed; `make test` installs it (robosuite==1.5.2 "
            "--no-deps, see the README's install notes)."
        ) from exc
    robot = Panda()
    robot.add_gripper(PandaGripper())
    folder = Path(tempfile.mkdtemp(prefix="ohio_panda_"))
    path = folder / "panda_gripper.xml"
    path.write_text(robot.get_xml())
    return path


@functools.cache
def panda_rigid_body() -> RigidBodyModel:
    """The Panda and gripper as a :class:`RigidBodyModel` (9 dofs, MJCF armature)."""
    body = RigidBodyModel.from_mjcf(panda_xml_path())
    if body.nv != ROBOT_DOF or EEF_FRAME not in body.frame_names:
        raise DeclarationError(
            f"robosuite's Panda gave {body.nv} dofs and frames {body.frame_names[:5]}...; "
            f"expected {ROBOT_DOF} dofs and the frame {EEF_FRAME!r} (robosuite 1.5.2)."
        )
    return body


def _skew(w: Any) -> Any:
    return ca.vertcat(
        ca.horzcat(0, -w[2], w[1]), ca.horzcat(w[2], 0, -w[0]), ca.horzcat(-w[1], w[0], 0)
    )


def _exp_so3(w: Any) -> Any:
    """Rodrigues' formula, smooth at zero (Taylor branch below θ² = 1e-8)."""
    s = ca.dot(w, w)
    theta = ca.sqrt(ca.fmax(s, 1e-8))
    a = ca.if_else(s < 1e-8, 1 - s / 6, ca.sin(theta) / theta)
    b = ca.if_else(s < 1e-8, 0.5 - s / 24, (1 - ca.cos(theta)) / (theta * theta))
    k = _skew(w)
    return ca.SX.eye(3) + a * k + b * (k @ k)


def _clip(x: Any, bound: Sequence[float]) -> Any:
    lim = ca.DM(list(bound))
    return ca.fmin(ca.fmax(x, -lim), lim)


#: Goal-independent operational-space terms of one substep (see :func:`osc_terms`).
TERMS_PER_SUBSTEP = 67


@functools.cache
def osc_terms(substeps: int, nullspace_kp: float = NULLSPACE_KP) -> ca.Function:
    """What the OSC computes from the robot's state alone, at every substep.

    ``terms(joint_states (substeps*18), initial_joints (7)) -> terms (substeps*67)``; per
    substep, in this order: the end-effector position ``p`` (3) and rotation ``R`` (9,
    column-major), its twist ``J v`` (6, linear first), ``J_pᵀ Λ_p`` (7 × 3, column-major),
    ``J_oᵀ Λ_o`` (7 × 3) and the goal-free torques ``h + Nᵀ M z`` (7: bias and nullspace
    pull). None depends on the command or on the gains (only on ``nullspace_kp``), so one
    evaluation per logged state serves every controller setting's inverse.
    """
    _check_substeps(substeps)
    body = panda_rigid_body()
    fk = body.forward_kinematics(EEF_FRAME)
    jac = body.frame_jacobian(EEF_FRAME, "local_world_aligned")
    mass = body.mass_matrix()
    bias = body.nonlinear_effects()
    n = ROBOT_DOF
    x = ca.SX.sym("joint_states", 2 * n * substeps)
    q0 = ca.SX.sym("initial_joints", ARM_DOF)
    kn, kvn = float(nullspace_kp), 2.0 * math.sqrt(float(nullspace_kp))
    out = []
    for k in range(substeps):
        q = x[2 * n * k : 2 * n * k + n]
        v = x[2 * n * k + n : 2 * n * (k + 1)]
        qa, va = q[0:ARM_DOF], v[0:ARM_DOF]
        p, r = fk(q)
        j = jac(q)[:, 0:ARM_DOF]
        m = mass(q)[0:ARM_DOF, 0:ARM_DOF]
        h = bias(q, v)[0:ARM_DOF]
        m_inv_jt = ca.solve(m, j.T)
        lam_inv = j @ m_inv_jt
        # J_bᵀ Λ_b = (Λ_b J_b)ᵀ with Λ_b = (J_b M⁻¹ J_bᵀ)⁻¹ per block (symmetric).
        gain_p = ca.solve(lam_inv[0:3, 0:3], j[0:3, :]).T
        gain_o = ca.solve(lam_inv[3:6, 3:6], j[3:6, :]).T
        z = kn * (q0 - qa) - kvn * va
        free = h + m @ z - j.T @ ca.solve(lam_inv, j @ z)
        out += [p, ca.vec(r), j @ va, ca.vec(gain_p), ca.vec(gain_o), free]
    return ca.Function(
        "osc_terms", [x, q0], [ca.vertcat(*out)], ["joint_states", "initial_joints"], ["terms"]
    )


def _check_substeps(substeps: Any) -> None:
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise DeclarationError(f"substeps must be an integer >= 1, got {substeps!r}.")


def command_range(output_max: Any = None) -> tuple[float, ...]:
    """robosuite's ``output_max`` of ``OSC_POSE`` (what a unit command moves), checked.

    ``None`` gives the default :data:`OUTPUT_MAX` (±0.05 m, ±0.5 rad, the same in
    robosuite 1.4.1 and 1.5.2); a number scales that default (``2`` doubles both); six
    positive numbers set it per axis ``(x, y, z, rx, ry, rz)``, metres and radians. The
    controller's ``output_min`` is its negative.
    """
    if output_max is None:
        return OUTPUT_MAX
    try:
        arr = np.asarray(output_max, dtype=float)
    except (TypeError, ValueError):
        arr = np.full(0, np.nan)
    if arr.ndim == 0:
        arr = arr * np.asarray(OUTPUT_MAX)
    if arr.shape != (6,) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise DeclarationError(
            f"output_max must be a positive number (a multiple of robosuite's default "
            f"{OUTPUT_MAX}) or 6 positive numbers (metres, radians), got {output_max!r}."
        )
    return tuple(float(x) for x in arr)


def _law(gains: OSCGains | tuple[Any, Any], substeps: int, terms: Any, u: Any,
         clip_mask: Any = None, output_max: Sequence[float] = OUTPUT_MAX) -> Any:
    """The torques ``(substeps*7,)`` from the terms and the command (symbolic), clipped to
    the actuator range where ``clip_mask`` is 1 (everywhere when it is None); a unit
    command moves the goal by ``output_max``. ``gains``: numbers, or the symbols
    ``(kp, damping_ratio)`` (6 each) of a policy whose gains are params."""
    if isinstance(gains, OSCGains):
        kp = ca.DM(list(gains.kp))
        kd = ca.DM(gains.kd.tolist())
    else:
        kp, ratio = gains
        kd = 2 * ca.sqrt(kp) * ratio
    w = TERMS_PER_SUBSTEP
    scaled = ca.DM(list(output_max)) * _clip(u, (1.0,) * 6)
    p_goal = terms[0:3] + scaled[0:3]
    r_goal = _exp_so3(scaled[3:6]) @ ca.reshape(terms[3:12], 3, 3)
    torques = []
    for k in range(substeps):
        t = terms[w * k : w * (k + 1)]
        p, r, twist = t[0:3], ca.reshape(t[3:12], 3, 3), t[12:18]
        gain_p, gain_o = ca.reshape(t[18:39], ARM_DOF, 3), ca.reshape(t[39:60], ARM_DOF, 3)
        e_p = p_goal - p
        e_o = 0.5 * sum(ca.cross(r[:, i], r_goal[:, i]) for i in range(3))
        force = kp[0:3] * e_p - kd[0:3] * twist[0:3]
        moment = kp[3:6] * e_o - kd[3:6] * twist[3:6]
        tau = gain_p @ force + gain_o @ moment + t[60:67]
        if clip_mask is None:
            torques.append(_clip(tau, TORQUE_LIMITS))
        else:
            c = clip_mask[ARM_DOF * k : ARM_DOF * (k + 1)]
            torques.append(tau + c * (_clip(tau, TORQUE_LIMITS) - tau))
    return ca.vertcat(*torques)


def osc_torques(
    gains: OSCGains,
    substeps: int,
    *,
    nullspace_kp: float = NULLSPACE_KP,
    output_max: Any = None,
) -> ca.Function:
    """The OSC over one control step as a ``casadi.Function``.

    ``osc(joint_states (substeps*18), command (6,), initial_joints (7,)) ->
    torques (substeps*7,)``, where ``joint_states`` stacks ``(q (9), v (9))`` of the robot at
    every substep (the state the controller reads there) and ``torques`` the clipped arm
    torques it applies. ``output_max``: the command range (:func:`command_range`).
    """
    _check_substeps(substeps)
    out_max = command_range(output_max)
    terms = osc_terms(substeps, float(nullspace_kp))
    x = ca.SX.sym("joint_states", 2 * ROBOT_DOF * substeps)
    u = ca.SX.sym("command", 6)
    q0 = ca.SX.sym("initial_joints", ARM_DOF)
    return ca.Function(
        "osc_pose",
        [x, u, q0],
        [_law(gains, substeps, terms(x, q0), u, output_max=out_max)],
        ["joint_states", "command", "initial_joints"],
        ["torques"],
    )


def osc_pose_policy(
    kp: Any = 150.0,
    damping_ratio: Any = 1.0,
    substeps: int = 5,
    *,
    nullspace_kp: float = NULLSPACE_KP,
    terms: bool = False,
    output_max: Any = None,
    gain_params: bool = False,
) -> ExplicitPolicy:
    """``OSC_POSE`` over one control step as an ``ExplicitPolicy`` (torque matching).

    Parameters
    ----------
    kp, damping_ratio
        Scalars or 6-sequences, as in robosuite's controller config; the modified
        settings are ``kp=[150, 150, 150, 50, 50, 50]`` or ``damping_ratio=[3, 3, 3, 1, 1, 1]``.
    substeps
        Physics substeps per control step (``control_timestep / timestep``; 5 at
        ``control_freq=100`` with the 0.002 s timestep, 25 at robosuite's default 20 Hz).
    nullspace_kp
        Gain of the nullspace term (robosuite: 10).
    terms
        False: the whole law, kinematics and dynamics included, over the logged joint
        states. True: the law over the goal-independent :func:`osc_terms` of the logged
        states, passed as the param ``osc_terms``; the same torques from a far smaller
        expression, so an inverse evaluates the rigid-body algorithms once per transition
        (in :func:`policy_params`) instead of at every iteration. A second param,
        ``clip_mask`` (``substeps*7``), says which torques are clipped to the actuator
        range: all ones is robosuite's law; the logged saturation pattern (1 where the
        logged torque sits at its limit, from ``policy_params(..., torques=...)``) gives
        an inverse with the same exact solutions (a torque logged inside its range is
        reproduced unclipped only if clipping would not have changed it) but without the
        flat regions where a torque logged inside its range is clipped at the iterate
        and Gauss-Newton sees no gradient from it.
    output_max
        What a unit command moves the goal by (robosuite's ``output_max``; ``output_min``
        is its negative): ``None`` for the default ±0.05 m / ±0.5 rad, a number to scale
        that, or six numbers (:func:`command_range`). The command stays clipped to
        ``[-1, 1]``; a wider range lets it ask for larger pose offsets.
    gain_params
        With ``terms=True`` only. True: the stiffness and damping ratio are params ``kp``
        and ``damping_ratio`` (6 each, after ``osc_terms`` and ``clip_mask``) instead of
        the numbers ``kp`` and ``damping_ratio`` (which must then be left at their
        defaults): a controller whose gains ``oo.calibrate(policy, data=...,
        parameters=["kp", "damping_ratio"], ...)`` estimates from its logs.

    Returns
    -------
    ohio_opt.ExplicitPolicy
        state ``joint_state`` (18,): ``(q, v)`` of the 9 robot dofs at the control step's
        first substep; goal ``command`` (6,): the pose command in robosuite's action units
        (``[-1, 1]``, scaled to ±0.05 m, ±0.5 rad); action: the arm torques at every
        substep, ``(substeps*7,)`` in substep order. Params with ``terms=False``:
        ``substep_joint_states`` (``(substeps-1)*18``, the ``(q, v)`` at substeps 1 …,
        absent for one substep) and ``initial_joints`` (7, the episode's arm joints after
        reset); with ``terms=True``: ``osc_terms`` (``substeps*67``; the state is then
        read only through them) and ``clip_mask`` (``substeps*7``). :func:`policy_params`
        gives either from logged states. Derive the inverse without dynamics:
        ``derive_inverse(policy)`` recovers the command from the logged torques.
    """
    if gain_params and not terms:
        raise DeclarationError("gain_params=True needs terms=True (the gains enter the "
                               "law over the OSC's terms).")
    if gain_params and (not np.array_equal(np.asarray(kp), np.asarray(150.0))
                        or not np.array_equal(np.asarray(damping_ratio), np.asarray(1.0))):
        raise DeclarationError("with gain_params=True the gains are params: drop kp= and "
                               "damping_ratio= (give their values per transition, or as "
                               "calibrate's initial=).")
    gains = OSCGains.make(kp, damping_ratio)
    _check_substeps(substeps)
    out_max = command_range(output_max)
    state = ca.SX.sym("joint_state", 2 * ROBOT_DOF)
    goal = ca.SX.sym("command", 6)
    if terms:
        t = ca.SX.sym("osc_terms", TERMS_PER_SUBSTEP * substeps)
        mask = ca.SX.sym("clip_mask", ARM_DOF * substeps)
        if not gain_params:
            return ExplicitPolicy(
                state=state, goal=goal, action=_law(gains, substeps, t, goal, mask, out_max),
                params=[t, mask],
            )
        kp_sym, ratio_sym = ca.SX.sym("kp", 6), ca.SX.sym("damping_ratio", 6)
        return ExplicitPolicy(
            state=state, goal=goal,
            action=_law((kp_sym, ratio_sym), substeps, t, goal, mask, out_max),
            params=[t, mask, kp_sym, ratio_sym],
        )
    law = osc_torques(gains, substeps, nullspace_kp=nullspace_kp, output_max=out_max)
    q0 = ca.SX.sym("initial_joints", ARM_DOF)
    params: list[Any] = []
    if substeps > 1:
        later = ca.SX.sym("substep_joint_states", 2 * ROBOT_DOF * (substeps - 1))
        params.append(later)
        joints = ca.vertcat(state, later)
    else:
        joints = state
    params.append(q0)
    return ExplicitPolicy(state=state, goal=goal, action=law(joints, goal, q0), params=params)


def policy_params(
    substep_states: Any,
    initial_joints: Any,
    *,
    terms: bool = False,
    torques: Any = None,
    nullspace_kp: float = NULLSPACE_KP,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Split logged joint states into the policy's ``state`` and ``params``.

    Parameters
    ----------
    substep_states : (N, substeps, 18)
        ``(q, v)`` of the robot at every substep of each control step.
    initial_joints : (N, 7)
        The episode's arm joints after reset, per row.
    terms : bool
        Params of ``osc_pose_policy(..., terms=True)``: :func:`osc_terms` evaluated on
        every row at once (a mapped CasADi call, threads as ``ohio_opt``'s batched
        evaluation: ``OMP_NUM_THREADS`` or all cores).
    torques : (N, substeps*7), optional
        The logged torques (``terms=True`` only): ``clip_mask`` is their saturation
        pattern (1 where a torque sits at its actuator limit). Without them the mask is
        all ones (robosuite's law, for forward evaluation).
    nullspace_kp : float
        The nullspace gain the terms are computed with (``terms=True`` only).

    Returns
    -------
    (states (N, 18), params dict) for ``Inverse.solve`` / ``ExplicitPolicy.evaluate``.
    """
    x = np.asarray(substep_states, dtype=float)
    q0 = np.asarray(initial_joints, dtype=float)
    if x.ndim != 3 or x.shape[2] != 2 * ROBOT_DOF or x.shape[1] < 1:
        raise InputError(
            f"substep_states must have shape (N, substeps, {2 * ROBOT_DOF}), got {x.shape}."
        )
    if q0.shape != (x.shape[0], ARM_DOF):
        raise InputError(
            f"initial_joints must have shape ({x.shape[0]}, {ARM_DOF}), got {q0.shape}."
        )
    if terms:
        n, steps = x.shape[0], x.shape[1]
        limits = np.tile(TORQUE_LIMITS, steps)
        if torques is None:
            mask = np.ones((n, ARM_DOF * steps))
        else:
            tau = np.asarray(torques, dtype=float)
            if tau.shape != (n, ARM_DOF * steps):
                raise InputError(
                    f"torques must have shape ({n}, {ARM_DOF * steps}) (the arm torques of "
                    f"every substep), got {tau.shape}."
                )
            mask = (np.abs(tau) >= limits * (1 - 1e-12)).astype(float)
        if n == 0:
            return x[:, 0, :], {"osc_terms": np.zeros((0, TERMS_PER_SUBSTEP * steps)),
                                "clip_mask": mask}
        f = BatchedFunction(osc_terms(steps, float(nullspace_kp)))
        (terms_out,) = f.rows(x.reshape(n, -1), q0)
        return x[:, 0, :], {"osc_terms": terms_out, "clip_mask": mask}
    params = {"initial_joints": q0}
    if x.shape[1] > 1:
        params["substep_joint_states"] = x[:, 1:, :].reshape(x.shape[0], -1)
    return x[:, 0, :], params
