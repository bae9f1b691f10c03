"""The supply-chain simulator (vectorised over episodes) and its gymnasium environment.

One step ``t`` of every episode, in order (``config.variant``, default ``"research_code"``):

1. The demand ``d_t`` of every store is revealed (it is in the observation).
2. The action ``(production, shipment to store 1, ..., shipment to store N)`` is applied.
   Negative entries (below ``-ACTION_TOL``) are refused with an ``InputError``; production
   above the production capacity is cut to it and counted as a violation
   (``production_violation``). In the ``"research_code"`` variant production and shipments
   are rounded to the nearest integers (the research code's integer actions; fractional
   entries are rounded, not refused, and ``info["rounded"]`` counts the entries changed by
   more than ``ACTION_TOL``). Shipments beyond the warehouse stock are rationed
   proportionally (integer units where actions are integers, the remainder to the largest
   fractional shares, ties to the lower store index); the units that could not be shipped
   are counted as a stock violation.
3. Stores sell ``min(stock, d_t + backlog)`` from the stock they held at the start of the
   step; unmet demand is backordered.
4. ``"research_code"``: holding cost is charged on the stock after sales (stores) and after
   shipping (warehouse), so units in transit pay only transport; stock above a node's
   capacity at that point is kept and charged ``capacity_violation_cost`` per unit (a soft
   capacity). Then shipments arrive and production is stocked.
   ``"paper_text"``: shipments arrive and production is stocked first; stock above a
   node's capacity is discarded at ``capacity_violation_cost`` per unit, and holding cost
   is charged on the stock at the end of the step.
5. Reward: ``price x sold - holding - production_cost x produced - transport_cost x
   shipped - capacity_violation_cost x excess - backorder_cost x backlog
   - unshippable_penalty x over-ordered)``, where over-ordered is the requested shipments'
   total (non-negative, before rounding) less the warehouse stock (the research code's 6
   per unit; 0 in ``"paper_text"``).

Since the demand of the step is known when acting, the stock a store holds after its
sales, ``y_i = max(0, x_i - d_i - b_i)``, is known too. The low-level LP's state is
``SupplyChainSimulator.controller_stock``: ``y_i`` in ``"paper_text"``, and in
``"research_code"`` the most stock that can remain after the next step's sales,
``x_i - d_i - b_i - dmin_i(t+1)``, so that the LP's capacity row bounds what this variant
charges.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import networkx as nx
import numpy as np

from ohio_opt.errors import InputError

from .config import (
    SupplyChainConfig,
    expected_floor_uniform,
    expected_rounded_noise,
    get_config,
    noise_offsets,
    seasonal_mean,
)

__all__ = [
    "FEATURES",
    "N_BASE_FEATURES",
    "SupplyChainSimulator",
    "SupplyChainEnv",
    "SupplyChainBatchEnv",
    "controller_state",
    "build_graph",
    "graph_arrays",
    "sample_demand",
    "sample_demands",
    "episode_rngs",
    "expected_demand",
    "minimum_demand",
    "ration",
]

# Node features of an observation, in column order; forecast columns follow.
FEATURES: tuple[str, ...] = (
    "inventory",  # stock on hand at the start of the step
    "available",  # the LP's state: SupplyChainSimulator.controller_stock
    "demand",  # this step's demand (warehouse: 0)
    "backlog",  # unmet demand carried into this step (warehouse: 0)
    "capacity",  # storage capacity
    "storage_cost",  # per unit held
    "is_warehouse",  # 1 at node 0
    "production_capacity",  # warehouse only
    "steps_left",  # (T - t) / T
)
N_BASE_FEATURES = len(FEATURES)
AVAILABLE = FEATURES.index("available")
# Edge features: travel time, transport cost per unit.
EDGE_FEATURES: tuple[str, ...] = ("travel_time", "transport_cost")
# Tolerance below which a discarded or unshipped quantity is rounding, not a violation.
VIOLATION_TOL = 1e-7
# Actions below -ACTION_TOL are refused; smaller negatives (solver round-off) count as 0.
ACTION_TOL = 1e-6


def ration(requested: np.ndarray, stock: np.ndarray, integer: bool) -> np.ndarray:
    """Shipments ``(B, stores)`` from orders ``requested`` and warehouse ``stock (B,)``:
    unchanged where the stock covers them, else scaled down proportionally; with
    ``integer`` the scaled orders are floored and the remaining whole units go to the
    largest fractional parts (ties to the lower store index)."""
    total = requested.sum(axis=1)
    short = total > stock + VIOLATION_TOL
    ratio = np.where(short, stock / np.maximum(total, 1e-300), 1.0)
    ship = requested * ratio[:, None]
    if not integer or not short.any():
        return ship
    base = np.where(short[:, None], np.floor(ship + 1e-9), ship)
    left = np.where(short, np.floor(stock + 1e-9) - base.sum(axis=1), 0.0)
    frac = ship - base
    order = np.argsort(-frac, axis=1, kind="stable")
    rank = np.empty_like(order)
    np.put_along_axis(rank, order, np.arange(ship.shape[1])[None].repeat(len(ship), 0), axis=1)
    return base + ((rank < left[:, None]) & short[:, None])


def expected_demand(config: SupplyChainConfig, t: Any) -> np.ndarray:
    """The demand's conditional mean at steps ``t`` (any shape) -> ``(..., stores)``."""
    m = seasonal_mean(config, np.asarray(t))
    if config.research_code:
        return expected_rounded_noise(m, config)
    return expected_floor_uniform(m, config.demand_noise)


