"""The results store: one JSON file per finished cell, the source of every results table.

``Store(root)`` keeps ``<root>/<domain>/<preset>/<cell.id>.json``. A record holds the cell,
the raw score of every evaluation episode with their mean and std, the normalisation
reference, constraint violations, extra metrics, the resolved budget, the wall time, the
machine (cores, device), the commit, the exact command, the package versions and the
cell's ``provenance``.

**Provenance.** A record written by the runner holds ``provenance`` read at the cell's
start (``per_cell``: True): ``commit`` (None outside a git checkout, with
``commit_reason``), ``dirty`` (with ``diff_sha256`` and ``changed_files``), ``code`` (the
fingerprint keying its shared artefacts), ``reused`` (the shared artefacts another cell or
process built, each ``{"key", "built_by"}``) and ``run_commit`` when the run had started at
another commit. Older records have none: their ``commit`` was read once at the run's start.
:attr:`CellRecord.provenance_issues` lists, without git, what a record's provenance lacks
(uncommitted changes, no commit, no package versions, training that took longer than the
cell ran with no reuse recorded, and the findings :func:`mark_provenance` wrote into it);
:func:`audit` adds what git says about the record's commit (absent from the repository, or
lacking the domain's code) and :func:`mark_provenance` writes those findings into the
records once, so that tables read the same verdict on every machine. Neither changes a
stored number.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import subprocess
import sys
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from ohio_opt._files import atomic_write
from ohio_opt.errors import DatasetError, InputError

from .cells import Cell
from .domain import CellOutcome

__all__ = ["Store", "CellRecord", "run_info", "audit", "mark_provenance", "origin_notes",
           "FORMAT"]

FORMAT = "ohio-opt/cell-result/1"
_PACKAGES = ("ohio-opt", "numpy", "scipy", "casadi", "cvxpy", "torch", "gymnasium", "mujoco",
             "dm-control", "robosuite", "ray")


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def run_info(command: str | None = None, device: str = "cpu") -> dict[str, Any]:
    """What every record of one run shares: command, machine, package versions.

    The commit is not among them: the runner reads it at each cell's start (the record's
    ``commit`` and ``provenance``).
    """
    return {
        "command": command if command is not None else " ".join(
            [Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "python", *sys.argv[1:]]),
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
    """command, commit, provenance, machine, versions, finished (time), and ``migrated`` for
    records converted from an older results file."""

    @property
    def provenance(self) -> dict[str, Any]:
        """The record's ``provenance`` (empty for a record older than per-cell provenance)."""
        value = self.info.get("provenance")
        return dict(value) if isinstance(value, Mapping) else {}

    @property
    def provenance_issues(self) -> list[str]:
        """What this record's provenance lacks, one sentence each; empty when complete.

        Read from the record alone (no git): uncommitted changes when the cell ran; no
        commit; no package versions; a training that took more than twice the cell's wall
        time (``metrics["train_seconds"]`` plus ``pretrain_seconds``) while no reused
        artefact is recorded, so another cell or process trained it unsaid; and what
        :func:`mark_provenance` found in git and wrote into ``provenance["incomplete"]``.
        """
        prov = self.provenance
        issues: list[str] = []
        commit = self.info.get("commit")
        if prov.get("per_cell"):
            if prov.get("commit") is None:
                issues.append("no commit: " + str(prov.get("commit_reason") or "not recorded"))
            if prov.get("dirty"):
                files = list(prov.get("changed_files") or [])
                shown = ", ".join(files[:5]) + (f" and {len(files) - 5} more"
                                                if len(files) > 5 else "")
                issues.append(f"run from a tree with uncommitted changes ({shown}; diff "
                              f"sha256 {str(prov.get('diff_sha256'))[:12]})")
        elif not isinstance(commit, str) or not commit or commit == "unknown":
            issues.append("no commit recorded")
        elif "uncommitted" in commit:
            issues.append(f"run from a tree with uncommitted changes at "
                          f"{commit.split()[0][:12]} (which changes was not recorded)")
        if not self.info.get("versions"):
            issues.append("no package versions recorded")
        train = _seconds(self.outcome.metrics.get("train_seconds")) + _seconds(
            self.outcome.metrics.get("pretrain_seconds"))
        if train > 2.0 * self.wall_seconds and not prov.get("reused"):
            issues.append(f"its training took {train:.0f} s, more than twice the cell's "
                          f"{self.wall_seconds:.0f} s: another cell or process trained it, "
                          "and the record does not say which")
        for line in prov.get("incomplete") or []:
            if line not in issues:
                issues.append(str(line))
        return issues

    @property
    def provenance_ok(self) -> bool:
        """Whether :attr:`provenance_issues` is empty."""
        return not self.provenance_issues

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
            **({"converged_given": True}
               if self.outcome.convergence.reason == "given by the domain" else {}),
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
                 "learner", "validation_curve", "converged", "converged_given"}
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
                                  # Assessed again from the curve unless the domain gave it.
                                  converged=(data.get("converged")
                                             if data.get("converged_given")
                                             or not data.get("validation_curve") else None),
                                  learner=data.get("learner"))
            cell = Cell.from_dict(data["cell"])
        except (InputError, TypeError, ValueError) as err:
            raise DatasetError(f"{source} is not a valid cell result ({err}); delete the file "
                               "to run the cell again.") from err
        info = {k: v for k, v in data.items() if k not in known}
        return cls(cell, outcome, float(data.get("wall_seconds", 0.0)), info)


