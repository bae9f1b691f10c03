"""The mobility-on-demand rebalancing simulator (gymnasium API).

Cities (``scenario.py``): NYC Brooklyn, 14 stations, 1,498 vehicles, demand ratio 9 from
19:00, 4-minute steps; Shenzhen downtown west, 17 stations, 1,768 vehicles, demand ratio
2.5 from 08:00, 3-minute steps; 20 steps per episode, ``beta = 0.5 * step_minutes``; any
other city by its scenario file (``load_scenario(path=...)``).

One decision step (``step_minutes`` of city time, see ``scenario.py``):

1. **Matching.** Requests of the step, Poisson-drawn per origin-destination pair at
   ``reset``, are served by an LP that maximises ``sum price * flow`` subject to
   ``flow <= requests`` and ``sum_j flow_ij <= idle_i``. The LP separates by origin into
   fractional knapsacks with unit weights, whose optimum is filling destinations in
   decreasing price order; that exact solution is computed in closed form (and is
   checked against HiGHS in the tests). Unserved requests leave.
2. **Observation** of the idle vehicles after matching (node features below); the agent
   answers with **rebalancing** flows on the edges ``i -> j`` (``i != j``, row-major).
3. **Arrivals.** A trip or rebalancing move departing at step ``t`` with duration ``tau``
   steps returns its vehicle to the idle pool at step ``t + tau + 1``, as in the research
   code (arrivals during a step are usable from the next one). Arrivals are *added* to the
   pool: the research simulator overwrote passenger flows arriving on one pair at one step
   (vehicles vanished, 3-10 % of the fleet per episode); this one conserves the fleet, which
   a test checks, so its profits are not directly comparable with the paper's.

Reward of step ``t``: ``max(0, sum served * (price - trip_steps * beta)) - beta * sum
rebalancing flow * reb_steps``; an episode's return is the operator's profit over its 20
steps. The episode ends by time limit (``truncated``), never by a terminal state.

Observation: ``(n, 13)`` node features scaled by 0.01 (the research code's GNN input):
idle vehicles after matching; idle plus vehicles joining the pool at each of the next 6
steps; ``sum_j`` expected requests times price from each node over the next 6 steps.
:attr:`VehicleRoutingEnv.edge_index` (the scenario's ``topology_graph``) gives the GNN's
edges. Everything is deterministic given the ``reset`` seed.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from ohio_opt.errors import InputError

from .scenario import CitySettings, Scenario, load_scenario

__all__ = [
    "VehicleRoutingEnv",
    "match_requests",
    "FEATURE_SCALE",
    "FORECAST_STEPS",
    "N_FEATURES",
]

log = logging.getLogger(__name__)

FEATURE_SCALE = 0.01
"""Scale of the node features (the research code's)."""
FORECAST_STEPS = 6
"""Steps of projected vehicles and of expected demand in the node features."""
N_FEATURES = 1 + 2 * FORECAST_STEPS

Matcher = Callable[["VehicleRoutingEnv"], np.ndarray]


def match_requests(idle: np.ndarray, requests: np.ndarray, prices: np.ndarray) -> np.ndarray:
    """Optimal solution of the matching LP, ``(n, n)`` passenger flows.

    ``max sum price_ij x_ij  s.t.  0 <= x_ij <= requests_ij, sum_j x_ij <= idle_i``: per
    origin, destinations are filled in decreasing price order (ties by index); pairs with
    a non-positive price are not served.
    """
    order = np.argsort(-prices, axis=1, kind="stable")
    d = np.take_along_axis(np.where(prices > 0, requests, 0), order, axis=1)
    before = np.cumsum(d, axis=1) - d
    served_sorted = np.clip(idle[:, None] - before, 0, d)
    served = np.zeros_like(served_sorted)
    np.put_along_axis(served, order, served_sorted, axis=1)
    return served


class VehicleRoutingEnv(gym.Env):  # type: ignore[misc]
    """Fleet rebalancing on a city's stations; the action is the rebalancing flows.

    Parameters
    ----------
    city : str, CitySettings or Scenario
        ``"nyc_brooklyn"``, ``"shenzhen_downtown_west"``, a city registered with
        ``register_city``, settings given directly, or a loaded :class:`Scenario`.
    matcher : callable ``env -> (n, n) flows``, optional
        Replaces the matching LP (the oracle plans matching and rebalancing together); its
        flows are clipped to the requests and the idle vehicles.
    **settings
        City settings to override when ``city`` is a name or settings (``step_minutes=3``).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, city: str | CitySettings | Scenario = "nyc_brooklyn", *,
                 matcher: Matcher | None = None, **settings: Any) -> None:
        super().__init__()
        if isinstance(city, Scenario):
            if settings:
                raise InputError(
                    "settings overrides apply to a city name or CitySettings, not a loaded "
                    "Scenario: load_scenario(..., **settings) it again.")
            self.scenario = city
        else:
            self.scenario = load_scenario(city, **settings)
        sc = self.scenario
        self.n = sc.n_regions
        self.episode_steps = sc.settings.episode_steps
        if sc.n_steps < self.episode_steps + FORECAST_STEPS + 1:
            raise InputError(
                f"the scenario has {sc.n_steps} steps of data but an episode of "
                f"{self.episode_steps} steps needs {self.episode_steps + FORECAST_STEPS + 1} "
                f"(with the forecast); shorten the episode or the step."
            )
        self.beta = sc.beta
        self.origins, self.destinations = sc.edges
        self.n_edges = int(self.origins.size)
        self.reb_steps = sc.reb_steps
        self.edge_reb_steps = sc.edge_reb_steps
        self.edge_index = sc.topology
        self.matcher = matcher
        self._horizon_len = self.episode_steps + max(
            int(max(sc.trip_steps.max(), sc.reb_steps.max())) + 2, FORECAST_STEPS + 1)
        self.observation_space = gym.spaces.Box(0.0, np.inf, (self.n, N_FEATURES), np.float64)
        # No edge can carry more vehicles than the fleet has.
        self.action_space = gym.spaces.Box(0.0, float(sc.fleet.sum()), (self.n_edges,),
                                           np.float64)
        self.time = 0
        self.demand = np.zeros((sc.n_steps, self.n, self.n), dtype=np.int64)
        self.idle = np.zeros(self.n, dtype=np.int64)
        self.incoming = np.zeros((self._horizon_len, self.n), dtype=np.int64)
        self._pax_reward = 0.0
        self.last_served = np.zeros((self.n, self.n), dtype=np.int64)
        """Passenger flows ``(n, n)`` of the matching at the current step."""
        self._last_match: dict[str, Any] = {}
        self._started = False

    # ------------------------------------------------------------------ gymnasium API

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        sc = self.scenario
        self.demand = self.np_random.poisson(sc.rates).astype(np.int64)
        self.time = 0
        self.idle = sc.fleet.astype(np.int64).copy()
        self.incoming = np.zeros((self._horizon_len, self.n), dtype=np.int64)
        self._started = True
        self._match()
        return self._observation(), self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self._started or self.time >= self.episode_steps:
            raise InputError("no episode is running; call reset() first.")
        flows = self._applicable(action)
        out = np.bincount(self.origins, weights=flows, minlength=self.n).astype(np.int64)
        self.idle = self.idle - out
        np.add.at(self.incoming, (self.time + self.edge_reb_steps.astype(np.int64) + 1,
                                  self.destinations), flows.astype(np.int64))
        reb_cost = self.beta * float(flows @ self.edge_reb_steps)
        reward = self._pax_reward - reb_cost
        # The step's reward: the matching done before the action, minus rebalancing.
        info_step = {"rebalancing_flows": flows, "rebalancing_cost": reb_cost,
                     "step_matching_reward": self._pax_reward}
        self.time += 1
        self.idle = self.idle + self.incoming[self.time]
        self.incoming[self.time] = 0
        self._match()
        truncated = self.time >= self.episode_steps
        info = self._info()
        info.update(info_step)
        return self._observation(), float(reward), False, truncated, info

    # ------------------------------------------------------------------ internals

    def _applicable(self, action: Any) -> np.ndarray:
        try:
            f = np.asarray(action, dtype=float).reshape(-1)
        except (TypeError, ValueError) as err:
            raise InputError("the action must be a numeric array of edge flows.") from err
        if f.shape != (self.n_edges,):
            raise InputError(
                f"the action must hold {self.n_edges} edge flows (i != j, row-major), got "
                f"shape {np.shape(action)}."
            )
        if not np.all(np.isfinite(f)):
            raise InputError("the action contains non-finite flows.")
        f = np.floor(np.clip(f, 0.0, None) + 1e-9)
        out = np.bincount(self.origins, weights=f, minlength=self.n)
        over = out > self.idle
        if np.any(over):
            # More vehicles asked of a station than are idle: scale its flows down.
            ratio = np.where(over, self.idle / np.maximum(out, 1), 1.0)
            f = np.floor(f * ratio[self.origins] + 1e-9)
        return f

    def _match(self) -> None:
        t = self.time
        sc = self.scenario
        requests = self.demand[t]
        if self.matcher is None:
            served = match_requests(self.idle, requests, sc.prices[t])
        else:
            served = np.asarray(self.matcher(self), dtype=float)
            if served.shape != (self.n, self.n):
                raise InputError(f"the matcher must return ({self.n}, {self.n}) flows.")
            served = np.clip(np.floor(served + 1e-9), 0, requests)
            np.fill_diagonal(served, 0)
            out = served.sum(axis=1)
            if np.any(out > self.idle):
                raise InputError("the matcher serves more requests than there are idle vehicles.")
        served = served.astype(np.int64)
        self.last_served = served
        trip = sc.trip_steps[t]
        margin = sc.prices[t] - trip * self.beta
        self._pax_reward = max(0.0, float((served * margin).sum()))
        self.idle = self.idle - served.sum(axis=1)
        ii, jj = np.nonzero(served)
        np.add.at(self.incoming, (t + trip[ii, jj] + 1, jj), served[ii, jj])
        self._last_match = {
            "served": int(served.sum()),
            "requests": int(requests.sum()),
            "revenue": float((served * sc.prices[t]).sum()),
        }

    def _observation(self) -> np.ndarray:
        sc = self.scenario
        t = self.time
        k = np.arange(1, FORECAST_STEPS + 1)
        projected = self.idle[None, :] + self.incoming[t + k]
        value = (sc.rates[t + k] * sc.prices[t + k]).sum(axis=2)
        feats = np.concatenate([self.idle[None, :], projected, value], axis=0).T
        return feats.astype(np.float64) * FEATURE_SCALE

    def _info(self) -> dict[str, Any]:
        return {
            "time": self.time,
            "idle": self.idle.copy(),
            "matching_reward": self._pax_reward,
            "fleet": self.fleet_size(),
            **self._last_match,
        }

    # ------------------------------------------------------------------ helpers

    def fleet_size(self) -> int:
        """Vehicles idle or on their way (constant over an episode)."""
        return int(self.idle.sum() + self.incoming[self.time + 1 :].sum())

    def expected_requests(self, steps: Any) -> np.ndarray:
        """``(len(steps), n, n)`` Poisson rates at the steps ``self.time + steps``."""
        k = np.asarray(steps, dtype=np.int64)
        idx = np.clip(self.time + k, 0, self.scenario.n_steps - 1)
        return self.scenario.rates[idx]
