"""``ohio_opt.rl.make_learner``: one constructor by algorithm name, with config overrides."""

from __future__ import annotations

import pytest

from ohio_opt.errors import InputError
from ohio_opt.rl import (
    ALGORITHMS,
    BC,
    CQL,
    IQL,
    SAC,
    BCConfig,
    CQLConfig,
    IQLConfig,
    NetworkConfig,
    SACConfig,
    algorithm_class,
    make_config,
    make_learner,
)

SMALL = NetworkConfig(hidden_dims=(8, 8))


def test_the_registry_names_each_algorithm_and_which_trains_online():
    assert ALGORITHMS == {"BC": BC, "IQL": IQL, "CQL": CQL, "SAC": SAC}
    assert [name for name, cls in ALGORITHMS.items() if cls.trains_online] == ["SAC"]


def test_an_unknown_algorithm_is_refused_with_the_known_names():
    with pytest.raises(InputError, match="unknown algorithm 'TD3'; choose from BC, IQL, CQL, SAC"):
        make_learner("TD3", (3,), (2,))
    with pytest.raises(InputError, match="unknown algorithm 'bc'"):
        algorithm_class("bc")  # names are case-sensitive
    # Not a name at all (unhashable or not a string): the same refusal, not a TypeError.
    for bad in (["CQL"], {"name": "CQL"}, None, 3):
        with pytest.raises(InputError, match="unknown algorithm .*; choose from BC, IQL, CQL"):
            algorithm_class(bad)


def test_an_unknown_setting_is_refused_with_the_known_ones():
    # BC has no critics: a TD setting is refused, and the message lists BC's fields.
    with pytest.raises(InputError, match=r"BC \(BCConfig\) has no setting 'discount'; "
                                         r"its settings are .*learning_rate.*head"):
        make_learner("BC", (3,), (2,), discount=0.9)
    with pytest.raises(InputError, match="'expectle', 'tau'"):
        make_config("IQL", expectle=0.8, tau=0.1)


@pytest.mark.parametrize("name, overrides, config_class", [
    ("BC", dict(head="gaussian", loss="nll", learning_rate=1e-3, cosine_period=50),
     BCConfig),
    ("IQL", dict(head="beta", expectile=0.7, temperature=2.0, reward_scale=0.1,
                 actor_learning_rate=1e-4), IQLConfig),
    ("CQL", dict(num_sampled_actions=4, conservative_weight=0.3, lagrange=False,
                 grad_clip_norm=1.0, discount=0.97), CQLConfig),
    ("SAC", dict(temperature=0.3, warmup_steps=7, reward_scale=0.01), SACConfig),
])
def test_each_algorithm_is_built_with_its_overrides(name, overrides, config_class):
    learner = make_learner(name, (3,), (2,), network=SMALL, seed=5, batch_size=16,
                           capacity=2.0, **overrides)
    assert type(learner) is ALGORITHMS[name]
    assert type(learner.config) is config_class
    assert learner.config == config_class(network=SMALL, seed=5, batch_size=16, **overrides)
    for field, value in overrides.items():
        assert getattr(learner.config, field) == value
    default = config_class()
    assert any(getattr(default, f) != v for f, v in overrides.items())  # they did override
    assert (learner.observation_shape, learner.action_shape, learner.capacity) == (
        (3,), (2,), 2.0)


def test_the_config_checks_still_apply():
    with pytest.raises(InputError, match="num_sampled_actions must be at least 1"):
        make_config("CQL", num_sampled_actions=0)


def _small_sac(seed: int = 0):
    return make_learner("SAC", (2,), (2,), network=SMALL, batch_size=8, warmup_steps=8,
                        replay_capacity=200, seed=seed)


def test_train_from_scratch_fits_the_normaliser_then_trains_online_as_by_hand():
    import numpy as np
    import torch

    from ohio_opt.rl import pointmass as pm
    from ohio_opt.rl import train_from_scratch, vector_env

    stats = np.random.default_rng(0).normal(size=(50, 2))
    helped = _small_sac()
    returns = train_from_scratch(helped, pm.PointMassEnv, 2, seed=3, observations=stats)
    by_hand = _small_sac()
    by_hand.normalizer.fit(stats)
    assert returns == by_hand.train_online(pm.PointMassEnv(), 2, seed=3, progress=False)
    for got, want in zip(helped.actor.parameters(), by_hand.actor.parameters(), strict=True):
        torch.testing.assert_close(got, want, rtol=0, atol=0)
    # Copies side by side: one vectorised env of num_envs sub-environments.
    side = _small_sac()
    assert len(train_from_scratch(side, pm.PointMassEnv, 4, seed=3, observations=stats,
                                  num_envs=2)) == 4
    assert vector_env(pm.PointMassEnv, 3).num_envs == 3
    with pytest.raises(InputError, match="num_envs must be a positive integer"):
        vector_env(pm.PointMassEnv, 0)
    with pytest.raises(InputError, match="learns from a dataset"):
        train_from_scratch(make_learner("BC", (2,), (2,)), pm.PointMassEnv, 1, seed=0,
                           observations=stats)
    with pytest.raises(InputError, match="updates already"):
        train_from_scratch(helped, pm.PointMassEnv, 1, seed=0, observations=stats)
