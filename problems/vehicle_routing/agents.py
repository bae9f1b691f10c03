"""Learned rebalancing agents: OHIO (goal shares through the rebalancing LP) and E2E (flows).

Both read the ``(n, 13)`` node features through the same backbone, one GCN layer with a
residual over the scenario's ``topology_graph`` followed by a per-node MLP
(``NetworkConfig(encoder="gcn")``), and both are trained offline with ``ohio_opt.rl``'s
BC, IQL or CQL. The GCN layer keeps the 13 input features (``graph_width``) and adds
its input back (a residual), as the research code's ``GCNConv(13, 13)`` plus input does,
so that a station's own features reach the per-node MLP unmixed with its neighbours'.

**OHIO.** The high-level action is the relabelled goal as shares of the idle fleet
(:func:`~.collect.goal_fractions`, one per station). BC and IQL use a Dirichlet head over
stations (BC regresses the Dirichlet mean by squared error, IQL weights its
log-likelihood); CQL's policy is a tanh-Gaussian on ``[-1, 1]`` (its uniform proposal
lives there), so for CQL the shares are mapped to ``2 s - 1``: each learner's
``action_support`` (simplex for the Dirichlet, ``[-1, 1]`` for tanh heads) encodes the
targets and decodes its goals. Deployed through ``oo.HierarchicalAgent`` (horizon 1) over
:class:`~.controller.GoalController`: shares times the idle fleet, largest-remainder
rounding to integer counts, rebalancing LP.

**E2E.** The action is one entry per edge ``i -> j``: the share of station ``i``'s idle
vehicles sent along it, ``p_ij = f_ij / q_i`` (0 where ``q_i = 0``), mapped to
``2 p - 1``. The learners get ``action_edges`` (``ohio_opt.rl``'s edge-wise actor): each
edge's output comes from its two endpoint embeddings, ``W_o h_i + W_d h_j + b`` (the first
layer split by endpoint, so the per-node products are computed once per node), then the
second MLP layer and the head, with a Gaussian head (tanh mean,
state-independent scale) for BC / IQL and a tanh-Gaussian for CQL. Deployed through the
same ``oo.HierarchicalAgent`` with :class:`EdgeFlows` in place of the LP: ``p = (a + 1) /
2`` clipped to ``[0, 1]``; a station whose shares sum above one has them divided by the
sum (outflow <= idle vehicles); flows are ``floor(p_ij q_i)``.

Observations: the env's features (scaled by 0.01, the research code's input) are
standardised per feature *column* with the mean and standard deviation pooled over the
dataset's stations and steps: every learner is built with
``observation_statistics="feature"``, so the statistics live in its normaliser (and its
checkpoint) and do not depend on the number of stations (an NYC policy keeps them on
Shenzhen). Pooled columns keep the inputs of order one where per-entry statistics would divide a
feature that is constant at one station (e.g. idle vehicles under INF) by a floored
standard deviation.

**SAC online.** Both families are also trained online from scratch with ``ohio_opt.rl``'s
SAC (:func:`make_sac`, :func:`train_sac`) in :func:`make_env`'s environment: the core's
``ohio_opt.envs.GoalConditionedEnv`` over the simulator with the agent's low-level map
(OHIO: the goal shares through the rebalancing LP; E2E: the edge shares through
:class:`EdgeFlows`), under ``ohio_opt.envs.SupportActionEnv`` (``2 s - 1`` / ``2 p - 1``),
the path of the deployed agents. Uniform random actions for ``warmup_steps`` env steps, then one
update per step; no dataset is needed, so SAC is trained per city. :func:`make_vector_env`
runs several episodes side by side (``train_sac(..., num_envs=N)``), with the same one
update per transition.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np

import ohio_opt as oo
from ohio_opt.agent import ActionSupport, HierarchicalAgent, support_of
from ohio_opt.envs import GoalConditionedEnv, SupportActionEnv
from ohio_opt.errors import InputError
from ohio_opt.evaluate import evaluate
from ohio_opt.rl import (
    BC,
    CQL,
    IQL,
    SAC,
    BCConfig,
    CQLConfig,
    FineTuneSchedule,
    Graph,
    IQLConfig,
    NetworkConfig,
    SACConfig,
)
from ohio_opt.rl.base import check_device
from ohio_opt.rl.diagnostics import head_statistics

from .collect import SEED_STRIDE, controller_state, goal_fractions, node_features
from .controller import GoalController
from .env import N_FEATURES, VehicleRoutingEnv
from .scenario import Scenario

__all__ = [
    "ALGOS",
    "KINDS",
    "AgentSettings",
    "EdgeFlows",
    "ohio_dataset",
    "e2e_dataset",
    "edge_shares",
    "shares_to_flows",
    "make_learner",
    "make_agent",
    "agent_returns",
    "make_env",
    "make_vector_env",
    "make_sac",
    "train_sac",
    "SAC_WARMUP_STEPS",
    "head_diagnostics",
    "fit_with_diagnostics",
]

ALGOS = ("BC", "IQL", "CQL")
"""Offline algorithms of Table 4 (SAC, online, is built by :func:`make_sac`)."""
SAC_WARMUP_STEPS = 100
"""Env steps of uniform random actions before SAC trained from scratch starts learning."""
KINDS = ("E2E", "OHIO")
"""Agent families of Table 4."""


@dataclass(frozen=True)
class AgentSettings:
    """Training settings shared by the agents of one table.

    Defaults follow the research code (IQL: discount 0.97, temperature 3, expectile
    0.9, batch 100, reward scale 0.01, learning rates 1e-4 / 3e-4; CQL: alpha 0.3, 10
    sampled actions, no Lagrange) except the update count (the paper: 200k). ``device``
    is every learner's torch device (an ``InputError`` for ``"cuda"`` without a GPU).
    """

    # Gradient updates per agent; IQL and CQL use their own counts where given.
    steps: int = 2000
    iql_steps: int | None = None
    cql_steps: int | None = None
    # Width of the two MLP layers (the paper: 256) and of the E2E edge layer.
    hidden: int = 256
    # Width of the GCN layer's output; N_FEATURES keeps the residual (the research code's
    # GCNConv(13, 13) + input); None uses ``hidden`` (no residual: the widths differ).
    graph_width: int | None = N_FEATURES
    # BC's learning rate.
    bc_learning_rate: float = 1e-3
    # Transitions per update.
    batch_size: int = 100
    # SAC's fixed entropy temperature (the paper's default 0.3).
    sac_temperature: float = 0.3
    # Torch device of every learner ("cuda" for a GPU).
    device: str = "cpu"

    def __post_init__(self) -> None:
        counts = (self.steps, self.iql_steps, self.cql_steps, self.hidden, self.batch_size,
                  self.graph_width)
        if min(c for c in counts if c is not None) < 1:
            raise InputError(
                "steps, iql_steps, cql_steps, hidden, graph_width and batch_size must be "
                "positive integers."
            )
        check_device(self.device)
        if self.bc_learning_rate <= 0 or self.sac_temperature <= 0:
            raise InputError("bc_learning_rate and sac_temperature must be positive, got "
                             f"{self.bc_learning_rate} and {self.sac_temperature}.")

    def steps_for(self, algo: str) -> int:
        """Updates for ``algo`` (``"BC"``, ``"IQL"``, ``"CQL"``)."""
        own = {"IQL": self.iql_steps, "CQL": self.cql_steps}.get(algo)
        return self.steps if own is None else own


# --------------------------------------------------------------------------- actions


def edge_shares(idle: Any, flows: Any, origins: Any) -> np.ndarray:
    """Shares ``f_ij / q_i`` of the origin's idle vehicles, ``(N, E)`` (0 where ``q_i = 0``)."""
    q = np.atleast_2d(np.asarray(idle, dtype=float))
    f = np.atleast_2d(np.asarray(flows, dtype=float))
    o = np.asarray(origins, dtype=np.int64)
    qo = q[:, o]
    return np.divide(f, qo, out=np.zeros_like(f), where=qo > 0).clip(0.0, 1.0)


