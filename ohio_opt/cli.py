"""The ``ohio`` command: relabel datasets on disk, inspect them, run and render result tables.

    ohio info DATA.npz
    ohio relabel LOW.npz --controller my_pkg.my_mod:make_controller --out HIGH.npz \
        [--horizon T] [--method auto] [--max-residual R] [--stride K] [--chunk-size C] \
        [--threads N] [--carry FIELD ...] [--init zeros|start|target|FILE.npy] [--resume] \
        [--checkpoint DIR] [--backend local|ray] [--address A] [--quiet]
    ohio calibrate LOW.npz --controller my_pkg.my_mod:make_controller --out THETA.json \
        [--horizon T] [--method auto] [--loss linear|huber|cauchy] [--max-iterations K]

``ohio calibrate`` estimates the params that the controller's mapping names under
``parameters`` (with ``initial`` values, optionally ``lower``/``upper``) from windows of
the trajectories (``ohio_opt.calibrate``), prints them with their standard deviations and
rank, and writes the result as JSON.

``--controller`` names a function taking no arguments that returns the controller as an
``ohio_opt.Hierarchy`` (the controller, dynamics, horizon, functions, goal bounds and
inverse options in one object; the flags may add ``--method`` where it states none, and
``--stride``, ``--max-residual``, ``--carry``, ``--init``), ``(policy, dynamics)``,
``(policy, dynamics, horizon)`` or a mapping. The mapping holds
``policy`` and optionally ``dynamics``, ``horizon``, ``method``, ``options`` (a dict of
``derive_inverse`` options: bounds, restarts, init, ...) and any relabel option a command
line cannot hold: ``state_fn``, ``action_fn``, ``params_fn``, ``reward_fn``, ``prior``,
``prior_weight``, ``init``, ``temporal_prior``, ``noise_variance``, ``goal_bounds``,
``stride``, ``max_residual``, ``carry`` (as ``relabel`` takes them). An unknown key is
refused, naming the known ones; an option stated both by the module and by its flag is
refused (state it in one place). A function that raises is reported in one line (exit 2).
``dynamics`` may be None for the observed-action case and ``policy`` may be a sequence of
policies, one per low-level step. The horizon (low-level steps per goal) is ``--horizon``,
else what the module states: the returned horizon, a module attribute ``HORIZON``, or the
length of a sequence of policies. With one policy and no stated horizon the command
refuses to guess. ``--carry`` names extra fields of the trajectories to copy into the
output, taken at each kept window's first row (``relabel(carry=...)``); an unknown name is
refused before any window is solved. ``--init`` gives the iterative inverses' starting
goals (``relabel(init=...)``): ``zeros``, ``start`` (each window's start state) or
``target`` (the state after its last step), where the goal has the controller state's
width, or a ``.npy`` file of one ``(n_goal,)`` goal or one row per low-level row.

``ohio relabel`` (with the local backend) saves every completed chunk in a checkpoint
directory (``--checkpoint``, default ``OUT.partial/`` next to the output); after an
interruption, the same command with ``--resume`` continues from the last completed chunk and
writes the same file, byte for byte, that an uninterrupted run would have (for ``dual_lp``
and ``kkt``, which solve windows in groups, give a fixed ``--chunk-size`` to be sure of
every bit). The checkpoint is removed once the output is written.

The experiment runner (``ohio_opt.experiments``)::

    ohio run DOMAIN --preset P [--rows R ...] [--columns C ...] [--seeds N] \
        [--backend local|ray] [--address A] [--device cpu|cuda] [--cpus-per-cell N] \
        [--results DIR] [--allow-dirty] [--quiet] [--verbose]
    ohio results table DOMAIN [--preset P] [--format markdown|json] [--view V] [--results DIR]
    ohio results readme [--check] [--file F ...] [--results DIR]
    ohio results domains
    ohio results audit DOMAIN [--preset P] [--mark] [--results DIR]

``ohio run`` runs the domain's grid at the preset, skipping cells already in the store
(``--results``, default ``results``; for the ``quick`` preset, a smoke run,
``quick-results`` under the cache root ``$OHIO_CACHE`` or ``~/.cache/ohio-opt``, where
``ohio results table`` and ``audit`` at ``--preset quick`` read it); it exits with 1 when
a cell failed, after the others finished and the failures were listed. Each result is stored
as its cell finishes: after an interruption the same command runs the cells still missing, a
cell that was running resuming from its training checkpoint. Each record holds the commit
read at its cell's start; when the domain's code has uncommitted changes the run is refused
(exit 2) unless ``--allow-dirty`` is given, and the records then keep the diff's hash and
the changed files. ``ohio results audit`` lists each stored record's provenance issues
(uncommitted changes, no commit or package versions, training done elsewhere unsaid, a
commit lacking the domain's code); ``--mark`` writes them into the older records, changing
no number. ``ohio results table`` prints the table from the store beside the paper's figures
(``--view V``: the domain's other layout ``V`` of it, e.g. a paper table arranged
differently). ``ohio results readme`` regenerates, in ``README.md`` and the store's
``<domain>/README.md`` files (or ``--file``), the blocks between
``<!-- results:DOMAIN:PRESET begin -->`` and ``<!-- results:DOMAIN:PRESET end -->``
(``results:DOMAIN:PRESET:V`` for a view); with ``--check`` it changes nothing and exits with
1 when a block differs from the store.

Exit codes: 0 success; 1 an unexpected error (with a traceback), a failed cell (``ohio
run``) or a stale result block (``ohio results readme --check``); 2 a bad argument, input
file or controller (one line on stderr); 130 interrupted by Ctrl-C (SIGINT); 143 ended by
SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib
import json
import logging
import os
import signal
import sys
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ._validation import horizon as check_horizon
from ._version import __version__
from .datasets import HighLevelDataset, Trajectories, npz_path
from .errors import InputError, OhioError
from .hierarchy import Hierarchy
from .inverse import METHODS, derive_inverse
from .relabel import relabel

__all__ = ["main"]

EXIT_ERROR = 2
EXIT_SIGINT = 130
EXIT_SIGTERM = 143


class _Terminated(BaseException):
    """SIGTERM arrived while the command ran."""


def _load_any(path: Path) -> Trajectories | HighLevelDataset:
    kind = ""
    with contextlib.suppress(Exception):  # Trajectories.load reports what is wrong.
        # Opened here so that a truncated file leaves no handle open.
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            kind = str(z["__kind__"]) if "__kind__" in z.files else ""
    cls = HighLevelDataset if kind == HighLevelDataset.KIND else Trajectories
    return cls.load(path)


# What a controller module's mapping may state: the controller (for derive_inverse) and
# every relabel option a command line cannot hold (functions, arrays).
_DERIVE_KEYS = ("policy", "dynamics", "horizon", "method", "options")
_RELABEL_KEYS = ("state_fn", "action_fn", "params_fn", "reward_fn", "prior", "prior_weight",
                 "init", "temporal_prior", "noise_variance", "goal_bounds", "stride",
                 "max_residual", "carry")
# What ``ohio calibrate`` reads besides: the params to calibrate and their start and box.
_CALIBRATE_KEYS = ("parameters", "initial", "lower", "upper")
CONTROLLER_KEYS = (*_DERIVE_KEYS, *_RELABEL_KEYS, *_CALIBRATE_KEYS)
# Options that also have a flag: stated in one place only.
_FLAGS = {"method": "--method", "stride": "--stride", "max_residual": "--max-residual",
          "carry": "--carry", "init": "--init"}


def _controller(spec: str) -> dict[str, Any]:
    """What the controller module states, from ``module:function``.

    A dict with ``policy``, ``dynamics``, ``horizon`` (the stated horizon or None) and any
    other key of ``CONTROLLER_KEYS`` the function's mapping holds.
    """
    if ":" not in spec:
        raise InputError(f"--controller must look like 'module:function', got {spec!r}.")
    mod_name, func_name = spec.split(":", 1)
    sys.path.insert(0, str(Path.cwd()))
    try:
        module = importlib.import_module(mod_name)
    except ImportError as err:
        raise InputError(f"cannot import module {mod_name!r}: {err}") from err
    if not hasattr(module, func_name):
        raise InputError(f"{mod_name!r} has no function {func_name!r}.")
    func = getattr(module, func_name)
    if not callable(func):
        raise InputError(
            f"{mod_name}.{func_name} is not callable: it is a {type(func).__name__}; "
            f"--controller names a function taking no arguments that returns the controller."
        )
    try:
        out = func()
    except Exception as err:  # the user's code: one line, not a traceback
        lines = str(err).strip().splitlines()
        said = f": {lines[0]}" if lines else ""
        raise InputError(
            f"{spec}() raised {type(err).__name__}{said}; fix the controller module (call "
            f"{func_name}() in Python to see the traceback)."
        ) from err
    horizon = getattr(module, "HORIZON", None)
    if isinstance(out, Hierarchy):
        # The hierarchy states its horizon; a module's HORIZON does not override it.
        return {"policy": out.controller, "dynamics": out.dynamics, "horizon": out.horizon,
                "hierarchy": out}
    if isinstance(out, Mapping):
        unknown = sorted(str(k) for k in out if k not in CONTROLLER_KEYS)
        if unknown:
            raise InputError(
                f"{spec} returned a mapping with unknown key(s) {unknown}; the known keys "
                f"are {list(CONTROLLER_KEYS)}."
            )
        if "policy" not in out:
            raise InputError(f"{spec} returned a mapping without 'policy' (the controller).")
        stated = dict(out)
        stated.setdefault("dynamics", None)
        horizon = stated.get("horizon", horizon)
    elif isinstance(out, tuple) and len(out) in (2, 3):
        stated = {"policy": out[0], "dynamics": out[1]}
        if len(out) == 3:
            horizon = out[2]
    else:
        raise InputError(
            f"{spec} must return an ohio_opt.Hierarchy, (policy, dynamics), (policy, "
            f"dynamics, horizon) or a dict "
            f"with 'policy' and optionally 'dynamics', 'horizon' and relabel options (known "
            f"keys: {list(CONTROLLER_KEYS)}), got {type(out).__name__}."
        )
    stated["horizon"] = None if horizon is None else check_horizon(horizon, f"{spec} states a")
    options = stated.get("options")
    if options is not None and not isinstance(options, Mapping):
        raise InputError(
            f"{spec} states options of type {type(options).__name__}; 'options' must be a "
            f"dict of derive_inverse options, e.g. {{'restarts': 5}}."
        )
    return stated


def _relabel_options(args: argparse.Namespace, stated: Mapping[str, Any], inverse: Any,
                     traj: Trajectories, only_flags: bool = False) -> dict[str, Any]:
    """The relabel options: the controller module's and the flags' (never both).

    With ``only_flags`` (a Hierarchy, which ``relabel`` reads itself) ``stated`` serves
    ``--init`` alone and the options are the flags'.
    """
    flags = {"stride": args.stride, "max_residual": args.max_residual, "carry": args.carry,
             "init": args.init}
    if only_flags:
        merged = {k: v for k, v in flags.items() if v is not None}
        if args.init is not None:
            merged["init"] = _init_from_flag(args.init, inverse, traj, stated.get("state_fn"))
        return merged
    both = [k for k, v in flags.items() if v is not None and k in stated]
    if both:
        k = both[0]
        raise InputError(
            f"{_FLAGS[k]} is given and the controller module states {k!r} too; state it in "
            f"one place."
        )
    merged = {k: v for k, v in stated.items() if k in _RELABEL_KEYS}
    merged.update({k: v for k, v in flags.items() if v is not None})
    if args.init is not None:
        merged["init"] = _init_from_flag(args.init, inverse, traj, stated.get("state_fn"))
    return merged


def _init_from_flag(text: str, inverse: Any, traj: Trajectories, state_fn: Any) -> Any:
    """``--init``: ``zeros``, ``start`` (each window's start state), ``target`` (the state
    after its last step) or a ``.npy`` file, in the forms ``relabel(init=)`` takes."""
    n_goal = int(inverse.n_goal)
    if text == "zeros":
        return np.zeros(n_goal)
    if text == "start":
        return lambda states: _goal_wide(np.asarray(states), text, n_goal)
    if text == "target":
        # One row per low-level row: the controller state horizon steps on (a window never
        # crosses an episode end, so at every window start it is the window's end state).
        n = len(traj)
        rows = np.minimum(np.arange(n) + int(inverse.horizon) - 1, max(n - 1, 0))
        nxt = traj.next_observations[rows]
        ends = np.asarray(state_fn(nxt)) if state_fn is not None else nxt.reshape(n, -1)
        return _goal_wide(ends, text, n_goal)
    path = Path(text)
    if path.suffix != ".npy":
        raise InputError(
            f"--init takes zeros, start, target or a FILE.npy of starting goals, got {text!r}."
        )
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise InputError(f"--init {text}: cannot read the array ({err}).") from err


def _goal_wide(states: np.ndarray, which: str, n_goal: int) -> np.ndarray:
    if states.ndim != 2 or states.shape[1] != n_goal:
        raise InputError(
            f"--init {which} starts each goal at a controller state, of width "
            f"{states.shape[-1]}, but the goal has width {n_goal}; use --init zeros or a "
            f"FILE.npy."
        )
    return states


def _horizon(args: argparse.Namespace, policy: Any, stated: int | None) -> int:
    from_policies = len(policy) if isinstance(policy, Sequence) else None
    known = [h for h in (stated, from_policies) if h is not None]
    if args.horizon is not None:
        for h in known:
            if h != args.horizon:
                raise InputError(
                    f"--horizon {args.horizon} but the controller states horizon {h}; drop "
                    f"--horizon or make them agree."
                )
        return int(args.horizon)
    if known:
        return known[0]
    raise InputError(
        "the controller is one policy and states no horizon, so the low-level steps per goal "
        "are unknown; pass --horizon T (the horizon the data were collected with), or state "
        "it in the controller module (HORIZON = T, or return (policy, dynamics, T))."
    )


def _prepare(args: argparse.Namespace, traj: Trajectories) -> tuple[Any, dict[str, Any]]:
    """The inverse of the controller module's controller (or its Hierarchy, with
    ``--method`` applied), and the relabel options."""
    stated = _controller(args.controller)
    hierarchy = stated.get("hierarchy")
    if hierarchy is not None:
        _horizon(args, hierarchy.controller, hierarchy.horizon)
        if args.method != "auto":
            if hierarchy.method != "auto":
                raise InputError(
                    f"--method is given and the controller module's Hierarchy states method "
                    f"{hierarchy.method!r}; state it in one place.")
            hierarchy = dataclasses.replace(hierarchy, method=args.method)
        return hierarchy, _relabel_options(args, {"state_fn": hierarchy.state_fn},
                                           hierarchy.inverse(), traj, only_flags=True)
    policy = stated["policy"]
    horizon = _horizon(args, policy, stated["horizon"])
    method = stated.get("method", "auto")
    if args.method != "auto" and "method" in stated:
        raise InputError("--method is given and the controller module states 'method' too; "
                         "state it in one place.")
    if args.method != "auto":
        method = args.method
    inverse = derive_inverse(policy, stated["dynamics"], horizon=horizon, method=method,
                             **dict(stated.get("options") or {}))
    return inverse, _relabel_options(args, stated, inverse, traj)


def _method(inverse: Any) -> str:
    """The inverse method of an Inverse or a Hierarchy's inverse."""
    return str((inverse.inverse() if isinstance(inverse, Hierarchy) else inverse).method)


