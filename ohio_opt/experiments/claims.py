"""The paper's claims about a table, checked three ways: holds, does not hold, undetermined.

A domain states each claim once, as a **rule**: a function of :class:`Figures` (the
numbers of one table, looked up by ``(row, column)``) that combines comparisons
(:func:`above`, :func:`at_least`, :func:`near`, :func:`below`, :func:`keeps_level`,
:func:`collapses`, :func:`works`) with :func:`all_of` and :func:`at_least_count` into
a :class:`Verdict`. :func:`check` evaluates the rule on our table and on the paper's own
numbers and returns a :class:`ClaimCheck` holding both verdicts.

**The three-valued rule.** A comparison reads :class:`Figure` values: a mean, the
standard error of the seed means (``se``), the number of seeds and whether the cells'
learners were shown to have converged. Its difference is *beyond the spread* when it is
larger than ``SPREAD_SE`` (2) standard errors of the difference
(``sqrt(se_a² + se_b²)``). The comparison's verdict is

- **holds** when the point estimates bear the claim out, the difference is beyond the
  spread, and every cell it reads has at least ``MIN_SEEDS`` (3) seeds and was shown to
  have converged;
- **does not hold** when the point estimates go against the claim beyond the spread,
  with the same conditions on the cells;
- **undetermined** otherwise, with the reasons (fewer than 3 seeds, cells not converged
  or whose convergence is unknown, the difference within the seeds' spread) and the way
  the point estimates lean (``Verdict.lean``). One seed has no spread at all: its
  standard error is infinite, so a one-seed comparison is always undetermined.

"≈" (:func:`near`) is within ``max(NEAR_POINTS, 2 standard errors)``: it holds when the
gap is at most ``NEAR_POINTS`` and so is the spread, does not hold when the gap exceeds
both, and is undetermined when the spread is too wide to tell. A difference of two
differences (:class:`Figure` subtraction) adds their standard errors in quadrature, as if
the cells were independent.

A cell's convergence is read from its stored records (``outcome.converged``: True,
False, or None where the record does not say); None counts as not shown converged.
Columns of fixed policies (a behaviour policy, a scripted expert: nothing trained) are
named to :func:`ours`: they count as converged, need no seeds, and their standard error
is that of their evaluation episodes.

**Combining.** :func:`all_of` does not hold when any part does not hold, holds when
every part holds, else is undetermined; :func:`at_least_count` (``k`` of ``n``) holds
when at least ``k`` parts hold, does not hold when more than ``n − k`` do not hold, else
is undetermined.

**The paper's numbers** (:func:`paper_figures`) are single values: no seeds, converged
by assumption, zero standard error, so each comparison is decided by its point
estimates. A claim whose paper verdict is not "holds" is one the paper does not show;
the domains restate such claims as what the paper's numbers do show.

**Tolerances are constants**, not per-run spreads: ``NEAR_POINTS`` for "≈",
``KEEP_POINTS`` for "keeps its level", ``COLLAPSE_POINTS`` for "collapses" and
``WORKS_AT`` for "a working learner", all in normalised points (100 = the table's
reference).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

__all__ = [
    "HOLDS",
    "FAILS",
    "UNDETERMINED",
    "MIN_SEEDS",
    "SPREAD_SE",
    "NEAR_POINTS",
    "KEEP_POINTS",
    "COLLAPSE_POINTS",
    "WORKS_AT",
    "Figure",
    "Figures",
    "Verdict",
    "ClaimCheck",
    "ours",
    "paper_figures",
    "check",
    "above",
    "at_least",
    "near",
    "below",
    "keeps_level",
    "collapses",
    "works",
    "all_of",
    "at_least_count",
]

HOLDS, FAILS, UNDETERMINED = "holds", "does not hold", "undetermined"


class ClaimEntry(Protocol):
    """What a claim reads of one entry of our table (a ``table.Entry``).

    Typed by its shape: the table module builds on the claims (its tables hold their
    checks), so the claims do not import it back.
    """

    @property
    def mean(self) -> float: ...
    @property
    def std_seeds(self) -> float: ...
    @property
    def std_episodes(self) -> float: ...
    @property
    def episodes(self) -> int: ...
    @property
    def seeds(self) -> tuple[int, ...]: ...
    @property
    def converged(self) -> bool | None: ...
    @property
    def violations(self) -> float | None: ...
    @property
    def records(self) -> Sequence[Any]: ...


class ClaimTable(Protocol):
    """What a claim reads of our table (a ``table.ResultTable``): its entries."""

    def get(self, row: str, column: str) -> ClaimEntry | None: ...

#: Seeds a cell needs before a comparison reading it can be decided.
MIN_SEEDS = 3
#: A difference is beyond the seeds' spread when it exceeds this many standard errors of
#: the difference (about a 95 % interval for a normal estimate).
SPREAD_SE = 2.0
#: "≈": within max(NEAR_POINTS, SPREAD_SE standard errors) normalised points. 5 points is
#: about the paper's own seed-to-seed spread on its tightest tables (1–3 points in Tables 4
#: and 5) and below the gaps its claims rest on (10+ points).
NEAR_POINTS = 5.0
#: "Y keeps its level": Y is at most this many points below its reference (its score under
#: the original controller, or the behaviour policy's). The paper's largest drop it still
#: calls holding is 17.4 (Door OHIO, 94.1 -> 76.7 under the modified damping).
KEEP_POINTS = 20.0
#: "X collapses": X is at least this many points below its reference. The paper's smallest
#: drop it calls a collapse is 49.3 (E2E IQL on the supply-chain transfer, 95.1 -> 45.8);
#: its robosuite IQL drops are 64–89.
COLLAPSE_POINTS = 40.0
#: "a working learner" (a baseline worth beating): a normalised score of at least this.
#: The paper's weakest baseline it compares OHIO against is 64.75 (HRL on Door's expert
#: data); a learner below 60 has lost most of what the reference (100) achieves.
WORKS_AT = 60.0


@dataclass(frozen=True)
class Figure:
    """One number a claim reads: a mean with its standard error and what stands behind it.

    ``se`` is the standard error of the seed means (``inf`` with one seed, 0 for the
    paper's figures); ``seeds`` the number of seeds, None where the requirement does not
    apply (the paper's figures, fixed policies); ``converged`` True when every cell's
    learner was shown to have converged, False when one was shown not to, None when a
    record does not say. ``a - b`` is the figure of the difference (standard errors added
    in quadrature, the fewer seeds, the weaker convergence).
    """

    label: str
    mean: float
    se: float = 0.0
    seeds: int | None = None
    converged: bool | None = True

    def __sub__(self, other: Figure) -> Figure:
        return Figure(f"{self.label} − {other.label}", self.mean - other.mean,
                      math.hypot(self.se, other.se), _fewest(self.seeds, other.seeds),
                      _weakest(self.converged, other.converged))

    def __str__(self) -> str:
        return f"{self.label} {self.mean:.1f}" if self.label else f"{self.mean:g}"


def _fewest(a: int | None, b: int | None) -> int | None:
    return b if a is None else a if b is None else min(a, b)


def _weakest(a: bool | None, b: bool | None) -> bool | None:
    if a is False or b is False:
        return False
    return None if a is None or b is None else True


@dataclass(frozen=True)
class Verdict:
    """The outcome of a claim, or of one comparison inside it.

    ``outcome`` is :data:`HOLDS`, :data:`FAILS` or :data:`UNDETERMINED`; ``lean`` whether
    the point estimates alone bear the claim out; ``reasons`` why it is undetermined;
    ``text`` what was compared (``"OHIO 42.4 vs IQL 34.1"``).
    """

    outcome: str
    lean: bool
    reasons: tuple[str, ...] = ()
    text: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"outcome": self.outcome, "lean": self.lean, "reasons": list(self.reasons),
                "text": self.text}


@dataclass(frozen=True)
class ClaimCheck:
    """One of the paper's claims about a table: its verdict on ours and on the paper's.

    ``ours`` / ``paper`` are None where the table (or the paper) lacks the numbers the
    claim reads ("not checked"). ``detail`` says what was compared in ours (by default
    ``ours.text``).
    """

    claim: str
    ours: Verdict | None
    detail: str = ""
    paper: Verdict | None = None

    @property
    def verdict(self) -> str:
        """Our verdict: "holds", "does not hold", "undetermined" or "not checked"."""
        return "not checked" if self.ours is None else self.ours.outcome

    @property
    def paper_verdict(self) -> str:
        """The verdict on the paper's own numbers, "not checked" where it has none."""
        return "not checked" if self.paper is None else self.paper.outcome

    @property
    def holds(self) -> bool | None:
        """True when our verdict is "holds", False when "does not hold", else None."""
        return {HOLDS: True, FAILS: False}.get(self.verdict)

    @property
    def lean(self) -> bool | None:
        """Whether our point estimates alone bear the claim out (None: not checked)."""
        return None if self.ours is None else self.ours.lean

    @property
    def reasons(self) -> tuple[str, ...]:
        return () if self.ours is None else self.ours.reasons

    @property
    def text(self) -> str:
        """``detail``, else what the verdict compared."""
        return self.detail or ("" if self.ours is None else self.ours.text)

    def to_dict(self) -> dict[str, Any]:
        return {"claim": self.claim, "verdict": self.verdict, "holds": self.holds,
                "lean": self.lean, "reasons": list(self.reasons), "detail": self.text,
                "paper": self.paper_verdict}


class Figures:
    """The numbers of one table by ``(row, column)``: ours (:func:`ours`) or the paper's
    (:func:`paper_figures`)."""

    def __init__(self, get: Callable[[str, str], Figure | None], *, source: str,
                 table: ClaimTable | None = None) -> None:
        self._get = get
        self.source = source
        self.table = table

    def get(self, row: str, column: str, label: str | None = None) -> Figure | None:
        """The figure at ``(row, column)``, labelled ``label`` (default the column)."""
        fig = self._get(row, column)
        if fig is None or label is None:
            return fig
        return Figure(label, fig.mean, fig.se, fig.seeds, fig.converged)

    def entry(self, row: str, column: str) -> ClaimEntry | None:
        """Our table's entry (with its records), None for the paper's numbers."""
        return None if self.table is None else self.table.get(row, column)

    def curve(self, row: str, column: str, metric: str, *,
              label: str | None = None) -> list[Figure] | None:
        """Per checkpoint, the figure over seeds of the list ``metric`` in the records'
        metrics (a learning curve), or None where it is missing (the paper's numbers, a
        record without it, seeds of different lengths)."""
        entry = self.entry(row, column)
        if entry is None or not entry.records:
            return None
        curves = [rec.outcome.metrics.get(metric) for rec in entry.records]
        lists = [c for c in curves if isinstance(c, list) and c]
        if len(lists) != len(curves) or len({len(c) for c in lists}) != 1:
            return None
        return [_over_seeds(f"{label or column}[{k}]", [float(v) for v in values],
                            entry.converged)
                for k, values in enumerate(zip(*lists, strict=True))]


def _over_seeds(label: str, means: Sequence[float], converged: bool | None) -> Figure:
    n = len(means)
    mean = float(sum(means) / n)
    se = math.inf if n < 2 else math.sqrt(
        sum((m - mean) ** 2 for m in means) / (n - 1) / n)
    return Figure(label, mean, se, n, converged)


def ours(table: ClaimTable, fixed: Iterable[str] | Callable[[str], bool] = ()) -> Figures:
    """Our table's numbers as figures. ``fixed``: the columns (or a predicate on the
    column) of fixed policies, which count as converged and need no seeds."""
    is_fixed = fixed if callable(fixed) else set(fixed).__contains__

    def get(row: str, column: str) -> Figure | None:
        e = table.get(row, column)
        if e is None:
            return None
        n = len(e.seeds)
        if is_fixed(column):
            return Figure(column, e.mean, e.std_episodes / math.sqrt(max(e.episodes, 1)),
                          None, True)
        # std_seeds is the population std of the seed means: the standard error is
        # std · sqrt(n / (n − 1)) / sqrt(n).
        se = math.inf if n < 2 else e.std_seeds / math.sqrt(n - 1)
        return Figure(column, e.mean, se, n, e.converged)

    return Figures(get, source="ours", table=table)


def paper_figures(paper_table: Mapping[tuple[str, str], Any]) -> Figures:
    """The paper's numbers (objects with ``mean``) as figures: exact, converged."""
    def get(row: str, column: str) -> Figure | None:
        cell = paper_table.get((row, column))
        return None if cell is None else Figure(column, float(cell.mean))

    return Figures(get, source="paper")


Rule = Callable[[Figures], "Verdict | None"]


def check(claim: str, rule: Rule, table: ClaimTable,
          paper_table: Mapping[tuple[str, str], Any],
          fixed: Iterable[str] | Callable[[str], bool] = ()) -> ClaimCheck:
    """``rule`` evaluated on ``table`` (:func:`ours`) and on ``paper_table``."""
    fixed = fixed if callable(fixed) else tuple(fixed)
    return ClaimCheck(claim, rule(ours(table, fixed)), paper=rule(paper_figures(paper_table)))


# ---------------------------------------------------------------------------- comparisons
Value = Figure | float


def _fig(v: Value) -> Figure:
    return v if isinstance(v, Figure) else Figure("", float(v))


def _soundness(figs: Sequence[Figure]) -> list[str]:
    reasons = []
    few = sorted({f.seeds for f in figs if f.seeds is not None and f.seeds < MIN_SEEDS})
    if few:
        reasons.append(f"{' / '.join(map(str, few))} seed{'s' if few != [1] else ''}, "
                       f"fewer than {MIN_SEEDS}")
    if any(f.converged is False for f in figs):
        reasons.append("cells not converged")
    elif any(f.converged is None for f in figs):
        reasons.append("convergence unknown")
    return reasons


def _decide(lean: bool, decisive: bool, figs: Sequence[Figure], text: str) -> Verdict:
    reasons = _soundness(figs)
    if not decisive and all(math.isfinite(f.se) for f in figs):
        reasons.append("difference within the seeds' spread")
    elif not decisive and not reasons:  # pragma: no cover - infinite se needs < 2 seeds
        reasons.append("no spread to decide on")
    if reasons:
        return Verdict(UNDETERMINED, lean, tuple(reasons), text)
    return Verdict(HOLDS if lean else FAILS, lean, (), text)


def _compare(a: Value | None, b: Value | None, by: float, strict: bool,
             text: str) -> Verdict | None:
    if a is None or b is None:
        return None
    fa, fb = _fig(a), _fig(b)
    diff = fa.mean - fb.mean - by
    spread = SPREAD_SE * math.hypot(fa.se, fb.se)
    lean = diff > 0 if strict else diff >= 0
    decisive = spread == 0 or abs(diff) > spread
    return _decide(lean, decisive, [fa, fb], text or f"{fa} vs {fb}")


def above(a: Value | None, b: Value | None, by: float = 0.0, text: str = "") -> Verdict | None:
    """``a > b + by``; None when either is missing."""
    return _compare(a, b, by, True, text)


def at_least(a: Value | None, b: Value | None, by: float = 0.0,
             text: str = "") -> Verdict | None:
    """``a ≥ b + by``; None when either is missing."""
    return _compare(a, b, by, False, text)


def below(a: Value | None, level: Value | None, text: str = "") -> Verdict | None:
    """``a < level``; None when either is missing."""
    return _compare(level, a, 0.0, True, text or (
        "" if a is None or level is None else f"{_fig(a)} vs {_fig(level)}"))


def near(a: Value | None, b: Value | None, tolerance: float = NEAR_POINTS,
         text: str = "") -> Verdict | None:
    """``a ≈ b``: ``|a − b| ≤ max(tolerance, SPREAD_SE standard errors)``.

    Holds when ``|a − b| ≤ tolerance`` and the spread is within the tolerance too (the
    seeds resolve it); does not hold when ``|a − b|`` exceeds both; undetermined when it
    lies within the spread but not the tolerance, or the spread exceeds the tolerance.
    """
    if a is None or b is None:
        return None
    fa, fb = _fig(a), _fig(b)
    gap = abs(fa.mean - fb.mean)
    spread = SPREAD_SE * math.hypot(fa.se, fb.se)
    lean = gap <= tolerance
    decisive = spread <= tolerance or gap > spread
    return _decide(lean, decisive, [fa, fb], text or (
        f"{fa} vs {fb}, |difference| {gap:.1f} against "
        f"{max(tolerance, spread):.1f}" if math.isfinite(spread) else
        f"{fa} vs {fb}, |difference| {gap:.1f} against {tolerance:g}"))


def keeps_level(y: Value | None, reference: Value | None, text: str = "") -> Verdict | None:
    """Y keeps its level: at most :data:`KEEP_POINTS` below ``reference``."""
    if y is None or reference is None:
        return None
    return at_least(y, reference, -KEEP_POINTS, text or (
        f"{_fig(y)} against {_fig(reference)} (keeps its level within {KEEP_POINTS:g})"))


def collapses(x: Value | None, reference: Value | None, text: str = "") -> Verdict | None:
    """X collapses: at least :data:`COLLAPSE_POINTS` below ``reference``."""
    if x is None or reference is None:
        return None
    return at_least(reference, x, COLLAPSE_POINTS, text or (
        f"{_fig(x)} against {_fig(reference)} (collapse: {COLLAPSE_POINTS:g} below)"))


def works(x: Value | None, text: str = "") -> Verdict | None:
    """X is a working learner: at least :data:`WORKS_AT`."""
    if x is None:
        return None
    return at_least(x, WORKS_AT, 0.0, text or f"{_fig(x)} (works at {WORKS_AT:g})")


def _parts(verdicts: Iterable[Verdict | None]) -> list[Verdict]:
    return [v for v in verdicts if v is not None]


def _join(parts: Sequence[Verdict], text: str) -> tuple[tuple[str, ...], str]:
    reasons = tuple(dict.fromkeys(r for v in parts for r in v.reasons))
    return reasons, text or "; ".join(v.text for v in parts if v.text)


def all_of(verdicts: Iterable[Verdict | None], text: str = "") -> Verdict | None:
    """Every part: does not hold if one does not, holds if all do, else undetermined.

    A missing part (None) cannot hold: with one missing the conjunction does not hold if
    another part does not, else it is undetermined ("k of the n parts missing") and its
    point estimates do not bear it out (``lean`` False). None when every part is
    missing."""
    given = list(verdicts)
    parts = _parts(given)
    if not parts:
        return None
    missing = len(given) - len(parts)
    reasons, joined = _join(parts, text)
    lean = all(v.lean for v in parts) and not missing
    if any(v.outcome == FAILS for v in parts):
        return Verdict(FAILS, lean, (), joined)
    if missing:
        return Verdict(UNDETERMINED, lean,
                       (*reasons, f"{missing} of the {len(given)} parts missing"), joined)
    if all(v.outcome == HOLDS for v in parts):
        return Verdict(HOLDS, lean, (), joined)
    return Verdict(UNDETERMINED, lean, reasons, joined)


def at_least_count(verdicts: Iterable[Verdict | None], k: int,
                   text: str = "") -> Verdict | None:
    """At least ``k`` of the ``n`` parts hold: holds when ``k`` hold, does not hold when
    more than ``n − k`` do not hold, else undetermined (missing parts, None, count as
    neither: they leave it undetermined unless the others decide it). The text gives the
    counts and the parts whose point estimates go against the claim."""
    given = list(verdicts)
    parts = _parts(given)
    if not parts:
        return None
    n, missing = len(given), len(given) - len(parts)
    held = sum(v.outcome == HOLDS for v in parts)
    failed = sum(v.outcome == FAILS for v in parts)
    leaning = sum(v.lean for v in parts)
    reasons, _ = _join(parts, "")
    if missing:
        reasons = (*reasons, f"{missing} of the {n} entries missing")
    against = "; ".join(v.text for v in parts if not v.lean and v.text)
    count = (f"{leaning} of {n} by the point estimates ({held} hold, {failed} do not hold "
             f"beyond the spread{f', {missing} missing' if missing else ''})")
    body = text or (count + (f"; against: {against}" if against else ""))
    if held >= k:
        return Verdict(HOLDS, True, (), body)
    if failed > n - k:
        return Verdict(FAILS, leaning >= k, (), body)
    return Verdict(UNDETERMINED, leaning >= k, reasons, body)
