"""Behaviour policies and the oracle, all with open solvers.

Every policy has ``act(env) -> flows`` (the ``(E,)`` rebalancing flows for the env's
current state, after matching) and ``reset(seed)``; ``last_goal`` holds the desired
distribution when the policy sets one, ``last_stays`` ``(n,)`` the vehicles an assignment
policy (INF, DTV) assigned to their own station at the last step (None for the others:
their rebalancing LP only moves vehicles).

- :class:`PROP`: goal proportional to the expected requests leaving each station over
  steps ``t+1 .. t+5``, then the rebalancing LP.
- :class:`DISP`: goal drawn from Dirichlet(1) per step, then the rebalancing LP.
- :class:`INF` (informed rebalancing): a region-level transportation problem over a
  forecast horizon ``H``. Station ``j`` expects ``D_j`` requests over ``t+1 .. t+H`` and
  ``S_j`` vehicles (idle now plus joining by ``t+H``); stations with ``S > D`` offer
  their idle surplus, stations with ``D > S`` ask for their deficit, and covering one unit
  of deficit at ``j`` is worth ``rho`` times the expected margin of a trip from ``j``
  (rate-weighted ``price - trip_steps * beta``) against ``beta * reb_time``. Solved as a
  min-cost flow with OR-Tools (costs rounded to cents). This is our region-level reading
  of the paper's vehicle-to-region assignment with horizon ``H`` and weight ``rho``
  (vehicles in one station are interchangeable, so the two coincide); defaults are the
  paper's grid-search picks (NYC ``H = 6, rho = 3``, Shenzhen ``H = 3, rho = 1``).
- :class:`DTV` (dynamic trip-vehicle assignment, as the paper's appendix states it): the
  idle vehicles are assigned to the open requests minimising the total pickup time
  (minutes between stations at the scenario hour; 0 within one), assigning all idle
  vehicles or all open requests, ``sum y = min(|V_idle|, |R_open|)``; a vehicle assigned
  to a request at another station moves there. Open requests are, by default, the
  requests expected over the next ``window_minutes = 15`` minutes (steps ``t+1 .. t+k``,
  ``k = max(1, round(15 / step_minutes))``: 4 steps in NYC, 5 in Shenzhen), rounded
  (``requests="forecast"``); ``steps=`` sets ``k`` directly. The other reading,
  ``requests="unserved"``, takes the current step's requests that the matching left
  unserved. The paper does not say which requests are open or over which window;
  measured on 30 episodes normalised by the 6-step oracle, the 15-minute forecast gives
  NYC 89.5 and Shenzhen 92.8 (paper 89.4 and 92.8), next step's forecast alone
  (``steps=1``) 84.9 and 86.5, three steps 90.2 / 90.5, six steps 84.1 / 92.2, and the
  unserved requests 73.3 / 86.3 (10 episodes). A region-level transportation problem
  (OR-Tools min-cost flow), equivalent to the vehicle-by-request assignment since
  vehicles (and requests) at one station are interchangeable.
- :class:`Oracle`: model-predictive control with perfect knowledge of the realised
  requests. At every step one LP on a time-expanded network plans passenger flows
  (``<=`` the realised requests), rebalancing flows and idle carry-over, with vehicles
  returning after their trip or move, maximising
  ``sum x (price - trip_steps * beta) - beta * sum r * reb_steps``; the first step's
  passenger flows replace the matching, its rebalancing flows are applied, and it
  re-plans (receding horizon). By default (``horizon=6``) it plans six steps ahead: the
  paper's "MPC-Oracle (T = 6)", the normaliser of its Table 4 (the raw INF returns of its
  grid search and the normalised INF scores imply its oracle's return); it is myopic
  (trips and moves longer than the horizon earn nothing after it), so a behaviour policy
  may beat it in an episode. ``horizon=None`` plans over the remaining steps of the
  episode, a stronger and slower reference that lowers every normalised score. The
  network matrix is totally unimodular, so HiGHS' simplex vertices are integral.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

from ohio_opt.errors import InputError
from ohio_opt.solvers import NetworkFlow, Status, solve_lp_auto

from .controller import RebalancingLP, apportion
from .env import VehicleRoutingEnv, match_requests
from .scenario import CitySettings, Scenario, city_name

__all__ = ["PROP", "DISP", "INF", "DTV", "Oracle", "planning_lp", "make_policy", "POLICIES",
           "INF_SETTINGS", "ORACLE_HORIZON", "DTV_REQUESTS", "DTV_WINDOW_MINUTES"]

log = logging.getLogger(__name__)

PROP_STEPS = 5
"""PROP's goal uses the expected requests over steps t+1 .. t+5."""
ORACLE_HORIZON: int | None = 6
"""Steps the oracle plans over by default (the paper's normaliser); None plans to the
episode end."""
DTV_REQUESTS = ("forecast", "unserved")
"""DTV's readings of "open requests"; the first is the default."""
DTV_WINDOW_MINUTES = 15.0
"""Minutes of expected requests that DTV's forecast reading counts as open."""
INF_SETTINGS: dict[str, tuple[int, float]] = {
    "nyc_brooklyn": (6, 3.0),
    "shenzhen_downtown_west": (3, 1.0),
}
"""(H, rho) of INF per city: the paper's grid-search choices."""


