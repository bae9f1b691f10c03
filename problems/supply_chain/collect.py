"""Rollouts, evaluation, datasets (HEU, MPC) and their relabelling with ``derive_inverse``.

Datasets are ``ohio_opt.Trajectories`` with graph observations ``(N, nodes, features)``
(the node features of ``env.FEATURES``), the realised ``(production, shipments)`` as
actions, the environment's rewards, ``timeouts`` at each episode's last step (never
``terminals``) and the extra fields ``controller_states`` (the LP's state), ``episode``,
``step`` and ``violations``. The graph (adjacency, edge features) is in the metadata.

``relabel_dataset`` recovers the goals of every transition with the controller's
``dual_lp`` inverse in one batched ``ohio_opt.relabel`` call on the graph observations
(high-level step = one low-level step, as in the paper's network domains).
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

import ohio_opt as oo
from ohio_opt.errors import InputError
from ohio_opt.evaluate import EvaluationResult
from ohio_opt.evaluate import evaluate as evaluate_agent

from .config import SupplyChainConfig, get_config
from .controller import LPController
from .env import (
    AVAILABLE,
    FEATURES,
    SupplyChainBatchEnv,
    SupplyChainSimulator,
    graph_arrays,
    sample_demands,
)
from .policies import MPCPolicy, OrderUpToPolicy, Policy, grid_search_order_up_to

__all__ = [
    "BEHAVIOUR_POLICIES",
    "EvaluationResult",
    "PAPER_HEURISTIC_LEVELS",
    "SimulatorPolicyAgent",
    "behaviour_policy",
    "paper_heuristic",
    "collect",
    "evaluate",
    "relabel_dataset",
]

log = logging.getLogger(__name__)

BEHAVIOUR_POLICIES = ("heuristic", "heuristic_tuned", "mpc", "mpc_oracle")

PAPER_HEURISTIC_LEVELS: dict[str, tuple[tuple[float, ...], float]] = {
    "1W3S": ((3.0, 9.0, 13.0), 46.0),
    "1W10S": ((2.0,) * 4 + (6.0,) * 3 + (10.0,) * 3, 79.0),
}
"""Order-up-to levels (stores, warehouse) of the paper's Heur datasets, per network; the
1W10S levels serve 1W10S-CAP too. They are deliberately weak (the paper's Heur datasets
score about 82 and 15 against MPC-Oracle); ``"heuristic_tuned"`` is the grid-searched
policy."""


def paper_heuristic(config: SupplyChainConfig | str) -> OrderUpToPolicy:
    """The order-up-to policy of the paper's Heur datasets (``PAPER_HEURISTIC_LEVELS``)."""
    c = get_config(config)
    base = c.name.split("-")[0]
    if base not in PAPER_HEURISTIC_LEVELS or len(PAPER_HEURISTIC_LEVELS[base][0]) != c.n_stores:
        raise InputError(
            f"no paper heuristic levels for config {c.name!r} (known: "
            f"{list(PAPER_HEURISTIC_LEVELS)}); use 'heuristic_tuned' or OrderUpToPolicy."
        )
    stores, warehouse = PAPER_HEURISTIC_LEVELS[base]
    return OrderUpToPolicy(c, stores, warehouse, name="heuristic")


def behaviour_policy(config: SupplyChainConfig | str, name: str, *, grid_episodes: int = 20,
                     seed: int = 0, **options: Any) -> Policy:
    """``"heuristic"`` (order-up-to with the levels of the paper's Heur datasets,
    ``PAPER_HEURISTIC_LEVELS``), ``"heuristic_tuned"`` (order-up-to, levels by grid search
    on ``grid_episodes`` paths drawn from ``seed``; ``options`` go to
    ``grid_search_order_up_to``), ``"mpc"`` (expected-demand forecast) or ``"mpc_oracle"``
    (``options`` go to ``MPCPolicy``)."""
    c = get_config(config)
    if name == "heuristic":
        if options:
            raise InputError(f"the paper heuristic takes no options, got {sorted(options)}.")
        return paper_heuristic(c)
    if name == "heuristic_tuned":
        return grid_search_order_up_to(c, episodes=grid_episodes, seed=seed, **options).policy(c)
    if name == "mpc":
        return MPCPolicy(c, forecast="expected", **options)
    if name == "mpc_oracle":
        return MPCPolicy(c, forecast="oracle", **options)
    raise InputError(f"unknown behaviour policy {name!r}; choose one of {BEHAVIOUR_POLICIES}.")


class SimulatorPolicyAgent:
    """A behaviour policy (``act(sim)``) as an agent of ``ohio_opt.evaluate``: it acts on
    the simulator of the :class:`~.env.SupplyChainBatchEnv` the evaluator steps (the
    policies read its stocks, demand paths and forecasts)."""

    def __init__(self, policy: Policy, env: SupplyChainBatchEnv) -> None:
        self.policy, self.env = policy, env
        self.name = str(getattr(policy, "name", type(policy).__name__))

    def step(self, observations: Any, info: dict[str, Any] | None = None) -> np.ndarray:
        return self.policy.act(self.env.sim)


