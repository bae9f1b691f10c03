"""Scenario files of the mobility-on-demand experiments and the paper's city settings.

A scenario JSON (``nlat``, ``nlon``, ``demand``, ``totalAcc``, ``rebTime``,
``topology_graph``) describes ``nlat * nlon`` stations on a complete digraph:

- ``demand`` records carry a minute time stamp, an origin-destination pair, a per-minute
  request rate, a travel time in minutes and a price. They are aggregated per time step
  of ``step_minutes``: the Poisson rate of a pair is ``demand_ratio`` times the rates
  summed over the step; its price is the rate-weighted mean price; its trip time is
  ``max(1, round(weighted mean travel time / step_minutes))`` steps.
- ``rebTime`` (minutes) is read at the scenario hour only and held for the episode:
  ``max(1, round(reb_time / step_minutes))`` steps.
- ``totalAcc`` at the scenario hour is split evenly over the stations,
  ``int(totalAcc / stations)`` each (1,498 vehicles in NYC Brooklyn, 1,768 in Shenzhen).
- ``topology_graph`` serves only as the GNN's edge list; vehicles move on the complete
  graph.

City settings follow the published research code: demand ratio 9
at hour 19 for NYC Brooklyn (14 stations), 2.5 at hour 8 for Shenzhen downtown west (17
stations), ``beta = 0.5 * step_minutes`` per step of travel, 20 steps per episode. The
research code collects data with 3-minute steps in both cities and tests NYC with
4-minute steps; here one step length (3 minutes by default) serves both collection and
evaluation, and ``step_minutes=4`` gives the code's NYC test setting.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ohio_opt.errors import InputError

__all__ = ["CitySettings", "Scenario", "CITIES", "load_scenario", "scenario_path"]

EPISODE_STEPS = 20
"""Decision steps per episode (the paper's setting)."""
BETA_PER_MINUTE = 0.5
"""Operating cost per vehicle-minute of travel: ``beta = 0.5 * step_minutes`` per step."""


@dataclass(frozen=True)
class CitySettings:
    """The settings of one city's experiment."""

    name: str
    """Short name used on the command line and in dataset metadata."""
    file: str
    """Scenario file inside the package's ``data`` folder."""
    demand_ratio: float
    """Scale of the recorded request rates."""
    hour: int
    """Scenario hour: start of the episode, of ``rebTime`` and of ``totalAcc``."""
    step_minutes: int = 3
    """Minutes per decision step."""
    episode_steps: int = EPISODE_STEPS
    """Decision steps per episode."""

    @property
    def beta(self) -> float:
        """Operating cost per vehicle and step of travel."""
        return BETA_PER_MINUTE * self.step_minutes


CITIES: dict[str, CitySettings] = {
    "nyc_brooklyn": CitySettings("nyc_brooklyn", "scenario_nyc_brooklyn.json", 9.0, 19),
    "shenzhen_downtown_west": CitySettings(
        "shenzhen_downtown_west", "scenario_shenzhen_downtown_west.json", 2.5, 8
    ),
}


def scenario_path(city: str) -> Path:
    """Path of a city's scenario file shipped with the package."""
    settings = _city(city)
    ref = resources.files("ohio_opt.problems.vehicle_routing") / "data" / settings.file
    return Path(str(ref))


def _city(city: str) -> CitySettings:
    if city not in CITIES:
        raise InputError(f"unknown city {city!r}; choose one of {sorted(CITIES)}.")
    return CITIES[city]


@dataclass(frozen=True, eq=False)
class Scenario:
    """A city's scenario aggregated to decision steps; arrays indexed ``[step, i, j]``.

    Steps count from the scenario hour; the arrays cover every step the file has data
    for, which includes the forecast window past the episode end.
    """

    settings: CitySettings
    """The city settings the scenario was aggregated with."""
    rates: np.ndarray
    """``(steps, n, n)`` Poisson rate of requests per step (``demand_ratio`` applied)."""
    prices: np.ndarray
    """``(steps, n, n)`` rate-weighted mean price (0 where no request is recorded)."""
    trip_steps: np.ndarray
    """``(steps, n, n)`` int trip times in steps (at least 1)."""
    reb_steps: np.ndarray
    """``(n, n)`` int rebalancing times in steps (at least 1 off the diagonal, 0 on it)."""
    fleet: np.ndarray
    """``(n,)`` int vehicles per station at the start of an episode."""
    topology: np.ndarray
    """``(2, m)`` int edges of the GNN graph (``topology_graph``), as (source, target)."""
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_regions(self) -> int:
        return int(self.fleet.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.rates.shape[0])

    @property
    def beta(self) -> float:
        return self.settings.beta

    @property
    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Origins and destinations of the rebalancing edges (all ``i != j``, row-major)."""
        n = self.n_regions
        ii, jj = np.nonzero(~np.eye(n, dtype=bool))
        return ii, jj

    @property
    def adjacency(self) -> np.ndarray:
        """``(n, n)`` GNN adjacency from ``topology_graph``: ``[j, i] = 1`` for an edge i -> j."""
        a = np.zeros((self.n_regions, self.n_regions))
        a[self.topology[1], self.topology[0]] = 1.0
        return a

    @property
    def edge_reb_steps(self) -> np.ndarray:
        """``(E,)`` rebalancing time of every edge, in the order of :attr:`edges`."""
        ii, jj = self.edges
        return self.reb_steps[ii, jj].astype(float)


def load_scenario(
    city: str = "nyc_brooklyn", *, path: str | Path | None = None, **overrides: Any
) -> Scenario:
    """Read a city's scenario file and aggregate it to decision steps.

    Parameters
    ----------
    city : str
        A key of :data:`CITIES`.
    path : path, optional
        A scenario file to read instead of the packaged one.
    **overrides
        Fields of :class:`CitySettings` to change (``step_minutes=4``, ``demand_ratio=...``).

    Returns
    -------
    Scenario
    """
    settings = _city(city)
    bad = [k for k in overrides if k not in CitySettings.__dataclass_fields__]
    if bad:
        raise InputError(
            f"unknown city settings {bad}; choose from {list(CitySettings.__dataclass_fields__)}."
        )
    settings = replace(settings, **overrides)
    if not (isinstance(settings.step_minutes, int) and settings.step_minutes >= 1):
        raise InputError(f"step_minutes must be a positive integer, got {settings.step_minutes!r}.")
    if not settings.demand_ratio > 0:
        raise InputError(f"demand_ratio must be positive, got {settings.demand_ratio!r}.")
    file = Path(path) if path is not None else scenario_path(city)
    try:
        data = json.loads(file.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise InputError(f"cannot read the scenario file {file}: {err}") from err
    missing = [k for k in ("nlat", "nlon", "demand", "totalAcc", "rebTime") if k not in data]
    if missing:
        raise InputError(f"scenario file {file} lacks the fields {missing}.")
    return _aggregate(data, settings, str(file))


def _aggregate(data: dict[str, Any], settings: CitySettings, source: str) -> Scenario:
    n = int(data["nlat"]) * int(data["nlon"])
    dt = settings.step_minutes
    start = settings.hour * 60
    rec = data["demand"]
    t = np.array([r["time_stamp"] for r in rec], dtype=np.int64)
    o = np.array([r["origin"] for r in rec], dtype=np.int64)
    d = np.array([r["destination"] for r in rec], dtype=np.int64)
    v = np.array([r["demand"] for r in rec], dtype=float) * settings.demand_ratio
    tt = np.array([r["travel_time"] for r in rec], dtype=float)
    price = np.array([r["price"] for r in rec], dtype=float)
    keep = (t >= start) & (o != d) & (o < n) & (d < n)
    if not keep.any():
        raise InputError(
            f"scenario {source} has no requests between stations after hour {settings.hour}."
        )
    t, o, d, v, tt, price = t[keep], o[keep], d[keep], v[keep], tt[keep], price[keep]
    step = (t - start) // dt
    steps = int(step.max()) + 1
    rates = np.zeros((steps, n, n))
    rev = np.zeros((steps, n, n))
    busy = np.zeros((steps, n, n))
    np.add.at(rates, (step, o, d), v)
    np.add.at(rev, (step, o, d), v * price)
    np.add.at(busy, (step, o, d), v * tt)
    has = rates > 0
    prices = np.divide(rev, rates, out=np.zeros_like(rev), where=has)
    mean_tt = np.divide(busy, rates, out=np.zeros_like(busy), where=has)
    trip_steps = np.maximum(1, np.rint(mean_tt / dt)).astype(np.int64)

    reb = np.zeros((n, n))
    seen = np.zeros((n, n), dtype=bool)
    for r in data["rebTime"]:
        if int(r["time_stamp"]) == settings.hour and r["origin"] < n and r["destination"] < n:
            reb[r["origin"], r["destination"]] = float(r["reb_time"])
            seen[r["origin"], r["destination"]] = True
    off = ~np.eye(n, dtype=bool)
    if not seen[off].all():
        raise InputError(
            f"scenario {source} lacks rebalancing times at hour {settings.hour} for "
            f"{int((~seen[off]).sum())} station pairs."
        )
    reb_steps = np.where(off, np.maximum(1, np.rint(reb / dt)), 0).astype(np.int64)

    acc = {int(a["hour"]): int(a["acc"]) for a in data["totalAcc"]}
    if settings.hour not in acc:
        raise InputError(
            f"scenario {source} has no fleet size (totalAcc) for hour {settings.hour}; it "
            f"has hours {sorted(acc)}."
        )
    fleet = np.full(n, acc[settings.hour] // n, dtype=np.int64)

    topo = data.get("topology_graph", [])
    topology = np.array([[e["i"], e["j"]] for e in topo], dtype=np.int64).T.reshape(2, -1)
    return Scenario(
        settings=settings,
        rates=rates,
        prices=prices,
        trip_steps=trip_steps,
        reb_steps=reb_steps,
        fleet=fleet,
        topology=topology,
        meta={"source": Path(source).name, "records": int(keep.sum())},
    )