def shares_to_flows(shares: Any, idle: Any, origins: Any) -> np.ndarray:
    """Integer flows ``floor(p_ij q_i)`` with each station's shares capped to sum to one.

    ``shares`` ``(E,)`` in ``[0, 1]`` (clipped), ``idle`` ``(n,)``; the outflow of every
    station is at most its idle vehicles.
    """
    p = np.clip(np.asarray(shares, dtype=float).reshape(-1), 0.0, 1.0)
    q = np.asarray(idle, dtype=float).reshape(-1)
    o = np.asarray(origins, dtype=np.int64)
    total = np.bincount(o, weights=p, minlength=q.size)
    p = p / np.maximum(total, 1.0)[o]
    return np.floor(p * q[o] + 1e-9)


def _transitions(obs: np.ndarray, next_obs: np.ndarray, actions: np.ndarray, traj: Any
                 ) -> dict[str, np.ndarray]:
    return {
        "observations": obs,
        "next_observations": next_obs,
        "actions": actions,
        "rewards": np.asarray(traj["rewards"], dtype=float),
        "terminals": np.asarray(traj["terminals"], dtype=bool),
        "timeouts": np.asarray(traj["timeouts"], dtype=bool),
    }


def _support(support: Any) -> ActionSupport:
    out = support if isinstance(support, ActionSupport) else support_of(support, None)
    if out is None:
        raise InputError("pass the learner (or its action_support) the dataset is built for.")
    return out


