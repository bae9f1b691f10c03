"""Clear words for unclear inputs, and a temporary file that a signal cannot leave behind."""

from __future__ import annotations

import gc
import os
import warnings

import casadi as ca
import numpy as np
import pytest

import ohio_opt as oo
import ohio_opt._files as files
from ohio_opt.agent import HierarchicalAgent
from ohio_opt.errors import DatasetError, InputError


def make(n=12, **over):
    rng = np.random.default_rng(0)
    kw = dict(observations=rng.standard_normal((n, 3)), actions=rng.standard_normal((n, 1)),
              rewards=rng.standard_normal(n), terminals=np.zeros(n, bool),
              timeouts=np.r_[np.zeros(n - 1, bool), True],
              next_observations=rng.standard_normal((n, 3)))
    kw.update(over)
    return oo.Trajectories(**kw)


def test_random_bytes_are_not_an_ohio_dataset_and_no_pickle_advice(tmp_path):
    path = tmp_path / "noise.npz"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(DatasetError) as err:
        oo.Trajectories.load(path)
    msg = str(err.value)
    assert "not a readable ohio-opt dataset" in msg and "not an .npz archive" in msg
    assert "pickle" not in msg


def test_a_truncated_file_leaks_no_open_file(tmp_path):
    blob = make().save(tmp_path / "good.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(blob[: len(blob) // 2])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ResourceWarning)
        try:
            oo.Trajectories.load(tmp_path / "cut.npz")
        except DatasetError as err:
            assert "corrupt or truncated" in str(err)
        else:  # pragma: no cover
            raise AssertionError("a truncated file loaded")
        gc.collect()
    assert not [w for w in caught if issubclass(w.category, ResourceWarning)]


def test_boolean_states_are_refused():
    with pytest.raises(DatasetError, match="observations is a boolean array.*astype"):
        make(observations=np.ones((12, 3), bool))
    with pytest.raises(DatasetError, match="next_observations is a boolean array"):
        make(next_observations=np.zeros((12, 3), bool))
    s, u = ca.SX.sym("s", 2), ca.SX.sym("u", 2)
    inv = oo.derive_inverse(oo.ExplicitPolicy(state=s, goal=u, action=u - s))
    with pytest.raises(InputError, match="states is a boolean array"):
        inv.solve(np.ones((4, 2), bool), actions=np.zeros((4, 2)))
    # Boolean extra fields (masks, flags) stay allowed.
    assert make(mask=np.ones(12, bool))["mask"].dtype == bool


def test_goal_bounds_in_the_wrong_order_are_named_as_such():
    with pytest.raises(InputError, match="goal_low must be below goal_high") as err:
        HierarchicalAgent(lambda o: o, lambda s, g: g, 1, goal_low=[1, 1], goal_high=[0, 0])
    assert "shape" not in str(err.value) and "2 component(s)" in str(err.value)
    with pytest.raises(InputError, match="the same shape; got shapes"):
        HierarchicalAgent(lambda o: o, lambda s, g: g, 1, goal_low=[0, 0], goal_high=[1])


def test_a_signal_just_after_the_temporary_file_appears_leaves_nothing(tmp_path, monkeypatch):
    """The race of a signal landing between os.open and knowing the path: an interrupt
    raised as soon as os.open has created the file."""
    target = tmp_path / "t.npz"
    make().save(target)
    before = target.read_bytes()
    real_open = os.open

    def open_then_interrupt(path, flags, mode=0o777, **kw):
        fd = real_open(path, flags, mode, **kw)
        os.close(fd)
        raise KeyboardInterrupt

    monkeypatch.setattr(files.os, "open", open_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        make(n=20).save(target)
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.npz"]
    assert target.read_bytes() == before
