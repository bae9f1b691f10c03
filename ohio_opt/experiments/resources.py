"""What one cell or shard may use: its CPU threads, and whether a Ray node can run it."""

from __future__ import annotations

import contextlib
import importlib.util
import os
import sys
from collections.abc import Iterator
from typing import Any

from ohio_opt.errors import InputError

__all__ = ["worker_threads", "check_fits"]


@contextlib.contextmanager
def worker_threads(threads: int, *, import_torch: bool = True) -> Iterator[None]:
    """Within the block, one cell (or shard) runs on ``threads`` CPU threads.

    torch's intra-op threads (``ohio_opt.rl.utils.torch_threads``; torch is imported for
    it when installed, unless ``import_torch=False``, where only a torch already loaded is
    set), CasADi's batched maps (``thread_limit``) and ``OMP_NUM_THREADS`` for libraries
    loaded during the block; each is restored on exit. The caller's ``OMP_NUM_THREADS``
    does not override the cell's count.
    """
    from ohio_opt._batch import thread_limit

    saved = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = str(int(threads))
    try:
        with contextlib.ExitStack() as stack:
            stack.enter_context(thread_limit(int(threads)))
            if "torch" in sys.modules or (
                    import_torch and importlib.util.find_spec("torch") is not None):
                from ohio_opt.rl.utils import torch_threads

                stack.enter_context(torch_threads(int(threads)))
            yield
    finally:
        if saved is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = saved


def check_fits(ray: Any, cpus: float, gpus: float, what: str, knob: str) -> None:
    """Refuse a task that no node of the Ray cluster can run (Ray would wait for ever)."""
    nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
    if any(r.get("CPU", 0.0) >= cpus and r.get("GPU", 0.0) >= gpus for r in nodes):
        return
    most = max((r.get("CPU", 0.0) for r in nodes), default=0.0)
    gpu = max((r.get("GPU", 0.0) for r in nodes), default=0.0)
    need = f"{cpus:g} CPU(s)" + (f" and {gpus:g} GPU(s)" if gpus else "")
    raise InputError(f"each {what} needs {need} but no node of the Ray cluster has that "
                     f"(the largest has {most:g} CPU(s) and {gpu:g} GPU(s)); lower {knob}, "
                     "or join a cluster with such a node (address=).")