def ohio_dataset(high: oo.HighLevelDataset, n: int, support: Any = None
                 ) -> dict[str, np.ndarray]:
    """OHIO transitions: the ``(N, n, 13)`` node features and the goal shares.

    The goal shares ``s`` are encoded in the learner's ``action_support`` (``support``:
    the learner or its support; default the simplex): as they are for a Dirichlet,
    ``2 s - 1`` for a tanh head.
    """
    sup = ActionSupport("simplex") if support is None else _support(support)
    actions = sup.encode(goal_fractions(high), 0.0, 1.0)
    return _transitions(node_features(high["observations"], n),
                        node_features(high["next_observations"], n), actions, high)


def e2e_dataset(traj: oo.Trajectories, scenario: Scenario, support: Any = None
                ) -> dict[str, np.ndarray]:
    """E2E transitions: the ``(N, n, 13)`` node features and the per-edge shares.

    Actions are the shares of the origin's idle fleet sent along each edge, encoded in
    the learner's ``action_support`` (``support``; default ``[-1, 1]``: ``2 p - 1``).
    """
    n = scenario.n_regions
    origins, _ = scenario.edges
    shares = edge_shares(traj["idle"], traj.actions, origins)
    sup = ActionSupport("interval") if support is None else _support(support)
    return _transitions(node_features(traj.observations, n),
                        node_features(traj.next_observations, n),
                        sup.encode(shares, 0.0, 1.0), traj)


# --------------------------------------------------------------------------- learners


def make_learner(kind: str, algo: str, scenario: Scenario, seed: int,
                 settings: AgentSettings | None = None) -> Any:
    """An untrained ``ohio_opt.rl`` algorithm for ``kind`` (``"OHIO"`` / ``"E2E"``).

    Parameters
    ----------
    kind : {"OHIO", "E2E"}
    algo : {"BC", "IQL", "CQL"}
    scenario : Scenario
        Gives the stations, the GCN's graph and the edges.
    seed : int
        Seed of initialisation and batch sampling.
    settings : AgentSettings, optional
    """
    s = settings or AgentSettings()
    if kind not in KINDS:
        raise InputError(f"unknown agent kind {kind!r}; choose from {', '.join(KINDS)}.")
    if algo == "SAC":
        raise InputError("SAC is trained online, not on a dataset; build it with make_sac "
                         "and train it with train_sac.")
    if algo not in ALGOS:
        raise InputError(f"unknown algorithm {algo!r}; choose from {', '.join(ALGOS)}.")
    network = _network(s)
    n = scenario.n_regions
    obs_shape = (n, N_FEATURES)
    act_shape = (n,) if kind == "OHIO" else (int(scenario.edges[0].size),)
    graph = Graph(scenario.adjacency)
    common: dict[str, Any] = dict(batch_size=s.batch_size, seed=seed, network=network,
                                  observation_statistics="feature", device=s.device)
    td: dict[str, Any] = dict(discount=0.97, reward_scale=0.01, actor_learning_rate=1e-4,
                              critic_learning_rate=3e-4, **common)
    if algo == "BC":
        cfg: Any = BCConfig(head="dirichlet" if kind == "OHIO" else "gaussian", loss="mse",
                            learning_rate=s.bc_learning_rate, **common)
        cls: type = BC
    elif algo == "IQL":
        cfg = IQLConfig(head="dirichlet" if kind == "OHIO" else "gaussian", temperature=3.0,
                        expectile=0.9, **td)
        cls = IQL
    else:
        cfg = CQLConfig(conservative_weight=0.3, num_sampled_actions=10, lagrange=False, **td)
        cls = CQL
    edges = None if kind == "OHIO" else scenario.edges
    return cls(cfg, obs_shape, act_shape, graph=graph, action_edges=edges)