def _check_writable(out: Path) -> None:
    """Refuse an output path that cannot be written, before any work is done.

    Creates the missing parent directories (``save`` would) and a probe file beside
    ``out``, removed at once.
    """
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".probe")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise InputError(
            f"cannot write {str(out)!r}: {err.strerror or err} in {str(out.parent)!r}; choose "
            f"another --out (or --checkpoint)."
        ) from err


def _clear_checkpoint(directory: Path) -> None:
    """Remove a checkpoint directory's own files (and the directory once empty)."""
    if not directory.is_dir():
        return
    for f in [*directory.glob("chunk-*.npz"), directory / "manifest.json"]:
        with contextlib.suppress(FileNotFoundError):
            f.unlink()
    with contextlib.suppress(OSError):
        directory.rmdir()


def _cmd_info(args: argparse.Namespace) -> int:
    ds = _load_any(Path(args.path))
    print(f"{ds.KIND}: {len(ds)} transitions, {sum(1 for _ in ds.episodes())} episodes")
    for name in ds.fields:
        arr = ds[name]
        print(f"  {name:<20} {str(arr.dtype):<8} {tuple(arr.shape)}")
    print("metadata:")
    print(json.dumps(ds.metadata, indent=2, sort_keys=True, default=str))
    return 0


def _cmd_relabel(args: argparse.Namespace) -> int:
    out = npz_path(args.out)
    _check_writable(out)
    if args.backend == "ray" and (args.resume or args.checkpoint):
        raise InputError("--backend ray keeps no checkpoint; drop --resume / --checkpoint.")
    if args.address is not None and args.backend != "ray":
        raise InputError("--address joins a Ray cluster; pass --backend ray with it.")
    if args.backend == "ray":
        return _relabel_ray(args, out)
    ckpt = Path(args.checkpoint) if args.checkpoint else out.with_name(out.name + ".partial")
    _check_writable(ckpt)
    traj = Trajectories.load(args.path)
    inverse, options = _prepare(args, traj)
    method = _method(inverse)
    if (ckpt / "manifest.json").exists() and not args.resume:
        print(f"ohio: starting over; removing the checkpoint in {ckpt} (pass --resume to "
              f"continue it instead)", file=sys.stderr)
        _clear_checkpoint(ckpt)
    elif args.resume and not (ckpt / "manifest.json").exists():
        print(f"ohio: no checkpoint in {ckpt}; starting from the beginning", file=sys.stderr)
    args._checkpoint_dir = ckpt
    high = relabel(traj, inverse, progress=not args.quiet, chunk_size=args.chunk_size,
                   threads=args.threads, checkpoint=ckpt, **options)
    high.metadata["controller"] = args.controller
    written = high.save(out)
    _clear_checkpoint(ckpt)
    m = high.metadata
    print(
        f"{m['windows']} windows -> {m['kept']} high-level transitions "
        f"(method {method}, dropped: residual {m['dropped_residual']}, "
        f"non-finite {m['dropped_nonfinite']}); converged {m['converged_rate']:.1%}; "
        f"wrote {written}"
    )
    return 0