def _rollout(c: SupplyChainConfig, policy: Policy, demand: np.ndarray, record: bool
             ) -> dict[str, Any]:
    E = demand.shape[0]
    sim = SupplyChainSimulator(c, E)
    obs = sim.reset(demand=demand)
    keys = ("obs", "act", "rew", "next", "state", "viol")
    buf: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    ret = np.zeros(E)
    viol = np.zeros(E, dtype=int)
    excess = np.zeros(E)
    while not sim.done:
        state = sim.controller_stock
        nxt, r, _, info = sim.step(policy.act(sim))
        if record:
            buf["obs"].append(obs)
            buf["act"].append(np.concatenate([info["production"][:, None], info["shipments"]],
                                             axis=1))
            buf["rew"].append(r)
            buf["next"].append(nxt)
            buf["state"].append(state)
            buf["viol"].append(info["violations"])
        ret += r
        viol += info["violations"]
        excess += info["capacity_violation"]
        obs = nxt
    out: dict[str, Any] = {"returns": ret, "violations": viol, "excess": excess}
    if record:  # steps of (E, ...) -> (E, T, ...)
        for k in keys:
            out[k] = np.stack(buf[k], axis=1)
    return out


def evaluate(config: SupplyChainConfig | str, policy: Any, episodes: int = 10,
             seed: int = 1, demand: Any = None) -> EvaluationResult:
    """Returns and violations of ``policy`` on ``episodes`` demand paths drawn from ``seed``
    (or on given ``demand`` paths, ``(episodes, T, stores)``), all episodes side by side.

    ``policy`` is a behaviour policy (``act(sim)``) or an agent of ``ohio_opt.agent``
    built with ``batched=True`` (its ``step`` gets the ``(episodes, nodes, features)``
    observations). Run by ``ohio_opt.evaluate`` on a :class:`~.env.SupplyChainBatchEnv`;
    the result's ``violations`` count the nodes over capacity and orders beyond the
    warehouse stock per episode, ``info_totals("capacity_violation")`` the units
    discarded.
    """
    c = get_config(config)
    d = sample_demands(c, episodes, seed) if demand is None else np.asarray(demand, float)
    env = SupplyChainBatchEnv(c, d.shape[0])
    agent = policy if hasattr(policy, "step") else SimulatorPolicyAgent(policy, env)
    return evaluate_agent(agent, lambda: env, d.shape[0], seed, violations_key="violations",
                          record_infos=True, reset_options={"demand": d},
                          name=str(getattr(policy, "name", type(policy).__name__)))


def collect(config: SupplyChainConfig | str, policy: Policy, episodes: int = 100,
            seed: int = 0) -> oo.Trajectories:
    """Roll out ``policy`` for ``episodes`` episodes (demand from ``seed``) into a dataset."""
    c = get_config(config)
    if not (isinstance(episodes, int) and episodes >= 1):
        raise InputError(f"episodes must be a positive integer, got {episodes!r}.")
    demand = sample_demands(c, episodes, seed)
    t0 = time.perf_counter()
    out = _rollout(c, policy, demand, record=True)
    adjacency, edge_features = graph_arrays(c)
    describe = getattr(policy, "describe", None)
    meta = {
        "domain": "supply_chain",
        "config": c.name,
        "config_settings": c.describe(),
        "behaviour": describe() if callable(describe) else {"policy": type(policy).__name__},
        "episodes": episodes,
        "seed": seed,
        "node_features": list(FEATURES) + [f"forecast_{k + 1}" for k in range(c.forecast_steps)],
        "adjacency": adjacency.tolist(),
        "edge_features": edge_features.tolist(),
        "mean_return": float(out["returns"].mean()),
        "collection_seconds": time.perf_counter() - t0,
    }
    log.info("collected %d episodes of %s on %s: mean return %.1f", episodes,
             meta["behaviour"].get("policy"), c.name, meta["mean_return"])
    return oo.Trajectories.from_rollout(
        out["obs"], out["act"], out["rew"], out["next"], metadata=meta,
        controller_states=out["state"], violations=out["viol"],
    )


def relabel_dataset(trajectories: oo.Trajectories, controller: LPController | None = None,
                    max_residual: float | None = None, **options: Any) -> oo.HighLevelDataset:
    """Recover every transition's goal with the LP's ``dual_lp`` inverse: one
    ``ohio_opt.relabel`` call (horizon 1).

    ``state_fn`` reads the LP's state (the nodes' available stock) from the graph
    observations, ``action_fn`` lifts the realised ``(production, shipments)`` to the LP's
    decision vector (``LPController.lift``); goals are scaled with the controller's
    natural bounds (production capacity, store capacities). The extra fields
    ``controller_states``, ``episode`` and ``step`` (those present) are carried into the
    high-level dataset; the metadata adds ``relabel_seconds`` and ``controller``.
    ``options`` go to ``ohio_opt.relabel`` (``chunk_size``, ``progress``, ``checkpoint``,
    ``threads``).
    """
    meta = trajectories.metadata
    if controller is None:
        if "config" not in meta:
            raise InputError("pass the controller, or trajectories from collect() (their "
                             "metadata names the config).")
        controller = LPController(meta["config"])
    ctrl = controller
    obs = trajectories.observations
    if obs.ndim != 3 or obs.shape[1] != ctrl.n_stores + 1:
        raise InputError(
            f"observations must be graph features (N, {ctrl.n_stores + 1}, features), "
            f"got {obs.shape}."
        )
    carry = [nm for nm in ("controller_states", "episode", "step") if nm in trajectories]
    t0 = time.perf_counter()
    hl = oo.relabel(trajectories, ctrl.inverse, max_residual=max_residual,
                    state_fn=lambda o: o[:, :, AVAILABLE],
                    action_fn=lambda o, a: ctrl.lift(o[:, :, AVAILABLE], a),
                    goal_bounds=(ctrl.goal_low, ctrl.goal_high), carry=carry, **options)
    seconds = time.perf_counter() - t0
    hl.metadata["relabel_seconds"] = seconds
    hl.metadata["controller"] = {"weight": ctrl.weight, "lexicographic": True}
    log.info("relabelled %d transitions in %.2f s (converged %.4f)", len(hl), seconds,
             hl.metadata["converged_rate"])
    return hl
