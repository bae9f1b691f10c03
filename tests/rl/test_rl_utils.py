"""``ohio_opt.rl.utils``: the seeded torch block and the transition buffer's checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ohio_opt.errors import InputError
from ohio_opt.rl.utils import seeded_torch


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
