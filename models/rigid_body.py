"""Rigid-body dynamics of pinocchio models as CasADi symbolic expressions.

Pinocchio's PyPI wheel ships no ``pinocchio.casadi``, so this module reads a numeric
``pinocchio.Model`` (joint placements, spatial inertias, joint axes, parents, frames,
gravity, damping, armature) once and re-implements the spatial algebra and the recursive
algorithms in CasADi ``SX``: forward kinematics of frames, frame Jacobians, the joint-space
mass matrix (CRBA), inverse dynamics (RNEA), forward dynamics (ABA) and a discrete step
with MuJoCo's semi-implicit Euler integrator.

Conventions follow pinocchio: spatial motion vectors are ``(linear, angular)``, spatial
forces ``(force, torque)``, joint quantities are expressed in the joint's own frame, the
world acceleration starts at ``-gravity``. Kinematic trees (several children per body) are
handled, not only serial chains. Supported joints are the one-degree-of-freedom revolute
and prismatic joints with a constant axis (pinocchio's ``RX``, ``RY``, ``RZ``,
``RevoluteUnaligned``, ``PX``, ``PY``, ``PZ``, ``PrismaticUnaligned``), which is what
pinocchio builds for MuJoCo hinge/slide joints and URDF revolute/prismatic joints.

Armature (rotor inertia reflected to the joint, MuJoCo's ``armature``) is added to the
diagonal of the mass matrix, as both MuJoCo and pinocchio's ``crba``/``rnea``/``aba`` do.
Viscous joint damping is a passive torque ``-damping * v``: pinocchio's algorithms ignore
it, so :meth:`RigidBodyModel.forward_dynamics` evaluates ``aba(q, v, tau - damping * v)``
while :meth:`RigidBodyModel.inverse_dynamics` stays the actuation-free RNEA of pinocchio.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca

from ohio_opt.errors import DeclarationError

__all__ = ["RigidBodyModel", "JACOBIAN_REFERENCES", "SUPPORTED_JOINT_TYPES"]

#: Reference frames of :meth:`RigidBodyModel.frame_jacobian`, named as pinocchio's
#: ``ReferenceFrame`` enumeration (lower case).
JACOBIAN_REFERENCES = ("local_world_aligned", "world", "local")

_REVOLUTE_TYPES = ("JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned")
_PRISMATIC_TYPES = ("JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned")
#: Pinocchio joint types (``joint.shortname()``) the bridge can translate.
SUPPORTED_JOINT_TYPES = _REVOLUTE_TYPES + _PRISMATIC_TYPES

# A joint axis whose components are this close to a coordinate axis is treated as that
# axis, so the symbolic rotation is exact (cos/sin entries, structural zeros).
_AXIS_TOLERANCE = 1e-14

_Vec = Any  # a casadi SX or DM column
_SE3 = tuple[Any, Any]  # (rotation 3x3, translation 3x1)


@dataclass(frozen=True)
class _Joint:
    name: str
    parent: int  # index into the joint list, -1 for the world
    index_v: int
    prismatic: bool
    axis: tuple[float, float, float]
    placement: _SE3  # placement of the joint frame in its parent joint's frame (q = 0)
    inertia: ca.DM  # 6x6 spatial inertia of the supported body, joint frame
    armature: float
    damping: float


@dataclass(frozen=True)
class _Frame:
    name: str
    joint: int  # index into the joint list, -1 for the world
    placement: _SE3  # placement in the parent joint's frame


# ---------------------------------------------------------------------------------------
# Spatial algebra on CasADi columns (motion = (v, w), force = (f, n)).


def _skew(x: _Vec) -> Any:
    return ca.vertcat(
        ca.horzcat(0, -x[2], x[1]),
        ca.horzcat(x[2], 0, -x[0]),
        ca.horzcat(-x[1], x[0], 0),
    )


def _se3_compose(a: _SE3, b: _SE3) -> _SE3:
    return a[0] @ b[0], a[0] @ b[1] + a[1]


def _act_motion(m: _SE3, x: _Vec) -> Any:
    w = m[0] @ x[3:6]
    return ca.vertcat(m[0] @ x[0:3] + ca.cross(m[1], w), w)


def _act_inv_motion(m: _SE3, x: _Vec) -> Any:
    rt = m[0].T
    return ca.vertcat(rt @ (x[0:3] - ca.cross(m[1], x[3:6])), rt @ x[3:6])


def _act_force(m: _SE3, x: _Vec) -> Any:
    f = m[0] @ x[0:3]
    return ca.vertcat(f, m[0] @ x[3:6] + ca.cross(m[1], f))


def _cross_motion(a: _Vec, b: _Vec) -> Any:
    return ca.vertcat(
        ca.cross(a[3:6], b[0:3]) + ca.cross(a[0:3], b[3:6]), ca.cross(a[3:6], b[3:6])
    )


def _cross_force(a: _Vec, f: _Vec) -> Any:
    return ca.vertcat(
        ca.cross(a[3:6], f[0:3]), ca.cross(a[3:6], f[3:6]) + ca.cross(a[0:3], f[0:3])
    )


def _force_transform(m: _SE3) -> Any:
    """6x6 matrix of ``f -> m.act(f)`` on spatial forces (its transpose maps motions back)."""
    zero = ca.SX.zeros(3, 3)
    return ca.vertcat(ca.horzcat(m[0], zero), ca.horzcat(_skew(m[1]) @ m[0], m[0]))


def _spatial_inertia(mass: float, com: Sequence[float], inertia_com: Any) -> ca.DM:
    """6x6 spatial inertia about the frame origin, in pinocchio's (linear, angular) order."""
    c = _skew(ca.DM(list(com)))
    return ca.DM(
        ca.vertcat(
            ca.horzcat(mass * ca.DM.eye(3), -mass * c),
            ca.horzcat(mass * c, ca.DM(inertia_com) - mass * c @ c),
        )
    )


