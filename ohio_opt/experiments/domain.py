"""What a domain gives the runner: its grid of cells, how to run one, its paper table.

A domain is a :class:`Domain` instance that its package exposes and names in the
``ohio_opt.domains`` entry-point group
(``reacher = "ohio_opt.problems.reacher.experiment:DOMAIN"``); :func:`domain` and
:func:`domains` look them up, so the core never imports a domain.
:func:`register` adds one in-process (tests, notebooks).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import logging
import math
import os
import pickle
import platform
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import numpy.typing as npt

from ohio_opt._files import atomic_write
from ohio_opt.errors import InputError

from .cells import Cell, Options, Preset, slug
from .claims import ClaimCheck

if TYPE_CHECKING:  # pragma: no cover
    from .convergence import Convergence

__all__ = [
    "Domain",
    "FamilyAlgorithmDomain",
    "CellContext",
    "CellOutcome",
    "ClaimCheck",
    "ENTRY_POINT_GROUP",
    "cache_root",
    "domain",
    "domains",
    "register",
    "fit_resumable",
]

ENTRY_POINT_GROUP = "ohio_opt.domains"
T = TypeVar("T")


def cache_root() -> Path:
    """``$OHIO_CACHE`` if set, else ``~/.cache/ohio-opt``: checkpoints and shared artefacts."""
    env = os.environ.get("OHIO_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "ohio-opt"


def default_store(preset: str | None) -> Path:
    """Where a run at ``preset`` stores its cells unless told: ``results``, or for the
    ``quick`` preset (a smoke run) ``quick-results`` under :func:`cache_root`, so that a
    first try leaves the repository's ``results/`` alone."""
    return cache_root() / "quick-results" if preset == "quick" else Path("results")


@dataclass
class CellOutcome:
    """What :meth:`Domain.run_cell` returns: raw scores and what the table needs to score them.

    ``scores`` holds the raw return of every evaluation episode. ``reference`` (and
    ``random``, for a ``100 · (score − random) / (reference − random)`` normalisation) are
    the raw values the table normalises with (:meth:`Domain.normalise`); None leaves the
    scores raw. ``violations`` counts constraint violations per evaluation episode where
    the domain has constraints. ``budget`` overrides or extends the preset's sizes with
    the values actually used.

    ``learner`` says whether the cell trains a learner (True), or scores something that
    is not trained in it, such as a behaviour policy, an oracle, a scripted expert (False);
    None: not stated (records from before the field). ``validation_curve`` holds a learner
    cell's ``[step, score]`` pairs: its mean score on held-out validation episodes (never
    the evaluation ones) before and during training, in the same raw units as ``scores``;
    steps are gradient updates for offline learners and episodes for online SAC (see
    :mod:`ohio_opt.experiments.convergence`). ``converged`` is
    :func:`~ohio_opt.experiments.convergence.assess` of that curve on the score's scale
    (:attr:`score_scale`) unless given: None when the curve is missing, too short or too
    noisy to judge (unknown) and for cells that train nothing. A stored record's verdict
    is assessed again when it is read (with the rule of the code that reads it), unless
    the domain gave it.
    """

    scores: npt.ArrayLike
    reference: float | None = None
    random: float | None = None
    violations: npt.ArrayLike | None = None
    metrics: dict[str, Any] = field(default_factory=dict)
    budget: dict[str, Any] = field(default_factory=dict)
    validation_curve: list[list[float]] | None = None
    converged: bool | None = None
    learner: bool | None = None

    def __post_init__(self) -> None:
        scores = np.asarray(self.scores, dtype=float).reshape(-1)
        if scores.size == 0:
            raise InputError("a cell's outcome needs at least one evaluation score.")
        self.scores = [float(v) for v in scores]
        if self.validation_curve is not None:
            from .convergence import assess

            # Refuses what is not [step, score]s.
            verdict = assess(self.validation_curve, self.score_scale)
            pairs = np.asarray(self.validation_curve, dtype=float).reshape(-1, 2)
            self.validation_curve = [[int(s), float(v)] for s, v in pairs]
            if self.converged is None:
                self.converged = verdict.converged
        if self.violations is not None:
            viol = np.asarray(self.violations, dtype=float).reshape(-1)
            if viol.size != scores.size:
                raise InputError(f"violations has {viol.size} entries for {scores.size} "
                                 "evaluation episodes; give one count per episode.")
            self.violations = [float(v) for v in viol]
        for name in ("reference", "random"):
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, float(value))

    @property
    def score_scale(self) -> float | None:
        """Raw score units per 100 normalised points (``reference - random``; random 0
        when not given), or None without a reference or where it equals the random."""
        if self.reference is None:
            return None
        scale = float(self.reference) - (0.0 if self.random is None else float(self.random))
        return scale if math.isfinite(scale) and scale != 0 else None

    @property
    def convergence(self) -> Convergence:
        """``converged`` with its reason (for verdicts that cite it): the
        :func:`~ohio_opt.experiments.convergence.assess` of the validation curve, or why
        there is none."""
        from .convergence import Convergence, assess

        if self.validation_curve is not None:
            verdict = assess(self.validation_curve, self.score_scale)
            if verdict.converged == self.converged:
                return verdict
            return Convergence(self.converged, "given by the domain", verdict.margin)
        if self.learner is False:
            return Convergence(self.converged, "no learner is trained in this cell")
        return Convergence(self.converged, "no validation curve recorded")


