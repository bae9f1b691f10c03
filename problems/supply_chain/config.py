"""Settings of the supply-chain domain: one warehouse (node 0) and ``n_stores`` stores.

The numbers are the paper's appendix tables (1W3S, 1W10S) and the transfer setting
1W10S-CAP (store capacities 15 -> 10). Each setting comes in two variants (``variant``):
``"research_code"`` (the default), the environment of the paper's research code, which
produced the paper's Table 5, and ``"paper_text"``, the environment as the paper's text
describes it. The package docstring lists where they differ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ohio_opt.errors import InputError

__all__ = ["SupplyChainConfig", "CONFIGS", "VARIANTS", "get_config", "expected_floor_uniform",
           "seasonal_mean"]

VARIANTS = ("research_code", "paper_text")
"""The environment variants: the research code's (default) and the paper text's."""


def _vector(x: Any, n: int, name: str) -> tuple[float, ...]:
    arr = np.broadcast_to(np.asarray(x, dtype=float), (n,))
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite, got {x!r}.")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class SupplyChainConfig:
    """One supply-chain setting. Vectors over stores have ``n_stores`` entries; vectors over
    nodes have ``n_stores + 1`` (the warehouse first).
    """

    name: str
    """Label, e.g. ``"1W3S"``."""
    n_stores: int
    """Number of stores (the warehouse is node 0, stores are nodes 1..n_stores)."""
    demand_max: tuple[float, ...]
    """``d_max`` per store: peak of the seasonal demand."""
    demand_frequency: tuple[float, ...]
    """``f`` per store: cycles of the cosine per episode."""
    demand_phase: tuple[float, ...]
    """``r`` per store: phase shift of the cosine."""
    demand_noise: float = 2.0
    """``d_var``. ``"research_code"``: an integer ``k`` uniform in ``{-d_var, ..., d_var - 1}``
    is added before rounding; ``"paper_text"``: ``U(0, d_var)`` before the floor."""
    storage_capacity: tuple[float, ...] = ()
    """Per node. ``"research_code"``: stock above it after sales is kept and charged the
    capacity-violation cost per unit and step (soft); ``"paper_text"``: stock above it after
    arrivals is discarded at that cost."""
    storage_cost: tuple[float, ...] = ()
    """Per node, per unit held: on the stock after sales and shipping (``"research_code"``),
    or at the end of the step, arrivals included (``"paper_text"``)."""
    production_cost: float = 5.0
    """Per unit produced."""
    production_capacity: float = 25.0
    """Largest production per step (orders beyond it are clipped)."""
    transport_cost: float = 0.5
    """Per unit shipped on any warehouse-store edge."""
    price: float = 15.0
    """Revenue per unit sold."""
    backorder_cost: float = 1.5
    """Per unit of unmet demand carried to the next step (1W3S: 1 in the research code, 1.5 in
    the paper's table)."""
    capacity_violation_cost: float = 22.5
    """Per unit above a storage capacity (the code's 1.5 x price; paper silent)."""
    unshippable_penalty: float = 6.0
    """Per unit ordered beyond the warehouse stock: the research code's 6 (the default; its
    environment subtracts it from every step's reward, so the paper's Table 5 includes it),
    0 in the ``"paper_text"`` variant (the paper names no such cost). The units are the
    requested shipments' total (non-negative, before rounding to integers) less the
    warehouse's stock; a policy that respects the stock (the LP, MPC, the heuristics) never
    pays it, an end-to-end agent can."""
    initial_inventory: tuple[float, ...] = ()
    """Per node at reset (the code's 10 per 1W3S store, 5 per 1W10S store; warehouse 0)."""
    episode_length: int = 30
    """``T``: steps per episode. The demand's cosine has period ``T + 1`` over steps
    ``1..T`` (``"research_code"``) or period ``T`` over steps ``0..T-1`` (``"paper_text"``)."""
    travel_time: int = 1
    """Steps from shipping to arrival (the paper's 1; the only value supported)."""
    production_time: int = 1
    """Steps from ordering production to stock (the paper's 1; the only value supported)."""
    forecast_steps: int = 10
    """Steps of expected demand in each store's observation (the code's 10)."""
    variant: str = "research_code"
    """``"research_code"`` (the environment of the paper's numbers) or ``"paper_text"``."""
    extra: dict[str, Any] = field(default_factory=dict, compare=False)
    """Free-form notes recorded into dataset metadata."""

    def __post_init__(self) -> None:
        n = self.n_stores
        if self.variant not in VARIANTS:
            raise InputError(f"variant must be one of {VARIANTS}, got {self.variant!r}.")
        if not (isinstance(n, int) and n >= 1):
            raise InputError(f"n_stores must be a positive integer, got {n!r}.")
        for name in ("demand_max", "demand_frequency", "demand_phase"):
            object.__setattr__(self, name, _vector(getattr(self, name), n, name))
        for name in ("storage_capacity", "storage_cost", "initial_inventory"):
            value = getattr(self, name)
            if len(value) not in (1, n + 1):
                raise InputError(
                    f"{name} needs {n + 1} entries (warehouse first, then {n} stores), "
                    f"got {len(value)}."
                )
            object.__setattr__(self, name, _vector(value, n + 1, name))
        if self.travel_time != 1 or self.production_time != 1:
            raise InputError(
                "travel_time and production_time must be 1 (the paper's settings): with longer "
                "delays the store inventory on arrival depends on unknown demand and the "
                f"low-level LP is no longer exact; got {self.travel_time}, {self.production_time}."
            )
        if not (isinstance(self.episode_length, int) and self.episode_length >= 2):
            raise InputError(f"episode_length must be an integer >= 2, got {self.episode_length}.")
        if any(c <= 0 for c in self.storage_capacity) or self.production_capacity <= 0:
            raise InputError("capacities must be positive.")
        if any(i < 0 or i > c for i, c in zip(self.initial_inventory, self.storage_capacity,
                                              strict=True)):
            raise InputError("initial inventories must lie within [0, storage capacity].")
        if not (math.isfinite(self.unshippable_penalty) and self.unshippable_penalty >= 0):
            raise InputError(f"unshippable_penalty must be a finite number >= 0, got "
                             f"{self.unshippable_penalty!r}.")
        if self.demand_noise < 0 or any(d < 0 for d in self.demand_max):
            raise InputError("demand_max and demand_noise must be non-negative.")
        if self.research_code and self.demand_noise != round(self.demand_noise):
            raise InputError(
                "the research code's demand noise is an integer in {-d_var, ..., d_var - 1}: "
                f"demand_noise must be a whole number, got {self.demand_noise}; or use "
                "variant='paper_text' for U(0, d_var)."
            )
        if self.forecast_steps < 1:
            raise InputError(f"forecast_steps must be >= 1, got {self.forecast_steps}.")

    # ------------------------------------------------------------------ derived
    @property
    def n_nodes(self) -> int:
        return self.n_stores + 1

    @property
    def research_code(self) -> bool:
        """True for the research code's environment (the default variant)."""
        return self.variant == "research_code"

    @property
    def integer_actions(self) -> bool:
        """Actions are rounded to integers by the environment (research code)."""
        return self.research_code

    @property
    def soft_store_capacity(self) -> bool:
        """Capacity excess is penalised, not discarded (research code)."""
        return self.research_code

    @property
    def demand_period(self) -> int:
        """Period of the demand's cosine: ``T + 1`` (research code) or ``T``."""
        return self.episode_length + 1 if self.research_code else self.episode_length

    @property
    def demand_step_offset(self) -> int:
        """Episode step ``t`` enters the cosine as ``t + offset`` (1 in the research code)."""
        return 1 if self.research_code else 0

    @property
    def store_capacity(self) -> np.ndarray:
        return np.asarray(self.storage_capacity[1:])

    @property
    def shipment_high(self) -> np.ndarray:
        """``(stores,)`` natural bound of one shipment: the store's capacity where it is hard
        (``"paper_text"``); where store capacity is soft (stores may receive more, to cover
        backlog and the coming demand), the capacity plus the largest demand,
        ``cap + d_max + d_var``, at most the warehouse capacity. (The bound scales the goals
        of learners: the warehouse capacity alone, 50, left OHIO IQL on 1W3S-MPC at -62.5
        where this bound gave 74.5, width 64, 1000 updates.)"""
        if self.soft_store_capacity:
            peak = self.store_capacity + np.asarray(self.demand_max) + self.demand_noise
            return np.minimum(peak, self.warehouse_capacity)
        return self.store_capacity

    @property
    def warehouse_capacity(self) -> float:
        return self.storage_capacity[0]

    @property
    def edges(self) -> list[tuple[int, int]]:
        """Directed edges warehouse -> store, in store order."""
        return [(0, i) for i in range(1, self.n_nodes)]

    def with_store_capacity(self, capacity: float, name: str | None = None) -> SupplyChainConfig:
        """The same setting with every store's capacity set to ``capacity``."""
        caps = (self.storage_capacity[0],) + (float(capacity),) * self.n_stores
        inits = tuple(min(i, c) for i, c in zip(self.initial_inventory, caps, strict=True))
        return replace(self, name=name or f"{self.name}-CAP{capacity:g}",
                       storage_capacity=caps, initial_inventory=inits)

    def describe(self) -> dict[str, Any]:
        """JSON-serialisable summary for dataset metadata."""
        out: dict[str, Any] = {}
        for k in self.__dataclass_fields__:
            v = getattr(self, k)
            out[k] = list(v) if isinstance(v, tuple) else v
        return out


_CONFIG_1W3S = SupplyChainConfig(
    name="1W3S",
    n_stores=3,
    demand_max=(5.0, 15.0, 20.0),
    demand_frequency=(2.0, 4.0, 6.0),
    demand_phase=(1.0, 3.0, 6.0),
    demand_noise=2.0,
    storage_capacity=(50.0, 15.0, 15.0, 15.0),
    storage_cost=(0.1, 0.5, 0.5, 0.5),
    production_cost=5.0,
    production_capacity=25.0,
    transport_cost=0.5,
    price=15.0,
    # The research code's 1W3S backorder cost (the paper's table: 1.5, the "paper_text" variant).
    backorder_cost=1.0,
    initial_inventory=(0.0, 10.0, 10.0, 10.0),
)

_CONFIG_1W10S = SupplyChainConfig(
    name="1W10S",
    n_stores=10,
    demand_max=(5.0,) * 4 + (10.0,) * 3 + (18.0,) * 3,
    demand_frequency=(2.0, 4.0, 6.0, 2.0, 4.0, 6.0, 2.0, 4.0, 6.0, 3.0),
    demand_phase=(1.0, 1.0, 1.0, 3.0, 3.0, 3.0, 6.0, 6.0, 6.0, 2.0),
    # The paper's table gives d_var only for 1W3S; the same 2 is used here.
    demand_noise=2.0,
    storage_capacity=(80.0,) + (15.0,) * 10,
    storage_cost=(0.005,) + (2.0,) * 10,
    production_cost=5.0,
    production_capacity=60.0,
    transport_cost=0.5,
    price=15.0,
    backorder_cost=1.5,
    initial_inventory=(0.0,) + (5.0,) * 10,
)

CONFIGS: dict[str, SupplyChainConfig] = {
    "1W3S": _CONFIG_1W3S,
    "1W10S": _CONFIG_1W10S,
    "1W10S-CAP": _CONFIG_1W10S.with_store_capacity(10.0, name="1W10S-CAP"),
}


PAPER_TEXT_CONFIGS: dict[str, SupplyChainConfig] = {
    k: replace(v, variant="paper_text", backorder_cost=1.5, unshippable_penalty=0.0)
    for k, v in CONFIGS.items()
}


def get_config(name: str | SupplyChainConfig, variant: str | None = None
               ) -> SupplyChainConfig:
    """A configuration by name (``"1W3S"``, ``"1W10S"``, ``"1W10S-CAP"``) or passed through.

    ``variant``: ``"research_code"`` (the default for names: the environment that produced
    the paper's Table 5) or ``"paper_text"`` (the paper's description: no
    ``unshippable_penalty``, and backorder cost 1.5 for 1W3S too). A configuration object
    passed with another variant gets only its ``variant`` field changed.
    """
    if variant is not None and variant not in VARIANTS:
        raise InputError(f"variant must be one of {VARIANTS}, got {variant!r}.")
    if isinstance(name, SupplyChainConfig):
        if variant is None or variant == name.variant:
            return name
        return replace(name, variant=variant)
    if name not in CONFIGS:
        raise InputError(f"unknown supply-chain config {name!r}; choose one of {list(CONFIGS)}.")
    return PAPER_TEXT_CONFIGS[name] if variant == "paper_text" else CONFIGS[name]


def expected_floor_uniform(mean: np.ndarray, width: float) -> np.ndarray:
    """``E[floor(m + U)]`` with ``U ~ U(0, width)``, elementwise, for ``m >= 0``."""
    m = np.asarray(mean, dtype=float)
    if width <= 0:
        return np.floor(m)

    def integral(z: np.ndarray) -> np.ndarray:
        # int_0^z floor(w) dw for z >= 0.
        k = np.floor(z)
        return k * (k - 1) / 2 + k * (z - k)

    return (integral(m + width) - integral(m)) / width


def seasonal_mean(config: SupplyChainConfig, t: np.ndarray) -> np.ndarray:
    """``d_max/2 (1 + cos(f pi (2 r + t + o) / P))`` for episode steps ``t`` (any shape) ->
    ``(..., stores)``, with ``o`` and ``P`` the variant's ``demand_step_offset`` and
    ``demand_period`` (research code: 1 and ``T + 1``; paper text: 0 and ``T``)."""
    t = np.asarray(t, dtype=float)[..., None] + config.demand_step_offset
    dmax = np.asarray(config.demand_max)
    f = np.asarray(config.demand_frequency)
    r = np.asarray(config.demand_phase)
    return dmax / 2 * (1 + np.cos(f * math.pi * (2 * r + t) / config.demand_period))


def noise_offsets(config: SupplyChainConfig) -> np.ndarray:
    """The research code's integer demand noise values ``{-d_var, ..., d_var - 1}``."""
    k = int(round(config.demand_noise))
    return np.arange(-k, k, dtype=float) if k > 0 else np.zeros(1)


def expected_rounded_noise(mean: np.ndarray, config: SupplyChainConfig) -> np.ndarray:
    """``E[max(0, round(m + k))]`` with ``k`` uniform on ``noise_offsets``, elementwise."""
    m = np.asarray(mean, dtype=float)
    ks = noise_offsets(config)
    return np.mean([np.maximum(0.0, np.round(m + k)) for k in ks], axis=0)