def minimum_demand(config: SupplyChainConfig, t: Any) -> np.ndarray:
    """The smallest value the demand can take at steps ``t`` (any shape) -> ``(..., stores)``:
    ``max(0, round(m_t - d_var))`` (``"research_code"``) or ``floor(m_t)``."""
    m = seasonal_mean(config, np.asarray(t))
    if config.research_code:
        return np.maximum(0.0, np.round(m + noise_offsets(config).min()))
    return np.floor(m)


def sample_demand(config: SupplyChainConfig, rng: np.random.Generator) -> np.ndarray:
    """One episode's demand, ``(T, stores)``: ``max(0, round(m_t + k))`` with ``k`` an integer
    uniform in ``{-d_var, ..., d_var - 1}`` (``"research_code"``) or ``floor(m_t + U(0,
    d_var))`` (``"paper_text"``)."""
    t = np.arange(config.episode_length)
    shape = (config.episode_length, config.n_stores)
    if config.research_code:
        ks = noise_offsets(config)
        k = ks[rng.integers(0, ks.size, size=shape)]
        return np.maximum(0.0, np.round(seasonal_mean(config, t) + k))
    noise = rng.uniform(0.0, config.demand_noise, size=shape)
    return np.floor(seasonal_mean(config, t) + noise)


def episode_rngs(seed: int | None, episodes: int) -> list[np.random.Generator]:
    """One independent generator per episode, spawned from ``seed``."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(episodes)]


def sample_demands(config: SupplyChainConfig, episodes: int, seed: int | None) -> np.ndarray:
    """``(episodes, T, stores)`` demand paths, episode ``k`` from the ``k``-th spawned seed."""
    return np.stack([sample_demand(config, g) for g in episode_rngs(seed, episodes)])


def build_graph(config: SupplyChainConfig) -> nx.DiGraph:
    """The network as a ``networkx.DiGraph`` with node and edge attributes."""
    g = nx.DiGraph(name=config.name)
    for i in range(config.n_nodes):
        g.add_node(
            i,
            kind="warehouse" if i == 0 else "store",
            capacity=config.storage_capacity[i],
            storage_cost=config.storage_cost[i],
        )
    for i, j in config.edges:
        g.add_edge(i, j, travel_time=config.travel_time, transport_cost=config.transport_cost)
    return g


def graph_arrays(config: SupplyChainConfig) -> tuple[np.ndarray, np.ndarray]:
    """Dense ``adjacency (n, n)`` and ``edge_features (n, n, 2)``.

    ``adjacency[j, i] = 1`` for the edge ``i -> j`` (messages flow along shipments), the
    convention of ``ohio_opt.rl.Graph``.
    """
    n = config.n_nodes
    adj = np.zeros((n, n))
    ef = np.zeros((n, n, len(EDGE_FEATURES)))
    for i, j in config.edges:
        adj[j, i] = 1.0
        ef[j, i] = (config.travel_time, config.transport_cost)
    return adj, ef


class SupplyChainSimulator:
    """``batch_size`` independent episodes of one configuration, stepped together.

    Parameters
    ----------
    config : SupplyChainConfig or str
    batch_size : int
    """

    def __init__(self, config: SupplyChainConfig | str, batch_size: int = 1) -> None:
        self.config = get_config(config)
        if not (isinstance(batch_size, int | np.integer) and batch_size >= 1):
            raise InputError(f"batch_size must be a positive integer, got {batch_size!r}.")
        self.batch_size = int(batch_size)
        c = self.config
        self.n_stores, self.n_nodes = c.n_stores, c.n_nodes
        self.capacity = np.asarray(c.storage_capacity)
        self.storage_cost = np.asarray(c.storage_cost)
        self.t = 0
        self.demand_path = np.zeros((self.batch_size, c.episode_length, c.n_stores))
        self.inventory = np.zeros((self.batch_size, c.n_nodes))
        self.backlog = np.zeros((self.batch_size, c.n_stores))
        self.arriving_production = np.zeros(self.batch_size)
        """``(B,)`` production ordered at the previous step, stocked at the warehouse at the
        start of this one (included in ``inventory[:, 0]``; zero at reset)."""
        self._reset_called = False
        # Forecast features: expected demand over t+1..t+K, precomputed for every t.
        steps = np.arange(c.episode_length)[:, None] + 1 + np.arange(c.forecast_steps)[None, :]
        # (T, K, stores); no demand after the episode's end.
        self._forecast = np.where((steps < c.episode_length)[..., None],
                                  expected_demand(c, steps), 0.0)
        # Smallest demand of step t + 1 for t = 0..T (zero after the end).
        nxt = np.arange(c.episode_length + 1) + 1
        self._next_min = np.where((nxt < c.episode_length)[:, None], minimum_demand(c, nxt),
                                  0.0)

    # ------------------------------------------------------------------ state
    @property
    def demand(self) -> np.ndarray:
        """``(B, stores)`` this step's demand (zero once the episode is over)."""
        if self.t >= self.config.episode_length:
            return np.zeros((self.batch_size, self.n_stores))
        return self.demand_path[:, self.t]

    @property
    def available(self) -> np.ndarray:
        """``(B, nodes)``: stock left after this step's sales (warehouse: its stock)."""
        out = self.inventory.copy()
        out[:, 1:] = np.maximum(0.0, self.inventory[:, 1:] - self.demand - self.backlog)
        return out

    @property
    def controller_stock(self) -> np.ndarray:
        """``(B, nodes)``: the low-level LP's state, the ``"available"`` feature.

        Warehouse: its stock. Stores, ``"paper_text"``: the stock left after this step's
        sales, ``y_i``. Stores, ``"research_code"``: ``x_i - d_i - b_i - dmin_i(t+1)``, the
        most stock that can remain after the next step's sales if nothing is shipped
        (``dmin`` the smallest value the next demand can take, ``minimum_demand``; negative
        where backlog or the coming demand exceed the stock). The LP's capacity row
        ``s_i + f_i <= cap_i`` then guarantees no capacity excess after sales, which is
        what this variant charges, without capping a store's sales at its capacity.
        """
        out = self.available
        if self.config.research_code:
            out[:, 1:] = out[:, 1:] - self.backlog_after_sales - self._next_min[self.t]
        return out

    @property
    def backlog_after_sales(self) -> np.ndarray:
        """``(B, stores)``: unmet demand left after this step's sales."""
        return np.maximum(0.0, self.demand + self.backlog - self.inventory[:, 1:])

    @property
    def done(self) -> bool:
        return self.t >= self.config.episode_length

    def future_demand(self, steps: int) -> np.ndarray:
        """``(B, steps, stores)`` realised demand of ``t+1 .. t+steps`` (perfect foresight).

        Steps beyond the episode's end are zero.
        """
        T = self.config.episode_length
        out = np.zeros((self.batch_size, steps, self.n_stores))
        lo, hi = self.t + 1, min(self.t + 1 + steps, T)
        if hi > lo:
            out[:, : hi - lo] = self.demand_path[:, lo:hi]
        return out

    def forecast(self, steps: int) -> np.ndarray:
        """``(B, steps, stores)`` expected demand of ``t+1 .. t+steps`` (zero after the end)."""
        T = self.config.episode_length
        t = self.t + 1 + np.arange(steps)
        out = np.where((t < T)[:, None], expected_demand(self.config, t), 0.0)
        return np.broadcast_to(out, (self.batch_size, steps, self.n_stores)).copy()

    def observation(self) -> np.ndarray:
        """``(B, nodes, features)`` node features (see ``FEATURES``), forecasts last."""
        c = self.config
        B, n = self.batch_size, self.n_nodes
        obs = np.zeros((B, n, N_BASE_FEATURES + c.forecast_steps))
        obs[:, :, 0] = self.inventory
        obs[:, :, 1] = self.controller_stock
        obs[:, 1:, 2] = self.demand
        obs[:, 1:, 3] = self.backlog
        obs[:, :, 4] = self.capacity
        obs[:, :, 5] = self.storage_cost
        obs[:, 0, 6] = 1.0
        obs[:, 0, 7] = c.production_capacity
        obs[:, :, 8] = (c.episode_length - self.t) / c.episode_length
        t = min(self.t, c.episode_length - 1)
        obs[:, 1:, N_BASE_FEATURES:] = self._forecast[t].T[None]
        return obs

    # ------------------------------------------------------------------ dynamics
    def reset(
        self,
        seed: int | None = None,
        rngs: Sequence[np.random.Generator] | None = None,
        demand: Any = None,
    ) -> np.ndarray:
        """Start new episodes.

        Parameters
        ----------
        seed : int, optional
            Spawns one generator per episode (``numpy.random.SeedSequence(seed).spawn``).
        rngs : sequence of numpy generators, optional
            One per episode, instead of ``seed``.
        demand : (B, T, stores) array, optional
            Given demand paths (common random numbers across policies), instead of both.
        """
        T, n = self.config.episode_length, self.n_stores
        if demand is not None:
            d = np.asarray(demand, dtype=float)
            if d.shape != (self.batch_size, T, n):
                raise InputError(
                    f"demand must have shape ({self.batch_size}, {T}, {n}) (episodes, steps, "
                    f"stores), got {d.shape}."
                )
            if not np.all(np.isfinite(d)):
                raise InputError(f"demand must be finite; {int((~np.isfinite(d)).sum())} "
                                 "entries are NaN or infinite.")
            if np.any(d < 0):
                e, t, i = np.argwhere(d < 0)[0]
                raise InputError(
                    f"demand must be non-negative; {int((d < 0).sum())} entries are negative, "
                    f"the first at episode {e}, step {t}, store {i} ({d[e, t, i]:g}). Clip "
                    "the paths at 0."
                )
            self.demand_path = d.copy()
        else:
            if rngs is None:
                rngs = episode_rngs(seed, self.batch_size)
            if len(rngs) != self.batch_size:
                raise InputError(
                    f"rngs must have {self.batch_size} generators, got {len(rngs)}."
                )
            self.demand_path = np.stack([sample_demand(self.config, g) for g in rngs])
        self.inventory = np.broadcast_to(np.asarray(self.config.initial_inventory),
                                         (self.batch_size, self.n_nodes)).copy()
        self.backlog = np.zeros((self.batch_size, self.n_stores))
        self.arriving_production = np.zeros(self.batch_size)
        self.t = 0
        self._reset_called = True
        return self.observation()

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, bool, dict[str, np.ndarray]]:
        """Apply ``actions (B, 1 + stores)``: ``(production, shipments)``.

        Returns ``(observation, reward (B,), done, info)``; ``info`` holds per-episode
        arrays: the realised ``production`` and ``shipments``, ``sold``,
        ``capacity_violation`` (units above a capacity: kept and charged in
        ``"research_code"``, discarded in ``"paper_text"``), ``stock_violation`` (units
        ordered beyond the warehouse stock and not shipped), ``over_ordered`` (the requested
        total, before rounding, less the stock: what ``unshippable_penalty`` charges),
        ``production_violation`` (1 where production
        above capacity was cut), ``rounded`` (action entries rounded to integers by more than
        ``ACTION_TOL``), ``violations`` (count of nodes or orders that broke a constraint
        this step) and the reward's terms. Negative actions raise ``InputError``.
        """
        if not self._reset_called:
            raise InputError("call reset() before step().")
        if self.done:
            raise InputError("the episode is over; call reset() to start a new one.")
        c = self.config
        a = np.asarray(actions, dtype=float)
        if a.ndim == 1:
            a = a[None]
        if a.shape != (self.batch_size, 1 + self.n_stores):
            raise InputError(
                f"actions must have shape ({self.batch_size}, {1 + self.n_stores}) "
                f"(production, then one shipment per store), got {np.shape(actions)}."
            )
        if not np.all(np.isfinite(a)):
            raise InputError("actions must be finite.")
        if np.any(a < -ACTION_TOL):
            raise InputError(
                f"actions must be non-negative (production and shipments), got minimum "
                f"{a.min():g}; clip them at 0 before stepping."
            )
        a = np.maximum(a, 0.0)
        # The research code charges its penalty on the requested total before rounding.
        over_ordered = np.maximum(0.0, a[:, 1:].sum(axis=1) - self.inventory[:, 0])
        over_ordered = np.where(over_ordered > VIOLATION_TOL, over_ordered, 0.0)
        if c.integer_actions:
            r = np.round(a)
            rounded = (np.abs(r - a) > ACTION_TOL).sum(axis=1)
            a = r
        else:
            rounded = np.zeros(self.batch_size, dtype=int)
        over_production = a[:, 0] > c.production_capacity + ACTION_TOL
        production = np.minimum(a[:, 0], c.production_capacity)
        requested = a[:, 1:]
        total = requested.sum(axis=1)
        stock = self.inventory[:, 0]
        shipments = ration(requested, stock, c.integer_actions)
        unshipped = total - shipments.sum(axis=1)

        store = self.inventory[:, 1:]
        owed = self.demand + self.backlog
        sold = np.minimum(store, owed)
        backlog = owed - sold
        warehouse_after = np.maximum(0.0, stock - shipments.sum(axis=1))
        if c.soft_store_capacity:
            held = np.concatenate([warehouse_after[:, None], store - sold], axis=1)
            excess = np.maximum(0.0, held - self.capacity)
            storage = held @ self.storage_cost
            new_inv = held + np.concatenate([production[:, None], shipments], axis=1)
        else:
            new_inv = np.concatenate([(warehouse_after + production)[:, None],
                                      store - sold + shipments], axis=1)
            excess = np.maximum(0.0, new_inv - self.capacity)
            new_inv = new_inv - excess
            storage = new_inv @ self.storage_cost

        revenue = c.price * sold.sum(axis=1)
        production_cost = c.production_cost * production
        transport = c.transport_cost * shipments.sum(axis=1)
        capacity_cost = c.capacity_violation_cost * excess.sum(axis=1)
        backorder = c.backorder_cost * backlog.sum(axis=1)
        penalty = c.unshippable_penalty * over_ordered
        reward = (revenue - storage - production_cost - transport - capacity_cost - backorder
                  - penalty)

        violations = ((excess > VIOLATION_TOL).sum(axis=1) + (unshipped > VIOLATION_TOL)
                      + over_production)
        info = {
            "production": production,
            "shipments": shipments,
            "sold": sold.sum(axis=1),
            "backlog": backlog.sum(axis=1),
            "capacity_violation": excess.sum(axis=1),
            "stock_violation": unshipped,
            "over_ordered": over_ordered,
            "production_violation": over_production.astype(int),
            "rounded": rounded,
            "violations": violations.astype(int),
            "revenue": revenue,
            "storage_cost": storage,
            "production_cost": production_cost,
            "transport_cost": transport,
            "capacity_cost": capacity_cost,
            "backorder_cost": backorder,
            "unshippable_cost": penalty,
        }
        self.inventory = new_inv
        self.backlog = backlog
        self.arriving_production = production.copy()
        self.t += 1
        return self.observation(), reward, self.done, info