def _store_dir(results: str | None, preset: str | None) -> Path:
    """``--results`` if given, else the preset's default store."""
    from .experiments import default_store

    return Path(results) if results is not None else default_store(preset)


def _cmd_run(args: argparse.Namespace) -> int:
    from .experiments import domain, run_cells

    if args.address is not None and args.backend != "ray":
        raise InputError("--address joins a Ray cluster; pass --backend ray with it.")
    dom = domain(args.domain)
    args.results = _store_dir(args.results, args.preset)
    cells = dom.cells(args.preset, rows=args.rows, columns=args.columns, seeds=args.seeds)
    if not cells:
        raise InputError(f"no cells of {args.domain!r} at preset {args.preset!r} match the "
                         "given rows and columns.")
    command = "ohio " + " ".join(args._argv)
    if not args.verbose:  # the progress bar says what runs; learners log at INFO
        logging.getLogger().setLevel(logging.WARNING)
    args._resume_hint = (f"the finished cells are stored in {args.results}: rerun the same "
                         "command to run the others (a cell that was running resumes from "
                         "its checkpoint)")
    report = run_cells(cells, backend=args.backend, address=args.address, device=args.device,
                       cpus_per_cell=args.cpus_per_cell, store=args.results,
                       progress=not args.quiet, command=command,
                       allow_dirty=args.allow_dirty)
    if report.failed:
        print(report.summary(), file=sys.stderr)
    print(report.summary() if not report.failed else
          report.summary().splitlines()[0] + " (failures listed on stderr)")
    return 0 if report.ok else 1


