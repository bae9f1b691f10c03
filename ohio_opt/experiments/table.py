"""A domain's results table from the store: ours (mean ± std over seeds) beside the paper's.

An entry of one seed prints as ``81.2 (1 seed)`` (a domain whose spread is over the
seeds' means has none to show; one whose spread is over episodes prints
``81.2 ± 3.0 (1 seed)``), never ``± 0.0``. An entry one of whose records says its learner
did not converge (``outcome.converged`` False) is marked ``†``; the line under the table
counts the entries whose convergence is unknown (no validation curve, or one too short or
too noisy to judge). The claims print their three-valued verdict (:mod:`.claims`) on ours
and on the paper's numbers.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ohio_opt.errors import InputError

from .claims import HOLDS, ClaimCheck
from .domain import Domain
from .store import CellRecord, Store, origin_notes

__all__ = ["Entry", "ResultTable", "build_table", "claim_line", "render_markdown", "render_json"]


@dataclass(frozen=True)
class Entry:
    """One table entry over its seeds: normalised mean and spreads, and the paper's figure.

    ``mean`` is the mean of the seeds' mean normalised scores; ``std_seeds`` the standard
    deviation of those seed means; ``std_episodes`` that of every evaluation episode of
    every seed. ``std`` is the one the domain prints (``Domain.spread``); ``spread`` says
    which (``"seeds"`` or ``"episodes"``). ``converged`` is True when every record says
    its learner converged, False when one says it did not, None when a record does not
    say (``outcome.converged`` missing or None). ``records`` are the seeds' records (for
    claims that read their metrics, e.g. a learning curve).
    """

    row: str
    column: str
    mean: float
    std: float
    std_seeds: float
    std_episodes: float
    seeds: tuple[int, ...]
    episodes: int
    violations: float | None
    paper: Any | None
    spread: str = "seeds"
    converged: bool | None = None
    records: tuple[CellRecord, ...] = field(default=(), repr=False, compare=False)

    def text(self, digits: int = 1) -> str:
        """``mean ± std``; ``mean (1 seed)`` for one seed (``mean ± std (1 seed)`` when the
        spread is over episodes); ``†`` after it when a seed did not converge."""
        mark = " †" if self.converged is False else ""
        if len(self.seeds) == 1:
            std = f" ± {self.std:.{digits}f}" if self.spread == "episodes" else ""
            return f"{self.mean:.{digits}f}{std} (1 seed){mark}"
        return f"{self.mean:.{digits}f} ± {self.std:.{digits}f}{mark}"

    def to_dict(self) -> dict[str, Any]:
        paper = None if self.paper is None else {"mean": float(self.paper.mean),
                                                 "std": float(self.paper.std)}
        return {"row": self.row, "column": self.column, "mean": self.mean, "std": self.std,
                "std_seeds": self.std_seeds, "std_episodes": self.std_episodes,
                "seeds": list(self.seeds), "episodes": self.episodes,
                "violations_mean": self.violations, "converged": self.converged,
                "paper": paper}


@dataclass
class ResultTable:
    """The entries of one domain at one preset, in the domain's row and column order."""

    domain: str
    preset: str
    rows: tuple[str, ...]
    columns: tuple[str, ...]
    entries: dict[tuple[str, str], Entry]
    budget: dict[str, list[Any]]
    normalisation: str
    spread: str
    wall_seconds: float
    claims: list[ClaimCheck] = field(default_factory=list)
    notes: tuple[str, ...] = ()
    """Lines printed under the budget line: where the records came from
    (:func:`~ohio_opt.experiments.store.origin_notes`)."""
    labels: dict[str, str] = field(default_factory=dict)
    """Column headers where they differ from the column labels."""

    def get(self, row: str, column: str) -> Entry | None:
        """The entry at ``(row, column)``, None when the store has none."""
        return self.entries.get((row, column))

    def budget_line(self) -> str:
        parts = []
        for key, values in self.budget.items():
            shown = " / ".join(_fmt(v) for v in values)
            parts.append(f"{key} {shown}")
        return f"Budget `{self.preset}`: " + ", ".join(parts) + "."


def _fmt(value: Any) -> str:
    if isinstance(value, list):
        return ", ".join(_fmt(v) for v in value)
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10_000:
        return f"{value:,}"
    return str(value)


