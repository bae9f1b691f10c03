"""Cells of a results table and the budget presets they run at."""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from ohio_opt.errors import InputError

__all__ = ["Options", "Cell", "Preset", "slug"]

_SCALARS = (str, int, float, bool, type(None))


def slug(text: str) -> str:
    """``text`` as a lower-case, filename-safe word: runs of other characters become ``-``."""
    out = re.sub(r"[^a-z0-9.]+", "-", text.lower()).strip("-.")
    return out or "x"


class Options(Mapping[str, Any]):
    """A small, frozen, hashable mapping of JSON scalars (str, int, float, bool, None)."""

    __slots__ = ("_items",)

    def __init__(self, items: Mapping[str, Any] | None = None, **kwargs: Any) -> None:
        merged = {**dict(items or {}), **kwargs}
        for key, value in merged.items():
            if not isinstance(key, str):
                raise InputError(f"option names are strings; got {key!r}.")
            if not isinstance(value, _SCALARS):
                raise InputError(
                    f"option {key!r} = {value!r} is a {type(value).__name__}; options hold "
                    "JSON scalars (str, int, float, bool, None) so a cell stays hashable and "
                    "its id stable. Put larger settings in the domain's preset.")
        self._items: tuple[tuple[str, Any], ...] = tuple(sorted(merged.items()))

    def __getitem__(self, key: str) -> Any:
        for k, v in self._items:
            if k == key:
                return v
        raise KeyError(key)

    def __iter__(self) -> Iterator[str]:
        return (k for k, _ in self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __hash__(self) -> int:
        return hash(self._items)

    def __eq__(self, other: object) -> bool:
        if isinstance(other, Options):
            return self._items == other._items
        if isinstance(other, Mapping):
            return dict(self._items) == dict(other)
        return NotImplemented

    def __repr__(self) -> str:
        return f"Options({dict(self._items)!r})"

    def __reduce__(self) -> tuple[Any, ...]:
        return (Options, (dict(self._items),))


@dataclass(frozen=True)
class Cell:
    """One entry of a results table for one seed: what to train, on what, at what budget.

    ``dataset`` is the table's row label and ``column`` its column label (the labels of the
    paper's table, so the paper's figure is ``paper_table[(dataset, column)]``); ``family``
    is ``"OHIO"``, ``"E2E"`` or a baseline's name; ``algorithm`` the offline learner
    (``"BC"``, ``"IQL"``, ``"CQL"``, ...); ``preset`` the budget's name; ``options`` a few
    extra scalars that distinguish cells sharing the other fields.
    """

    domain: str
    dataset: str
    column: str
    family: str
    algorithm: str
    seed: int
    preset: str
    options: Options = field(default_factory=Options)

    def __post_init__(self) -> None:
        for name in ("domain", "dataset", "column", "family", "algorithm", "preset"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise InputError(f"Cell.{name} must be a non-empty string; got {value!r}.")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise InputError(f"Cell.seed must be an int; got {self.seed!r}.")
        if not isinstance(self.options, Options):
            if not isinstance(self.options, Mapping):
                raise InputError(f"Cell.options must be a mapping; got {self.options!r}.")
            object.__setattr__(self, "options", Options(self.options))

    @property
    def id(self) -> str:
        """Deterministic, filename-safe name of the cell within its domain and preset.

        Readable parts (row, column, family-algorithm, seed) and 8 hex digits of a hash of
        every field but ``domain`` and ``preset`` (already the store's folders), so labels
        that slug alike ("E2E-10C" and "e2e 10c") still get different ids.
        """
        digest = hashlib.sha256(json.dumps(self._key(), sort_keys=True).encode()).hexdigest()
        return "__".join((slug(self.dataset), slug(self.column),
                          slug(f"{self.family}-{self.algorithm}"), f"s{self.seed}",
                          digest[:8]))

    def _key(self) -> dict[str, Any]:
        return {"dataset": self.dataset, "column": self.column, "family": self.family,
                "algorithm": self.algorithm, "seed": self.seed, "options": dict(self.options)}

    @property
    def entry(self) -> tuple[str, str]:
        """The table entry ``(row, column)`` this cell contributes a seed to."""
        return (self.dataset, self.column)

    def to_dict(self) -> dict[str, Any]:
        """JSON form (``Cell.from_dict`` reads it back)."""
        return {"domain": self.domain, "preset": self.preset, **self._key()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Cell:
        """The cell of :meth:`to_dict`."""
        try:
            return cls(domain=data["domain"], dataset=data["dataset"], column=data["column"],
                       family=data["family"], algorithm=data["algorithm"],
                       seed=int(data["seed"]), preset=data["preset"],
                       options=Options(data.get("options") or {}))
        except KeyError as err:
            raise InputError(f"a cell record lacks the field {err.args[0]!r}.") from None

    def __str__(self) -> str:
        extra = "".join(f" {k}={v}" for k, v in self.options.items())
        return (f"{self.domain}/{self.preset}: {self.dataset} / {self.column} "
                f"({self.family} {self.algorithm}, seed {self.seed}{extra})")


@dataclass(frozen=True)
class Preset:
    """A named budget: the sizes a domain trains and evaluates with, and its seeds.

    ``sizes`` are the domain's own knobs (dataset episodes, network width, updates,
    evaluation episodes, ...); the store records them with every cell (a domain may report
    what it actually used in ``CellOutcome.budget``).
    """

    name: str
    sizes: Mapping[str, Any]
    seeds: tuple[int, ...] = (0, 1, 2)
    description: str = ""

    def __post_init__(self) -> None:
        if not self.name or slug(self.name) != self.name:
            raise InputError(f"a preset's name is a lower-case word such as 'quick'; got "
                             f"{self.name!r}.")
        object.__setattr__(self, "sizes", dict(self.sizes))
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        if not self.seeds:
            raise InputError(f"preset {self.name!r} needs at least one seed.")

    def __getitem__(self, key: str) -> Any:
        try:
            return self.sizes[key]
        except KeyError:
            raise InputError(f"preset {self.name!r} has no size {key!r}; it has "
                             f"{sorted(self.sizes)}.") from None

    def budget(self) -> dict[str, Any]:
        """The sizes and seeds as one JSON-ready dict."""
        return {**self.sizes, "seeds": list(self.seeds)}
