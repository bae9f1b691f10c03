"""The results store: one JSON file per finished cell, the source of every results table.

``Store(root)`` keeps ``<root>/<domain>/<preset>/<cell.id>.json``. A record holds the cell,
the raw score of every evaluation episode with their mean and std, the normalisation
reference, constraint violations, extra metrics, the resolved budget, the wall time, the
machine (cores, device), the commit, the exact command and the package versions.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import subprocess
import sys
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from ohio_opt._files import atomic_write
from ohio_opt.errors import DatasetError, InputError

from .cells import Cell
from .domain import CellOutcome

__all__ = ["Store", "CellRecord", "run_info", "FORMAT"]

FORMAT = "ohio-opt/cell-result/1"
_PACKAGES = ("ohio-opt", "numpy", "scipy", "casadi", "cvxpy", "torch", "gymnasium", "mujoco",
             "dm-control", "robosuite", "ray")


def _commit(cwd: Path | None = None) -> str:
    where = cwd or Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=where, capture_output=True, text=True, timeout=10,
                               check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{head} (with uncommitted changes)" if dirty else head


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def run_info(command: str | None = None, device: str = "cpu") -> dict[str, Any]:
    """What every record of one run shares: command, commit, machine, package versions."""
    return {
        "command": command if command is not None else " ".join(
            [Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "python", *sys.argv[1:]]),
        "commit": _commit(),
        "machine": {"cores": os.cpu_count(), "device": device, "platform": platform.platform(),
                    "hostname": platform.node()},
        "versions": _versions(),
    }


@dataclass
class CellRecord:
    """One stored cell: the cell, its outcome and how it was produced."""

    cell: Cell
    outcome: CellOutcome
    wall_seconds: float
    info: dict[str, Any] = field(default_factory=dict)
    """command, commit, machine, versions, finished (time), and ``migrated`` for records
    converted from an older results file."""

    def to_dict(self) -> dict[str, Any]:
        scores = np.asarray(self.outcome.scores, dtype=float)
        viol = self.outcome.violations
        return {
            "format": FORMAT,
            "id": self.cell.id,
            "cell": self.cell.to_dict(),
            "scores": scores.tolist(),
            "mean": float(scores.mean()),
            "std": float(scores.std()),
            "episodes": int(scores.size),
            "reference": self.outcome.reference,
            "random": self.outcome.random,
            "violations": None if viol is None else np.asarray(viol, dtype=float).tolist(),
            "violations_mean": None if viol is None else float(np.mean(
                np.asarray(viol, dtype=float))),
            "metrics": self.outcome.metrics,
            "budget": self.outcome.budget,
            "learner": self.outcome.learner,
            "validation_curve": self.outcome.validation_curve,
            "converged": self.outcome.converged,
            "wall_seconds": float(self.wall_seconds),
            **self.info,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "a record") -> CellRecord:
        if not isinstance(data, Mapping) or data.get("format") != FORMAT:
            fmt = data.get("format") if isinstance(data, Mapping) else type(data).__name__
            raise DatasetError(f"{source} is not a cell result ({FORMAT}); its format is "
                               f"{fmt!r}.")
        known = {"format", "id", "cell", "scores", "mean", "std", "episodes", "reference",
                 "random", "violations", "violations_mean", "metrics", "budget", "wall_seconds",
                 "learner", "validation_curve", "converged"}
        missing = [k for k in ("cell", "scores") if k not in data]
        if missing:
            raise DatasetError(f"{source} lacks {missing}; it is not a complete cell result. "
                               "Delete the file to run the cell again.")
        try:
            outcome = CellOutcome(scores=data["scores"], reference=data.get("reference"),
                                  random=data.get("random"), violations=data.get("violations"),
                                  metrics=dict(data.get("metrics") or {}),
                                  budget=dict(data.get("budget") or {}),
                                  validation_curve=data.get("validation_curve"),
                                  converged=data.get("converged"), learner=data.get("learner"))
            cell = Cell.from_dict(data["cell"])
        except (InputError, TypeError, ValueError) as err:
            raise DatasetError(f"{source} is not a valid cell result ({err}); delete the file "
                               "to run the cell again.") from err
        info = {k: v for k, v in data.items() if k not in known}
        return cls(cell, outcome, float(data.get("wall_seconds", 0.0)), info)


class Store:
    """Finished cells as JSON files under ``root`` (default ``results``)."""

    def __init__(self, root: str | os.PathLike[str] = "results") -> None:
        self.root = Path(root)

    def path(self, cell: Cell) -> Path:
        """Where ``cell``'s record lives."""
        return self.root / cell.domain / cell.preset / f"{cell.id}.json"

    def has(self, cell: Cell) -> bool:
        """Whether ``cell`` has a stored result."""
        return self.path(cell).is_file()

    def save(self, cell: Cell, outcome: CellOutcome, wall_seconds: float,
             info: Mapping[str, Any] | None = None) -> Path:
        """Store ``cell``'s outcome atomically and return the file's path."""
        record = CellRecord(cell, outcome, wall_seconds, {
            **dict(info or {}),
            "finished": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")})
        return self.write(record)

    def write(self, record: CellRecord) -> Path:
        """Write a complete record (used by :meth:`save` and by migration scripts)."""
        path = self.path(record.cell)
        text = json.dumps(record.to_dict(), indent=1, sort_keys=False) + "\n"
        with atomic_write(path) as fh:
            fh.write(text.encode())
        return path

    def load(self, cell: Cell) -> CellRecord | None:
        """``cell``'s record, or None when it has none."""
        path = self.path(cell)
        return self._read(path) if path.is_file() else None

    def _read(self, path: Path) -> CellRecord:
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise DatasetError(f"cannot read the cell result {path}: {err}; delete the file "
                               "to run the cell again.") from err
        record = CellRecord.from_dict(data, source=str(path))
        if record.cell.id != path.stem:
            raise DatasetError(f"{path} holds the cell {record.cell.id!r}, not {path.stem!r}; "
                               "the file was renamed or edited by hand.")
        return record

    def records(self, domain: str, preset: str | None = None) -> list[CellRecord]:
        """Every stored record of ``domain`` (at ``preset`` if given), sorted by path."""
        return list(self._iter(domain, preset))

    def _iter(self, domain: str, preset: str | None) -> Iterator[CellRecord]:
        base = self.root / domain
        folders = [base / preset] if preset is not None else sorted(
            p for p in base.glob("*") if p.is_dir())
        for folder in folders:
            for path in sorted(folder.glob("*.json")):
                if self._is_record(path):
                    yield self._read(path)

    @staticmethod
    def _is_record(path: Path) -> bool:
        # Other JSON files may sit beside the store's (an expert's metadata): skip them.
        try:
            head = path.read_text()[:200]
        except OSError:
            return False
        return f'"format": "{FORMAT}"' in head

    def presets(self, domain: str) -> list[str]:
        """The presets ``domain`` has stored results at."""
        base = self.root / domain
        return sorted(p.name for p in base.glob("*")
                      if p.is_dir() and any(self._is_record(f) for f in p.glob("*.json")))