def _network(s: AgentSettings) -> NetworkConfig:
    return NetworkConfig(encoder="gcn", hidden_dims=(s.hidden, s.hidden),
                         graph_hidden_dim=s.graph_width or s.hidden, graph_layers=1)


def make_sac(scenario: Scenario, seed: int, schedule: FineTuneSchedule | None = None,
             settings: AgentSettings | None = None, kind: str = "OHIO",
             warmup_steps: int = SAC_WARMUP_STEPS) -> SAC:
    """A SAC learner (tanh-Gaussian on ``[-1, 1]``) for ``kind``'s actions.

    Discount 0.97, reward scale 0.01, fixed temperature ``settings.sac_temperature``
    (default 0.3, the paper's), one update per env step; the learning rates are
    ``SACConfig``'s (3e-4).

    Parameters
    ----------
    scenario : Scenario
        Gives the stations, the GCN's graph and the edges.
    seed : int
        Seed of initialisation, warm-up actions and batch sampling.
    schedule : FineTuneSchedule, optional
        Used when ``train_online`` gets an offline dataset (fine-tuning); default
        ``FineTuneSchedule()``.
    settings : AgentSettings, optional
        Widths and batch size.
    kind : {"OHIO", "E2E"}
        ``"OHIO"``: goal shares ``2 s - 1``, ``(n,)``; ``"E2E"``: edge shares ``2 p - 1``,
        ``(E,)``, with the edge-wise actor (see :func:`make_env`).
    warmup_steps : int
        Env steps of uniform random actions before learning, when trained from scratch.
    """
    s = settings or AgentSettings()
    if kind not in KINDS:
        raise InputError(f"unknown agent kind {kind!r}; choose from {', '.join(KINDS)}.")
    if warmup_steps < 1:
        raise InputError(f"warmup_steps must be a positive integer, got {warmup_steps}.")
    n = scenario.n_regions
    act_shape = (n,) if kind == "OHIO" else (int(scenario.edges[0].size),)
    cfg = SACConfig(discount=0.97, reward_scale=0.01, batch_size=s.batch_size, seed=seed,
                    temperature=s.sac_temperature, network=_network(s),
                    observation_statistics="feature", device=s.device,
                    schedule=schedule or FineTuneSchedule(), warmup_steps=warmup_steps)
    edges = None if kind == "OHIO" else scenario.edges
    return SAC(cfg, (n, N_FEATURES), act_shape, graph=Graph(scenario.adjacency),
               action_edges=edges)


