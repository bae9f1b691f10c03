"""Learning agents of the supply chain: the end-to-end (E2E) baseline and online SAC.

Imports torch (through ``ohio_opt.rl``), so the package ``__init__`` does not import it.

End-to-end agents map the graph observation ``(nodes, features)`` straight to the
environment's action ``(production, shipment to store 1, ..., store N)``: one entry per
node (node 0 carries the production, store ``i`` the shipment it receives), so the MPNN's
per-node head applies, as for the OHIO agents whose goals have the same layout. The action
bounds are ``[0, action_high(config, bounds)]``: ``bounds="warehouse"`` (the default, the
research code's, which produced the paper's Table 5) bounds production by its capacity
and every shipment by the warehouse's capacity (1W10S: 60 and 80; unchanged on
1W10S-CAP, whose agents are trained on 1W10S); ``bounds="store"`` (ours, a named option)
bounds a shipment by ``config.shipment_high``, the store's capacity plus its peak demand
where store capacity is soft (``"research_code"`` variant) or the store's capacity
(``"paper_text"``) -- the natural bounds of the OHIO agents' goals, which keep them.
Deployed (:func:`e2e_agent`), a Beta head's mean times the bound is the action, as in the
research code, and its production is rounded down (the research code's ``int``). These
bounds do not make an action feasible: the sum of shipments can exceed the warehouse's stock and a
shipment can leave a store above its capacity, so E2E agents can break constraints; the
simulator rations, charges (or discards) and counts each event in ``info["violations"]``.
OHIO agents act through the LP and cannot.

Heads: BC and IQL use Beta heads scaled per node by ``action_high`` (raw units; E2E BC
fits them by negative log-likelihood, the research code's, or MSE on the mean); CQL's
uniform proposal lives on ``[-1, 1]^d``, so ``ohio_opt.rl.CQL`` always uses a tanh-Gaussian
and its E2E actions are the same bounds scaled to ``[-1, 1]``. Which applies is read from
the learner's ``action_support``: :func:`e2e_dataset` encodes targets with it and the
deployed agents (:func:`e2e_agent`, :func:`ohio_agent`: ``ohio_opt``'s ``EndToEndAgent``
and ``HierarchicalAgent`` over the LP) decode with it. SAC (:func:`make_sac`:
``ohio_opt.rl.make_learner("SAC", ...)``) trains online from scratch (:func:`train_sac`:
``ohio_opt.rl.train_from_scratch``) through ``ohio_opt.envs`` (``SupportActionEnv``
over the environment, or over ``GoalConditionedEnv`` with the LP for OHIO, whose goals'
natural bounds are the same numbers).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

import ohio_opt as oo
from ohio_opt._validation import positive_int
from ohio_opt.agent import ActionSupport, EndToEndAgent, HierarchicalAgent, support_of
from ohio_opt.envs import GoalConditionedEnv, SupportActionEnv
from ohio_opt.errors import InputError

from .config import SupplyChainConfig, get_config
from .controller import LPController
from .env import (
    SupplyChainEnv,
    SupplyChainSimulator,
    controller_state,
    episode_rngs,
    graph_arrays,
)

__all__ = [
    "E2E_BOUNDS",
    "E2E_PRODUCTIONS",
    "ENCODERS",
    "action_high",
    "e2e_agent",
    "e2e_dataset",
    "make_sac",
    "offline_network",
    "ohio_agent",
    "online_env",
    "online_vector_env",
    "random_observations",
    "rl_graph",
    "train_sac",
]


E2E_BOUNDS = ("warehouse", "store")
"""The end-to-end action bounds (:func:`action_high`): the research code's (default), ours."""