class _Policy:
    name = "policy"

    def __init__(self) -> None:
        self.last_goal: np.ndarray | None = None
        self.last_stays: np.ndarray | None = None
        self._lps: dict[int, RebalancingLP] = {}

    def reset(self, seed: int | None = None) -> None:
        self.last_goal = None
        self.last_stays = None

    def _lp(self, n: int) -> RebalancingLP:
        if n not in self._lps:
            self._lps[n] = RebalancingLP(n)
        return self._lps[n]

    def to_goal(self, env: VehicleRoutingEnv, weights: np.ndarray) -> np.ndarray:
        """The rebalancing LP's flows towards ``weights`` times the idle fleet."""
        goal = apportion(weights, int(env.idle.sum()))
        self.last_goal = goal
        flows, status = self._lp(env.n).solve(env.idle, goal, env.edge_reb_steps)
        if status is not Status.OPTIMAL:
            log.warning("%s: rebalancing LP %s at step %d; not rebalancing",
                        self.name, status.value, env.time)
        return flows

    def act(self, env: VehicleRoutingEnv) -> np.ndarray:
        raise InputError(f"{type(self).__name__} does not define act().")


class PROP(_Policy):
    """Goal proportional to the expected requests over the next ``steps`` steps."""

    name = "PROP"

    def __init__(self, steps: int = PROP_STEPS) -> None:
        super().__init__()
        self.steps = int(steps)

    def act(self, env: VehicleRoutingEnv) -> np.ndarray:
        d = env.expected_requests(np.arange(1, self.steps + 1)).sum(axis=(0, 2))
        return self.to_goal(env, d)


class DISP(_Policy):
    """Goal drawn from a flat Dirichlet at every step."""

    name = "DISP"

    def __init__(self, seed: int | None = None) -> None:
        super().__init__()
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def act(self, env: VehicleRoutingEnv) -> np.ndarray:
        return self.to_goal(env, self.rng.dirichlet(np.ones(env.n)))


def _edge_flows(env: VehicleRoutingEnv, matrix: np.ndarray) -> np.ndarray:
    return np.rint(matrix[env.origins, env.destinations]).clip(0, None)