def _rotation(axis: tuple[float, float, float], angle: Any) -> Any:
    c, s = ca.cos(angle), ca.sin(angle)
    for k in range(3):
        if abs(abs(axis[k]) - 1.0) <= _AXIS_TOLERANCE:
            s = s if axis[k] > 0 else -s
            i, j = (k + 1) % 3, (k + 2) % 3
            rot = ca.SX.eye(3)
            rot[i, i], rot[j, j], rot[i, j], rot[j, i] = c, c, -s, s
            return rot
    u = ca.DM(list(axis))
    return c * ca.DM.eye(3) + s * _skew(u) + (1 - c) * (u @ u.T)


def _motion_subspace(joint: _Joint) -> ca.DM:
    axis = ca.DM(list(joint.axis))
    zero = ca.DM.zeros(3, 1)
    return ca.vertcat(axis, zero) if joint.prismatic else ca.vertcat(zero, axis)


def _joint_transform(joint: _Joint, q: Any) -> _SE3:
    if joint.prismatic:
        return ca.SX.eye(3), ca.DM(list(joint.axis)) * q
    return _rotation(joint.axis, q), ca.SX.zeros(3, 1)


def _se3_from_pinocchio(placement: Any) -> _SE3:
    return ca.DM(placement.rotation), ca.DM(placement.translation)


def _unit_axis(values: Sequence[float]) -> tuple[float, float, float]:
    norm = math.sqrt(sum(v * v for v in values))
    x, y, z = (float(v) / norm for v in values)
    return x, y, z


# ---------------------------------------------------------------------------------------