def action_high(config: SupplyChainConfig | str, bounds: str = "warehouse") -> np.ndarray:
    """Upper bounds of the per-node actions ``(production, shipment to store 1, ...)``.

    ``bounds="warehouse"`` (the default: the research code's end-to-end action space,
    which produced the paper's numbers): the production capacity, then the warehouse's
    storage capacity for every shipment. ``bounds="store"`` (a named option; the OHIO
    goals' bounds, ``LPController.goal_high``): the production capacity, then
    ``config.shipment_high`` (the store capacities where they are hard, capacity plus peak
    demand in the default ``"research_code"`` variant)."""
    c = get_config(config)
    if bounds == "warehouse":
        ship = np.full(c.n_stores, c.warehouse_capacity)
    elif bounds == "store":
        ship = c.shipment_high
    else:
        raise InputError(f"bounds must be one of {E2E_BOUNDS}, got {bounds!r}.")
    return np.concatenate([[c.production_capacity], ship]).astype(float)


def rl_graph(config: SupplyChainConfig | str) -> Any:
    """The configuration's ``ohio_opt.rl.Graph`` with messages both ways on every edge.

    ``graph_arrays`` has the shipment direction only (warehouse -> store), with which one
    message-passing layer leaves the warehouse blind to the stores, and the warehouse's
    node decides production; so each edge also carries a message store -> warehouse, with
    the same edge features.
    """
    from ohio_opt.rl import Graph

    adj, ef = graph_arrays(get_config(config))
    return Graph(np.maximum(adj, adj.T), ef + ef.transpose(1, 0, 2))


ENCODERS = ("edgeconv", "mpnn")
"""The graph layers of :func:`offline_network`: the research code's (default), the paper
text's."""


def offline_network(width: int, encoder: str = "edgeconv") -> Any:
    """The ``ohio_opt.rl.NetworkConfig`` of the learners (BC, IQL, CQL, SAC) at ``width``.

    ``"edgeconv"`` (the default): the research code's supply-chain layer, which produced
    the paper's numbers: one edge convolution (a two-layer message MLP of ``width`` whose
    sum is appended to each node's features), then one per-node layer of ``width``.
    ``"mpnn"`` (a named option, the message-passing layer of the paper's text): one
    message-passing layer of ``width`` (message and update networks), then two per-node
    layers of ``width``.
    """
    from ohio_opt.rl import NetworkConfig

    if encoder == "mpnn":
        return NetworkConfig(encoder="mpnn", hidden_dims=(width, width), graph_hidden_dim=width)
    if encoder == "edgeconv":
        return NetworkConfig(encoder="edgeconv", hidden_dims=(width,), graph_hidden_dim=width)
    raise InputError(f"the supply chain's network is 'edgeconv' or 'mpnn'; got {encoder!r}.")


def e2e_dataset(trajectories: oo.Trajectories, support: Any,
                high: np.ndarray | None = None, bounds: str = "warehouse"
                ) -> dict[str, np.ndarray]:
    """The raw transitions of ``collect()`` as an E2E training set.

    Actions are the realised ``(production, shipments)`` clipped to ``[0, high]`` (default
    ``action_high(config, bounds)`` of the dataset's config) and encoded in the learner's
    action support
    (``support``: the learner or its ``action_support``): raw units for a Beta head,
    scaled to ``[-1, 1]`` for a tanh head (CQL, SAC).
    """
    sup = support if isinstance(support, ActionSupport) else support_of(support, None)
    if sup is None:
        raise InputError("pass the learner (or its action_support) the dataset is built for.")
    if high is None:
        if "config" not in trajectories.metadata:
            raise InputError("pass high=, or trajectories from collect() (their metadata names "
                             "the config).")
        high = action_high(trajectories.metadata["config"], bounds)
    high = np.asarray(high, dtype=float)
    acts = np.asarray(trajectories.actions, dtype=float)
    if acts.ndim != 2 or acts.shape[1] != high.shape[0]:
        raise InputError(f"actions must have shape (N, {high.shape[0]}) (production, shipments), "
                         f"got {acts.shape}.")
    low = np.zeros_like(high)
    acts = sup.encode(np.clip(acts, low, high), low, high)
    return {
        "observations": trajectories.observations,
        "actions": acts,
        "rewards": trajectories.rewards,
        "next_observations": trajectories.next_observations,
        "terminals": trajectories.terminals,
        "timeouts": trajectories.timeouts,
    }


