"""Running a grid of cells: in-process, or as Ray tasks on this machine or a cluster.

:func:`run_cells` skips cells the store already has, runs the others and stores each result
as soon as it arrives, so an interrupted grid loses at most the cells in flight (and those
resume from their training checkpoints). A failing cell is reported with its traceback
and never stops the others.

Ray Core rather than Ray Tune: a cell is one self-contained training-and-evaluation job
with a fixed budget, not a trial of a hyper-parameter search; Core tasks give exactly the
scheduling needed (per-task ``num_cpus`` / ``num_gpus``, retries when a worker dies)
without Tune's trial directories, reporters and search state, and results go to our own
store rather than Tune's. ``ray`` is imported only when ``backend="ray"``.

**Provenance per cell.** Each cell reads, where it starts (on the Ray worker that runs
it), the commit of the repository holding its domain's code and the uncommitted changes
of that code (:func:`ohio_opt.experiments.provenance.tree_state`: the domain's package and
``ohio_opt``'s computing packages; edits to results, READMEs or tests do not count). A
cell whose code has uncommitted changes is refused unless ``allow_dirty`` is given; then
its record keeps the diff's SHA-256 and the changed files. Outside a git checkout (an
installed package, or no ``git``) the commit is None with the reason, and nothing is
refused. The record's ``provenance`` also holds the code fingerprint that keyed the cell's
shared artefacts and the artefacts it reused from another cell or process
(:attr:`CellContext.reused`). A module imported before the cell started keeps the code it
was imported with: when the commit at the cell's start differs from the one at the run's
start, ``run_commit`` says so.

**Wall time over attempts.** A cell interrupted (a session ending, a killed worker) and
resumed from its checkpoints took the time of every attempt, not only the last one's: each
attempt's seconds are kept in ``attempts.json`` in the cell's checkpoint folder, rewritten
every :data:`HEARTBEAT_SECONDS` while it runs, and the record's ``wall_seconds`` is their
sum over the attempts with the cell's code fingerprint (those whose progress the last
attempt could resume), listed in ``provenance["attempts"]``.
"""

from __future__ import annotations

import json
import os
import platform
import threading
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ohio_opt._files import atomic_write
from ohio_opt._validation import positive_int
from ohio_opt.errors import InputError

from .cells import Cell
from .domain import CellContext, CellOutcome, Domain, domain
from .provenance import TreeState, code_fingerprint, tree_state
from .resources import worker_threads
from .store import Store, run_info

__all__ = ["run_cells", "RunReport", "CellFailure", "execute_cell", "BACKENDS",
           "ALLOW_DIRTY_ENV"]

BACKENDS = ("local", "ray")
ALLOW_DIRTY_ENV = "OHIO_ALLOW_DIRTY"
"""An environment variable: ``1`` (or ``true``, ``yes``) acts as ``allow_dirty=True``."""


def _env_allows_dirty() -> bool:
    return os.environ.get(ALLOW_DIRTY_ENV, "").strip().lower() in ("1", "true", "yes")


def _dirty_message(dom: Domain, state: TreeState, when: str) -> str:
    files = ", ".join(state.changed[:8]) + (f" and {len(state.changed) - 8} more"
                                            if len(state.changed) > 8 else "")
    return (f"the code of domain {dom.name!r} has uncommitted changes {when} ({files}), so "
            f"a cell run from it could not be reproduced from its commit "
            f"{(state.commit or '')[:12]}. Commit the changes, or pass allow_dirty=True "
            "(`ohio run ... --allow-dirty`) to store its cells anyway, with the diff's hash "
            "and the changed files recorded.")


@dataclass(frozen=True)
class CellFailure:
    """A cell that raised (or whose worker died): the error's one line and its traceback."""

    cell: Cell
    error: str
    traceback: str


@dataclass
class RunReport:
    """What :func:`run_cells` did: cells stored now, skipped (already stored), failed."""

    done: list[Cell] = field(default_factory=list)
    skipped: list[Cell] = field(default_factory=list)
    failed: list[CellFailure] = field(default_factory=list)
    wall_seconds: float = 0.0

    @property
    def ok(self) -> bool:
        """Whether no cell failed."""
        return not self.failed

    def summary(self) -> str:
        text = (f"{len(self.done)} cell(s) run, {len(self.skipped)} already stored, "
                f"{len(self.failed)} failed, in {self.wall_seconds:.1f} s.")
        if not self.failed:
            return text
        parts = [text, "", "Failed cells:"]
        for f in self.failed:
            parts += [f"- {f.cell} ({f.cell.id}): {f.error}", _indent(f.traceback.rstrip())]
        return "\n".join(parts)


def _indent(text: str) -> str:
    return "\n".join("    " + line for line in text.splitlines())