def _cmd_results_table(args: argparse.Namespace) -> int:
    from .experiments import Store, build_table, domain, render_json, render_markdown

    store = Store(_store_dir(args.results, args.preset))
    dom = domain(args.domain)
    preset = args.preset
    if preset is None:
        have = store.presets(dom.name)
        if len(have) != 1:
            raise InputError(f"the store {store.root} has results for {dom.name!r} at "
                             f"{have or 'no preset'}; choose one with --preset.")
        preset = have[0]
    if args.view is not None and args.format == "json":
        raise InputError("--view renders markdown; drop --format json (the JSON holds every "
                         "entry of the table).")
    render = dom.view(args.view) if args.view is not None else None  # refuse before work
    table = build_table(dom, store, preset)
    if render is not None:
        print(render(table).rstrip("\n"))
    else:
        print(render_json(table) if args.format == "json" else render_markdown(table), end="")
    return 0


def _cmd_results_readme(args: argparse.Namespace) -> int:
    from .experiments import Store
    from .experiments.readme import SUMMARY, blocks, stale_blocks, update_blocks

    store = Store(args.results)
    files = [Path(f) for f in args.file] if args.file else [
        Path("README.md"), *sorted(store.root.glob("*/README.md"))]
    status = 0
    lines: list[tuple[str, bool]] = []  # (line, on stderr): printed once every file is done
    for path in files:
        try:
            text = path.read_text()
        except OSError as err:
            raise InputError(f"cannot read {path}: {err}") from err
        found = len(blocks(text)) + (SUMMARY.search(text) is not None)  # the summary too
        if args.check:
            stale = stale_blocks(text, store)
            lines += [(f"{path}: the results:{dom}{':' + preset if preset else ''} block "
                       "differs from the store; run `ohio results readme` to regenerate it",
                       True) for dom, preset in stale]
            if not stale:
                lines.append((f"{path}: {found} result block(s) agree with the store",
                              False))
            status = max(status, 1 if stale else 0)
            continue
        new = update_blocks(text, store)
        if new != text:
            path.write_text(new)
        lines.append((f"{path}: {found} result block(s) regenerated", False))
    for line, to_stderr in lines:
        print(line, file=sys.stderr if to_stderr else sys.stdout)
    return status