class CellContext:
    """Where a running cell keeps its files and what it may use.

    ``checkpoint_dir`` is the cell's own folder for training checkpoints (outside git, kept
    until the cell's result is stored, so an interrupted cell resumes there);
    ``cache_dir`` holds artefacts the cells of a domain share (datasets, relabelled
    datasets, experts, learned models), built once through :meth:`shared`. ``device`` is
    ``"cpu"`` or ``"cuda"``, ``threads`` the CPU threads the cell may use (the runner has
    set torch's and CasADi's thread counts to it), ``budget`` the preset's sizes, ``log``
    a logger named after the cell.

    ``code`` is the fingerprint of the code that makes the domain's cells
    (:func:`ohio_opt.experiments.provenance.code_fingerprint`; the runner passes it), part
    of every shared artefact's key; None computes it from the domain the cell names when
    that domain is known in this process (registered or an entry point), else from
    ``ohio_opt``'s own packages alone. ``commit`` is the commit the cell started at, written
    beside the artefacts it builds. ``reused`` lists, as the cell runs, the shared artefacts
    it was handed that another cell or process had built (the runner stores it in the
    record's provenance).
    """

    def __init__(self, cell: Cell, preset: Preset, *, root: str | os.PathLike[str] | None = None,
                 device: str = "cpu", threads: int = 1, code: str | None = None,
                 commit: str | None = None) -> None:
        base = Path(root) if root is not None else cache_root() / "experiments"
        self.cell = cell
        self.preset = preset
        self.budget: dict[str, Any] = preset.budget()
        self.checkpoint_dir = base / slug(cell.domain) / cell.preset / cell.id
        self.cache_dir = base / slug(cell.domain) / "shared"
        self.device = device
        self.threads = int(threads)
        self.log = logging.getLogger(f"ohio_opt.experiments.{cell.domain}.{cell.id}")
        self.commit = commit
        self.reused: list[dict[str, Any]] = []
        self._code = code
        self._memo: dict[Path, Any] = _PROCESS_MEMO

    @property
    def code(self) -> str:
        """The code fingerprint that keys this cell's shared artefacts."""
        if self._code is None:
            try:
                module = type(domain(self.cell.domain)).__module__
            except InputError:  # a domain this process does not know: the core's code alone
                module = "ohio_opt"
            from .provenance import code_fingerprint

            self._code = code_fingerprint(module)
        return self._code

    def shared(self, key: str | Sequence[Any], build: Callable[[], T], *,
               save: Callable[[T, Path], None] | None = None,
               load: Callable[[Path], T] | None = None) -> T:
        """The artefact named ``key``, built by ``build()`` the first time any cell asks.

        ``key`` names the artefact and every setting it depends on (``("dataset", "HR",
        250)``): cells asking for the same key get the same object, as long as the code
        that makes them is the same (:attr:`code` is part of the key, so an artefact built
        by other code is never handed out; a changed statement or data file of the
        domain's package or of ``ohio_opt``'s computing packages builds it afresh, a changed
        comment or docstring does not). The first caller builds it under a file lock (a
        second process asking meanwhile waits, then loads), writes it atomically, and
        later callers load it; within one process it is also kept in memory.
        ``save(obj, path)`` / ``load(path)`` give the file format (default: pickle of
        ``obj``, for artefacts of this package's own making).

        Beside the artefact, ``<name>.key.json`` holds the key and ``<name>.built.json``
        its builder (cell id, domain, preset, commit, code, process, host, when, and the
        seconds ``build()`` took). When the artefact handed out was built by another cell,
        or by another process, an entry ``{"key", "built_by"}`` is appended to
        :attr:`reused` (``built_by`` None when the builder was not written down).
        """
        text = json.dumps(_key_parts(key), sort_keys=True, default=str)
        name = self._artefact_name(key)
        path = self.cache_dir / name
        if path in self._memo:
            self._note_reuse(json.loads(text), _BUILT_BY.get(path))
            return self._memo[path]  # type: ignore[no-any-return]
        load_fn = load or _pickle_load
        save_fn = save or _pickle_save
        meta = self.cache_dir / f"{name}.built.json"
        with _file_lock(self.cache_dir / f".{name}.lock"):
            if path.exists():
                obj = load_fn(path)
                try:
                    built_by = json.loads(meta.read_text())
                except (OSError, ValueError):
                    built_by = None
                self._note_reuse(json.loads(text), built_by)
            else:
                t0 = time.perf_counter()
                obj = build()
                seconds = time.perf_counter() - t0
                save_fn(obj, path)
                (self.cache_dir / f"{name}.key.json").write_text(text + "\n")
                built_by = {"cell": self.cell.id, "domain": self.cell.domain,
                            "preset": self.cell.preset, "commit": self.commit,
                            "code": self.code, "pid": os.getpid(), "host": platform.node(),
                            "finished": _dt.datetime.now(_dt.UTC).isoformat(
                                timespec="seconds"), "seconds": round(seconds, 3)}
                with atomic_write(meta) as fh:
                    fh.write((json.dumps(built_by) + "\n").encode())
        self._memo[path] = obj
        _BUILT_BY[path] = built_by
        return obj

    def progress_dir(self, key: str | Sequence[Any]) -> Path:
        """The folder where building the shared artefact ``key`` keeps its progress.

        For a ``build()`` that takes hours (relabelling a replay buffer, an online training):
        it checkpoints there and resumes from there when a killed run starts again. The
        folder is named as :meth:`shared` names the artefact, so it is keyed by the same
        settings and by :attr:`code` (a build never resumes another key's or other code's
        progress); it is not created here and stays after the artefact is stored.
        """
        return self.cache_dir / "progress" / self._artefact_name(key)

    def _artefact_name(self, key: str | Sequence[Any]) -> str:
        parts = _key_parts(key)
        digest = hashlib.sha256(json.dumps({"key": parts, "code": self.code}, sort_keys=True,
                                           default=str).encode()).hexdigest()
        return slug("-".join(str(p) for p in parts))[:80] + "-" + digest[:10]

    def _note_reuse(self, key: Any, built_by: dict[str, Any] | None) -> None:
        own = (built_by is not None and built_by.get("cell") == self.cell.id
               and built_by.get("pid") == os.getpid())
        if own or any(r["key"] == key for r in self.reused):
            return
        self.reused.append({"key": key, "built_by": built_by})

    def clear_checkpoints(self) -> None:
        """Remove the cell's checkpoint folder (the runner calls it once the result is stored)."""
        import shutil

        shutil.rmtree(self.checkpoint_dir, ignore_errors=True)


