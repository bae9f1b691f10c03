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

City settings follow the paper's main table: demand ratio 9 at hour 19 and 4-minute
steps for NYC Brooklyn (14 stations), 2.5 at hour 8 and 3-minute steps for Shenzhen
downtown west (17 stations), ``beta = 0.5`` per vehicle-minute of travel (``0.5 *
step_minutes`` per step), 20 steps per episode. By default one step length serves both
collection and evaluation; an experiment budget's ``train_step "research"``
(:func:`train_step_minutes`) collects the datasets and trains SAC at 3-minute steps in
every city, as the published research code does, while evaluation keeps the city's own
step. The step is recorded in every dataset's metadata.

Any other city in the same file format loads by path with its own settings::

    load_scenario(path="scenario_porto.json", name="porto", demand_ratio=1.0, hour=8,
                  step_minutes=3, beta_per_minute=0.1)

or once registered (``register_city(CitySettings(...))``) by name; a
:class:`CitySettings` is accepted in place of a name too.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ohio_opt.errors import InputError

__all__ = ["CitySettings", "Scenario", "CITIES", "load_scenario", "register_city",
           "scenario_path", "city_name"]

EPISODE_STEPS = 20
"""Decision steps per episode (the paper's setting)."""
BETA_PER_MINUTE = 0.5
"""Operating cost per vehicle-minute of travel of the packaged cities: ``beta = 0.5 *
step_minutes`` per step."""


@dataclass(frozen=True)
class CitySettings:
    """The settings of one city's experiment."""

    name: str
    """Short name used on the command line and in dataset metadata."""
    file: str
    """Scenario file: a name inside the package's ``data`` folder, or a path."""
    demand_ratio: float
    """Scale of the recorded request rates."""
    hour: int
    """Scenario hour: start of the episode, of ``rebTime`` and of ``totalAcc``."""
    step_minutes: int = 3
    """Minutes per decision step."""
    episode_steps: int = EPISODE_STEPS
    """Decision steps per episode."""
    beta_per_minute: float = BETA_PER_MINUTE
    """Operating cost per vehicle-minute of travel (the research code calibrates 0.5 for
    NYC and Shenzhen, 0.1 for Porto and Rome, 0.2 for San Francisco)."""

    @property
    def beta(self) -> float:
        """Operating cost per vehicle and step of travel."""
        return self.beta_per_minute * self.step_minutes

    def validate(self) -> CitySettings:
        """``self`` when every setting is usable; an ``InputError`` that names the bad one."""
        if not (isinstance(self.step_minutes, int | np.integer) and self.step_minutes >= 1):
            raise InputError(
                f"step_minutes must be a positive integer, got {self.step_minutes!r}.")
        if not (isinstance(self.episode_steps, int | np.integer) and self.episode_steps >= 1):
            raise InputError(
                f"episode_steps must be a positive integer, got {self.episode_steps!r}.")
        if not (isinstance(self.hour, int | np.integer) and 0 <= self.hour):
            raise InputError(f"hour must be a non-negative integer, got {self.hour!r}.")
        for key, lowest, word in (("demand_ratio", 1e-300, "positive"),
                                  ("beta_per_minute", 0.0, "non-negative")):
            value = getattr(self, key)
            if not (isinstance(value, int | float | np.number) and np.isfinite(value)
                    and value >= lowest):
                raise InputError(f"{key} must be a {word} number, got {value!r}.")
        return self

    def to_json(self) -> dict[str, Any]:
        """The settings as JSON-safe values (for dataset metadata)."""
        return {"name": str(self.name), "file": str(self.file),
                "demand_ratio": float(self.demand_ratio), "hour": int(self.hour),
                "step_minutes": int(self.step_minutes),
                "episode_steps": int(self.episode_steps),
                "beta_per_minute": float(self.beta_per_minute), "beta": float(self.beta)}