def train_sac(kind: str, scenario: Scenario, observations: Any, episodes: int, seed: int,
              settings: AgentSettings | None = None,
              warmup_steps: int = SAC_WARMUP_STEPS, num_envs: int = 1,
              validate: Any = None, validate_every: int | None = None
              ) -> tuple[SAC, np.ndarray]:
    """Train a ``kind`` SAC agent online from scratch on ``scenario``'s city.

    Parameters
    ----------
    kind : {"OHIO", "E2E"}
    scenario : Scenario
    observations : array_like, (N, n, 13)
        Node features (``node_features`` of some episodes of the city) on which the
        agent's observation statistics are fitted before it starts.
    episodes : int
        Online episodes (each ``env.episode_steps`` steps).
    seed : int
        Seed of the learner; the first env reset gets ``seed * SEED_STRIDE + 1`` (later
        resets continue its stream), not a seed of the examples' evaluation episodes.
    settings : AgentSettings, optional
        Widths and batch size; the batch is capped at ``warmup_steps`` so that learning
        starts right after the warm-up.
    warmup_steps : int
        Env steps of uniform random actions before the first update.
    num_envs : int
        Episodes run side by side (:func:`make_vector_env`; ``episodes`` a multiple of
        it), one update per transition as with one: 1 (default) runs :func:`make_env`.
    validate, validate_every
        ``validate(learner) -> float`` scored every ``validate_every`` episodes
        (``SAC.train_online``; the curve in ``learner.validation_curve``); None: not scored.

    Returns
    -------
    learner : SAC
    returns : ndarray
        The profit of each training episode (stochastic policy, warm-up included).
    """
    if episodes < 1:
        raise InputError(f"episodes must be a positive integer, got {episodes}.")
    if warmup_steps < 1:
        raise InputError(f"warmup_steps must be a positive integer, got {warmup_steps}.")
    s = settings or AgentSettings()
    s = replace(s, batch_size=min(s.batch_size, warmup_steps))
    sac = make_sac(scenario, seed, settings=s, kind=kind, warmup_steps=warmup_steps)
    sac.normalizer.fit(observations)
    env = (make_env(kind, scenario, sac) if num_envs == 1
           else make_vector_env(kind, scenario, sac, num_envs))
    returns = sac.train_online(env, episodes, seed=seed * SEED_STRIDE + 1, progress=False,
                               validate=validate, validate_every=validate_every)
    return sac, np.asarray(returns, dtype=float)


class EdgeFlows:
    """The E2E low-level map: edge shares ``(E,)`` of the origins' idle vehicles to integer
    flows (:func:`shares_to_flows`), called as ``(idle, shares)`` like a controller."""

    def __init__(self, origins: Any) -> None:
        self.origins = np.asarray(origins, dtype=np.int64)

    def __call__(self, state: Any, shares: Any) -> np.ndarray:
        return shares_to_flows(shares, state, self.origins)


def _low_level(kind: str, env: VehicleRoutingEnv) -> tuple[Any, int]:
    """The low-level policy of ``kind`` and the width of its goal."""
    if kind == "OHIO":
        return GoalController(env.n, env.edge_reb_steps), env.n
    if kind == "E2E":
        return EdgeFlows(env.origins), env.n_edges
    raise InputError(f"unknown agent kind {kind!r}; choose from {', '.join(KINDS)}.")


def make_agent(kind: str, learner: Any, env: VehicleRoutingEnv) -> HierarchicalAgent:
    """The deployable agent: ``HierarchicalAgent`` (horizon 1) over the LP (OHIO) or over
    :class:`EdgeFlows` (E2E).

    The learner's deterministic outputs are decoded by its ``action_support`` to shares
    in ``[0, 1]`` (goal shares per station, or edge shares), which the low-level map
    turns into flows from the idle vehicles in the observation.
    """
    low_level, width = _low_level(kind, env)
    return HierarchicalAgent(learner, low_level, 1, state_fn=controller_state,
                             goal_low=np.zeros(width), goal_high=np.ones(width))


def make_env(kind: str, city: str | Scenario, learner: Any) -> SupportActionEnv:
    """The simulator as ``learner`` acts in it online: its outputs (in its
    ``action_support``) decoded to shares and applied by ``kind``'s low-level map, the
    path of :func:`make_agent`."""
    env = VehicleRoutingEnv(city)
    low_level, width = _low_level(kind, env)
    goal_env = GoalConditionedEnv(env, low_level, np.zeros(width), np.ones(width),
                                  state_fn=controller_state)
    return SupportActionEnv(goal_env, learner)


def make_vector_env(kind: str, city: str | Scenario, learner: Any, num_envs: int
                    ) -> gym.vector.SyncVectorEnv:
    """``num_envs`` copies of :func:`make_env`'s environment stepped side by side
    (gymnasium's ``SyncVectorEnv``) for ``SAC.train_online``: one forward pass acts for
    all of them. Synchronous: on 2 cores the updates, not the simulator, take the time,
    so worker processes would only compete with them."""
    if not (isinstance(num_envs, int) and num_envs >= 1):
        raise InputError(f"num_envs must be a positive integer, got {num_envs!r}.")
    scenario = city if isinstance(city, Scenario) else VehicleRoutingEnv(city).scenario
    return gym.vector.SyncVectorEnv([lambda: make_env(kind, scenario, learner)
                                     for _ in range(num_envs)])