def _key_parts(key: str | Sequence[Any]) -> list[Any]:
    return [key] if isinstance(key, str) else list(key)


_PROCESS_MEMO: dict[Path, Any] = {}
_BUILT_BY: dict[Path, dict[str, Any] | None] = {}  # who built each artefact in _PROCESS_MEMO


def _pickle_save(obj: Any, path: Path) -> None:
    with atomic_write(path) as fh:
        pickle.dump(obj, fh, protocol=pickle.HIGHEST_PROTOCOL)


def _pickle_load(path: Path) -> Any:
    with open(path, "rb") as fh:
        return pickle.load(fh)  # noqa: S301 - our own cache files


@contextlib.contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def fit_resumable(learner: Any, dataset: Any, steps: int, context: CellContext, *,
                  name: str = "learner", every: int = 1000) -> Any:
    """Train an ``ohio_opt.rl`` learner for ``steps`` updates, checkpointing every ``every``.

    The checkpoint is ``context.checkpoint_dir / f"{name}.pt"``; when it exists (the cell
    was interrupted) training resumes from it, so the updates already done count toward
    ``steps`` and the result is the one an uninterrupted run gives. Returns the learner.
    """
    if every < 1:
        raise InputError(f"every must be a positive number of updates; got {every}.")
    context.checkpoint_dir.mkdir(parents=True, exist_ok=True)
    learner.fit(dataset, steps, checkpoint_path=context.checkpoint_dir / f"{name}.pt",
                checkpoint_interval=every, progress=False)
    return learner