CITIES: dict[str, CitySettings] = {
    "nyc_brooklyn": CitySettings(
        "nyc_brooklyn", "scenario_nyc_brooklyn.json", 9.0, 19, step_minutes=4
    ),
    "shenzhen_downtown_west": CitySettings(
        "shenzhen_downtown_west", "scenario_shenzhen_downtown_west.json", 2.5, 8,
        step_minutes=3,
    ),
}
"""The packaged cities, and those added with :func:`register_city`."""
_PACKAGED = frozenset(CITIES)


def register_city(settings: CitySettings, *, replace_existing: bool = False) -> CitySettings:
    """Add a city to :data:`CITIES` so that every function taking a city name accepts it.

    ``settings.file`` is the scenario file's path (checked here). The packaged cities
    cannot be replaced; another registered name only with ``replace_existing=True``.
    """
    if not isinstance(settings, CitySettings):
        raise InputError(f"register_city takes a CitySettings, got {type(settings).__name__}.")
    settings.validate()
    if settings.name in _PACKAGED or (settings.name in CITIES and not replace_existing):
        raise InputError(
            f"the city {settings.name!r} is already registered; choose another name"
            + ("" if settings.name in _PACKAGED else " or pass replace_existing=True") + ".")
    if not _file_of(settings).is_file():
        raise InputError(f"the scenario file {settings.file!r} of {settings.name!r} does not "
                         "exist; give its path.")
    CITIES[settings.name] = settings
    return settings


def _file_of(settings: CitySettings) -> Path:
    if settings.name in _PACKAGED and CITIES[settings.name].file == settings.file:
        ref = resources.files("ohio_opt.problems.vehicle_routing") / "data" / settings.file
        return Path(str(ref))
    return Path(settings.file)


def scenario_path(city: str | CitySettings) -> Path:
    """Path of a city's scenario file (shipped with the package for the packaged cities)."""
    return _file_of(city if isinstance(city, CitySettings) else _city(city))


def city_name(city: Any) -> str:
    """The name of a city given as a name, a :class:`CitySettings` or a :class:`Scenario`."""
    if isinstance(city, Scenario):
        return city.settings.name
    if isinstance(city, CitySettings):
        return city.name
    if isinstance(city, str):
        return city
    raise InputError(
        f"a city is a name, a CitySettings or a Scenario, got {type(city).__name__}.")