class _FlooredProduction(EndToEndAgent):
    """An :class:`EndToEndAgent` whose production (entry 0) is rounded down."""

    def step(self, observation: np.ndarray, info: dict | None = None) -> np.ndarray:
        action = np.array(super().step(observation, info), dtype=float)
        action[..., 0] = np.floor(action[..., 0])
        return action


E2E_PRODUCTIONS = ("floor", "round")
"""How an end-to-end agent's production is made whole (:func:`e2e_agent`): rounded down as
the research code's deployment (default), or left to the environment's rounding (ours)."""


def e2e_agent(learner: Any, config: SupplyChainConfig | str, bounds: str = "warehouse",
              production: str = "floor") -> EndToEndAgent:
    """A trained learner deployed end to end (deterministic actions, a Beta head's mean
    times the bound; no projection: the simulator rounds, clips, rations and counts).

    Its outputs are decoded by its ``action_support`` to ``[0, action_high(config,
    bounds)]``, ``config`` being the configuration it was trained on (its bounds stay when
    it is tested on another), so every entry is ``max(0, .)``. ``production="floor"``
    (the default: the research code's deployment casts the production to ``int``) rounds
    the production down; ``"round"`` leaves it to the environment's rounding (ours)."""
    high = action_high(config, bounds)
    if production == "floor":
        return _FlooredProduction(learner, action_low=np.zeros_like(high), action_high=high)
    if production == "round":
        return EndToEndAgent(learner, action_low=np.zeros_like(high), action_high=high)
    raise InputError(f"production must be one of {E2E_PRODUCTIONS}, got {production!r}.")


def ohio_agent(learner: Any, config: SupplyChainConfig | str, goal_low: Any, goal_high: Any
               ) -> HierarchicalAgent:
    """A trained high-level learner deployed through ``config``'s LP, one goal per step,
    batched over episodes (for ``collect.evaluate``).

    ``goal_low, goal_high`` are the bounds the learner's goals were scaled with (a
    relabelled dataset's, or the training configuration's LP's); the test LP clips the
    decoded goals to its own bounds.
    """
    return HierarchicalAgent(learner, LPController(config), 1, state_fn=controller_state,
                             goal_low=goal_low, goal_high=goal_high, batched=True)


def online_env(config: SupplyChainConfig | str, learner: Any, hierarchical: bool,
               bounds: str = "warehouse") -> gym.Env:
    """A supply-chain environment for ``SAC.train_online``: observations are the node
    features ``(nodes, features)`` (the edge features are constant and live in the
    graph), actions are the learner's (in its ``action_support``), decoded to
    ``[0, action_high(config, bounds)]``, the environment's action (E2E), or to the LP's
    goal bounds ``[0, action_high(config, "store")]`` (OHIO, through
    ``ohio_opt.envs.GoalConditionedEnv``)."""
    c = get_config(config)
    base = SupplyChainEnv(c)
    nodes = base.observation_space["nodes"]  # type: ignore[index]
    env: gym.Env = gym.wrappers.TransformObservation(base, lambda obs: obs["nodes"], nodes)
    high = action_high(c, "store" if hierarchical else bounds)
    if hierarchical:
        ctrl = LPController(c)
        env = GoalConditionedEnv(env, ctrl, ctrl.goal_low, ctrl.goal_high,
                                 state_fn=controller_state)
    return SupportActionEnv(env, learner, np.zeros_like(high), high)


def online_vector_env(config: SupplyChainConfig | str, learner: Any, hierarchical: bool,
                      num_envs: int, bounds: str = "warehouse") -> gym.vector.SyncVectorEnv:
    """``num_envs`` copies of :func:`online_env` stepped side by side
    (``ohio_opt.rl.vector_env``) for ``SAC.train_online``: one forward pass acts for all of
    them."""
    from ohio_opt.rl import vector_env

    c = get_config(config)
    return vector_env(lambda: online_env(c, learner, hierarchical, bounds), num_envs)