def controller_state(observations: Any) -> np.ndarray:
    """The LP's state from node features ``(..., nodes, features)``: the ``"available"``
    column (``SupplyChainSimulator.controller_stock``), ``(..., nodes)``."""
    return np.asarray(observations, dtype=float)[..., AVAILABLE]


class SupplyChainBatchEnv:
    """``num_envs`` episodes of one configuration stepped side by side, with the batched
    reset/step of ``ohio_opt.evaluate``.

    Observations are the simulator's node features ``(num_envs, nodes, features)``,
    actions ``(num_envs, 1 + stores)``, rewards ``(num_envs,)``; every episode ends by
    timeout after ``episode_length`` steps (``truncated``). ``reset(seed=s)`` draws one
    demand path per episode from ``s`` (``sample_demands``); ``reset(options={"demand":
    paths})`` uses given paths (common random numbers across policies). ``info`` is the
    simulator's (per-episode arrays, ``violations`` among them). Behaviour policies act
    on ``self.sim``.
    """

    def __init__(self, config: SupplyChainConfig | str, num_envs: int) -> None:
        self.config = get_config(config)
        self.sim = SupplyChainSimulator(self.config, num_envs)
        self.num_envs = self.sim.batch_size

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        demand = (options or {}).get("demand")
        if demand is not None:
            return self.sim.reset(demand=demand), {}
        return self.sim.reset(seed=seed), {}

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                          dict[str, np.ndarray]]:
        obs, reward, done, info = self.sim.step(actions)
        return (obs, reward, np.zeros(self.num_envs, dtype=bool),
                np.full(self.num_envs, done), info)