class Domain(ABC):
    """A domain's results table: its grid of cells, how one runs, the paper's figures.

    Subclasses set the class attributes and implement :meth:`grid` and :meth:`run_cell`.

    ``paper_table`` maps ``(row, column)`` to the paper's figure (an object with ``mean``
    and ``std``, e.g. ``ohio_opt.problems.paper.PaperCell``), handed in by the domain;
    ``rows`` and ``columns`` are the table's labels in order; ``presets`` the budgets by
    name; ``normalisation`` one line saying what 100 means; ``spread`` which standard
    deviation the table prints: ``"seeds"`` (over the seeds' mean scores) or
    ``"episodes"`` (over every evaluation episode of every seed); ``column_labels`` the
    header a rendered table shows for a column where it differs from the label;
    ``choices`` the presets' choices among named alternatives: a size's name and its valid
    values, the first the default where a preset omits it (read with :meth:`choice`).
    :meth:`preset` refuses a preset whose choice is not valid, so no cell listed or run
    from it starts any work; a domain's ``run_cell`` that may be handed another preset's
    context checks ``context.budget`` with :meth:`check_choices` (as
    :class:`FamilyAlgorithmDomain` does).
    """

    name: str = ""
    paper_table: Mapping[tuple[str, str], Any] = {}
    rows: tuple[str, ...] = ()
    columns: tuple[str, ...] = ()
    presets: Mapping[str, Preset] = {}
    normalisation: str = ""
    spread: str = "seeds"
    column_labels: Mapping[str, str] = {}
    choices: Mapping[str, tuple[Any, ...]] = {}

    def check_choices(self, sizes: Mapping[str, Any]) -> None:
        """Refuse ``sizes`` (a preset's, or ``context.budget``) in which a size named in
        :attr:`choices` is not one of its valid values, naming them."""
        for key, valid in self.choices.items():
            if key in sizes and sizes[key] not in valid:
                raise InputError(f"{key} must be one of {', '.join(map(str, valid))}; got "
                                 f"{sizes[key]!r} (the preset's {key!r}).")

    def choice(self, sizes: Mapping[str, Any], key: str) -> Any:
        """The choice ``key`` of ``sizes`` (a preset's, or ``context.budget``): its value,
        checked, or the first valid one where ``sizes`` omits it."""
        if key not in self.choices:
            raise InputError(f"{self.name} declares no choice {key!r}; its choices are "
                             f"{sorted(self.choices)}.")
        self.check_choices({key: sizes[key]} if key in sizes else {})
        return sizes.get(key, self.choices[key][0])

    def normalisation_of(self, preset: str) -> str:
        """What 100 means in the table of ``preset`` (default :attr:`normalisation`; a
        domain whose presets normalise differently says so here)."""
        return self.normalisation

    @abstractmethod
    def grid(self, preset: Preset, seeds: Sequence[int]) -> list[Cell]:
        """Every cell of the table at ``preset`` for ``seeds``, in the table's order."""

    @abstractmethod
    def run_cell(self, cell: Cell, context: CellContext) -> CellOutcome:
        """Train and evaluate one cell (resuming from ``context.checkpoint_dir`` if there)."""

    # The hooks below receive the ``table.ResultTable`` the layer builds from a domain;
    # they annotate it as Any because that module builds on this one.
    def claims(self, table: Any) -> list[ClaimCheck]:
        """The paper's claims checked on ``table`` (a ``ResultTable``); none by default."""
        return []

    def views(self) -> Mapping[str, Callable[[Any], str]]:
        """Other markdown layouts of the table by name (e.g. a paper table that arranges
        some of the grid's entries differently); none by default.

        ``ohio results table DOMAIN --view NAME`` prints one, and a README block
        ``<!-- results:DOMAIN:PRESET:NAME begin -->`` is regenerated from it.
        """
        return {}

    def view(self, name: str) -> Callable[[Any], str]:
        """The view ``name``, or an error listing the known ones."""
        known = self.views()
        if name not in known:
            raise InputError(f"domain {self.name!r} has no view {name!r}; choose from "
                             f"{sorted(known)}.")
        return known[name]

    def normalise(self, scores: np.ndarray, reference: float | None,
                  random: float | None = None) -> np.ndarray:
        """Per-episode normalised scores: ``100 · (score − random) / (reference − random)``.

        With no reference the raw scores are returned.
        """
        scores = np.asarray(scores, dtype=float)
        if reference is None:
            return scores
        low = 0.0 if random is None else float(random)
        if reference == low:
            raise InputError(f"{self.name}: the normalisation reference equals the random "
                             f"score ({reference}); the normalised score is undefined.")
        return 100.0 * (scores - low) / (float(reference) - low)

    # ------------------------------------------------------------------ concrete helpers
    def preset(self, name: str) -> Preset:
        """The preset ``name``, its choices checked (:meth:`check_choices`), or an error
        listing the known ones."""
        try:
            preset = self.presets[name]
        except KeyError:
            raise InputError(f"domain {self.name!r} has no preset {name!r}; choose from "
                             f"{sorted(self.presets)}.") from None
        self.check_choices(preset.sizes)
        return preset

    def cells(self, preset: str, rows: Sequence[str] | None = None,
              columns: Sequence[str] | None = None,
              seeds: int | Sequence[int] | None = None) -> list[Cell]:
        """The grid at ``preset``, restricted to ``rows`` / ``columns`` when given.

        ``seeds``: a count ``N`` (seeds ``0 … N−1``), a sequence of seeds, or None for the
        preset's own.
        """
        p = self.preset(preset)
        for what, given, known in (("row", rows, self.rows), ("column", columns, self.columns)):
            unknown = [v for v in (given or ()) if v not in known]
            if unknown:
                raise InputError(f"domain {self.name!r} has no {what} {unknown}; choose "
                                 f"from {list(known)}.")
        if seeds is None:
            chosen: tuple[int, ...] = p.seeds
        elif isinstance(seeds, int):
            if seeds < 1:
                raise InputError(f"seeds must be a positive count; got {seeds}.")
            chosen = tuple(range(seeds))
        else:
            chosen = tuple(int(s) for s in seeds)
        out = [c for c in self.grid(p, chosen)
               if (rows is None or c.dataset in rows) and (columns is None or c.column in columns)]
        return out

    def cell(self, dataset: str, column: str, family: str, algorithm: str, seed: int,
             preset: str | Preset, **options: Any) -> Cell:
        """A :class:`Cell` of this domain (a convenience for :meth:`grid`)."""
        name = preset.name if isinstance(preset, Preset) else preset
        return Cell(self.name, dataset, column, family, algorithm, seed, name, Options(options))

    def family_algorithm_grid(self, preset: Preset, seeds: Sequence[int],
                              single: Sequence[str] = ("behaviour",)) -> list[Cell]:
        """The grid of a table whose columns read ``"<family> <algorithm>"``
        (``"OHIO IQL"``; the algorithm is the last word, so a family may have spaces:
        ``"E2E (shares) IQL"``): every row × column × seed, in the table's order; a column
        named in ``single`` (a behaviour policy's own score) is one cell of seed 0 whose
        family and algorithm are the column's name."""
        out = []
        for row in self.rows:
            for column in self.columns:
                if column in single:
                    out.append(self.cell(row, column, column, column, 0, preset))
                    continue
                parts = column.rsplit(" ", 1)
                if len(parts) != 2 or not all(p.strip() for p in parts):
                    raise InputError(
                        f"{self.name}: column {column!r} is not '<family> <algorithm>'; "
                        f"name it so, list it in single=, or write the domain's own grid().")
                out += [self.cell(row, column, parts[0], parts[1], s, preset) for s in seeds]
        return out


