"""ohio_opt._validation: the one set of checks for plain settings."""

import casadi as ca
import numpy as np
import pytest

import ohio_opt as oo
from ohio_opt import _validation as v
from ohio_opt.errors import DeclarationError, InputError, InverseError


@pytest.mark.parametrize("bad", [True, False, np.bool_(True), 0, -3, 2.0, "3", None])
def test_positive_int_refuses_bools_floats_and_non_positive(bad):
    with pytest.raises(InputError, match=r"n must be a positive integer, got "):
        v.positive_int(bad, "n")


def test_positive_int_accepts_numpy_integers_and_returns_int():
    out = v.positive_int(np.int64(4), "n")
    assert out == 4 and type(out) is int
    assert v.positive_int(2, "n", minimum=2) == 2
    with pytest.raises(InputError, match="n must be an integer >= 2, got 1"):
        v.positive_int(1, "n", minimum=2)
    with pytest.raises(DeclarationError, match=r"n must be a positive integer \(or None\)"):
        v.positive_int(0, "n", hint=" (or None)", error=DeclarationError)


def test_horizon_refuses_true_everywhere_it_is_taken():
    with pytest.raises(InverseError, match="horizon must be a positive integer, got True"):
        v.horizon(True, error=InverseError)
    x, g = ca.SX.sym("x"), ca.SX.sym("g")
    policy = oo.ExplicitPolicy(state=x, goal=g, action=g - x)
    dyn = oo.Dynamics(state=x, action=ca.SX.sym("a"), next_state=x)
    with pytest.raises(InverseError, match="horizon must be a positive integer, got True"):
        oo.derive_inverse(policy, dyn, horizon=True)
    with pytest.raises(InputError, match="Hierarchy horizon must be a positive integer, got True"):
        oo.Hierarchy(controller=policy, dynamics=dyn, horizon=True)
    with pytest.raises(InputError, match="horizon must be a positive integer, got True"):
        oo.HierarchicalAgent(lambda obs: np.zeros(1), policy, horizon=True)
    assert v.horizon(np.int32(3)) == 3


def test_real_and_is_real():
    assert v.real(np.float32(0.5), "x", minimum=0) == 0.5
    assert v.real(0, "x", minimum=0, strict=False) == 0.0
    for bad in (True, float("nan"), float("inf"), "1", None):
        with pytest.raises(InputError, match="x must be a finite real number"):
            v.real(bad, "x")
    with pytest.raises(InputError, match="x must be a finite real number > 0, got 0"):
        v.real(0, "x", minimum=0)
    assert v.is_real(np.int8(1)) and not v.is_real(True) and not v.is_real(1j)


def test_bounds_broadcast_order_and_refusals():
    lo, hi = v.bounds(-1, [1.0, 2.0], 2)
    np.testing.assert_array_equal(lo, [-1.0, -1.0])
    np.testing.assert_array_equal(hi, [1.0, 2.0])
    with pytest.raises(InputError, match=r"low has shape \(3,\) but the goal has 2"):
        v.bounds(np.zeros(3), 1, 2)
    with pytest.raises(InputError, match="need finite low <= high"):
        v.bounds(1, 0, 2)
    with pytest.raises(InputError, match="need finite low <= high"):
        v.bounds(-np.inf, 0, 2)
    lo, hi = v.bounds(-np.inf, np.inf, 2, finite=False)
    assert np.all(np.isinf(lo)) and np.all(np.isinf(hi))
    with pytest.raises(InputError, match="need low < high"):
        v.bounds(0, 0, 1, finite=False, strict=True)
    with pytest.raises(InputError, match="G bounds need finite"):
        v.bounds(1, 0, 1, label="G bounds")
