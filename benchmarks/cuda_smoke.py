"""CUDA smoke check: one small cell per domain on ``cuda`` and on the CPU, same seed.

For each domain (``--domains``, default every registered one) the first cell of its
``quick`` preset that trains an OHIO learner offline (BC, IQL or CQL; else its first OHIO
cell) runs twice through :func:`ohio_opt.experiments.execute_cell`, with
``device="cpu"`` and with ``device="cuda"``, each from its own empty cache (so both build
their datasets and time the whole cell), on ``--threads`` CPU threads. Nothing is stored.
Printed per domain: the cell, each device's mean evaluation score and wall time (and the
training seconds where the domain reports ``train_seconds``), the score difference, and
whether the cuda run allocated GPU memory at all (a domain that trains on the CPU
whatever ``context.device`` says shows ``no``). The scores of the two devices are not
expected to be equal (other kernels, other floating-point order), only close.

Without CUDA (``torch.cuda.is_available()`` false), or with ``--cpu-only``, only the CPU
side runs and the script prints ``cuda not available`` (or ``--cpu-only``) first.
``--dry-run`` prints the chosen cells and runs nothing. The quick cells take seconds to a
minute each on one CPU thread; the whole check is meant to take under 5 minutes on a
machine with one GPU.

    python benchmarks/cuda_smoke.py                       # every domain, cpu and cuda
    python benchmarks/cuda_smoke.py --domains supply_chain --cpu-only
    python benchmarks/cuda_smoke.py --dry-run
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from ohio_opt.experiments import Cell, Domain, domain, domains, execute_cell  # noqa: E402

OFFLINE = ("BC", "IQL", "CQL")


def smoke_cell(dom: Domain, preset: str = "quick") -> Cell:
    """The domain's first OHIO offline-learner cell at ``preset`` (else its first OHIO
    cell, else its first cell), seed 0 where it has one."""
    cells = dom.cells(preset, seeds=[0])
    for keep in (lambda c: c.family == "OHIO" and c.algorithm in OFFLINE,
                 lambda c: c.family == "OHIO", lambda c: True):
        chosen = [c for c in cells if keep(c)]
        if chosen:
            return chosen[0]
    raise SystemExit(f"domain {dom.name!r} has no cell at preset {preset!r}")


def cuda_available() -> bool:
    try:
        import torch
    except ImportError:
        return False
    return bool(torch.cuda.is_available())


def run_one(dom: Domain, cell: Cell, device: str, threads: int) -> dict[str, Any]:
    """One cell on ``device`` from an empty cache: mean score, wall and training seconds,
    and (cuda) the peak GPU memory allocated."""
    peak = None
    if device == "cuda":
        import torch

        torch.cuda.reset_peak_memory_stats()
    with tempfile.TemporaryDirectory(prefix=f"ohio-smoke-{device}-") as tmp:
        t0 = time.perf_counter()
        result = execute_cell(dom, cell, cache=tmp, device=device, threads=threads,
                              allow_dirty=True)
        wall = time.perf_counter() - t0
    if device == "cuda":
        import torch

        torch.cuda.synchronize()
        peak = int(torch.cuda.max_memory_allocated())
    outcome = result["outcome"]
    train = outcome.metrics.get("train_seconds")
    if isinstance(train, dict):
        train = sum(float(v) for v in train.values())
    return {"score": float(np.mean(outcome.scores)), "wall": wall,
            "train": None if train is None else float(train), "gpu_bytes": peak}


def _fmt(run: dict[str, Any] | None) -> str:
    if run is None:
        return "-"
    train = "" if run["train"] is None else f", train {run['train']:.1f} s"
    return f"{run['score']:.4g} in {run['wall']:.1f} s{train}"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domains", nargs="+", default=None,
                        help="domain names (default: every registered domain)")
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--threads", type=int, default=1, help="CPU threads per cell")
    parser.add_argument("--cpu-only", action="store_true", help="skip the cuda side")
    parser.add_argument("--dry-run", action="store_true",
                        help="print the chosen cells, run nothing")
    args = parser.parse_args(argv)
    if args.threads < 1:
        parser.error("--threads must be at least 1")
    names = args.domains or domains()
    chosen = [(domain(n), smoke_cell(domain(n), args.preset)) for n in names]
    for dom, cell in chosen:
        print(f"{dom.name}: {cell}")
    if args.dry_run:
        return 0
    on_cuda = not args.cpu_only and cuda_available()
    if not on_cuda:
        print("--cpu-only: the CPU side only" if args.cpu_only else
              "cuda not available: the CPU side only")
    print()
    print("| domain | cell | cpu: score, time | cuda: score, time | cuda − cpu | GPU used |")
    print("|---|---|---|---|---|---|")
    failed = 0
    for dom, cell in chosen:
        runs: dict[str, dict[str, Any] | None] = {"cpu": None, "cuda": None}
        error = ""
        for device in ("cpu", "cuda") if on_cuda else ("cpu",):
            try:
                runs[device] = run_one(dom, cell, device, args.threads)
            except Exception as err:  # noqa: BLE001 - report it and go on to the next domain
                error = f"{device} failed: {type(err).__name__}: {err}".splitlines()[0]
                failed += 1
                break
        cpu, cuda = runs["cpu"], runs["cuda"]
        diff = "-" if cpu is None or cuda is None else f"{cuda['score'] - cpu['score']:+.4g}"
        used = "-" if cuda is None else (
            "yes" if cuda["gpu_bytes"] else "no (trains on the CPU)")
        label = f"{cell.dataset} / {cell.column} ({cell.family} {cell.algorithm})"
        print(f"| {dom.name} | {label} | {_fmt(cpu)} | {_fmt(cuda)} | {diff} | {used} |"
              + (f" {error}" if error else ""), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
