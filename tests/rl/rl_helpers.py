"""Helpers of the offline-RL tests: tiny datasets built here (ohio_opt.datasets is not used)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class TinyDataset:
    """The duck-typed HighLevelDataset protocol: named arrays and len()."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray

    def __len__(self) -> int:
        return len(self.observations)


def make_dataset(
    n: int = 200,
    obs_shape: tuple[int, ...] = (3,),
    act_shape: tuple[int, ...] = (2,),
    seed: int = 0,
    episode_length: int = 20,
    simplex_actions: bool = False,
) -> TinyDataset:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, *obs_shape)).astype(np.float32)
    if simplex_actions:
        actions = rng.dirichlet(np.ones(act_shape[-1]), size=(n, *act_shape[:-1]))
    else:
        actions = rng.uniform(-0.9, 0.9, size=(n, *act_shape))
    terminals = np.zeros(n, bool)
    terminals[episode_length - 1 :: 2 * episode_length] = True
    timeouts = np.zeros(n, bool)
    timeouts[2 * episode_length - 1 :: 2 * episode_length] = True
    return TinyDataset(
        observations=obs,
        actions=actions.astype(np.float32),
        rewards=rng.normal(size=n).astype(np.float32),
        next_observations=(obs + 0.1 * rng.normal(size=obs.shape)).astype(np.float32),
        terminals=terminals,
        timeouts=timeouts,
    )


def star_graph(n_nodes: int = 5):
    """Node 0 receives from every other node, nodes 1-3 from node 0, node 4 from none."""
    from ohio_opt.rl import Graph

    adj = np.zeros((n_nodes, n_nodes))
    adj[0, 1:] = 1.0
    adj[1:4, 0] = 1.0
    ef = np.random.default_rng(0).uniform(size=(n_nodes, n_nodes, 2))
    return Graph(adj, ef)


def kept_replay_actions(monkeypatch) -> list:
    """The actions SAC's replay receives from now on (``_Replay.add_batch`` spied on)."""
    from ohio_opt.rl import sac as sac_module

    kept: list[np.ndarray] = []
    add = sac_module._Replay.add_batch

    def spy(self, obs, actions, *rest):
        kept.append(np.asarray(actions).copy())
        return add(self, obs, actions, *rest)

    monkeypatch.setattr(sac_module._Replay, "add_batch", spy)
    return kept
