"""Episodes of a policy in the simulator, datasets and their relabelling.

Datasets are ``oo.Trajectories`` with one row per decision step:

- ``observations`` / ``next_observations``: the env's ``(n, 13)`` node features, as
  graph observations ``(N, n, 13)``;
- ``actions``: the applied rebalancing flows ``(n(n-1),)``;
- ``rewards``: the step's profit; ``timeouts`` at the 20th step, ``terminals`` never;
- ``metadata``: city name, policy, episodes, seed, the city settings (step length
  ``step_minutes`` included), the scenario file's path and SHA-256 checksum, all
  JSON-safe;
- extra fields ``idle`` (vehicles after matching: the controller's state ``q``),
  ``params`` (edge rebalancing times, the inverse's ``reb_time``), ``episode``, ``step``,
  ``stays`` ``(n,)`` (vehicles an assignment policy, INF or DTV, kept at their own station:
  its ``last_stays``; zeros for the others), ``rebalancing_cost`` (the step's) and
  ``next_matching_reward`` (the matching profit at the next step, after the action): the
  research code's transition reward is ``next_matching_reward - rebalancing_cost``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

import ohio_opt as oo
from ohio_opt.errors import InputError
from ohio_opt.evaluate import EvaluationResult, evaluate

from .controller import RebalancingLP
from .env import FEATURE_SCALE, N_FEATURES, VehicleRoutingEnv
from .policies import Oracle, make_policy
from .scenario import CitySettings, Scenario, load_scenario

City = str | CitySettings | Scenario
"""A city: a name (packaged or registered), settings given directly, or a loaded scenario."""

__all__ = [
    "EpisodeStats",
    "EnvPolicyAgent",
    "episode_stats",
    "run_episode",
    "evaluate_policy",
    "collect",
    "node_features",
    "idle_from_observations",
    "relabel_dataset",
    "goal_fractions",
    "controller_state",
    "SEED_STRIDE",
]

log = logging.getLogger(__name__)

SEED_STRIDE = 1_000_003
"""Episode ``i`` of the seed stream ``s`` has seed ``s * SEED_STRIDE + i``."""


@dataclass
class EpisodeStats:
    """Outcome of one episode."""

    profit: float
    served: int
    requests: int
    rebalancing_cost: float
    fleet_start: int
    fleet_end: int


def _env_and_policy(city: City, policy: str | Any, seed: int, **settings: Any
                    ) -> tuple[VehicleRoutingEnv, Any]:
    if isinstance(city, Scenario):
        if settings:
            raise InputError(
                "settings overrides apply to a city name or CitySettings, not a loaded "
                "Scenario: load_scenario(..., **settings) it again.")
        scenario = city
    else:
        scenario = load_scenario(city, **settings)
    pol = make_policy(policy, scenario, seed=seed) if isinstance(policy, str) else policy
    matcher = pol.matcher if isinstance(pol, Oracle) else None
    return VehicleRoutingEnv(scenario, matcher=matcher), pol


def run_episode(env: VehicleRoutingEnv, policy: Any, seed: int,
                record: bool = False) -> tuple[EpisodeStats, dict[str, np.ndarray]]:
    """One episode of ``policy`` from ``env.reset(seed=seed)``.

    Returns the episode's statistics and, with ``record``, the per-step arrays.
    """
    policy.reset(seed)
    obs, info = env.reset(seed=seed)
    fleet0 = info["fleet"]
    rec: dict[str, list[Any]] = {k: [] for k in (
        "observations", "actions", "rewards", "next_observations", "idle", "stays",
        "rebalancing_cost", "next_matching_reward")}
    profit = reb = 0.0
    served, requests = info["served"], info["requests"]
    truncated = False
    while not truncated:
        idle = env.idle.copy()
        flows = policy.act(env)
        nxt, r, _, truncated, info = env.step(flows)
        profit += r
        reb += info["rebalancing_cost"]
        if not truncated:
            served += info["served"]
            requests += info["requests"]
        if record:
            rec["observations"].append(obs)
            rec["actions"].append(info["rebalancing_flows"])
            rec["rewards"].append(r)
            rec["next_observations"].append(nxt)
            rec["idle"].append(idle)
            stays = getattr(policy, "last_stays", None)
            rec["stays"].append(np.zeros(env.n) if stays is None else np.asarray(stays))
            rec["rebalancing_cost"].append(info["rebalancing_cost"])
            rec["next_matching_reward"].append(info["matching_reward"])
        obs = nxt
    stats = EpisodeStats(profit, served, requests, reb, fleet0, info["fleet"])
    return stats, {k: np.asarray(v) for k, v in rec.items()} if record else {}


class EnvPolicyAgent:
    """A behaviour policy (``act(env)``, ``reset(seed)``) as an agent of
    ``ohio_opt.evaluate``: it acts on the simulator it was given, which is the one the
    evaluator steps (behaviour policies read its idle fleet, forecasts and times)."""

    def __init__(self, policy: Any, env: VehicleRoutingEnv) -> None:
        self.policy, self.env = policy, env
        self.name = str(getattr(policy, "name", type(policy).__name__))

    def reset(self, seed: int | None = None) -> None:
        self.policy.reset(seed)

    def step(self, observation: Any, info: dict[str, Any] | None = None) -> np.ndarray:
        return self.policy.act(self.env)


def episode_stats(result: EvaluationResult) -> list[EpisodeStats]:
    """Per-episode statistics from an evaluation with ``record_infos=True``.

    Requests and services are counted at every decision (the reset's matching and each
    step's but the last, whose matching falls after the episode), rebalancing costs at
    every step.
    """
    out = []
    for profit, infos in zip(result.returns, result.episode_infos, strict=True):
        decisions = infos[:-1]
        out.append(EpisodeStats(
            float(profit),
            int(sum(i["served"] for i in decisions)),
            int(sum(i["requests"] for i in decisions)),
            float(sum(i["rebalancing_cost"] for i in infos[1:])),
            int(infos[0]["fleet"]),
            int(infos[-1]["fleet"]),
        ))
    return out


def evaluate_policy(city: City, policy: str | Any, episodes: int, seed: int = 0,
                    **settings: Any) -> list[EpisodeStats]:
    """Statistics of ``episodes`` episodes of a named policy (or a policy object), run
    by ``ohio_opt.evaluate`` on the episodes ``seed * SEED_STRIDE + i``.

    ``city`` is a name, a ``CitySettings`` or a ``Scenario``; ``settings`` override the
    city's (not a Scenario's). ``"oracle"`` is the 6-step receding-horizon oracle (the
    paper's normaliser); pass ``Oracle(horizon=None)`` for the one planning to the end.
    """
    env, pol = _env_and_policy(city, policy, seed, **settings)
    result = evaluate(EnvPolicyAgent(pol, env), lambda: env, episodes, seed * SEED_STRIDE,
                      record_infos=True, max_steps=env.episode_steps)
    return episode_stats(result)


def collect(city: City, policy: str | Any, episodes: int, seed: int = 0, **settings: Any
            ) -> oo.Trajectories:
    """A low-level dataset of ``episodes`` episodes of a behaviour policy (a name or a
    policy object) in ``city`` (a name, a ``CitySettings`` or a ``Scenario``)."""
    if episodes < 1:
        raise InputError(f"episodes must be a positive integer, got {episodes!r}.")
    env, pol = _env_and_policy(city, policy, seed, **settings)
    parts: list[dict[str, np.ndarray]] = []
    stats: list[EpisodeStats] = []
    for i in range(episodes):
        s, rec = run_episode(env, pol, seed * SEED_STRIDE + i, record=True)
        parts.append(rec)
        stats.append(s)
    # Every episode lasts the scenario's steps: (episodes, steps, ...) arrays.
    data = {k: np.stack([p[k] for p in parts]) for k in parts[0]}
    profits = [s.profit for s in stats]
    sc = env.scenario
    meta = {
        "domain": "vehicle_routing",
        "city": sc.settings.name,
        "policy": policy if isinstance(policy, str) else str(getattr(policy, "name", policy)),
        "episodes": int(episodes),
        "seed": int(seed),
        "settings": sc.settings.to_json(),
        "step_minutes": int(sc.settings.step_minutes),
        "scenario_file": str(sc.meta.get("path", sc.meta.get("source", ""))),
        "scenario_sha256": str(sc.meta.get("sha256", "")),
        "nodes": env.n,
        "node_features": N_FEATURES,
        "feature_scale": FEATURE_SCALE,
        "profit_mean": float(np.mean(profits)),
        "profit_std": float(np.std(profits)),
    }
    e, steps = data["rewards"].shape
    return oo.Trajectories.from_rollout(
        data["observations"], data["actions"], data["rewards"], data["next_observations"],
        metadata=meta,
        idle=data["idle"].astype(float),
        params=np.tile(env.edge_reb_steps, (e, steps, 1)),
        stays=data["stays"].astype(float),
        rebalancing_cost=data["rebalancing_cost"].astype(float),
        next_matching_reward=data["next_matching_reward"].astype(float),
    )


def node_features(observations: Any, n_nodes: int) -> np.ndarray:
    """Observations as ``(N, n, 13)`` node features (flattened ``(N, n * 13)`` ones are
    reshaped)."""
    x = np.asarray(observations, dtype=float)
    return x.reshape(x.shape[0], n_nodes, N_FEATURES)


def idle_from_observations(observations: Any, n_nodes: int) -> np.ndarray:
    """The controller's state (idle vehicles after matching), ``(N, n)``, from
    ``(N, n, 13)`` observations (or flattened ``(N, n * 13)`` ones)."""
    return np.rint(node_features(observations, n_nodes)[:, :, 0] / FEATURE_SCALE)


def controller_state(observation: Any) -> np.ndarray:
    """Idle vehicles ``(n,)`` from one env observation ``(n, 13)`` (``state_fn`` of agents)."""
    x = np.asarray(observation, dtype=float)
    x = x.reshape(-1, N_FEATURES)
    return np.rint(x[:, 0] / FEATURE_SCALE)


def goal_fractions(high: oo.HighLevelDataset) -> np.ndarray:
    """Relabelled goals as shares of the idle fleet, ``(N, n)`` rows summing to one.

    ``sum_i q_hat_i = sum_i q_i`` holds for every recovered goal, so the shares are the
    Dirichlet targets of the paper's high-level policy; rows without idle vehicles are
    uniform.
    """
    g = np.asarray(high["goals"], dtype=float)
    total = g.sum(axis=1, keepdims=True)
    uniform = np.full_like(g, 1.0 / g.shape[1])
    return np.where(total > 0, g / np.where(total > 0, total, 1.0), uniform)


def relabel_dataset(traj: oo.Trajectories, inverse: oo.Inverse | None = None, **kwargs: Any
                    ) -> oo.HighLevelDataset:
    """``oo.relabel`` with the rebalancing LP's inverse (``"dual_lp"``), in one call.

    Goals are the desired idle-vehicle distributions, recovered from the idle vehicles
    read from the graph observations (``state_fn``) and the observed flows; they are
    scaled to ``[-1, 1]`` with bounds ``[0, fleet]`` unless ``goal_bounds`` is given. The
    extra fields ``idle``, ``episode``, ``step``, ``rebalancing_cost`` and
    ``next_matching_reward`` (those present; the last two give the research code's
    reward) are carried into the high-level dataset unless ``carry`` is given; other
    ``kwargs`` go to ``oo.relabel``.
    """
    n = int(traj.metadata["nodes"])
    inv = inverse if inverse is not None else RebalancingLP(n).inverse()
    fleet = float(np.max(traj["idle"].sum(axis=1))) if len(traj) else 1.0
    kwargs.setdefault("goal_bounds", (np.zeros(n), np.full(n, max(fleet, 1.0))))
    kwargs.setdefault("carry", [nm for nm in ("idle", "episode", "step", "rebalancing_cost",
                                              "next_matching_reward") if nm in traj])
    return oo.relabel(traj, inv, state_fn=lambda x: idle_from_observations(x, n), **kwargs)