class INF(_Policy):
    """Informed rebalancing: surplus-to-deficit transportation over a horizon ``H``."""

    name = "INF"

    def __init__(self, horizon: int = 6, rho: float = 3.0) -> None:
        super().__init__()
        if horizon < 1 or rho <= 0:
            raise InputError(f"INF needs horizon >= 1 and rho > 0, got {horizon}, {rho}.")
        self.horizon = int(horizon)
        self.rho = float(rho)

    def act(self, env: VehicleRoutingEnv) -> np.ndarray:
        """The flows; ``last_stays`` the idle vehicles not moved. The vehicle-to-region
        assignment this reads gives every idle vehicle a region (its own when that is
        worth most), so the vehicles it keeps at a station are those the flows leave."""
        flows = self._flows(env)
        out = np.bincount(env.origins, weights=flows, minlength=env.n)
        self.last_stays = np.clip(env.idle - out, 0, None).astype(float)
        return flows

    def _flows(self, env: VehicleRoutingEnv) -> np.ndarray:
        n = env.n
        k = np.arange(1, self.horizon + 1)
        rates = env.expected_requests(k)
        demand = rates.sum(axis=(0, 2))
        supply = env.idle + env.incoming[env.time + k].sum(axis=0)
        sc = env.scenario
        idx = np.clip(env.time + k, 0, sc.n_steps - 1)
        margin_pair = sc.prices[idx] - sc.trip_steps[idx] * env.beta
        w = rates.sum(axis=2)
        margin = np.divide((rates * margin_pair).sum(axis=(0, 2)), w.sum(axis=0),
                           out=np.zeros(n), where=w.sum(axis=0) > 0)
        surplus = np.minimum(env.idle, np.floor(np.clip(supply - demand, 0, None)))
        deficit = np.floor(np.clip(demand - supply, 0, None))
        if surplus.sum() == 0 or deficit.sum() == 0:
            return np.zeros(env.n_edges)
        # Nodes: 0..n-1 surplus side, n..2n-1 deficit side, 2n sink.
        oi, dj = env.origins, env.destinations
        value = np.round(env.beta * env.edge_reb_steps - self.rho * margin[dj], 2)
        tail = np.concatenate([oi, n + np.arange(n), np.arange(n)])
        head = np.concatenate([n + dj, np.full(n, 2 * n), np.full(n, 2 * n)])
        cost = np.concatenate([value, np.zeros(2 * n)])
        cap = np.concatenate([np.full(oi.size, np.inf), deficit, np.full(n, np.inf)])
        sup = np.concatenate([surplus, np.zeros(n), [-surplus.sum()]])
        res = NetworkFlow(tail, head, cost, sup, capacity=cap, num_nodes=2 * n + 1).solve()
        if res.status is not Status.OPTIMAL:
            log.warning("INF: transportation problem %s; not rebalancing", res.status.value)
            return np.zeros(env.n_edges)
        return np.rint(res.flow[: oi.size]).clip(0, None)


class DTV(_Policy):
    """Assignment of the idle vehicles to the open requests, minimising pickup time.

    Parameters
    ----------
    requests : {"forecast", "unserved"}
        The open requests: the expected requests over the next steps (rounded), or the
        current step's requests the matching left unserved.
    window_minutes : float
        The forecast reading's window: steps ``t+1 .. t+k`` with ``k = max(1,
        round(window_minutes / step_minutes))`` of the env's city.
    steps : int, optional
        ``k`` itself (``steps=1``: next step's expected requests only); overrides
        ``window_minutes``.
    """

    name = "DTV"

    def __init__(self, requests: str = DTV_REQUESTS[0], *,
                 window_minutes: float = DTV_WINDOW_MINUTES, steps: int | None = None
                 ) -> None:
        super().__init__()
        if requests not in DTV_REQUESTS:
            raise InputError(f"DTV's requests must be one of {DTV_REQUESTS}, got {requests!r}.")
        if not (isinstance(window_minutes, int | float) and np.isfinite(window_minutes)
                and window_minutes > 0):
            raise InputError(
                f"DTV's window_minutes must be a positive number, got {window_minutes!r}.")
        if steps is not None and not (isinstance(steps, int | np.integer) and steps >= 1):
            raise InputError(f"DTV's steps must be a positive integer or None, got {steps!r}.")
        self.requests = requests
        self.window_minutes = float(window_minutes)
        self.steps = None if steps is None else int(steps)

    def forecast_steps(self, env: VehicleRoutingEnv) -> int:
        """``k``: the steps of expected requests the forecast reading counts in ``env``."""
        if self.steps is not None:
            return self.steps
        return max(1, round(self.window_minutes / env.scenario.settings.step_minutes))

    def open_requests(self, env: VehicleRoutingEnv) -> np.ndarray:
        """``(n,)`` open requests per station (origin) for the current state."""
        if self.requests == "unserved":
            return (env.demand[env.time] - env.last_served).sum(axis=1).astype(float)
        k = np.arange(1, self.forecast_steps(env) + 1)
        return np.rint(env.expected_requests(k).sum(axis=(0, 2)))

    def act(self, env: VehicleRoutingEnv) -> np.ndarray:
        """The flows; ``last_stays`` the vehicles assigned to open requests at their own
        station (the assignment's diagonal; surplus vehicles left idle are not counted)."""
        n = env.n
        self.last_stays = np.zeros(n)
        need = self.open_requests(env)
        supply = env.idle.astype(float)
        if need.sum() == 0 or supply.sum() == 0:
            return np.zeros(env.n_edges)
        # Surplus vehicles stay put; requests beyond the idle fleet go to a zero-cost dummy
        # supplier, so exactly min(|V_idle|, |R_open|) are assigned.
        cost = np.round(np.asarray(env.scenario.pickup_minutes, dtype=float), 2)
        gap = need.sum() - supply.sum()
        if gap > 0:
            cost, supply = np.vstack([cost, np.zeros((1, n))]), np.append(supply, gap)
        res = NetworkFlow.transportation(cost, supply, need).solve()
        if res.status is not Status.OPTIMAL:
            log.warning("DTV: assignment %s; not rebalancing", res.status.value)
            return np.zeros(env.n_edges)
        flows = res.flow.reshape(cost.shape)[:n, :n]
        self.last_stays = np.rint(np.diag(flows)).clip(0, None)
        return _edge_flows(env, flows)


