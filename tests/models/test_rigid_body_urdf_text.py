"""from_urdf on XML text, and euler_step's damping against a plain pinocchio aba rollout."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from ohio_opt.errors import DeclarationError
from ohio_opt.models.rigid_body import RigidBodyModel

# Two links swinging about x, damped joints.
DOUBLE_PENDULUM = """<?xml version="1.0"?>
<robot name="double_pendulum">
  <link name="base"/>
  <link name="upper">
    <inertial><origin xyz="0 0 -0.5"/><mass value="1.0"/>
      <inertia ixx="0.02" iyy="0.02" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="lower">
    <inertial><origin xyz="0 0 -0.5"/><mass value="1.0"/>
      <inertia ixx="0.02" iyy="0.02" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="shoulder" type="revolute">
    <parent link="base"/><child link="upper"/><axis xyz="1 0 0"/>
    <limit lower="-3" upper="3" effort="100" velocity="100"/>
    <dynamics damping="0.5"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="upper"/><child link="lower"/><origin xyz="0 0 -1"/><axis xyz="1 0 0"/>
    <limit lower="-3" upper="3" effort="100" velocity="100"/>
    <dynamics damping="0.5"/>
  </joint>
</robot>
"""


def test_from_urdf_takes_the_xml_text_as_well_as_a_path(tmp_path):
    from_text = RigidBodyModel.from_urdf(DOUBLE_PENDULUM)
    (tmp_path / "dp.urdf").write_text(DOUBLE_PENDULUM)
    from_file = RigidBodyModel.from_urdf(tmp_path / "dp.urdf")
    from_str_path = RigidBodyModel.from_urdf(str(tmp_path / "dp.urdf"))
    assert from_text.joint_names == from_file.joint_names == ("shoulder", "elbow")
    assert from_text.damping == from_file.damping == from_str_path.damping == (0.5, 0.5)
    q, v, tau = np.array([0.5, -0.3]), np.array([0.0, 1.0]), np.array([0.2, -0.1])
    np.testing.assert_array_equal(np.array(from_text.forward_dynamics()(q, v, tau)),
                                  np.array(from_file.forward_dynamics()(q, v, tau)))
    with pytest.raises(DeclarationError, match="XML text"):
        RigidBodyModel.from_urdf(tmp_path / "missing.urdf")


def _plain_aba_rollout(model, q, v, tau, h, steps):
    data = model.createData()
    for _ in range(steps):
        a = pin.aba(model, data, q, v, tau - model.damping * v)
        v = v + h * a
        q = q + h * v
    return q, v


def test_euler_step_default_damping_is_mujocos_not_a_plain_aba_rollout():
    """The documented difference: implicit damping (the default, MuJoCo's) departs from
    explicit Euler on pinocchio's aba; implicit_damping=False reproduces it exactly."""
    model = pin.buildModelFromXML(DOUBLE_PENDULUM)
    body = RigidBodyModel.from_pinocchio(model)
    q0, v0, tau = np.array([0.5, -0.3]), np.array([0.0, 1.0]), np.array([0.2, -0.1])
    h, steps = 0.01, 100
    q_ref, v_ref = _plain_aba_rollout(model, q0, v0, tau, h, steps)
    q_imp, v_imp = (np.array(x).ravel() for x in body.euler_step(h, steps)(q0, v0, tau))
    q_exp, v_exp = (np.array(x).ravel() for x in body.euler_step(
        h, steps, implicit_damping=False)(q0, v0, tau))
    np.testing.assert_allclose(q_exp, q_ref, atol=1e-12)
    np.testing.assert_allclose(v_exp, v_ref, atol=1e-12)
    assert 1e-4 < np.abs(q_imp - q_ref).max() < 1e-3
    assert 1e-3 < np.abs(v_imp - v_ref).max() < 1e-2
    # Without damping both forms are the same rollout.
    undamped = RigidBodyModel.from_pinocchio(model, damping=[0.0, 0.0])
    a = np.array(undamped.euler_step(h, steps)(q0, v0, tau)[0]).ravel()
    b = np.array(undamped.euler_step(h, steps, implicit_damping=False)(q0, v0, tau)[0]).ravel()
    np.testing.assert_allclose(a, b, atol=1e-14)
    assert "implicit_damping=False" in RigidBodyModel.euler_step.__doc__
    assert "plain explicit-Euler rollout" in RigidBodyModel.euler_step.__doc__