def agent_returns(kind: str, learner: Any, city: str | Scenario, episodes: int, seed: int
                  ) -> np.ndarray:
    """Profits of the deployed agent on the episodes ``seed * SEED_STRIDE + i``.

    These are the episodes of ``evaluate_policy(city, ..., episodes, seed)``, so agents
    and behaviour policies meet the same requests.
    """
    env = VehicleRoutingEnv(city)
    result = evaluate(make_agent(kind, learner, env), lambda: env, episodes, seed * SEED_STRIDE)
    return np.asarray(result.returns, dtype=float)


# --------------------------------------------------------------------------- diagnostics


def head_diagnostics(learner: Any, data: dict[str, np.ndarray], max_transitions: int = 2000,
                     seed: int = 0, goal_shares: bool = False) -> dict[str, float]:
    """How well the learner's action head explains the dataset's actions.

    On up to ``max_transitions`` transitions of ``data`` (drawn with ``seed``; the actions
    encoded in the learner's ``action_support``, as :func:`ohio_dataset` and
    :func:`e2e_dataset` give them):

    - ``log_prob``: mean log-probability of the dataset actions per transition, and
      ``log_prob_per_entry`` divided by the action's entries;
    - ``mode_abs_error``: mean absolute error between the deterministic action (the one
      deployed: the Dirichlet mean, the tanh mean) and the dataset action, in shares;
      with ``goal_shares`` (OHIO goals, which :class:`GoalController` rescales to sum to
      one) both are first divided by their sum over stations;
    - Dirichlet heads: ``concentration_sum`` (mean over states of ``sum_i alpha_i``: the
      larger, the tighter around the mean), ``concentration_min`` / ``_max`` / ``_median``
      over all entries, ``below_one`` (share of ``alpha_i < 1``: mass piled on the
      simplex's faces) and ``at_floor`` (share within 1e-2 of the numerical floor);
    - Gaussian heads: ``std_mean`` / ``std_min`` of the (state-independent) scale;
      tanh-Gaussian heads: the same of the state-dependent scale over the states.
    """
    n = len(data["actions"])
    idx = np.random.default_rng(seed).permutation(n)[: max(1, int(max_transitions))]
    target = np.asarray(data["actions"], dtype=np.float64)[idx]
    out, mode = head_statistics(learner, np.asarray(data["observations"])[idx], target)
    support = learner.action_support
    mode, target = support.decode(mode, 0.0, 1.0), support.decode(target, 0.0, 1.0)
    if goal_shares:
        mode, target = (np.clip(x, 0.0, None) for x in (mode, target))
        mode, target = (x / np.maximum(x.sum(-1, keepdims=True), 1e-12)
                        for x in (mode, target))
    out["mode_abs_error"] = float(np.mean(np.abs(mode - target)))
    return out


def fit_with_diagnostics(learner: Any, data: dict[str, np.ndarray], steps: int, every: int,
                         max_transitions: int = 2000, goal_shares: bool = False
                         ) -> list[dict[str, float]]:
    """Train ``learner`` for ``steps`` updates on ``data``, recording
    :func:`head_diagnostics` before the first update and every ``every`` updates.

    Each row holds ``updates`` and the diagnostics; the training is the one of
    ``learner.fit(data, steps)`` (the same batches, in ``every``-update chunks).
    """
    if steps < 1 or every < 1:
        raise InputError(f"steps and every must be positive integers, got {steps}, {every}.")
    if learner.total_updates == 0:
        learner.normalizer.fit(np.asarray(data["observations"]))
    def row(done: int) -> dict[str, float]:
        return {"updates": float(done),
                **head_diagnostics(learner, data, max_transitions, goal_shares=goal_shares)}

    rows = [row(0)]
    done = 0
    while done < steps:
        chunk = min(every, steps - done)
        learner.fit(data, chunk, progress=False)
        done += chunk
        rows.append(row(done))
    return rows
