"""The experiment layer: a domain's results table as a grid of cells, run and stored.

A **cell** (:class:`Cell`) is one seed of one table entry: ``domain``, ``dataset`` (the
table's row), ``column`` (the table's column label), ``family`` (``"OHIO"``, ``"E2E"`` or a
baseline's name), ``algorithm`` (``"BC"``, ``"IQL"``, ``"CQL"``, ...), ``seed``, ``preset``
(the budget's name) and a few scalar ``options``. ``cell.id`` is a deterministic,
filename-safe slug.

A **preset** (:class:`Preset`) is a named budget: a mapping of the domain's sizes (dataset
episodes, width, updates, evaluation episodes, ...) and its seeds. Domains offer at least
``quick`` (seconds per cell, run in CI) and usually ``reduced`` and ``paper``.

A **domain** subclasses :class:`Domain`::

    class MyDomain(Domain):
        name = "my_domain"
        paper_table = TABLE9                  # (row, column) -> PaperCell, from the domain
        rows = ("A", "B")
        columns = ("OHIO BC", "E2E BC")
        presets = {"quick": Preset("quick", {"episodes": 4, "updates": 100}, seeds=(0, 1))}
        normalisation = "Normalised score 100 × return / expert return."
        spread = "seeds"                      # or "episodes": which std the table prints

        def grid(self, preset, seeds):        # the table, declared once
            return [self.cell(r, c, c.split()[0], "BC", s, preset)
                    for r in self.rows for c in self.columns for s in seeds]

        def run_cell(self, cell, context):
            data = context.shared(("dataset", cell.dataset, context.budget["episodes"]),
                                  lambda: collect(...))
            ...  # train (fit_resumable(learner, data, steps, context)), evaluate
            return CellOutcome(scores=returns, reference=expert_return)

        def claims(self, table):               # optional; see .claims
            return [check("OHIO ≈ E2E", lambda f: near(f.get("A", "OHIO BC"),
                                                        f.get("A", "E2E BC")),
                          table, self.paper_table)]

    DOMAIN = MyDomain()

and is named in the ``ohio_opt.domains`` entry-point group of its distribution
(``my_domain = "my_pkg.experiment:DOMAIN"``); :func:`domain` and :func:`domains` look
domains up, so this package never imports one. :meth:`Domain.cells` gives the grid at a
preset, restricted to rows, columns and seeds. A table of learners by family and
algorithm (columns ``"OHIO IQL"``, ``"E2E SAC"``, a behaviour column) subclasses
:class:`FamilyAlgorithmDomain`: its grid is read from the columns and ``run_cell`` hands a
cell to ``run_behaviour``, ``run_online`` (SAC) or ``run_offline``.

:meth:`Domain.run_cell` gets a :class:`CellContext`: ``checkpoint_dir`` (the cell's own
folder under ``~/.cache/ohio-opt/experiments/<domain>/<preset>/<cell.id>/``, or under
``$OHIO_CACHE``), ``cache_dir`` and ``shared(key, build)`` for artefacts the cells share
(built once, under a file lock, written atomically), ``device``, ``threads``, ``budget``
and ``log``. It returns a :class:`CellOutcome`: the raw score of every evaluation episode,
the normalisation reference (the table normalises, the store keeps raw returns),
constraint violations, extra metrics and the budget actually used.

The **store** (:class:`Store`) keeps one JSON per finished cell at
``results/<domain>/<preset>/<cell.id>.json`` with the scores per episode, mean ± std,
violations, budget, wall time, machine, commit, command and package versions;
:func:`build_table` and :func:`render_markdown` / :func:`render_json` turn a domain's
records into its table beside the paper's figures, with the claims and the budget line.
A claim (:mod:`.claims`) is stated once as a rule on a table's numbers and checked on
ours and on the paper's: it holds, does not hold, or is undetermined (fewer than 3 seeds,
cells not shown converged, a difference within the seeds' spread).

**Running**: :func:`run_cells` runs the cells the store lacks, in-process
(``backend="local"``) or as Ray Core tasks (``backend="ray"``, ``address=`` to join a
cluster), each with its declared resources, stores each result as it arrives, reports
failed cells with their tracebacks (:class:`RunReport`) and shows a progress bar.
:func:`fit_resumable` trains an ``ohio_opt.rl`` learner with checkpoints in the cell's
folder, so a cell whose worker died resumes where it stopped. The ``ohio run`` and ``ohio
results`` commands wrap these.

Each cell runs on ``cpus_per_cell`` threads: torch's, CasADi's batched maps' and
``OMP_NUM_THREADS`` are set for the cell and restored after it, on either backend. A cell's
checkpoints are removed only once its result is stored.

**Relabelling and evaluation on Ray**: ``relabel(..., backend="ray", address=None)``
shards the windows by episode over Ray tasks (``sharding``) and returns the serial run's
dataset byte for byte (``ohio relabel --backend ray``); ``evaluate(..., backend="ray")``
shards the episodes, each task building its environment from the pickled factory, and
returns the serial run's episodes.

Nothing here imports torch; ray is imported only when the Ray backend is used.
"""

from .cells import Cell, Options, Preset, slug
from .domain import (
    ENTRY_POINT_GROUP,
    CellContext,
    CellOutcome,
    ClaimCheck,
    Domain,
    FamilyAlgorithmDomain,
    cache_root,
    default_store,
    domain,
    domains,
    fit_resumable,
    register,
)
from .runner import BACKENDS, CellFailure, RunReport, execute_cell, run_cells
from .store import CellRecord, Store, run_info
from .table import Entry, ResultTable, build_table, render_json, render_markdown

__all__ = [
    "Cell",
    "Options",
    "Preset",
    "slug",
    "Domain",
    "FamilyAlgorithmDomain",
    "CellContext",
    "CellOutcome",
    "ClaimCheck",
    "ENTRY_POINT_GROUP",
    "cache_root",
    "default_store",
    "domain",
    "domains",
    "register",
    "fit_resumable",
    "run_cells",
    "RunReport",
    "CellFailure",
    "execute_cell",
    "BACKENDS",
    "Store",
    "CellRecord",
    "run_info",
    "Entry",
    "ResultTable",
    "build_table",
    "render_markdown",
    "render_json",
]