def build_table(domain: Domain, store: Store, preset: str) -> ResultTable:
    """The table of ``domain`` at ``preset`` from ``store``'s records (seeds grouped)."""
    records = store.records(domain.name, preset)
    if not records:
        have = store.presets(domain.name)
        raise InputError(f"the store {store.root} has no results for {domain.name!r} at preset "
                         f"{preset!r}" + (f" (it has {have})" if have else "") +
                         f"; run `ohio run {domain.name} --preset {preset}` first.")
    if domain.spread not in ("seeds", "episodes"):
        raise InputError(f"{domain.name}: spread must be 'seeds' or 'episodes'; got "
                         f"{domain.spread!r}.")
    groups: dict[tuple[str, str], list[CellRecord]] = {}
    for rec in records:
        groups.setdefault(rec.cell.entry, []).append(rec)
    entries = {key: _entry(domain, key, recs) for key, recs in groups.items()}
    rows = tuple(r for r in domain.rows if any(k[0] == r for k in entries)) + tuple(
        sorted({k[0] for k in entries} - set(domain.rows)))
    columns = tuple(c for c in domain.columns if any(k[1] == c for k in entries)) + tuple(
        sorted({k[1] for k in entries} - set(domain.columns)))
    budget: dict[str, list[Any]] = {}
    for rec in records:
        for key, value in rec.outcome.budget.items():
            if key == "seeds":
                continue
            seen = budget.setdefault(key, [])
            if value not in seen:
                seen.append(value)
    seeds = sorted({rec.cell.seed for rec in records})
    budget["seeds"] = [seeds]
    table = ResultTable(domain.name, preset, rows, columns, entries, budget,
                        domain.normalisation_of(preset), domain.spread,
                        float(sum(r.wall_seconds for r in records)),
                        notes=tuple(origin_notes(records)),
                        labels=dict(domain.column_labels))
    table.claims = list(domain.claims(table))
    return table


def _entry(domain: Domain, key: tuple[str, str], recs: Sequence[CellRecord]) -> Entry:
    recs = sorted(recs, key=lambda r: r.cell.seed)
    per_seed = [domain.normalise(np.asarray(r.outcome.scores), r.outcome.reference,
                                 r.outcome.random) for r in recs]
    means = np.array([s.mean() for s in per_seed])
    every = np.concatenate(per_seed)
    std_seeds, std_episodes = float(means.std()), float(every.std())
    viol = [v for r in recs if (v := r.outcome.violations) is not None]
    flags = [getattr(r.outcome, "converged", None) for r in recs]
    converged = (False if any(f is False for f in flags)
                 else True if all(f is True for f in flags) else None)
    return Entry(row=key[0], column=key[1], mean=float(means.mean()),
                 std=std_episodes if domain.spread == "episodes" else std_seeds,
                 std_seeds=std_seeds, std_episodes=std_episodes,
                 seeds=tuple(r.cell.seed for r in recs), episodes=int(every.size),
                 violations=float(np.mean(np.concatenate(viol))) if viol else None,
                 paper=domain.paper_table.get(key), spread=domain.spread,
                 converged=converged, records=tuple(recs))


def render_markdown(table: ResultTable, digits: int = 1) -> str:
    """The table as markdown: ``ours (paper)`` per entry, then the budget line and claims."""
    spread = ("std over every evaluation episode of every seed" if table.spread == "episodes"
              else "std over the seeds' means")
    lines = [f"{table.normalisation} Ours: mean over seeds ± {spread}; the paper's in "
             "parentheses.", "",
             "| dataset | " + " | ".join(table.labels.get(c, c) for c in table.columns) + " |",
             "|---|" + "---|" * len(table.columns)]
    for row in table.rows:
        cells = []
        for column in table.columns:
            entry = table.get(row, column)
            if entry is None:
                cells.append("–")
                continue
            paper = "" if entry.paper is None else f" ({entry.paper})"
            cells.append(f"{entry.text(digits)}{paper}")
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    lines += ["", table.budget_line()]
    lines += table.notes
    entries = list(table.entries.values())
    # Entries of fixed policies (every record says no learner is trained) need no verdict.
    unknown = sum(1 for e in entries if e.converged is None
                  and not all(r.outcome.learner is False for r in e.records))
    if any(e.converged is False for e in entries):
        lines.append("† a seed's learner did not converge (its record's validation curve).")
    if unknown:
        lines.append(f"{unknown} of the {len(entries)} entries have no convergence verdict (no "
                     "validation curve, or one too short or too noisy to judge).")
    if table.claims:
        lines += ["", "Claims (three-valued: a claim holds only on converged cells of at least "
                  "3 seeds with the difference beyond their spread; ours, then the paper's "
                  "own numbers):"]
        lines += [claim_line(check) for check in table.claims]
    return "\n".join(lines) + "\n"


def claim_line(check: ClaimCheck) -> str:
    """One claim as a markdown list item: our verdict (with why it is undetermined and
    which way the point estimates lean), what was compared, the paper's verdict."""
    why = ""
    if check.ours is not None and check.reasons:
        lean = HOLDS if check.lean else "does not hold"
        why = f" ({'; '.join(check.reasons)}; the point estimates lean to {lean})"
    detail = f" — {check.text}" if check.text else ""
    return f"- {check.claim}: **{check.verdict}**{why}{detail}; paper: {check.paper_verdict}"


def render_json(table: ResultTable) -> str:
    """The table as JSON for tools."""
    return json.dumps({
        "domain": table.domain, "preset": table.preset, "rows": list(table.rows),
        "columns": list(table.columns), "normalisation": table.normalisation,
        "spread": table.spread, "budget": table.budget, "wall_seconds": table.wall_seconds,
        "entries": [e.to_dict() for e in table.entries.values()],
        "claims": [c.to_dict() for c in table.claims],
    }, indent=1) + "\n"
