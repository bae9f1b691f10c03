"""Every bad input is refused with a ValueError/TypeError subclass and a message that helps."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from systems import double_integrator, saturated_pendulum

import ohio_opt as oo
from ohio_opt.errors import (
    DatasetError,
    DeclarationError,
    InputError,
    InverseError,
    MethodNotApplicableError,
    OhioError,
)


def lqr_inverse(**kw):
    A, B, dyn = double_integrator()
    u = ca.SX.sym("u", 2)
    pol = oo.ExplicitPolicy(state=dyn.state, goal=u, action=ca.DM([[-1.0, -1.2]]) @ (dyn.state - u))
    return oo.derive_inverse(pol, dyn, **kw), pol, dyn


def data(n=10, w=2):
    return np.random.default_rng(0).standard_normal((n, w))


SOLVE_CASES = [
    ("nan in states", lambda inv: inv.solve(np.full((10, 2), np.nan), data()), InputError,
     "non-finite"),
    ("inf in targets", lambda inv: inv.solve(data(), np.full((10, 2), np.inf)), InputError,
     "non-finite"),
    ("wrong target width", lambda inv: inv.solve(data(), data(w=3)), InputError, "width 3"),
    ("wrong state width", lambda inv: inv.solve(data(w=5), data()), InputError, "width 5"),
    ("length mismatch", lambda inv: inv.solve(data(), data(n=4)), InputError, "4 rows"),
    ("3-d states", lambda inv: inv.solve(np.zeros((2, 2, 2)), data()), InputError, "2-D array"),
    ("missing targets", lambda inv: inv.solve(data()), InputError, "targets are missing"),
    ("actions in the state case", lambda inv: inv.solve(data(), data(), actions=data(w=1)),
     InputError, "not actions"),
    ("strings", lambda inv: inv.solve([["a", "b"]], data(1)), InputError, "numeric array"),
    ("init of wrong width", lambda inv: inv.solve(data(), data(), init=data(w=3)), InputError,
     "init has width 3"),
    ("unexpected params", lambda inv: inv.solve(data(), data(), params=data()), InputError,
     "no params symbols"),
]


@pytest.mark.parametrize("name, call, error, match", SOLVE_CASES, ids=[c[0] for c in SOLVE_CASES])
def test_solve_refuses(name, call, error, match):
    inv, _, _ = lqr_inverse()
    with pytest.raises(error, match=match) as info:
        call(inv)
    assert isinstance(info.value, OhioError) and isinstance(info.value, ValueError)


def test_observed_action_case_refuses_targets_and_missing_actions():
    _, pol, _ = lqr_inverse()
    inv = oo.derive_inverse(pol)
    with pytest.raises(InputError, match="observed-action case"):
        inv.solve(data(), data())
    with pytest.raises(InputError, match="actions are missing"):
        inv.solve(data())
    inv3 = oo.derive_inverse(pol, horizon=3)
    with pytest.raises(InputError, match=r"\(N, 3, 2\)"):
        inv3.solve(data(), actions=np.zeros((10, 3, 1)))


def test_missing_and_misnamed_params():
    s, u, k = ca.SX.sym("s", 1), ca.SX.sym("u", 1), ca.SX.sym("k", 1)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=k * (s - u), params=k)
    inv = oo.derive_inverse(pol)
    with pytest.raises(InputError, match="pass their values per transition"):
        inv.solve(data(w=1), actions=data(w=1))
    with pytest.raises(InputError, match="missing \\['k'\\]"):
        inv.solve(data(w=1), actions=data(w=1), params={"kk": data(w=1)})


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"horizon": 0}, InverseError, "at least 1"),
        ({"horizon": 2.5}, InverseError, "positive integer"),
        ({"method": "newton"}, InverseError, "unknown method 'newton'"),
        ({"method": "dual_lp"}, MethodNotApplicableError, "optimisation-based"),
        ({"ridge": -1.0}, InputError, "ridge must be"),
        ({"tolerence": 1e-3}, InputError, "did you mean .tolerance."),
        ({"covariance": np.ones((3, 3))}, InputError, "covariance must be a finite"),
        ({"covariance": -np.eye(2)}, InputError, "positive definite"),
    ],
)
def test_derive_inverse_refuses(kwargs, error, match):
    with pytest.raises(error, match=match):
        lqr_inverse(**kwargs)


def test_analytic_forced_on_nonlinear_map_says_why():
    pol, dyn = saturated_pendulum()
    with pytest.raises(MethodNotApplicableError, match="not affine in the goal.*gauss_newton"):
        oo.derive_inverse(pol, dyn, method="analytic")
    with pytest.raises(MethodNotApplicableError, match="not affine"):
        oo.derive_inverse(pol, dyn, method="regularised_analytic")


def test_mismatched_action_and_state_widths():
    s, u, a3 = ca.SX.sym("s", 2), ca.SX.sym("u", 2), ca.SX.sym("a", 3)
    _, _, dyn = double_integrator()
    pol = oo.ExplicitPolicy(state=s, goal=u, action=ca.vertcat(u - s, u[0]))
    with pytest.raises(DeclarationError, match="mismatched action widths"):
        oo.derive_inverse(pol, dyn)
    dyn3 = oo.Dynamics(state=ca.SX.sym("x", 3), action=a3, next_state=ca.SX.sym("x", 3) * 0 + a3)
    with pytest.raises(DeclarationError, match="same state"):
        oo.derive_inverse(pol, dyn3)


def test_wrong_number_of_policies_and_wrong_types():
    _, pol, dyn = lqr_inverse()
    with pytest.raises(InverseError, match="2 policies were given for horizon=3"):
        oo.derive_inverse([pol, pol], dyn, horizon=3)
    with pytest.raises(DeclarationError, match="ExplicitPolicy"):
        oo.derive_inverse("policy", dyn)
    with pytest.raises(InverseError, match="dynamics must be"):
        oo.derive_inverse(pol, "dynamics")


def test_goal_missing_from_action():
    s, u = ca.SX.sym("s", 2), ca.SX.sym("u", 2)
    with pytest.raises(DeclarationError, match="does not depend on the goal"):
        oo.ExplicitPolicy(state=s, goal=u, action=ca.sum1(s))


def test_bad_bounds_and_init_settings():
    pol, dyn = saturated_pendulum()
    with pytest.raises(InputError, match="lower <= upper"):
        oo.derive_inverse(pol, dyn, lower=1.0, upper=-1.0).solve(data(), data())
    with pytest.raises(InputError, match="init must be"):
        oo.derive_inverse(pol, dyn, init="random")
    with pytest.raises(InputError, match="samples must be"):
        oo.derive_inverse(pol, dyn, method="cem", samples=1)


def test_corrupted_dataset_file(tmp_path):
    traj = oo.Trajectories(
        observations=data(), actions=data(w=1), rewards=np.zeros(10),
        terminals=np.zeros(10, bool), timeouts=np.zeros(10, bool), next_observations=data(),
    )
    path = traj.save(tmp_path / "t.npz")
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(DatasetError):
        oo.Trajectories.load(path)
    path.write_bytes(b"not a zip file at all")
    with pytest.raises(DatasetError, match="not a readable ohio-opt dataset"):
        oo.Trajectories.load(path)