def origin_notes(records: Sequence[CellRecord]) -> list[str]:
    """What a table of ``records`` says under its budget line about where they came from.

    One line counting the records converted from an older results file (``migrated`` in
    their ``info``); none when every record was written by the runner.
    """
    migrated = sum(1 for r in records if r.info.get("migrated"))
    if not migrated:
        return []
    return [f"{migrated} of the cells were migrated from earlier result files (their "
            "records keep the original command and commit)."]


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
        """Write a complete record (used by :meth:`save`, and by scripts converting older
        results files into records)."""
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


def _seconds(value: Any) -> float:
    """A metric of seconds as one number: a number, or the sum of a mapping's numbers."""
    if isinstance(value, bool):
        return 0.0
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, Mapping):
        return float(sum(_seconds(v) for v in value.values()))
    return 0.0


def _record_commit(record: CellRecord) -> str | None:
    prov = record.provenance
    if prov.get("per_cell"):
        value = prov.get("commit")
        return value if isinstance(value, str) else None
    commit = record.info.get("commit")
    if not isinstance(commit, str) or not commit.strip() or commit == "unknown":
        return None
    return commit.split()[0]


def _domain_code(name: str) -> tuple[Path, str]:
    """The git checkout holding domain ``name``'s module, and that file's path in it."""
    from .domain import domain
    from .provenance import _git, _module_file

    module = type(domain(name)).__module__
    file = _module_file(module)
    if file is None:
        raise InputError(f"domain {name!r} is defined in {module!r}, which has no file to "
                         "check commits against.")
    try:
        root = Path(_git(["rev-parse", "--show-toplevel"], file.parent).decode().strip())
    except (OSError, subprocess.SubprocessError) as err:
        raise InputError(f"the audit reads git, but {file} is not in a git checkout ({err}); "
                         "run it in the repository that holds the domain's code.") from None
    return root, file.relative_to(root).as_posix()


def _git_findings(commit: str, root: Path, rel: str, seen: dict[tuple[str, str], list[str]]
                  ) -> list[str]:
    from .provenance import _git

    if (commit, rel) in seen:
        return seen[(commit, rel)]
    out: list[str] = []
    try:
        _git(["rev-parse", "--verify", "--quiet", f"{commit}^{{commit}}"], root)
    except (OSError, subprocess.SubprocessError):
        out.append(f"its commit {commit[:12]} is not in this repository")
    else:
        try:
            _git(["cat-file", "-e", f"{commit}:{rel}"], root)
        except (OSError, subprocess.SubprocessError):
            out.append(f"its commit {commit[:12]} lacks {rel}, the domain's code (not yet "
                       "committed when the cell ran)")
    seen[(commit, rel)] = out
    return out


def audit(store: Store, domain: str, preset: str | None = None
          ) -> list[tuple[CellRecord, list[str]]]:
    """Every record of ``domain`` (at ``preset``) with its provenance issues, git's included.

    The issues are :attr:`CellRecord.provenance_issues` and what git says about the
    record's commit in the checkout holding the domain's code: not in the repository, or
    lacking the domain's module file. Needs that checkout (an InputError otherwise).
    """
    root, rel = _domain_code(domain)
    seen: dict[tuple[str, str], list[str]] = {}
    out = []
    for rec in store.records(domain, preset):
        issues = rec.provenance_issues
        commit = _record_commit(rec)
        if commit is not None:
            issues += [f for f in _git_findings(commit, root, rel, seen) if f not in issues]
        out.append((rec, issues))
    return out


def mark_provenance(store: Store, domain: str, preset: str | None = None) -> list[Path]:
    """Write :func:`audit`'s findings into the records older than per-cell provenance.

    Each such record gets ``provenance = {"per_cell": False, "incomplete": [issues]}`` (an
    empty list when it has none); nothing else of the file changes. Records written with
    per-cell provenance are left alone. Returns the paths of the files that changed.
    """
    changed = []
    for rec, issues in audit(store, domain, preset):
        if rec.provenance.get("per_cell"):
            continue
        path = store.path(rec.cell)
        text = path.read_text()
        data = json.loads(text)
        new = {"per_cell": False, "incomplete": issues}
        if data.get("provenance") == new:
            continue
        data["provenance"] = new
        with atomic_write(path) as fh:
            fh.write((json.dumps(data, indent=1, sort_keys=False) + "\n").encode())
        changed.append(path)
    return changed