class FamilyAlgorithmDomain(Domain):
    """A table of learners by family and algorithm, as the network domains' tables are.

    Columns read ``"<family> <algorithm>"`` (the family, such as ``E2E`` or ``OHIO``, then
    a key of ``ohio_opt.rl.ALGORITHMS``; see :meth:`Domain.family_algorithm_grid`), and
    the columns in :attr:`single` are a behaviour policy's own score, one cell each.
    :meth:`run_cell` refuses a cell outside :attr:`~Domain.rows` × :attr:`~Domain.columns`
    or a budget whose choices are not valid (:meth:`~Domain.check_choices`), before any
    work, and hands the others to :meth:`run_behaviour` (a :attr:`single` column),
    :meth:`run_online` (an algorithm that ``trains_online``: SAC) or :meth:`run_offline`
    (one trained on a dataset), which a subclass implements.
    """

    single: tuple[str, ...] = ("behaviour",)

    def grid(self, preset: Preset, seeds: Sequence[int]) -> list[Cell]:
        return self.family_algorithm_grid(preset, seeds, self.single)

    def run_cell(self, cell: Cell, context: CellContext) -> CellOutcome:
        if cell.dataset not in self.rows or cell.column not in self.columns:
            raise InputError(f"{self.name} has no cell ({cell.dataset!r}, {cell.column!r}); "
                             f"rows {list(self.rows)}, columns {list(self.columns)}.")
        self.check_choices(context.budget)
        if cell.column in self.single:
            return self.run_behaviour(cell, context)
        from ohio_opt.rl import algorithm_class

        if algorithm_class(cell.algorithm).trains_online:
            return self.run_online(cell, context)
        return self.run_offline(cell, context)

    @abstractmethod
    def run_behaviour(self, cell: Cell, context: CellContext) -> CellOutcome:
        """Score the behaviour policy of a :attr:`single` column."""

    @abstractmethod
    def run_online(self, cell: Cell, context: CellContext) -> CellOutcome:
        """Train (online, from scratch) and evaluate the learner of an online algorithm."""

    @abstractmethod
    def run_offline(self, cell: Cell, context: CellContext) -> CellOutcome:
        """Train (on the row's dataset) and evaluate the learner of an offline algorithm."""