class Oracle(_Policy):
    """Receding-horizon time-expanded LP with the realised requests (see module doc).

    Use it as both the env's ``matcher`` and the policy::

        oracle = Oracle()
        env = VehicleRoutingEnv(city, matcher=oracle.matcher)
    """

    name = "oracle"

    def __init__(self, horizon: int | None = ORACLE_HORIZON) -> None:
        super().__init__()
        if horizon is not None and horizon < 1:
            raise InputError(f"the oracle's horizon must be >= 1 or None, got {horizon}.")
        self.horizon = None if horizon is None else int(horizon)
        self._planned: np.ndarray | None = None
        self._planned_at: int | None = None

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self._planned = None
        self._planned_at = None

    def matcher(self, env: VehicleRoutingEnv) -> np.ndarray:
        pax, reb = self.plan(env)
        self._planned, self._planned_at = reb, env.time
        return pax

    def act(self, env: VehicleRoutingEnv) -> np.ndarray:
        if self._planned is None or self._planned_at != env.time:
            raise InputError(
                "the oracle plans matching and rebalancing together: create the env with "
                "matcher=oracle.matcher."
            )
        # Flows planned before matching stay feasible: the matching applied is the plan's.
        return np.minimum(self._planned, np.repeat(env.idle, env.n - 1))

    def plan(self, env: VehicleRoutingEnv) -> tuple[np.ndarray, np.ndarray]:
        """First-step passenger flows ``(n, n)`` and rebalancing flows ``(E,)``."""
        n, t, sc = env.n, env.time, env.scenario
        left = env.episode_steps - t
        H = max(1, left if self.horizon is None else min(self.horizon, left))
        oi, dj = env.origins, env.destinations
        E = oi.size
        steps = slice(t, t + H)
        cost, A, b, ub = planning_lp(
            env.idle, env.incoming[t + 1 : t + H], sc.trip_steps[steps][:, oi, dj],
            sc.prices[steps][:, oi, dj], env.demand[steps][:, oi, dj],
            env.edge_reb_steps, env.beta, oi, dj,
        )
        res = solve_lp_auto(cost, A_eq=A, b_eq=b, lb=0.0, ub=ub, network=False)
        if res.status is not Status.OPTIMAL:
            log.warning("oracle: planning LP %s at step %d; falling back to matching only",
                        res.status.value, t)
            return match_requests(env.idle, env.demand[t], sc.prices[t]), np.zeros(E)
        x = np.rint(np.clip(res.x, 0, None))
        pax = np.zeros((n, n))
        pax[oi, dj] = x[:E]
        return pax, x[E : 2 * E]