def _relabel_ray(args: argparse.Namespace, out: Path) -> int:
    traj = Trajectories.load(args.path)
    inverse, options = _prepare(args, traj)
    high = relabel(traj, inverse, progress=not args.quiet, chunk_size=args.chunk_size,
                   threads=args.threads, backend="ray", address=args.address, **options)
    high.metadata["controller"] = args.controller
    written = high.save(out)
    m = high.metadata
    print(f"{m['windows']} windows -> {m['kept']} high-level transitions (method "
          f"{_method(inverse)}, on Ray); wrote {written}")
    return 0


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


def _windows_of(traj: Trajectories, horizon: int, case: str, state_fn: Any
                ) -> tuple[np.ndarray, dict[str, Any]]:
    """Start rows and the ``calibrate`` data of back-to-back windows inside episodes."""
    ends = np.asarray(traj.episode_ends, dtype=bool)
    n = ends.shape[0]
    last = np.flatnonzero(ends)[np.searchsorted(np.flatnonzero(ends), np.arange(n))]
    first = np.concatenate([[0], np.flatnonzero(ends)[:-1] + 1])[
        np.searchsorted(np.flatnonzero(ends), np.arange(n))]
    rows = np.arange(n)
    starts = rows[((rows - first) % horizon == 0) & (rows + horizon - 1 <= last)]
    if starts.size == 0:
        raise InputError(f"no episode has {horizon} steps: no window to calibrate on.")

    def states(x: np.ndarray) -> np.ndarray:
        flat = x.reshape(x.shape[0], -1) if state_fn is None else np.asarray(state_fn(x))
        return np.asarray(flat, dtype=float)

    obs, nxt = traj["observations"], traj["next_observations"]
    if case == "state":
        return starts, {"states": states(obs[starts]),
                        "targets": states(nxt[starts + horizon - 1])}
    steps = starts[:, None] + np.arange(horizon)[None, :]
    s = states(obs[steps.reshape(-1)])
    a = np.asarray(traj["actions"], dtype=float)[steps.reshape(-1)]
    k = starts.size
    return starts, {"states": s.reshape(k, horizon, -1), "actions": a.reshape(k, horizon, -1)}


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from .inverse.calibrate import calibrate

    out = Path(args.out)
    _check_writable(out)
    traj = Trajectories.load(args.path)
    stated = _controller(args.controller)
    if "parameters" not in stated or "initial" not in stated:
        raise InputError(
            f"{args.controller} must return a dict that names the params to calibrate and "
            f"their starting values: 'parameters' (casadi symbols or names) and 'initial'."
        )
    policy = stated["policy"]
    horizon = _horizon(args, policy, stated["horizon"])
    case = "state" if stated["dynamics"] is not None else "action"
    starts, data = _windows_of(traj, horizon, case, stated.get("state_fn"))
    from ._batch import _symbol_name

    method = args.method if args.method != "auto" else stated.get("method", "auto")
    options = dict(stated.get("options") or {})
    declared = derive_inverse(policy, stated["dynamics"], horizon=horizon, method=method,
                              **options).param_names
    calibrated = {p if isinstance(p, str) else _symbol_name(p) for p in stated["parameters"]}
    known = {}
    for p in declared:
        if p in calibrated:
            continue
        if p not in traj:
            raise InputError(f"the controller has the param {p!r}, which is not calibrated, "
                             f"and the trajectories have no field {p!r}; add it per row.")
        known[p] = traj[p][starts]
    if known:
        data["params"] = known
    result = calibrate(policy, stated["dynamics"], data, parameters=stated["parameters"],
                       initial=stated["initial"], horizon=horizon, method=method,
                       lower=stated.get("lower"), upper=stated.get("upper"), loss=args.loss,
                       max_iterations=args.max_iterations, options=options)
    summary = result.to_dict()
    summary["controller"] = args.controller
    summary["data"] = str(args.path)
    out.write_text(json.dumps(summary, indent=2) + "\n")
    print(result.summary())
    print(f"{len(starts)} windows of {horizon} steps; wrote {out}")
    return 0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ohio", description="ohio-opt datasets on disk and result tables",
        epilog="exit codes: 0 success, 1 a cell failed (ohio run) or a result block is "
               "stale (ohio results readme --check), 2 bad argument/input (one line on "
               "stderr), 130 Ctrl-C, 143 SIGTERM",
    )
    parser.add_argument("--version", action="version", version=f"ohio-opt {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    p_info = sub.add_parser("info", help="show a dataset file's fields and metadata")
    p_info.add_argument("path")
    p_info.set_defaults(func=_cmd_info)
    p_rel = sub.add_parser(
        "relabel", help="relabel low-level trajectories into goals",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Relabel low-level trajectories into a high-level dataset of recovered goals.\n\n"
            "The controller function returns an ohio_opt.Hierarchy, (policy, dynamics),\n"
            "(policy, dynamics, horizon) or a dict with 'policy' and optionally 'dynamics',\n"
            "'horizon', 'method', 'options' (derive_inverse options) and relabel options\n"
            "(state_fn, action_fn, params_fn, reward_fn, prior, prior_weight, init,\n"
            "temporal_prior, noise_variance, goal_bounds, stride, max_residual, carry).\n"
            "The horizon is --horizon, else\n"
            "the one the controller states (returned, a module attribute HORIZON, or the\n"
            "number of policies in a sequence); one policy with no stated horizon is\n"
            "refused rather than guessed.\n\n"
            "With the local backend completed chunks are checkpointed (--checkpoint,\n"
            "default OUT.partial/); after an interruption rerun the same command with\n"
            "--resume."
        ),
    )
    p_rel.add_argument("path", help="Trajectories file (.npz)")
    p_rel.add_argument("--controller", required=True,
                       help="module:function returning the controller (see above)")
    p_rel.add_argument("--out", required=True, help="output HighLevelDataset file")
    p_rel.add_argument("--horizon", type=_positive_int, default=None,
                       help="low-level steps per goal; required unless the controller "
                            "states it")
    p_rel.add_argument("--method", default="auto", choices=METHODS)
    p_rel.add_argument("--max-residual", type=float, default=None)
    p_rel.add_argument("--stride", type=_positive_int, default=None)
    p_rel.add_argument("--chunk-size", type=_positive_int, default=None,
                       help="windows per inverse solve (default: sized from the measured "
                            "rate, about half a second each); fix it for bit-reproducible "
                            "dual_lp and kkt output")
    p_rel.add_argument("--threads", type=_positive_int, default=None,
                       help="threads for batched evaluation (default: OMP_NUM_THREADS, "
                            "else all cores); with --backend ray, each shard's CPUs "
                            "(default 1)")
    p_rel.add_argument("--carry", nargs="+", default=None, metavar="FIELD",
                       help="extra fields of the trajectories to copy into the output (at "
                            "each kept window's first row)")
    p_rel.add_argument("--init", default=None, metavar="zeros|start|target|FILE.npy",
                       help="starting goals of the iterative inverses: zeros, each window's "
                            "start state (start) or end state (target), where the goal has "
                            "the state's width, or a .npy array of (n_goal,) or one row per "
                            "low-level row (default: the inverse's own start)")
    p_rel.add_argument("--checkpoint", default=None,
                       help="checkpoint directory (default: OUT.partial next to --out)")
    p_rel.add_argument("--resume", action="store_true",
                       help="continue an interrupted run from its checkpoint")
    p_rel.add_argument("--backend", choices=("local", "ray"), default="local",
                       help="ray: solve the windows as Ray tasks, sharded by episode")
    p_rel.add_argument("--address", default=None,
                       help="Ray cluster to join (with --backend ray)")
    p_rel.add_argument("--quiet", action="store_true", help="no progress bar")
    p_rel.set_defaults(func=_cmd_relabel)

    p_cal = sub.add_parser(
        "calibrate", help="estimate the controller's unknown params from trajectories",
        description=(
            "Estimate params shared by all transitions (gains, cost weights, unit costs)\n"
            "together with every window's goal (ohio_opt.calibrate). The controller\n"
            "function returns a dict as for relabel that also names 'parameters' (the\n"
            "params symbols, or their names, to calibrate) and 'initial' (their starting\n"
            "values), optionally 'lower' and 'upper'. Windows of --horizon steps start at\n"
            "each episode's first row, back to back; other params are read from the\n"
            "trajectories' fields of the same name. Prints theta ± std and the rank, and\n"
            "writes the result as JSON."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p_cal.add_argument("path", help="Trajectories file (.npz)")
    p_cal.add_argument("--controller", required=True,
                       help="module:function returning the controller and its parameters")
    p_cal.add_argument("--out", required=True, help="output JSON file")
    p_cal.add_argument("--horizon", type=_positive_int, default=None)
    p_cal.add_argument("--method", default="auto", choices=METHODS)
    p_cal.add_argument("--loss", default="linear", choices=("linear", "huber", "cauchy"))
    p_cal.add_argument("--max-iterations", type=_positive_int, default=50)
    p_cal.set_defaults(func=_cmd_calibrate)

    p_run = sub.add_parser("run", help="run a domain's results table (skips stored cells)")
    p_run.add_argument("domain", help="a domain name (see `ohio results domains`)")
    p_run.add_argument("--preset", required=True, help="budget preset, e.g. quick, paper")
    p_run.add_argument("--rows", nargs="+", default=None, help="only these rows (datasets)")
    p_run.add_argument("--columns", nargs="+", default=None, help="only these columns")
    p_run.add_argument("--seeds", type=_positive_int, default=None,
                       help="seeds 0..N-1 (default: the preset's)")
    p_run.add_argument("--backend", choices=("local", "ray"), default="local")
    p_run.add_argument("--address", default=None, help="Ray cluster to join (with --backend ray)")
    p_run.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p_run.add_argument("--cpus-per-cell", type=_positive_int, default=1)
    p_run.add_argument("--results", default=None,
                       help="the results store's folder (default results; quick preset: "
                            "CACHE/quick-results)")
    p_run.add_argument("--quiet", action="store_true", help="no progress bar")
    p_run.add_argument("--verbose", action="store_true", help="log the cells' progress")
    p_run.add_argument("--allow-dirty", action="store_true",
                       help="store cells run from uncommitted code (the diff's hash and the "
                            "changed files are recorded); refused without it")
    p_run.set_defaults(func=_cmd_run)

    p_res = sub.add_parser("results", help="render result tables from the store")
    res_sub = p_res.add_subparsers(dest="results_command", required=True)
    p_tab = res_sub.add_parser("table", help="a domain's table beside the paper's")
    p_tab.add_argument("domain")
    p_tab.add_argument("--preset", default=None,
                       help="budget preset (default: the only one stored)")
    p_tab.add_argument("--format", choices=("markdown", "json"), default="markdown")
    p_tab.add_argument("--view", default=None,
                       help="another layout of the table that the domain offers (by name)")
    p_tab.add_argument("--results", default=None,
                       help="the results store's folder (default results; quick preset: "
                            "CACHE/quick-results)")
    p_tab.set_defaults(func=_cmd_results_table)
    p_rd = res_sub.add_parser("readme", help="regenerate a markdown file's result blocks")
    p_rd.add_argument("--check", action="store_true",
                      help="change nothing; exit 1 when a block differs from the store")
    p_rd.add_argument("--file", nargs="+", default=None,
                      help="markdown files (default: README.md and RESULTS/*/README.md)")
    p_rd.add_argument("--results", default="results", help="the results store's folder")
    p_rd.set_defaults(func=_cmd_results_readme)
    p_dom = res_sub.add_parser("domains", help="list the known domains")
    p_dom.set_defaults(func=_cmd_domains)
    p_aud = res_sub.add_parser("audit", help="list each stored record's provenance issues")
    p_aud.add_argument("domain")
    p_aud.add_argument("--preset", default=None, help="only this preset (default: all)")
    p_aud.add_argument("--mark", action="store_true",
                       help="write the findings into the older records (no number changes)")
    p_aud.add_argument("--results", default=None,
                       help="the results store's folder (default results; quick preset: "
                            "CACHE/quick-results)")
    p_aud.set_defaults(func=_cmd_results_audit)
    return parser


def _cmd_results_audit(args: argparse.Namespace) -> int:
    from .experiments.store import Store, audit, mark_provenance

    store = Store(_store_dir(args.results, args.preset))
    rows = audit(store, args.domain, args.preset)
    for rec, issues in rows:
        print(f"{store.path(rec.cell)}: " + ("ok" if not issues else "; ".join(issues)))
    bad = sum(1 for _, issues in rows if issues)
    print(f"{bad} of {len(rows)} record(s) of {args.domain!r} have provenance issues.")
    if args.mark:
        print(f"{len(mark_provenance(store, args.domain, args.preset))} record(s) marked.")
    return 0


def _cmd_domains(args: argparse.Namespace) -> int:
    from .experiments import domains

    print("\n".join(domains()))
    return 0


def _on_sigterm(signum: int, frame: Any) -> None:
    raise _Terminated


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    args._argv = argv
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    previous = signal.getsignal(signal.SIGTERM)
    in_main = True
    try:
        signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread
        in_main = False
    try:
        return int(args.func(args))
    except OhioError as err:
        print(f"ohio: error: {err}", file=sys.stderr)
        return EXIT_ERROR
    except (KeyboardInterrupt, _Terminated) as err:
        what = "interrupted" if isinstance(err, KeyboardInterrupt) else "terminated"
        ckpt = getattr(args, "_checkpoint_dir", None)
        hint = getattr(args, "_resume_hint", None)
        if ckpt is not None and (ckpt / "manifest.json").exists():
            print(f"ohio: {what}; completed chunks are saved in {ckpt}: rerun the same "
                  f"command with --resume to continue", file=sys.stderr)
        elif hint is not None:
            print(f"ohio: {what}; {hint}", file=sys.stderr)
        else:
            print(f"ohio: {what}", file=sys.stderr)
        return EXIT_SIGINT if isinstance(err, KeyboardInterrupt) else EXIT_SIGTERM
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
