"""The ``ohio`` command: relabel datasets on disk, inspect them, run and render result tables.

    ohio info DATA.npz
    ohio relabel LOW.npz --controller my_pkg.my_mod:make_controller --out HIGH.npz \
        [--horizon T] [--method auto] [--max-residual R] [--stride K] [--chunk-size C] \
        [--threads N] [--carry FIELD ...] [--resume] [--checkpoint DIR] \
        [--backend local|ray] [--address A] [--quiet]

``--controller`` names a function taking no arguments that returns the controller as
``(policy, dynamics)``, ``(policy, dynamics, horizon)`` or a mapping with keys
``policy``, ``dynamics`` (optional) and ``horizon`` (optional); ``dynamics`` may be None
for the observed-action case and ``policy`` may be a sequence of policies, one per
low-level step. The horizon (low-level steps per goal) is ``--horizon``, else what the
module states: the returned horizon, a module attribute ``HORIZON``, or the length of a
sequence of policies. With one policy and no stated horizon the command refuses to guess.
``--carry`` names extra fields of the trajectories to copy into the output, taken at each
kept window's first row (``relabel(carry=...)``); an unknown name is refused before any
window is solved.

``ohio relabel`` (with the local backend) saves every completed chunk in a checkpoint
directory (``--checkpoint``, default ``OUT.partial/`` next to the output); after an
interruption, the same command with ``--resume`` continues from the last completed chunk and
writes the same file, byte for byte, that an uninterrupted run would have (for ``dual_lp``
and ``kkt``, which solve windows in groups, give a fixed ``--chunk-size`` to be sure of
every bit). The checkpoint is removed once the output is written.

The experiment runner (``ohio_opt.experiments``)::

    ohio run DOMAIN --preset P [--rows R ...] [--columns C ...] [--seeds N] \
        [--backend local|ray] [--address A] [--device cpu|cuda] [--cpus-per-cell N] \
        [--results DIR] [--quiet] [--verbose]
    ohio results table DOMAIN [--preset P] [--format markdown|json] [--view V] [--results DIR]
    ohio results readme [--check] [--file F ...] [--results DIR]
    ohio results domains

``ohio run`` runs the domain's grid at the preset, skipping cells already in the store
(``--results``, default ``results``); it exits with 1 when a cell failed, after the others
finished and the failures were listed. Each result is stored as its cell finishes: after an
interruption the same command runs the cells still missing, a cell that was running
resuming from its training checkpoint. ``ohio results table`` prints the table from the
store beside the paper's figures (``--view V``: the domain's other layout ``V`` of it,
e.g. a paper table arranged differently). ``ohio results readme`` regenerates, in
``README.md`` and the store's ``<domain>/README.md`` files (or ``--file``), the blocks
between ``<!-- results:DOMAIN:PRESET begin -->`` and ``<!-- results:DOMAIN:PRESET end -->``
(``results:DOMAIN:PRESET:V`` for a view); with ``--check`` it changes nothing and exits
with 1 when a block differs from the store.

Exit codes: 0 success; 1 an unexpected error (with a traceback), a failed cell (``ohio
run``) or a stale result block (``ohio results readme --check``); 2 a bad argument, input
file or controller (one line on stderr); 130 interrupted by Ctrl-C (SIGINT); 143 ended by
SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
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

from ._version import __version__
from .datasets import HighLevelDataset, Trajectories, npz_path
from .errors import InputError, OhioError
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
        with np.load(path, allow_pickle=False) as z:
            kind = str(z["__kind__"]) if "__kind__" in z.files else ""
    cls = HighLevelDataset if kind == HighLevelDataset.KIND else Trajectories
    return cls.load(path)


def _controller(spec: str) -> tuple[Any, Any, int | None]:
    """``(policy, dynamics, stated horizon or None)`` from ``module:function``."""
    if ":" not in spec:
        raise InputError(f"--controller must look like 'module:function', got {spec!r}.")
    mod_name, func_name = spec.split(":", 1)
    sys.path.insert(0, str(Path.cwd()))
    try:
        module = importlib.import_module(mod_name)
    except ImportError as err:
        raise InputError(f"cannot import module {mod_name!r}: {err}") from err
    func = getattr(module, func_name, None)
    if not callable(func):
        raise InputError(f"{mod_name!r} has no function {func_name!r}.")
    out = func()
    horizon = getattr(module, "HORIZON", None)
    if isinstance(out, Mapping) and "policy" in out:
        policy, dynamics = out["policy"], out.get("dynamics")
        horizon = out.get("horizon", horizon)
    elif isinstance(out, tuple) and len(out) in (2, 3):
        policy, dynamics = out[0], out[1]
        if len(out) == 3:
            horizon = out[2]
    else:
        raise InputError(
            f"{spec} must return (policy, dynamics), (policy, dynamics, horizon) or a dict "
            f"with 'policy', 'dynamics' and 'horizon', got {type(out).__name__}."
        )
    if horizon is not None and (
        isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon < 1
    ):
        raise InputError(f"{spec} states horizon {horizon!r}; it must be a positive integer.")
    return policy, dynamics, None if horizon is None else int(horizon)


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
    policy, dynamics, stated = _controller(args.controller)
    horizon = _horizon(args, policy, stated)
    inverse = derive_inverse(policy, dynamics, horizon=horizon, method=args.method)
    if (ckpt / "manifest.json").exists() and not args.resume:
        print(f"ohio: starting over; removing the checkpoint in {ckpt} (pass --resume to "
              f"continue it instead)", file=sys.stderr)
        _clear_checkpoint(ckpt)
    elif args.resume and not (ckpt / "manifest.json").exists():
        print(f"ohio: no checkpoint in {ckpt}; starting from the beginning", file=sys.stderr)
    args._checkpoint_dir = ckpt
    high = relabel(traj, inverse, max_residual=args.max_residual, stride=args.stride,
                   progress=not args.quiet, chunk_size=args.chunk_size, threads=args.threads,
                   checkpoint=ckpt, carry=args.carry)
    high.metadata["controller"] = args.controller
    written = high.save(out)
    _clear_checkpoint(ckpt)
    m = high.metadata
    print(
        f"{m['windows']} windows -> {m['kept']} high-level transitions "
        f"(method {inverse.method}, dropped: residual {m['dropped_residual']}, "
        f"non-finite {m['dropped_nonfinite']}); converged {m['converged_rate']:.1%}; "
        f"wrote {written}"
    )
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from .experiments import domain, run_cells

    if args.address is not None and args.backend != "ray":
        raise InputError("--address joins a Ray cluster; pass --backend ray with it.")
    dom = domain(args.domain)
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
                       progress=not args.quiet, command=command)
    if report.failed:
        print(report.summary(), file=sys.stderr)
    print(report.summary() if not report.failed else
          report.summary().splitlines()[0] + " (failures listed on stderr)")
    return 0 if report.ok else 1


def _cmd_results_table(args: argparse.Namespace) -> int:
    from .experiments import Store, build_table, domain, render_json, render_markdown

    store = Store(args.results)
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
    from .experiments.readme import blocks, stale_blocks, update_blocks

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
        found = blocks(text)
        if args.check:
            stale = stale_blocks(text, store)
            lines += [(f"{path}: the results:{dom}:{preset} block differs from the store; "
                       "run `ohio results readme` to regenerate it", True)
                      for dom, preset in stale]
            if not stale:
                lines.append((f"{path}: {len(found)} result block(s) agree with the store",
                              False))
            status = max(status, 1 if stale else 0)
            continue
        new = update_blocks(text, store)
        if new != text:
            path.write_text(new)
        lines.append((f"{path}: {len(found)} result block(s) regenerated", False))
    for line, to_stderr in lines:
        print(line, file=sys.stderr if to_stderr else sys.stdout)
    return status


def _relabel_ray(args: argparse.Namespace, out: Path) -> int:
    traj = Trajectories.load(args.path)
    policy, dynamics, stated = _controller(args.controller)
    horizon = _horizon(args, policy, stated)
    inverse = derive_inverse(policy, dynamics, horizon=horizon, method=args.method)
    high = relabel(traj, inverse, max_residual=args.max_residual, stride=args.stride,
                   progress=not args.quiet, chunk_size=args.chunk_size, threads=args.threads,
                   backend="ray", address=args.address, carry=args.carry)
    high.metadata["controller"] = args.controller
    written = high.save(out)
    m = high.metadata
    print(f"{m['windows']} windows -> {m['kept']} high-level transitions (method "
          f"{inverse.method}, on Ray); wrote {written}")
    return 0


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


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
            "The controller function returns (policy, dynamics), (policy, dynamics, horizon)\n"
            "or a dict with 'policy', 'dynamics', 'horizon'. The horizon is --horizon, else\n"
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
    p_run.add_argument("--results", default="results", help="the results store's folder")
    p_run.add_argument("--quiet", action="store_true", help="no progress bar")
    p_run.add_argument("--verbose", action="store_true", help="log the cells' progress")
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
    p_tab.add_argument("--results", default="results", help="the results store's folder")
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
    return parser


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