class RigidBodyModel:
    """CasADi symbolic rigid-body dynamics of a pinocchio model.

    Build one with :meth:`from_pinocchio`, :meth:`from_mjcf` or :meth:`from_urdf`; each
    method returns a ``casadi.Function`` with named inputs and outputs, so it can be
    evaluated numerically or called on ``SX``/``MX`` symbols to compose larger expressions.

    Parameters
    ----------
    joints, frames, gravity
        Internal description; use the ``from_*`` constructors.
    """

    def __init__(
        self,
        joints: Sequence[_Joint],
        frames: Sequence[_Frame],
        gravity: Sequence[float],
    ) -> None:
        self._joints = tuple(joints)
        self._frames = {f.name: f for f in reversed(frames)}  # first frame of a name wins
        self._frame_order = tuple(dict.fromkeys(f.name for f in frames))
        self._gravity = tuple(float(g) for g in gravity)

    # -- construction -----------------------------------------------------------------

    @classmethod
    def from_pinocchio(
        cls,
        model: Any,
        damping: Sequence[float] | None = None,
        armature: Sequence[float] | None = None,
    ) -> RigidBodyModel:
        """Translate a numeric ``pinocchio.Model``.

        Parameters
        ----------
        model
            A ``pinocchio.Model`` whose joints are all in :data:`SUPPORTED_JOINT_TYPES`.
        damping
            Viscous damping per velocity coordinate, shape ``(nv,)``; ``None`` takes
            ``model.damping`` (filled by pinocchio's MJCF and URDF parsers).
        armature
            Armature per velocity coordinate, shape ``(nv,)``; ``None`` takes
            ``model.armature``.

        Raises
        ------
        TypeError
            ``model`` is not a pinocchio model.
        DeclarationError
            A joint type is not supported (the joint is named), or ``damping``/``armature``
            has the wrong shape or negative or non-finite entries.
        """
        import pinocchio as pin

        if not isinstance(model, pin.Model):
            raise TypeError(
                f"from_pinocchio expects a pinocchio.Model, got {type(model).__name__}; "
                "load one with pinocchio.buildModelFromUrdf or buildModelFromMJCF."
            )
        nv = int(model.nv)
        damping_v = _per_dof("damping", model.damping if damping is None else damping, nv)
        armature_v = _per_dof("armature", model.armature if armature is None else armature, nv)

        joints: list[_Joint] = []
        for i in range(1, model.njoints):
            jmodel = model.joints[i]
            name = str(model.names[i])
            kind = str(jmodel.shortname())
            if kind not in SUPPORTED_JOINT_TYPES:
                raise DeclarationError(
                    f"joint '{name}' has pinocchio type {kind}, which the CasADi bridge does "
                    f"not support; supported types: {', '.join(SUPPORTED_JOINT_TYPES)}. "
                    "Replace it (for example an unbounded revolute by a bounded one)."
                )
            jdata = jmodel.createData()
            jmodel.calc(jdata, pin.neutral(model))
            subspace = [float(s) for s in jdata.S.flatten()]
            prismatic = kind in _PRISMATIC_TYPES
            axis = _unit_axis(subspace[0:3] if prismatic else subspace[3:6])
            inertia = model.inertias[i]
            iv = int(jmodel.idx_v)
            joints.append(
                _Joint(
                    name=name,
                    parent=int(model.parents[i]) - 1,
                    index_v=iv,
                    prismatic=prismatic,
                    axis=axis,
                    placement=_se3_from_pinocchio(model.jointPlacements[i]),
                    inertia=_spatial_inertia(
                        float(inertia.mass),
                        [float(c) for c in inertia.lever],
                        inertia.inertia,
                    ),
                    armature=armature_v[iv],
                    damping=damping_v[iv],
                )
            )
        frames = [
            _Frame(
                name=str(frame.name),
                joint=int(frame.parentJoint) - 1,
                placement=_se3_from_pinocchio(frame.placement),
            )
            for frame in model.frames
        ]
        return cls(joints, frames, model.gravity.linear)

    @classmethod
    def from_mjcf(
        cls,
        path: str | Path,
        damping: Sequence[float] | None = None,
        armature: Sequence[float] | None = None,
    ) -> RigidBodyModel:
        """Load a MuJoCo XML file with ``pinocchio.buildModelFromMJCF`` and translate it.

        Damping and armature default to the MJCF's joint attributes.
        """
        import pinocchio as pin

        return cls.from_pinocchio(
            pin.buildModelFromMJCF(str(_existing(path))), damping=damping, armature=armature
        )

    @classmethod
    def from_urdf(
        cls,
        path: str | Path,
        damping: Sequence[float] | None = None,
        armature: Sequence[float] | None = None,
    ) -> RigidBodyModel:
        """Load a URDF, from a file or from its XML text, with pinocchio and translate it.

        Parameters
        ----------
        path
            A path to a ``.urdf`` file (``pinocchio.buildModelFromUrdf``), or the URDF's
            XML text itself, a string starting with ``<`` (``pinocchio.buildModelFromXML``).
        damping, armature
            As in :meth:`from_pinocchio`. Damping defaults to the URDF's ``<dynamics
            damping=...>``; armature to zero.
        """
        import pinocchio as pin

        if isinstance(path, str) and path.lstrip().startswith("<"):
            try:
                model = pin.buildModelFromXML(path)
            except (RuntimeError, ValueError) as exc:
                raise DeclarationError(
                    f"the URDF XML text could not be parsed by pinocchio: {exc}"
                ) from exc
        else:
            model = pin.buildModelFromUrdf(str(_existing(
                path, " (from_urdf also takes the URDF's XML text, a string starting with '<')")))
        return cls.from_pinocchio(model, damping=damping, armature=armature)

    # -- description ------------------------------------------------------------------

    @property
    def nq(self) -> int:
        """Number of configuration coordinates (equal to :attr:`nv` for supported joints)."""
        return len(self._joints)

    @property
    def nv(self) -> int:
        """Number of velocity coordinates."""
        return len(self._joints)

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Joint names in velocity-coordinate order."""
        return tuple(j.name for j in sorted(self._joints, key=lambda j: j.index_v))

    @property
    def frame_names(self) -> tuple[str, ...]:
        """Names accepted by :meth:`forward_kinematics` and :meth:`frame_jacobian`."""
        return self._frame_order

    @property
    def damping(self) -> tuple[float, ...]:
        """Viscous damping per velocity coordinate."""
        return tuple(j.damping for j in sorted(self._joints, key=lambda j: j.index_v))

    @property
    def armature(self) -> tuple[float, ...]:
        """Armature per velocity coordinate (added to the mass-matrix diagonal)."""
        return tuple(j.armature for j in sorted(self._joints, key=lambda j: j.index_v))

    @property
    def gravity(self) -> tuple[float, float, float]:
        """Gravity acceleration in the world frame."""
        x, y, z = self._gravity
        return x, y, z

    # -- symbolic functions -----------------------------------------------------------

    def forward_kinematics(self, frame: str) -> ca.Function:
        """Placement of ``frame`` in the world, as ``pinocchio.framesForwardKinematics``.

        Returns
        -------
        casadi.Function
            ``fk_<frame>(q) -> (position (3,), rotation (3, 3))``.
        """
        q = ca.SX.sym("q", self.nq)
        rotation, position = self._frame_placement(self._frame(frame), self._placements(q))
        return ca.Function(
            f"fk_{frame}", [q], [position, rotation], ["q"], ["position", "rotation"]
        )

    def frame_jacobian(self, frame: str, reference: str = "local_world_aligned") -> ca.Function:
        """Jacobian of the spatial velocity of ``frame``, as ``pinocchio.getFrameJacobian``.

        Parameters
        ----------
        frame
            A name from :attr:`frame_names`.
        reference
            ``"local_world_aligned"``: linear velocity of the frame origin and angular
            velocity, both in world axes (MuJoCo's ``mj_jacSite``, robosuite's OSC);
            ``"world"``: spatial velocity at the world origin in world axes;
            ``"local"``: spatial velocity of the frame in its own axes.

        Returns
        -------
        casadi.Function
            ``J_<frame>(q) -> J (6, nv)``, rows (linear, angular).
        """
        if reference not in JACOBIAN_REFERENCES:
            raise DeclarationError(
                f"reference must be one of {', '.join(JACOBIAN_REFERENCES)}, got {reference!r}."
            )
        target = self._frame(frame)
        q = ca.SX.sym("q", self.nq)
        placements = self._placements(q)
        o_m_f = self._frame_placement(target, placements)
        columns: list[Any] = [ca.SX.zeros(6, 1) for _ in range(self.nv)]
        j = target.joint
        while j >= 0:
            column = _act_motion(placements[j], _motion_subspace(self._joints[j]))
            if reference == "local":
                column = _act_inv_motion(o_m_f, column)
            elif reference == "local_world_aligned":
                column = ca.vertcat(
                    column[0:3] - ca.cross(o_m_f[1], column[3:6]), column[3:6]
                )
            columns[self._joints[j].index_v] = column
            j = self._joints[j].parent
        jac = ca.horzcat(*columns) if columns else ca.SX.zeros(6, 0)
        return ca.Function(f"J_{frame}", [q], [jac], ["q"], ["J"])

    def mass_matrix(self) -> ca.Function:
        """Joint-space mass matrix with armature on its diagonal (CRBA).

        Returns
        -------
        casadi.Function
            ``mass_matrix(q) -> M (nv, nv)``, symmetric.
        """
        q = ca.SX.sym("q", self.nq)
        return ca.Function("mass_matrix", [q], [self._crba(q)], ["q"], ["M"])

    def inverse_dynamics(self) -> ca.Function:
        """Joint torques for an acceleration, as ``pinocchio.rnea`` (gravity included).

        Damping is not included: the torque the actuators must add against damping is
        ``damping * v`` on top of this.

        Returns
        -------
        casadi.Function
            ``inverse_dynamics(q, v, a) -> tau (nv,)``.
        """
        q, v, a = (ca.SX.sym(n, self.nv) for n in ("q", "v", "a"))
        tau = self._rnea(q, v, a, with_gravity=True)
        return ca.Function("inverse_dynamics", [q, v, a], [tau], ["q", "v", "a"], ["tau"])

    def nonlinear_effects(self) -> ca.Function:
        """Coriolis, centrifugal and gravity torques ``h = rnea(q, v, 0)`` (``pinocchio.nle``).

        Returns
        -------
        casadi.Function
            ``nonlinear_effects(q, v) -> h (nv,)``.
        """
        q, v = ca.SX.sym("q", self.nq), ca.SX.sym("v", self.nv)
        h = self._rnea(q, v, ca.SX.zeros(self.nv), with_gravity=True)
        return ca.Function("nonlinear_effects", [q, v], [h], ["q", "v"], ["h"])

    def gravity_torque(self) -> ca.Function:
        """Generalised gravity ``g = rnea(q, 0, 0)`` (``pinocchio.computeGeneralizedGravity``).

        Returns
        -------
        casadi.Function
            ``gravity_torque(q) -> g (nv,)``.
        """
        q = ca.SX.sym("q", self.nq)
        zero = ca.SX.zeros(self.nv)
        g = self._rnea(q, zero, zero, with_gravity=True)
        return ca.Function("gravity_torque", [q], [g], ["q"], ["g"])

    def forward_dynamics(self) -> ca.Function:
        """Joint accelerations under torques and joint damping (ABA).

        Evaluates ``aba(q, v, tau - damping * v)``, i.e. ``M⁻¹(tau − damping·v − h)`` with
        armature in ``M``; this is MuJoCo's ``qacc`` without contacts or joint limits.

        Returns
        -------
        casadi.Function
            ``forward_dynamics(q, v, tau) -> a (nv,)``.
        """
        q, v, tau = (ca.SX.sym(n, self.nv) for n in ("q", "v", "tau"))
        a = self._aba(q, v, tau - self._damping_column() * v, extra_diagonal=None)
        return ca.Function("forward_dynamics", [q, v, tau], [a], ["q", "v", "tau"], ["a"])

    def euler_step(
        self, timestep: float, substeps: int = 1, implicit_damping: bool = True
    ) -> ca.Function:
        """Discrete dynamics under MuJoCo's ``mjINT_EULER`` integrator.

        One substep is ``v' = v + h·a``, ``q' = q + h·v'`` with ``h = timestep``. With
        ``implicit_damping`` (MuJoCo's default, flag ``eulerdamp`` on) the acceleration is
        ``(M + h·diag(damping))⁻¹(tau − damping·v − c(q, v))``, with ``c`` the
        :meth:`nonlinear_effects`, so damping is integrated implicitly; otherwise it is
        :meth:`forward_dynamics`. The torque is held over the substeps, as MuJoCo holds
        ``ctrl``.

        The default therefore matches MuJoCo, not a plain explicit-Euler rollout of
        pinocchio's ``aba(q, v, tau - damping·v)``: with damped joints the two differ by
        ``O(h·damping)`` per step (on a double pendulum with damping 0.5, ``h = 0.01``,
        after 100 steps by about 6e-4 in ``q`` and 4e-3 in ``v``). To reproduce such a
        rollout (or a simulator that integrates damping explicitly) exactly, pass
        ``implicit_damping=False``; without damping the two agree either way.

        Parameters
        ----------
        timestep
            The simulator's time step ``h`` (seconds), positive.
        substeps
            Number of simulator steps per call (dm_control's ``n_sub_steps``), at least 1.
        implicit_damping
            Replicate MuJoCo's implicit treatment of joint damping (default); False
            integrates damping explicitly, as a plain ``aba`` rollout does.

        Returns
        -------
        casadi.Function
            ``euler_step(q, v, tau) -> (q_next, v_next)``.
        """
        if not (isinstance(timestep, int | float) and math.isfinite(timestep) and timestep > 0):
            raise DeclarationError(f"timestep must be a positive number, got {timestep!r}.")
        if not isinstance(substeps, int) or isinstance(substeps, bool) or substeps < 1:
            raise DeclarationError(f"substeps must be an integer >= 1, got {substeps!r}.")
        h = float(timestep)
        q, v, tau = (ca.SX.sym(n, self.nv) for n in ("q", "v", "tau"))
        damping = self._damping_column()
        extra = h * damping if implicit_damping else None
        q_next, v_next = q, v
        for _ in range(substeps):
            a = self._aba(q_next, v_next, tau - damping * v_next, extra_diagonal=extra)
            v_next = v_next + h * a
            q_next = q_next + h * v_next
        return ca.Function(
            "euler_step", [q, v, tau], [q_next, v_next], ["q", "v", "tau"], ["q_next", "v_next"]
        )

    # -- algorithms -------------------------------------------------------------------

    def _frame(self, name: str) -> _Frame:
        if not isinstance(name, str) or name not in self._frames:
            raise DeclarationError(
                f"unknown frame {name!r}; the model has frames: {', '.join(self._frame_order)}."
            )
        return self._frames[name]

    def _damping_column(self) -> ca.DM:
        return ca.DM(list(self.damping))

    def _local_placements(self, q: Any) -> list[_SE3]:
        """``liMi``: placement of each joint frame in its parent's, at configuration q."""
        return [
            _se3_compose(j.placement, _joint_transform(j, q[j.index_v])) for j in self._joints
        ]

    def _placements(self, q: Any) -> list[_SE3]:
        """``oMi``: placement of each joint frame in the world."""
        local = self._local_placements(q)
        world: list[_SE3] = []
        for joint, l_m_i in zip(self._joints, local, strict=True):
            world.append(l_m_i if joint.parent < 0 else _se3_compose(world[joint.parent], l_m_i))
        return world

    def _frame_placement(self, frame: _Frame, placements: list[_SE3]) -> _SE3:
        if frame.joint < 0:
            return ca.SX(frame.placement[0]), ca.SX(frame.placement[1])
        return _se3_compose(placements[frame.joint], frame.placement)

    def _gravity_motion(self, with_gravity: bool) -> Any:
        g = ca.DM(list(self._gravity)) if with_gravity else ca.DM.zeros(3, 1)
        return ca.vertcat(-g, ca.DM.zeros(3, 1))

    def _rnea(self, q: Any, v: Any, a: Any, with_gravity: bool) -> Any:
        local = self._local_placements(q)
        vel: list[Any] = []
        acc: list[Any] = []
        force: list[Any] = []
        root_acc = self._gravity_motion(with_gravity)
        for joint, l_m_i in zip(self._joints, local, strict=True):
            s = _motion_subspace(joint)
            v_joint = s * v[joint.index_v]
            v_parent = ca.SX.zeros(6, 1) if joint.parent < 0 else vel[joint.parent]
            a_parent = root_acc if joint.parent < 0 else acc[joint.parent]
            v_i = _act_inv_motion(l_m_i, v_parent) + v_joint
            a_i = (
                _act_inv_motion(l_m_i, a_parent)
                + s * a[joint.index_v]
                + _cross_motion(v_i, v_joint)
            )
            vel.append(v_i)
            acc.append(a_i)
            force.append(joint.inertia @ a_i + _cross_force(v_i, joint.inertia @ v_i))
        tau: list[Any] = [None] * self.nv
        for i in reversed(range(len(self._joints))):
            joint = self._joints[i]
            tau[joint.index_v] = (
                _motion_subspace(joint).T @ force[i] + joint.armature * a[joint.index_v]
            )
            if joint.parent >= 0:
                force[joint.parent] = force[joint.parent] + _act_force(local[i], force[i])
        return ca.vertcat(*tau) if tau else ca.SX.zeros(0, 1)

    def _crba(self, q: Any) -> Any:
        local = self._local_placements(q)
        composite: list[Any] = [ca.SX(j.inertia) for j in self._joints]
        transforms = [_force_transform(m) for m in local]
        for i in reversed(range(len(self._joints))):
            parent = self._joints[i].parent
            if parent >= 0:
                composite[parent] = (
                    composite[parent] + transforms[i] @ composite[i] @ transforms[i].T
                )
        mass = ca.SX.zeros(self.nv, self.nv)
        for i, joint in enumerate(self._joints):
            f = composite[i] @ _motion_subspace(joint)
            mass[joint.index_v, joint.index_v] = _motion_subspace(joint).T @ f + joint.armature
            j = i
            while self._joints[j].parent >= 0:
                f = transforms[j] @ f
                j = self._joints[j].parent
                entry = _motion_subspace(self._joints[j]).T @ f
                mass[joint.index_v, self._joints[j].index_v] = entry
                mass[self._joints[j].index_v, joint.index_v] = entry
        return mass

    def _aba(self, q: Any, v: Any, tau: Any, extra_diagonal: Any) -> Any:
        """Articulated-body algorithm; ``extra_diagonal`` adds to the armature (nv,)."""
        local = self._local_placements(q)
        n = len(self._joints)
        subspace = [_motion_subspace(j) for j in self._joints]
        vel: list[Any] = []
        bias_acc: list[Any] = []
        inertia: list[Any] = []
        bias_force: list[Any] = []
        for i, joint in enumerate(self._joints):
            v_joint = subspace[i] * v[joint.index_v]
            v_parent = ca.SX.zeros(6, 1) if joint.parent < 0 else vel[joint.parent]
            v_i = _act_inv_motion(local[i], v_parent) + v_joint
            vel.append(v_i)
            bias_acc.append(_cross_motion(v_i, v_joint))
            inertia.append(ca.SX(joint.inertia))
            bias_force.append(_cross_force(v_i, joint.inertia @ v_i))
        u_vec: list[Any] = [None] * n
        d_inv: list[Any] = [None] * n
        u_tau: list[Any] = [None] * n
        for i in reversed(range(n)):
            joint = self._joints[i]
            u_i = inertia[i] @ subspace[i]
            d_i = subspace[i].T @ u_i + joint.armature
            if extra_diagonal is not None:
                d_i = d_i + extra_diagonal[joint.index_v]
            u_vec[i], d_inv[i] = u_i, 1 / d_i
            u_tau[i] = tau[joint.index_v] - subspace[i].T @ bias_force[i]
            if joint.parent >= 0:
                ia = inertia[i] - d_inv[i] * (u_i @ u_i.T)
                pa = bias_force[i] + ia @ bias_acc[i] + u_i * (d_inv[i] * u_tau[i])
                x_f = _force_transform(local[i])
                inertia[joint.parent] = inertia[joint.parent] + x_f @ ia @ x_f.T
                bias_force[joint.parent] = bias_force[joint.parent] + _act_force(local[i], pa)
        acc: list[Any] = []
        qdd: list[Any] = [None] * self.nv
        root_acc = self._gravity_motion(True)
        for i, joint in enumerate(self._joints):
            a_parent = root_acc if joint.parent < 0 else acc[joint.parent]
            a_i = _act_inv_motion(local[i], a_parent) + bias_acc[i]
            qdd_i = d_inv[i] * (u_tau[i] - u_vec[i].T @ a_i)
            qdd[joint.index_v] = qdd_i
            acc.append(a_i + subspace[i] * qdd_i)
        return ca.vertcat(*qdd) if qdd else ca.SX.zeros(0, 1)


def _per_dof(name: str, values: Any, nv: int) -> list[float]:
    try:
        flat = [float(x) for x in values]
    except TypeError as exc:
        raise DeclarationError(
            f"{name} must be a sequence of {nv} numbers (one per velocity coordinate), "
            f"got {type(values).__name__}."
        ) from exc
    if len(flat) != nv:
        raise DeclarationError(
            f"{name} must have one entry per velocity coordinate: expected {nv}, "
            f"got {len(flat)}."
        )
    if not all(math.isfinite(x) and x >= 0 for x in flat):
        raise DeclarationError(f"{name} entries must be finite and >= 0, got {flat}.")
    return flat


def _existing(path: str | Path, hint: str = "") -> Path:
    p = Path(path)
    if not p.is_file():
        raise DeclarationError(f"model file {str(p)!r} does not exist{hint}.")
    return p
