"""One place that turns an algorithm's name and config overrides into a learner.

``ALGORITHMS`` maps each name to its class (the class's ``config_class`` is its config
dataclass). :func:`make_config` builds that dataclass from keyword overrides, refusing a
field the config does not have; :func:`make_learner` builds the learner with it. A
domain keeps its per-algorithm settings as data (a dict of overrides per name) and
calls :func:`make_learner` instead of choosing a class with ``if``/``elif``.

For an algorithm that learns by acting (``trains_online``: SAC), :func:`train_from_scratch`
is the one loop of training it online from scratch: its observation normaliser fitted
on given observations, then ``train_online`` in one environment or in copies side by
side (:func:`vector_env`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from ohio_opt._validation import positive_int
from ohio_opt.errors import InputError
from ohio_opt.rl.base import CommonConfig, OfflineAlgorithm
from ohio_opt.rl.bc import BC
from ohio_opt.rl.cql import CQL
from ohio_opt.rl.iql import IQL
from ohio_opt.rl.networks import Graph
from ohio_opt.rl.sac import SAC

__all__ = ["ALGORITHMS", "algorithm_class", "make_config", "make_learner", "vector_env",
           "train_from_scratch"]

#: The algorithms by name. SAC's ``trains_online`` is True: it learns from an
#: environment (``train_online``); the others learn from a dataset (``fit``).
ALGORITHMS: dict[str, type[OfflineAlgorithm]] = {"BC": BC, "IQL": IQL, "CQL": CQL, "SAC": SAC}


def algorithm_class(algorithm: str) -> type[OfflineAlgorithm]:
    """The class of ``algorithm`` (a key of :data:`ALGORITHMS`)."""
    cls = ALGORITHMS.get(algorithm) if isinstance(algorithm, str) else None
    if cls is None:
        raise InputError(f"unknown algorithm {algorithm!r}; choose from "
                         f"{', '.join(ALGORITHMS)}.")
    return cls


def make_config(algorithm: str, **overrides: Any) -> CommonConfig:
    """``algorithm``'s config dataclass with ``overrides`` in place of its defaults.

    A name the config has no field for is refused (the error lists the fields).
    """
    config_class = algorithm_class(algorithm).config_class
    fields = [f.name for f in dataclasses.fields(config_class)]
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise InputError(f"{algorithm} ({config_class.__name__}) has no setting "
                         f"{', '.join(map(repr, unknown))}; its settings are "
                         f"{', '.join(fields)}.")
    return config_class(**overrides)


def make_learner(
    algorithm: str,
    observation_shape: Any,
    action_shape: Any,
    *,
    graph: Graph | None = None,
    capacity: float | np.ndarray | None = None,
    action_edges: tuple[np.ndarray, np.ndarray] | None = None,
    **overrides: Any,
) -> OfflineAlgorithm:
    """An untrained ``algorithm`` learner whose config is :func:`make_config`'s.

    Parameters
    ----------
    algorithm
        A key of :data:`ALGORITHMS` ("BC", "IQL", "CQL", "SAC").
    observation_shape, action_shape, graph, capacity, action_edges
        As :class:`~ohio_opt.rl.base.OfflineAlgorithm` takes them.
    **overrides
        Fields of the algorithm's config (``network=``, ``seed=``, ``head=``, ...).
    """
    config = make_config(algorithm, **overrides)
    return algorithm_class(algorithm)(config, observation_shape, action_shape, graph=graph,
                                      capacity=capacity, action_edges=action_edges)


def vector_env(make_env: Callable[[], Any], num_envs: int) -> Any:
    """``num_envs`` environments of ``make_env`` stepped side by side (gymnasium's
    ``SyncVectorEnv``, synchronous: one forward pass acts for all of them)."""
    import gymnasium as gym

    positive_int(num_envs, "num_envs")
    if not callable(make_env):
        raise InputError(f"make_env must be a function returning an environment, got "
                         f"{type(make_env).__name__}.")
    return gym.vector.SyncVectorEnv([make_env for _ in range(num_envs)])


def train_from_scratch(
    learner: OfflineAlgorithm,
    make_env: Callable[[], Any],
    episodes: int,
    *,
    seed: int,
    observations: Any,
    num_envs: int = 1,
    validate: Callable[[Any], float] | None = None,
    validate_every: int | None = None,
) -> list[float]:
    """Train an untrained online ``learner`` (``trains_online``, e.g. SAC) in an environment.

    Its observation normaliser is fitted on ``observations`` first (``train_online``
    never refits it, so these statistics stay); then ``learner.train_online`` runs
    ``episodes`` episodes in ``make_env()`` (``num_envs`` 1) or in :func:`vector_env`'s
    ``num_envs`` copies (``episodes`` a multiple of it), from ``env.reset(seed=seed)``,
    scoring ``validate(learner)`` every ``validate_every`` episodes. Returns the return
    of every training episode.
    """
    if not getattr(learner, "trains_online", False):
        raise InputError(f"{type(learner).__name__} learns from a dataset (fit), not by "
                         f"acting; train_from_scratch trains an online algorithm such as "
                         f"SAC.")
    positive_int(episodes, "episodes")
    positive_int(num_envs, "num_envs")
    if learner.total_updates:
        raise InputError(f"the learner has made {learner.total_updates} updates already; "
                         f"train_from_scratch starts from an untrained one (call "
                         f"train_online to go on).")
    learner.normalizer.fit(observations)
    env = make_env() if num_envs == 1 else vector_env(make_env, num_envs)
    train = learner.train_online  # type: ignore[attr-defined]
    return list(train(env, episodes, seed=seed, progress=False, validate=validate,
                      validate_every=validate_every))