class SupplyChainEnv(gym.Env):
    """Gymnasium environment of one episode of a supply-chain configuration.

    Observation: ``{"nodes": (n_nodes, features), "edges": (n_edges, 2)}`` with the node
    features of ``FEATURES`` (then ``forecast_steps`` columns of expected demand) and the
    edge features ``(travel_time, transport_cost)``; ``self.graph`` is the networkx graph
    and ``self.edge_index`` the ``(2, n_edges)`` source/target array. Action: production
    and one shipment per store, ``Box(0, [production_capacity, warehouse_capacity, ...])``.
    Episodes end by timeout after ``episode_length`` steps (``truncated``, never
    ``terminated``). ``info`` counts constraint violations (see
    ``SupplyChainSimulator.step``).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, config: SupplyChainConfig | str = "1W3S") -> None:
        self.config = get_config(config)
        self.sim = SupplyChainSimulator(self.config, 1)
        c = self.config
        n_feat = N_BASE_FEATURES + c.forecast_steps
        self.graph = build_graph(c)
        self.edge_index = np.array(c.edges, dtype=np.int64).T
        self.edge_features = np.tile([float(c.travel_time), c.transport_cost],
                                     (len(c.edges), 1))
        self.observation_space = gym.spaces.Dict({
            "nodes": gym.spaces.Box(-np.inf, np.inf, (c.n_nodes, n_feat), np.float64),
            "edges": gym.spaces.Box(0.0, np.inf, self.edge_features.shape, np.float64),
        })
        high = np.array([c.production_capacity] + [c.warehouse_capacity] * c.n_stores)
        self.action_space = gym.spaces.Box(np.zeros_like(high), high, dtype=np.float64)

    def _obs(self, nodes: np.ndarray) -> dict[str, np.ndarray]:
        return {"nodes": nodes[0], "edges": self.edge_features.copy()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        nodes = self.sim.reset(rngs=[self.np_random])
        return self._obs(nodes), {}

    def step(self, action: Any):
        nodes, reward, done, info = self.sim.step(np.asarray(action, dtype=float)[None])
        flat = {k: (v[0] if np.ndim(v) and np.shape(v)[0] == 1 else v) for k, v in info.items()}
        return self._obs(nodes), float(reward[0]), False, bool(done), flat
