"""Algorithms sample only the buffer fields their losses read (BC: observations, actions)."""

from __future__ import annotations

import pytest
import torch
from rl_helpers import make_dataset

from ohio_opt.errors import DatasetError, InputError
from ohio_opt.rl import BC, BCConfig
from ohio_opt.rl.utils import TransitionBuffer


def test_buffer_draws_the_same_transitions_whichever_fields_are_asked_for():
    data = make_dataset(50, (3,), (2,))
    buffer = TransitionBuffer(data, (3,), (2,))
    full = buffer.sample(16, torch.Generator().manual_seed(3))
    some = buffer.sample(16, torch.Generator().manual_seed(3), ("observations", "actions"))
    assert set(some) == {"observations", "actions"}
    for key, value in some.items():
        torch.testing.assert_close(value, full[key], rtol=0, atol=0)
    with pytest.raises(InputError, match="no field"):
        buffer.sample(4, None, ("observations", "returns"))


class _FullBatchBC(BC):
    batch_fields = None


def test_bc_samples_observations_and_actions_only_and_learns_the_same():
    assert BC.batch_fields == ("observations", "actions")
    data = make_dataset(200, (3,), (2,))
    config = BCConfig(batch_size=32, log_interval=5)
    lean, full = BC(config, (3,), (2,)), _FullBatchBC(config, (3,), (2,))
    history = [lean.fit(data, 25, progress=False), full.fit(data, 25, progress=False)]
    assert history[0] == history[1]
    for got, want in zip(lean.actor.parameters(), full.actor.parameters(), strict=True):
        torch.testing.assert_close(got, want, rtol=0, atol=0)


def test_bc_fits_a_dataset_of_observations_and_actions_alone():
    data = make_dataset(200, (3,), (2,))
    lean = {k: getattr(data, k) for k in ("observations", "actions")}
    config = BCConfig(batch_size=32, log_interval=5)
    bare, full = BC(config, (3,), (2,)), BC(config, (3,), (2,))
    assert bare.fit(lean, 25, progress=False) == full.fit(data, 25, progress=False)
    for got, want in zip(bare.actor.parameters(), full.actor.parameters(), strict=True):
        torch.testing.assert_close(got, want, rtol=0, atol=0)
    buffer = TransitionBuffer(lean, (3,), (2,), fields=("observations", "actions"))
    assert set(buffer.tensors) == {"observations", "actions"}
    with pytest.raises(DatasetError, match="no 'rewards'"):
        TransitionBuffer(lean, (3,), (2,))  # every field by default
    with pytest.raises(InputError, match="unknown transition field"):
        TransitionBuffer(data, (3,), (2,), fields=("observations", "returns"))