#: Seconds between two writes of a running cell's elapsed time: what an interruption can
#: leave uncounted in the record's ``wall_seconds``.
HEARTBEAT_SECONDS = 30.0


class _AttemptClock:
    """The wall time of a cell over its attempts (module docstring), as a context manager
    around one attempt: ``total`` the seconds of this attempt and the earlier ones with the
    same code, ``attempts`` their entries (``code``, ``commit``, ``started``, ``seconds``)."""

    def __init__(self, folder: Path, code: str, commit: str | None,
                 heartbeat: float | None = None) -> None:
        self.path = folder / "attempts.json"
        self.code, self.commit = code, commit
        self.heartbeat = float(HEARTBEAT_SECONDS if heartbeat is None else heartbeat)
        self.earlier = self._read()
        self.t0 = 0.0
        self.started = ""
        self._elapsed: float | None = None  # frozen when the attempt ends
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _read(self) -> list[dict[str, Any]]:
        try:
            data = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return []  # none yet, or unreadable: count this attempt alone
        return [a for a in data if isinstance(a, dict)] if isinstance(data, list) else []

    @property
    def seconds(self) -> float:
        """This attempt's seconds so far (its whole time once it has ended)."""
        if self._elapsed is not None:
            return self._elapsed
        return time.perf_counter() - self.t0

    @property
    def attempts(self) -> list[dict[str, Any]]:
        now = {"code": self.code, "commit": self.commit, "started": self.started,
               "seconds": round(self.seconds, 3)}
        return [*self.earlier, now]

    @property
    def total(self) -> float:
        return sum(float(a.get("seconds", 0.0)) for a in self.attempts
                   if a.get("code") == self.code)

    def _write(self) -> None:
        with atomic_write(self.path) as fh:
            fh.write(json.dumps(self.attempts).encode())

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat):
            try:
                self._write()
            except OSError:  # a full or vanished disk must not kill the cell
                pass

    def __enter__(self) -> _AttemptClock:
        import datetime as _dt

        self.t0 = time.perf_counter()
        self.started = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        self._write()
        self._thread = threading.Thread(target=self._beat, name="ohio-attempt-clock",
                                        daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self._elapsed = time.perf_counter() - self.t0
        self._write()  # a failed attempt's time counts when the cell runs again


def execute_cell(dom: Domain, cell: Cell, *, cache: str | None = None, device: str = "cpu",
                 threads: int = 1, clear: bool = True,
                 allow_dirty: bool = False) -> dict[str, Any]:
    """Run one cell where this is called (the Ray task's body, and the local backend's).

    At the cell's start the commit and the uncommitted changes of its domain's code are read
    here (:func:`~ohio_opt.experiments.provenance.tree_state`); with uncommitted changes
    the cell is refused (an InputError) unless ``allow_dirty``. The cell runs inside
    :func:`worker_threads` with ``threads`` threads (torch's, CasADi's and
    ``OMP_NUM_THREADS``, whatever the caller's environment says), its shared artefacts
    keyed with its code's fingerprint. Returns ``{"outcome", "wall_seconds", "machine",
    "provenance"}``, ``wall_seconds`` summed over the cell's attempts (module docstring);
    the outcome's budget is the preset's sizes updated with what the domain reported;
    ``provenance`` holds ``per_cell`` (True), ``commit`` (None with ``commit_reason``
    outside a git checkout), ``dirty`` (with ``diff_sha256`` and ``changed_files``),
    ``code``, ``reused`` (:attr:`CellContext.reused`) and ``attempts``. With ``clear`` the
    cell's checkpoints are removed once it has finished; the runner passes ``clear=False``
    and removes them only after the result is stored, so a run interrupted
    in between resumes from them.
    """
    module = type(dom).__module__
    state = tree_state(module)
    if state.dirty and not allow_dirty:
        raise InputError(_dirty_message(dom, state, f"at the start of the cell {cell.id}"))
    code = code_fingerprint(module)
    context = CellContext(cell, dom.preset(cell.preset), root=cache, device=device,
                          threads=threads, code=code, commit=state.commit)
    with _AttemptClock(context.checkpoint_dir, code, state.commit) as clock, \
            worker_threads(threads):
        outcome = dom.run_cell(cell, context)
    wall = clock.total
    if not isinstance(outcome, CellOutcome):
        raise InputError(f"{dom.name}.run_cell returned a {type(outcome).__name__}; it must "
                         "return a CellOutcome.")
    outcome.budget = {**context.budget, **outcome.budget}
    if clear:
        context.clear_checkpoints()
    provenance = {"per_cell": True, **state.to_dict(), "code": code,
                  "reused": list(context.reused), "attempts": clock.attempts}
    return {"outcome": outcome, "wall_seconds": wall,
            "machine": {"cores": os.cpu_count(), "hostname": platform.node(),
                        "threads": threads, "device": device},
            "provenance": provenance}


def _clear(dom: Domain, cell: Cell, cache: str | None) -> None:
    CellContext(cell, dom.preset(cell.preset), root=cache).clear_checkpoints()


def _resolve(cells: Sequence[Cell], domains: dict[str, Domain] | None) -> dict[str, Domain]:
    out = dict(domains or {})
    for name in {c.domain for c in cells}:
        if name not in out:
            out[name] = domain(name)
    return out


def run_cells(cells: Sequence[Cell], *, backend: str = "local", address: str | None = None,
              device: str = "cpu", cpus_per_cell: int = 1,
              store: Store | str | os.PathLike[str] = "results", progress: bool = True,
              command: str | None = None, cache: str | os.PathLike[str] | None = None,
              max_retries: int = 3, domains: dict[str, Domain] | None = None,
              allow_dirty: bool = False) -> RunReport:
    """Run every cell of ``cells`` that ``store`` lacks and store each result as it arrives.

    Parameters
    ----------
    cells
        From :meth:`Domain.cells`; the domains are looked up by name (:func:`domain`)
        unless given in ``domains``.
    backend
        ``"local"``: one after another in this process (no Ray). ``"ray"``: one Ray task
        per cell; ``ray.init()`` on this machine's cores unless Ray is already initialised,
        or joins the cluster at ``address``.
    device, cpus_per_cell
        Each cell's resources: ``num_cpus=cpus_per_cell`` and, for ``device="cuda"``,
        ``num_gpus=1``; the cell sees them as ``context.device`` / ``context.threads``.
    store
        A :class:`Store` or its root folder.
    progress
        A tqdm bar (cells done / running / failed, ETA). Nothing else is printed: the
        caller reports ``report.failed`` (``report.summary()`` lists them).
    command
        The command recorded with each result (default: this process's command line).
    cache
        Root of the checkpoints and shared artefacts (default
        ``$OHIO_CACHE/experiments`` or ``~/.cache/ohio-opt/experiments``).
    max_retries
        Ray only: how often a cell whose worker died is started again; it resumes from its
        checkpoint. A cell that raises is not retried.
    allow_dirty
        Run and store cells whose domain's code has uncommitted changes (their records keep
        the diff's hash and the changed files). Without it (the default) such a run is
        refused before any work, with a message saying to commit or pass ``allow_dirty``;
        a cell whose code became dirty after the run started fails with that message and
        is not stored. The environment variable ``OHIO_ALLOW_DIRTY=1``
        (:data:`ALLOW_DIRTY_ENV`) has the same effect, for test suites and scripts run
        from a development tree. Outside a git checkout nothing is refused (the records
        say why they have no commit).

    Each cell's record holds the provenance read where and when the cell started (see
    :func:`execute_cell`); ``run_commit`` is added when the commit at the run's start
    differs.

    Returns a :class:`RunReport`; failed cells are in ``report.failed`` with tracebacks.
    """
    if backend not in BACKENDS:
        raise InputError(f"backend must be one of {BACKENDS}; got {backend!r}.")
    if device not in ("cpu", "cuda"):
        raise InputError(f"device must be 'cpu' or 'cuda'; got {device!r}.")
    positive_int(cpus_per_cell, "cpus_per_cell")
    if address is not None and backend != "ray":
        raise InputError("address joins a Ray cluster; pass backend='ray' with it.")
    st = store if isinstance(store, Store) else Store(store)
    doms = _resolve(cells, domains)
    for cell in cells:
        doms[cell.domain].preset(cell.preset)  # refuse an unknown preset before any work
    t0 = time.perf_counter()
    report = RunReport()
    todo: list[Cell] = []
    for cell in dict.fromkeys(cells):
        (report.skipped if st.has(cell) else todo).append(cell)
    allow = bool(allow_dirty) or _env_allows_dirty()
    run_commits: dict[str, str | None] = {}
    for name in dict.fromkeys(c.domain for c in todo):  # refuse before any work
        state = tree_state(type(doms[name]).__module__)
        if state.dirty and not allow:
            raise InputError(_dirty_message(doms[name], state, "in this tree"))
        run_commits[name] = state.commit
    info = {**run_info(command=command, device=device), "run_commits": run_commits}
    cache_s = None if cache is None else str(Path(cache).resolve())
    bar = _Progress(len(todo), progress)
    try:
        if backend == "local":
            _run_local(todo, doms, st, info, cache_s, device, cpus_per_cell, allow, report,
                       bar)
        else:
            _run_ray(todo, doms, st, info, cache_s, device, cpus_per_cell, allow, address,
                     max_retries, report, bar)
    finally:
        bar.close()
        report.wall_seconds = time.perf_counter() - t0
    return report


def _store(st: Store, cell: Cell, result: dict[str, Any], info: dict[str, Any]) -> None:
    machine = {**info["machine"], **result["machine"]}
    provenance = dict(result["provenance"])
    run_commit = info["run_commits"].get(cell.domain)
    if run_commit != provenance["commit"]:
        provenance["run_commit"] = run_commit
    rest = {k: v for k, v in info.items() if k != "run_commits"}
    st.save(cell, result["outcome"], result["wall_seconds"],
            {**rest, "machine": machine, "commit": provenance["commit"],
             "provenance": provenance})


def _run_local(todo: list[Cell], doms: dict[str, Domain], st: Store, info: dict[str, Any],
               cache: str | None, device: str, threads: int, allow_dirty: bool,
               report: RunReport, bar: _Progress) -> None:
    for cell in todo:
        bar.update(running=1)
        try:
            result = execute_cell(doms[cell.domain], cell, cache=cache, device=device,
                                  threads=threads, clear=False, allow_dirty=allow_dirty)
        except Exception as err:  # one failing cell never stops the others
            report.failed.append(CellFailure(cell, f"{type(err).__name__}: {err}",
                                             traceback.format_exc()))
            bar.update(running=0, failed=1)
            continue
        _store(st, cell, result, info)
        _clear(doms[cell.domain], cell, cache)  # only once the result is safe
        report.done.append(cell)
        bar.update(running=0, done=1)


def _run_ray(todo: list[Cell], doms: dict[str, Domain], st: Store, info: dict[str, Any],
             cache: str | None, device: str, cpus: int, allow_dirty: bool,
             address: str | None,
             max_retries: int, report: RunReport, bar: _Progress) -> None:
    try:
        import ray
    except ImportError as err:
        raise InputError("backend='ray' needs Ray: pip install 'ohio-opt[ray]'.") from err
    if not todo:
        return
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
    try:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        from .resources import check_fits

        check_fits(ray, cpus, 1 if device == "cuda" else 0, "cell",
                   "cpus_per_cell (--cpus-per-cell)" + (" or use device='cpu'"
                                                         if device == "cuda" else ""))

        task = ray.remote(_ray_task).options(
            num_cpus=cpus, num_gpus=1 if device == "cuda" else 0, max_retries=max_retries,
            retry_exceptions=False)
        clear = ray.remote(num_cpus=0)(_clear)
        cleared: list[Any] = []
        refs = {name: ray.put(doms[name]) for name in {c.domain for c in todo}}
        pending = {task.remote(refs[c.domain], c, cache, device, cpus, allow_dirty): c
                   for c in todo}
        total_cpus = float(ray.cluster_resources().get("CPU", cpus))
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in ready:
                cell = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as err:  # the task raised or its worker died for good
                    cause = getattr(err, "cause", None) or err
                    report.failed.append(CellFailure(
                        cell, f"{type(cause).__name__}: {cause}".splitlines()[0],
                        str(err)))
                    bar.update(failed=1)
                    continue
                _store(st, cell, result, info)
                # The checkpoints live on the node that ran the cell: cleared there, and
                # only now that the result is stored.
                where = NodeAffinitySchedulingStrategy(result["node"], soft=True)
                cleared.append(clear.options(scheduling_strategy=where).remote(
                    refs[cell.domain], cell, cache))
                report.done.append(cell)
                bar.update(done=1)
            free = float(ray.available_resources().get("CPU", 0.0))
            bar.update(running=min(len(pending), int(round((total_cpus - free) / cpus))))
        if cleared:
            ray.wait(cleared, num_returns=len(cleared), timeout=60.0)
    finally:
        if started:
            ray.shutdown()


def _ray_task(dom: Domain, cell: Cell, cache: str | None, device: str,
              threads: int, allow_dirty: bool) -> dict[str, Any]:
    import ray

    result = execute_cell(dom, cell, cache=cache, device=device, threads=threads,
                          clear=False, allow_dirty=allow_dirty)
    return {**result, "node": ray.get_runtime_context().get_node_id()}


class _Progress:
    """A tqdm bar over the cells to run: done, running and failed counts, and the ETA."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.counts = {"done": 0, "running": 0, "failed": 0}
        self.bar: Any = None
        if enabled and total:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, desc="cells", unit="cell", dynamic_ncols=True)

    def update(self, *, done: int = 0, failed: int = 0, running: int | None = None) -> None:
        self.counts["done"] += done
        self.counts["failed"] += failed
        if running is not None:
            self.counts["running"] = running
        if self.bar is not None:
            if done or failed:
                self.bar.update(done + failed)
            self.bar.set_postfix(self.counts, refresh=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