_REGISTERED: dict[str, Domain] = {}


def register(instance: Domain) -> Domain:
    """Make ``instance`` known to :func:`domain` in this process (tests, notebooks)."""
    if not isinstance(instance, Domain):
        raise InputError(f"register() takes a Domain instance; got {type(instance).__name__}.")
    if not instance.name:
        raise InputError("a domain needs a name before it is registered.")
    _REGISTERED[instance.name] = instance
    return instance


def _entry_points() -> dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def domains() -> list[str]:
    """Names of the known domains (entry points and :func:`register`-ed), sorted."""
    return sorted({*_entry_points(), *_REGISTERED})


def domain(name: str) -> Domain:
    """The domain called ``name``: registered in-process, else loaded from its entry point."""
    if name in _REGISTERED:
        return _REGISTERED[name]
    eps = _entry_points()
    if name not in eps:
        raise InputError(f"unknown domain {name!r}; known domains: {domains()}. A domain "
                         f"is registered through the {ENTRY_POINT_GROUP!r} entry-point "
                         "group or ohio_opt.experiments.register().")
    try:
        obj = eps[name].load()
    except (ImportError, AttributeError) as err:
        raise InputError(f"domain {name!r} is declared as {eps[name].value!r} but cannot be "
                         f"loaded ({type(err).__name__}: {err}); is its package complete "
                         "and installed (pip install -e .)?") from err
    if not isinstance(obj, Domain):
        raise InputError(f"entry point {name!r} = {eps[name].value!r} is a "
                         f"{type(obj).__name__}, not a Domain instance.")
    _REGISTERED[name] = obj
    return obj
