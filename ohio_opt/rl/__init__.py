"""Offline reinforcement learning for high-level policies: BC, IQL, CQL (+ Cal-QL) and SAC.

Every algorithm takes ``(config, observation_shape, action_shape)``, trains with
``fit(dataset, steps)`` on a ``HighLevelDataset`` (or any object or mapping with the
transition fields), steps with ``update(batch) -> dict[str, float]``, acts with
``act(observations, deterministic=True)`` and checkpoints with ``save`` / ``load``.
``make_learner(name, observation_shape, action_shape, **config_overrides)`` builds one
by name (``ALGORITHMS``), refusing an unknown name or config field;
``train_from_scratch(learner, make_env, episodes, seed=, observations=)`` trains an
online one (SAC) in an environment, or copies of it side by side (``vector_env``).
Importing this package imports torch; ``import ohio_opt`` does not.
"""

from ohio_opt.rl.base import CommonConfig, OfflineAlgorithm, TDConfig
from ohio_opt.rl.bc import BC, BCConfig
from ohio_opt.rl.cql import CQL, CQLConfig
from ohio_opt.rl.factory import (
    ALGORITHMS,
    algorithm_class,
    make_config,
    make_learner,
    train_from_scratch,
    vector_env,
)
from ohio_opt.rl.iql import IQL, IQLConfig
from ohio_opt.rl.networks import Graph, NetworkConfig, make_critic, make_value_function
from ohio_opt.rl.policies import Actor, make_head
from ohio_opt.rl.sac import SAC, FineTuneSchedule, SACConfig

__all__ = [
    "ALGORITHMS",
    "Actor",
    "BC",
    "BCConfig",
    "CQL",
    "CQLConfig",
    "CommonConfig",
    "FineTuneSchedule",
    "Graph",
    "IQL",
    "IQLConfig",
    "NetworkConfig",
    "OfflineAlgorithm",
    "SAC",
    "SACConfig",
    "TDConfig",
    "algorithm_class",
    "make_config",
    "make_critic",
    "make_head",
    "make_learner",
    "make_value_function",
    "train_from_scratch",
    "vector_env",
]