def planning_lp(idle: np.ndarray, incoming: np.ndarray, trip_steps: np.ndarray,
                prices: np.ndarray, requests: np.ndarray, reb_steps: np.ndarray, beta: float,
                origins: np.ndarray, destinations: np.ndarray
                ) -> tuple[np.ndarray, sp.csr_matrix, np.ndarray, np.ndarray]:
    """The oracle's time-expanded LP ``min c x  s.t.  A x = b, 0 <= x <= ub`` over ``H`` steps.

    Parameters
    ----------
    idle : (n,)
        Idle vehicles at the first step.
    incoming : (H - 1, n)
        Vehicles joining each station at steps 1 .. H-1 (already under way).
    trip_steps, prices, requests : (H, E)
        Per step and edge ``origins[e] -> destinations[e]``: trip duration in steps, price
        and realised requests.
    reb_steps : (E,)
        Rebalancing duration in steps per edge.
    beta : float
        Cost per vehicle-step of driving.

    Columns per step ``k``: passenger flows (``E``, ``<= requests``), rebalancing flows
    (``E``) and idle carry-over (``n``); one flow-conservation row per (step, station).
    A vehicle leaving at ``k`` arrives at ``k + duration + 1``; arrivals past the horizon
    leave the network. The matrix has one ``+1`` and at most one ``-1`` per column (a
    network matrix, so simplex vertices are integral).
    """
    H, E = trip_steps.shape
    n = idle.size
    if incoming.shape != (H - 1, n) or prices.shape != (H, E) or requests.shape != (H, E):
        raise InputError(
            f"planning_lp needs incoming ({H - 1}, {n}) and prices, requests ({H}, {E}); "
            f"got {incoming.shape}, {prices.shape}, {requests.shape}."
        )
    per_step = 2 * E + n
    ncol = H * per_step
    cost = np.zeros(ncol)
    ub = np.full(ncol, np.inf)
    reb_dur = np.asarray(reb_steps).astype(np.int64)
    stations = np.arange(n)
    rows, cols, vals = [], [], []
    for k in range(H):
        base = k * per_step
        pax_c = base + np.arange(E)
        reb_c = base + E + np.arange(E)
        stay_c = base + 2 * E + stations
        cost[pax_c] = -(prices[k] - trip_steps[k] * beta)
        ub[pax_c] = requests[k]
        cost[reb_c] = beta * reb_steps
        # Leaving node (k, i): +1; arriving at (k + tau + 1, j) inside the horizon: -1.
        for c, origin, dest, dur in (
            (pax_c, origins, destinations, np.asarray(trip_steps[k]).astype(np.int64)),
            (reb_c, origins, destinations, reb_dur),
            (stay_c, stations, stations, np.zeros(n, dtype=np.int64)),
        ):
            rows.append(k * n + origin)
            cols.append(c)
            vals.append(np.ones(c.size))
            arrive = k + dur + 1
            inside = arrive < H
            rows.append(arrive[inside] * n + dest[inside])
            cols.append(c[inside])
            vals.append(-np.ones(int(inside.sum())))
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(H * n, ncol))
    b = np.concatenate([np.asarray(idle, dtype=float), np.asarray(incoming, float).ravel()])
    return cost, A, b, ub


POLICIES = ("INF", "DTV", "PROP", "DISP")


def make_policy(name: str, city: str | CitySettings | Scenario, *, seed: int | None = None
                ) -> _Policy:
    """A behaviour policy (or ``"oracle"``, the 6-step one) with the city's settings.

    ``city`` is a name, a :class:`CitySettings` or a :class:`Scenario`; INF takes the
    city's ``(H, rho)`` from :data:`INF_SETTINGS` (``(6, 3)`` for a city not listed).
    """
    city = city_name(city)
    if name == "PROP":
        return PROP()
    if name == "DISP":
        return DISP(seed)
    if name == "INF":
        h, rho = INF_SETTINGS.get(city, (6, 3.0))
        return INF(h, rho)
    if name == "DTV":
        return DTV()
    if name == "oracle":
        return Oracle()
    raise InputError(f"unknown policy {name!r}; choose one of {[*POLICIES, 'oracle']}.")