def random_observations(config: SupplyChainConfig | str, episodes: int, seed: int,
                        controller: LPController | None = None) -> np.ndarray:
    """Observations ``(episodes x T, nodes, features)`` of uniformly random actions in
    ``[0, action_high(config, "store")]`` (through ``controller`` as goals when given):
    statistics for the observation normaliser of an agent trained from scratch online."""
    c = get_config(config)
    sim = SupplyChainSimulator(c, episodes)
    sim.reset(rngs=episode_rngs(seed, episodes))
    rng = np.random.default_rng(seed)
    high = action_high(c, "store")
    out = []
    while not sim.done:
        out.append(sim.observation())
        a = rng.uniform(0.0, 1.0, (episodes, high.shape[0])) * high
        if controller is not None:
            a = controller.act(sim.controller_stock, a)
        sim.step(a)
    return np.concatenate(out)


def make_sac(config: SupplyChainConfig | str, network: Any, seed: int, *,
             warmup_steps: int, replay_capacity: int, batch_size: int = 100,
             reward_scale: float = 0.1, discount: float = 0.99, temperature: float = 0.3,
             learning_rate: float = 3e-4, grad_clip_norm: float | None = None,
             device: str = "cpu") -> Any:
    """A tanh-Gaussian SAC (``ohio_opt.rl.make_learner("SAC", ...)``) with ``network`` over
    the configuration's graph; ``grad_clip_norm`` clips the critics' and the actor's
    gradient norms (the research code clips its SAC critics at 10); ``device`` is
    torch's."""
    from ohio_opt.rl import make_learner

    c = get_config(config)
    n_feat = SupplyChainEnv(c).observation_space["nodes"].shape[1]  # type: ignore[index]
    return make_learner(
        "SAC", (c.n_nodes, n_feat), (c.n_nodes,), graph=rl_graph(c), network=network,
        seed=seed, batch_size=batch_size, reward_scale=reward_scale, discount=discount,
        temperature=temperature, head="tanh_gaussian", warmup_steps=warmup_steps,
        replay_capacity=replay_capacity, actor_learning_rate=learning_rate,
        critic_learning_rate=learning_rate, grad_clip_norm=grad_clip_norm, device=device)


def train_sac(config: SupplyChainConfig | str, hierarchical: bool, episodes: int, seed: int,
              network: Any, *, warmup_steps: int = 300, num_envs: int = 1,
              validate: Any = None, validate_every: int | None = None,
              bounds: str = "warehouse", **options: Any) -> tuple[Any, list[float]]:
    """Train SAC from scratch online for ``episodes`` episodes.

    ``hierarchical``: the action is the LP's goal (OHIO SAC); otherwise the environment
    action (E2E SAC, within ``action_high(config, bounds)``); see :func:`online_env`.
    ``num_envs`` > 1 runs that many episodes side by side (:func:`online_vector_env`;
    ``episodes`` a multiple of it) with the same one update per transition. The observation
    normaliser is fitted on random-action rollouts first (no dataset is used).
    ``validate(agent) -> float`` is scored every ``validate_every`` episodes (``SAC.train_online``;
    the curve in ``agent.validation_curve``). The loop is ``ohio_opt.rl.train_from_scratch``'s.
    Returns the agent and the return of every training episode.
    """
    from ohio_opt.rl import train_from_scratch

    # Checked here as well as by train_from_scratch: the replay is sized from it first.
    positive_int(episodes, "episodes")
    c = get_config(config)
    ctrl = LPController(c) if hierarchical else None
    agent = make_sac(c, network, seed, warmup_steps=warmup_steps,
                     replay_capacity=episodes * c.episode_length, **options)
    returns = train_from_scratch(
        agent, lambda: online_env(c, agent, hierarchical, bounds), episodes, seed=seed,
        observations=random_observations(c, 4, seed + 10_000, ctrl), num_envs=num_envs,
        validate=validate, validate_every=validate_every)
    return agent, returns
