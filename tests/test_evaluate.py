"""evaluate()'s backend arguments and what it refuses to send to Ray workers (no cluster:
the refusals come before Ray starts; the sharded runs are in tests/experiments/test_ray.py)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from ohio_opt.errors import InputError
from ohio_opt.evaluate import evaluate


class OneStepEnv:
    def reset(self, seed=None, options=None):
        return np.zeros(1), {}

    def step(self, action):
        return np.zeros(1), 1.0, True, False, {}


class LockedAgent:
    def __init__(self):
        self.lock = threading.Lock()

    def act(self, obs):
        return obs


def test_backend_and_address_are_checked():
    with pytest.raises(InputError, match="backend must be 'local' or 'ray'"):
        evaluate(lambda obs: obs, OneStepEnv, 2, seed=0, backend="dask")
    with pytest.raises(InputError, match="backend='ray' with it"):
        evaluate(lambda obs: obs, OneStepEnv, 2, seed=0, address="ray://head:10001")
    with pytest.raises(InputError, match="env_factory must be a callable"):
        evaluate(lambda obs: obs, OneStepEnv(), 2, seed=0, backend="ray")
    with pytest.raises(InputError, match="no step"):
        evaluate(object(), OneStepEnv, 2, seed=0, backend="ray")


def test_what_cannot_be_pickled_for_the_workers_is_named():
    import ray  # the `ray` extra, which the Makefile installs

    with pytest.raises(InputError, match=r"the agent \(LockedAgent\) cannot be pickled"):
        evaluate(LockedAgent(), OneStepEnv, 2, seed=0, backend="ray")
    lock = threading.Lock()

    def factory():
        with lock:
            return OneStepEnv()

    with pytest.raises(InputError, match=r"env_factory \(function\) cannot be pickled.*"
                                         r"build such things inside env_factory"):
        evaluate(lambda obs: obs, factory, 2, seed=0, backend="ray")
    with pytest.raises(InputError, match=r"reset_options \(dict\) cannot be pickled"):
        evaluate(lambda obs: obs, OneStepEnv, 2, seed=0, backend="ray",
                 reset_options={"lock": lock})
    assert not ray.is_initialized()  # refused before any cluster was started


def test_serial_evaluation_closes_the_environment_and_seeds_each_episode():
    seeds, envs = [], []

    class Env(OneStepEnv):
        closed = False

        def reset(self, seed=None, options=None):
            seeds.append(seed)
            return super().reset(seed=seed, options=options)

        def close(self):
            self.closed = True

    def make():
        envs.append(Env())
        return envs[-1]

    result = evaluate(lambda obs: obs, make, 3, seed=5)
    assert seeds == [5, 6, 7] and len(envs) == 1 and envs[0].closed
    assert result.returns.tolist() == [1.0, 1.0, 1.0] and result.lengths.tolist() == [1, 1, 1]