def _city(city: str) -> CitySettings:
    if not isinstance(city, str):
        raise InputError(
            f"a city is a name, a CitySettings or a Scenario, got {type(city).__name__}.")
    if city not in CITIES:
        raise InputError(
            f"unknown city {city!r}; choose one of {sorted(CITIES)}, register it with "
            "register_city(CitySettings(...)), or load its file with "
            "load_scenario(path=FILE, name=..., demand_ratio=..., hour=...).")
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
    """What was read: ``source`` (file name), ``records``, ``path``, ``sha256``, ``settings``."""
    reb_minutes: np.ndarray | None = None
    """``(n, n)`` rebalancing times in minutes at the scenario hour (before rounding to
    steps); None where the scenario was built without them (then :attr:`reb_steps`)."""

    @property
    def pickup_minutes(self) -> np.ndarray:
        """``(n, n)`` travel time between stations in minutes (DTV's pickup times)."""
        if self.reb_minutes is not None:
            return self.reb_minutes
        return self.reb_steps * float(self.settings.step_minutes)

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
    city: str | CitySettings | None = None, *, path: str | Path | None = None,
    **overrides: Any
) -> Scenario:
    """Read a city's scenario file and aggregate it to decision steps.

    Parameters
    ----------
    city : str or CitySettings, optional
        A key of :data:`CITIES` (the packaged cities and those registered with
        :func:`register_city`) or settings given directly. Leave it out to load a file by
        ``path`` with its own settings.
    path : path, optional
        A scenario file to read. With a city it replaces the city's file; without one it
        loads the file with ``name`` (default: the file's stem), ``demand_ratio``
        (default 1) and ``hour`` (required) and the other settings' defaults.
    **overrides
        Fields of :class:`CitySettings` to set (``step_minutes=3``, ``demand_ratio=...``,
        ``beta_per_minute=...``).

    Returns
    -------
    Scenario
        Its ``meta`` records the file's path, SHA-256 checksum and the settings.
    """
    fields = CitySettings.__dataclass_fields__
    bad = [k for k in overrides if k not in fields or k == "file"]
    if bad:
        raise InputError(
            f"unknown city settings {bad}; choose from "
            f"{[f for f in fields if f != 'file']} (give the file as path=).")
    if city is None:
        if path is None:
            raise InputError("give a city name, a CitySettings, or a scenario file path=.")
        if "hour" not in overrides:
            raise InputError(
                "loading a scenario file by path needs its hour=: the episode's start, "
                "and the hour of its rebTime and totalAcc records.")
        overrides.setdefault("name", Path(path).stem)
        overrides.setdefault("demand_ratio", 1.0)
        settings = CitySettings(file=str(path), **overrides)
    else:
        base = city if isinstance(city, CitySettings) else _city(city)
        settings = replace(base, **overrides)
        if path is not None:
            settings = replace(settings, file=str(path))
    settings.validate()
    file = _file_of(settings)
    try:
        raw = file.read_bytes()
        data = json.loads(raw)
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read the scenario file {file}: {err}") from err
    if not isinstance(data, dict):
        raise InputError(f"scenario file {file} does not hold a JSON object.")
    missing = [k for k in ("nlat", "nlon", "demand", "totalAcc", "rebTime") if k not in data]
    if missing:
        raise InputError(f"scenario file {file} lacks the fields {missing}.")
    sc = _aggregate(data, settings, str(file))
    sc.meta.update({"path": str(file.resolve()), "sha256": hashlib.sha256(raw).hexdigest(),
                    "settings": settings.to_json()})
    return sc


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
        reb_minutes=np.where(off, reb, 0.0),
    )


#: ``train_step`` choices: the minutes per decision step of the datasets the offline
#: learners train on and of the city SAC trains in. ``"evaluation"`` the city's own (4 in
#: NYC, 3 in Shenzhen: the step every cell is evaluated at); ``"research"`` 3 in every city,
#: as the research code trains (its dataset script fixes 3-minute steps whatever the city,
#: its SAC trains at its 3-minute default; its tests run NYC at 4).
TRAIN_STEPS = ("evaluation", "research")
RESEARCH_TRAIN_STEP_MINUTES = 3
#: OHIO datasets' transition rewards (``agents.ohio_dataset``'s ``reward``, the presets'
#: ``ohio_reward``): the env's step profit ``pax(t) - reb(t)``, or the research code's
#: ``pax(t+1) - reb(t)`` (``agents.research_rewards``).
REWARDS = ("step", "research")
#: Choices of the OHIO CQL (``agents.AgentSettings.ohio_cql``, the presets' ``ohio_cql``):
#: the research code's (``agents.OHIO_CQL_OVERRIDES``), the default, or ours
#: (``agents.OURS_OHIO_CQL_OVERRIDES``).
OHIO_CQLS = ("research", "ours")


def train_step_minutes(city: str | CitySettings, budget: Mapping[str, Any]) -> int:
    """Minutes per step of ``city``'s (a name of :data:`CITIES` or a :class:`CitySettings`)
    datasets and online training under an experiment budget's ``train_step``
    (:data:`TRAIN_STEPS`; ``"evaluation"`` where the budget does not say)."""
    if not isinstance(budget, Mapping):
        raise InputError(f"budget must be a mapping of budget keys (an experiment's "
                         f"context.budget), got {type(budget).__name__}.")
    settings = city if isinstance(city, CitySettings) else _city(city)
    choice = str(budget.get("train_step", "evaluation"))
    if choice not in TRAIN_STEPS:
        raise InputError(f"train_step must be one of {', '.join(TRAIN_STEPS)}; got "
                         f"{choice!r}.")
    return (RESEARCH_TRAIN_STEP_MINUTES if choice == "research"
            else int(settings.step_minutes))
