"""One place that turns an algorithm's name and config overrides into a learner.

``ALGORITHMS`` maps each name to its class (the class's ``config_class`` is its config
dataclass). :func:`make_config` builds that dataclass from keyword overrides, refusing a
field the config does not have; :func:`make_learner` builds the learner with it. A
domain keeps its per-algorithm settings as data (a dict of overrides per name) and
calls :func:`make_learner` instead of choosing a class with ``if``/``elif``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ohio_opt.errors import InputError
from ohio_opt.rl.base import CommonConfig, OfflineAlgorithm
from ohio_opt.rl.bc import BC
from ohio_opt.rl.cql import CQL
from ohio_opt.rl.iql import IQL
from ohio_opt.rl.networks import Graph
from ohio_opt.rl.sac import SAC

__all__ = ["ALGORITHMS", "algorithm_class", "make_config", "make_learner"]

#: The algorithms by name. SAC's ``trains_online`` is True: it learns from an
#: environment (``train_online``); the others learn from a dataset (``fit``).
ALGORITHMS: dict[str, type[OfflineAlgorithm]] = {"BC": BC, "IQL": IQL, "CQL": CQL, "SAC": SAC}


def algorithm_class(algorithm: str) -> type[OfflineAlgorithm]:
    """The class of ``algorithm`` (a key of :data:`ALGORITHMS`)."""
    cls = ALGORITHMS.get(algorithm)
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
