"""``ohio_opt.rl.utils``: the seeded torch block and the transition buffer's checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from rl_helpers import make_dataset

from ohio_opt.errors import DatasetError, InputError
from ohio_opt.rl.utils import TRANSITION_FIELDS, TransitionBuffer, seeded_torch


def test_seeded_torch_draws_the_same_for_an_integer_seed_and_restores_the_stream():
    torch.manual_seed(7)
    expected = torch.rand(3)
    torch.manual_seed(7)
    with seeded_torch(np.int64(3)):
        first = torch.rand(2)
    with seeded_torch(3):
        again = torch.rand(2)
    torch.testing.assert_close(first, again)
    torch.testing.assert_close(torch.rand(3), expected)  # the outer stream is untouched


@pytest.mark.parametrize("seed", [2.5, 3.0, True, np.bool_(False), "3", None])
def test_seeded_torch_refuses_a_seed_that_is_not_an_integer(seed):
    with pytest.raises(InputError, match="seed must be an integer"):
        with seeded_torch(seed):
            pass


def _with(dataset, **fields):
    data = {name: getattr(dataset, name) for name in TRANSITION_FIELDS}
    return {**data, **fields}


@pytest.mark.parametrize("name", ["terminals", "timeouts"])
def test_the_buffer_refuses_flags_that_are_not_0_or_1_naming_the_rows(name):
    data = make_dataset(n=40)
    flags = getattr(data, name).astype(float)
    flags[[3, 17]] = [np.nan, 0.5]
    with pytest.raises(DatasetError, match=rf"'{name}' must be True/False or 0/1 flags; "
                                           r"rows 3 \(nan\), 17 \(0\.5\) are not"):
        TransitionBuffer(_with(data, **{name: flags}), (3,), (2,))
    many = np.full(40, np.inf)
    with pytest.raises(DatasetError, match=r"rows 0 \(inf\), 1 \(inf\), 2 \(inf\), 3 \(inf\), "
                                           r"4 \(inf\) and 35 more"):
        TransitionBuffer(_with(data, **{name: many}), (3,), (2,))
    with pytest.raises(DatasetError, match="dtype <U1"):
        TransitionBuffer(_with(data, **{name: np.array(["0"] * 40)}), (3,), (2,))


def test_the_buffer_takes_0_1_flags_as_booleans_and_holds_the_terminals():
    data = make_dataset(n=40)
    as_ints = _with(data, terminals=data.terminals.astype(np.int64),
                    timeouts=data.timeouts.astype(float))
    buffer = TransitionBuffer(as_ints, (3,), (2,))
    assert buffer.numpy["terminals"].dtype == bool and buffer.numpy["timeouts"].dtype == bool
    np.testing.assert_array_equal(buffer.numpy["terminals"], data.terminals)
    np.testing.assert_array_equal(buffer.tensors["terminals"].numpy(),
                                  data.terminals.astype(np.float32))
    assert "timeouts" not in buffer.tensors
