"""Work sharded over Ray tasks, below the core: relabelling's windows, evaluation's episodes.

The core hands its own serial steps here as plain callables and gets the shards' results
back in order; nothing here knows about inverses, agents or the experiment layer.

:func:`solve_sharded` (``relabel(..., backend="ray")``) cuts the windows into shards of
whole episodes (or, with a fixed ``chunk_size``, of whole chunks, so every shard solves the
same chunks the serial run does); each shard is one Ray task that runs the caller's
``solve`` on its windows exactly as the serial run would, and ``concat`` joins the results
in order. The explicit-policy methods solve each window on its own (CEM's samples are keyed
to the window's data), so the sharded result is byte-identical to the serial one; the
implicit methods (``dual_lp``, ``kkt``) are when ``chunk_size`` is fixed.

:func:`evaluate_sharded` (``evaluate(..., backend="ray")``) cuts the episodes into
contiguous shards of whole ``num_envs`` batches, one per CPU of the cluster; each Ray task
unpickles the agent and the environment factory, builds its environment and runs the
caller's episode loop with its own seeds, and the shards' results are joined in order.

What travels to the workers is pickled inside CasADi's pickle context (maps may be CasADi
functions). ``ray`` is imported only here, when this backend is used.
:func:`worker_threads` and :func:`check_fits` are the thread limit of one worker and the
refusal of a task no node can run; the experiment layer's runner uses them for its cells.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import pickle
import sys
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from ohio_opt._batch import thread_limit
from ohio_opt.errors import InputError, OhioError

__all__ = ["shard_bounds", "solve_sharded", "evaluate_sharded", "worker_threads", "check_fits"]

@contextlib.contextmanager
def worker_threads(threads: int, *, import_torch: bool = True) -> Iterator[None]:
    """Within the block, one cell (or shard) runs on ``threads`` CPU threads.

    torch's intra-op threads (``ohio_opt.rl.utils.torch_threads``; torch is imported for
    it when installed, unless ``import_torch=False``, where only a torch already loaded is
    set), CasADi's batched maps (``thread_limit``) and ``OMP_NUM_THREADS`` for libraries
    loaded during the block; each is restored on exit. The caller's ``OMP_NUM_THREADS``
    does not override the cell's count.
    """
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

def shard_bounds(window_episode: np.ndarray, shards: int, chunk_size: int | None = None
                 ) -> list[tuple[int, int]]:
    """Contiguous ``(lo, hi)`` window ranges, about equal in size, cut between episodes.

    ``window_episode`` gives each window's episode (non-decreasing). With ``chunk_size``
    the cuts fall on multiples of it instead (the serial run's chunk boundaries).
    """
    m = int(window_episode.shape[0])
    if m == 0:
        return []
    shards = max(1, min(int(shards), m))
    if chunk_size is not None:
        cuts = np.arange(0, m, int(chunk_size))[1:]
    else:
        cuts = np.flatnonzero(np.diff(window_episode)) + 1  # first window of each episode
    want = np.linspace(0, m, shards + 1)[1:-1]
    chosen = sorted({int(cuts[np.argmin(np.abs(cuts - w))]) for w in want} if cuts.size
                    else set())
    edges = [0, *chosen, m]
    return [(lo, hi) for lo, hi in zip(edges[:-1], edges[1:], strict=True) if hi > lo]


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as err:
        raise InputError("backend='ray' needs Ray: pip install 'ohio-opt[ray]'.") from err
    return ray


def _gather(ray: Any, refs: Any) -> Any:
    """``ray.get(refs)``, re-raising a task's own refusal (an OhioError) as itself."""
    try:
        return ray.get(refs)
    except ray.exceptions.RayTaskError as err:
        cause = getattr(err, "cause", None)
        if isinstance(cause, OhioError):
            raise cause from None
        raise


def _rows(v: Any, lo: int, hi: int) -> Any:
    if v is None:
        return None
    if isinstance(v, dict):
        return {k: np.asarray(x)[lo:hi] for k, x in v.items()}
    return np.asarray(v)[lo:hi]


def _solve_shard(solve: Callable[..., Any], blob: bytes, kwargs: dict[str, Any],
                 fixed: dict[str, Any], chunk_size: int | None, threads: int) -> Any:
    import casadi as ca

    with ca.global_unpickle_context():
        payload = pickle.loads(blob)  # noqa: S301 - our own pickle of the caller's payload
    m = int(next(np.asarray(v).shape[0] for v in kwargs.values()
                 if v is not None and not isinstance(v, dict)))
    with thread_limit(threads):
        return solve(payload, kwargs, m, chunk_size, False, None, fixed)


def solve_sharded(payload: Any, kwargs: dict[str, Any], fixed: dict[str, Any],
                  window_episode: np.ndarray, chunk_size: int | None, *,
                  address: str | None = None, shards: int | None = None,
                  cpus_per_shard: int = 1, progress: bool = True, desc: str = "relabel",
                  solve: Callable[..., Any], concat: Callable[[list[Any]], Any]) -> Any:
    """Solve every window on Ray, shard by shard; the windows' results in order.

    ``payload`` is what every shard's ``solve`` needs besides its rows (relabelling passes
    its inverse), pickled once; ``kwargs`` are the per-window arrays (or dicts of them, or
    None), sliced per shard; ``fixed`` the other arguments. ``solve(payload, kwargs, m,
    chunk_size, progress, checkpoint, fixed)`` is the serial run's chunked solver, run on
    each shard's ``m`` windows (without progress bar and checkpoint); ``concat`` joins the
    shards' results. ``window_episode`` is each window's episode (non-decreasing), where
    the shards may be cut. ``shards`` defaults to four per CPU of the cluster; ``desc``
    names the progress bar. Ray is initialised here unless it already is (locally, or at
    ``address``), and shut down again if it was.
    """
    ray = _import_ray()
    import casadi as ca

    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
    try:
        check_fits(ray, cpus_per_shard, 0, "relabelling shard", "threads")
        cpus = float(ray.cluster_resources().get("CPU", 1.0))
        n = shards or max(1, int(4 * cpus / cpus_per_shard))
        bounds = shard_bounds(np.asarray(window_episode), n, chunk_size)
        with ca.global_pickle_context():
            blob = ray.put(pickle.dumps(payload))
        task = ray.remote(_solve_shard).options(num_cpus=cpus_per_shard)
        refs = [task.remote(solve, blob, {k: _rows(v, lo, hi) for k, v in kwargs.items()}, fixed,
                            chunk_size, cpus_per_shard) for lo, hi in bounds]
        from tqdm.auto import tqdm

        with tqdm(total=len(refs), desc=f"{desc} on Ray", unit="shard",
                  disable=not progress) as bar:
            pending = list(refs)
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                bar.update(len(done))
        parts = _gather(ray, refs)
    finally:
        if started:
            ray.shutdown()
    return parts[0] if len(parts) == 1 else concat(parts)


# ------------------------------------------------------------------ evaluation


def _pickle_for_workers(agent: Any, env_factory: Any, reset_options: Any) -> bytes:
    """The agent, the factory and the reset options pickled together (shared objects stay
    shared), or an InputError naming the one that does not pickle."""
    import casadi as ca
    from ray import cloudpickle

    def dumps(obj: Any) -> bytes:
        with ca.global_pickle_context():
            return cloudpickle.dumps(obj)

    try:
        return dumps((agent, env_factory, reset_options))
    except Exception as together:  # noqa: BLE001 - any pickling failure is reported below
        error: Exception = together
        culprit = "the agent and env_factory together"
    for what, obj in (("the agent", agent), ("env_factory", env_factory),
                      ("reset_options", reset_options)):
        try:
            dumps(obj)
        except Exception as own:  # noqa: BLE001
            error, culprit = own, f"{what} ({type(obj).__name__})"
            break
    raise InputError(
        f"evaluate(backend='ray') sends the agent, env_factory and reset_options to the "
        f"Ray workers pickled, and {culprit} cannot be pickled ({type(error).__name__}: "
        f"{error}). Lambdas and closures travel by value, but not an object holding an "
        "open resource (a running simulator, a file, a lock, a thread): build such "
        "things inside env_factory, or evaluate with backend='local'.") from error


def _unpickle(blob: bytes) -> Any:
    import casadi as ca

    with ca.global_unpickle_context():
        return pickle.loads(blob)  # noqa: S301 - our own pickle of the caller's objects


def _probe_width(width: Callable[[Any], int | None], blob: bytes) -> int | None:
    _, env_factory, _ = _unpickle(blob)
    return width(env_factory)


def _evaluate_shard(run: Callable[..., dict[str, Any]], blob: bytes, first: int, count: int,
                    seed: int, options: dict[str, Any]) -> dict[str, Any]:
    agent, env_factory, reset_options = _unpickle(blob)
    with worker_threads(1, import_torch=False):
        return run(agent, env_factory, first, count, seed,
                   **{**options, "reset_options": reset_options})


def evaluate_sharded(run: Callable[..., dict[str, Any]], width: Callable[[Any], int | None],
                     agent: Any, env_factory: Callable[[], Any], episodes: int, seed: int,
                     options: dict[str, Any], *, address: str | None = None
                     ) -> list[dict[str, Any]]:
    """The episodes of ``evaluate`` on Ray: one part per shard, in episode order.

    ``run(agent, env_factory, first, count, seed, **options)`` runs episodes ``first ..
    first + count - 1`` (the serial run's episode loop); ``width(env_factory)`` gives the
    environment's ``num_envs`` (asked once, on a worker), so that shards hold whole
    batches. One shard per CPU of the cluster, at most one per batch, each a Ray task of
    one CPU with one thread. Ray is initialised here unless it already is (locally, or at
    ``address``), and shut down again if it was.
    """
    ray = _import_ray()
    blob = _pickle_for_workers(agent, env_factory, options.get("reset_options"))
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
    try:
        ref = ray.put(blob)
        size = _gather(ray, ray.remote(_probe_width).options(num_cpus=1).remote(width, ref))
        batch = 1 if size is None else int(size)
        if batch < 1 or episodes % batch:
            raise InputError(f"episodes ({episodes}) must be a multiple of the environment's "
                             f"num_envs ({size})")
        cpus = float(ray.cluster_resources().get("CPU", 1.0))
        batches = episodes // batch
        n = max(1, min(batches, int(cpus)))
        edges = np.linspace(0, batches, n + 1).round().astype(int) * batch
        task = ray.remote(_evaluate_shard).options(num_cpus=1)
        rest = {k: v for k, v in options.items() if k != "reset_options"}  # in the blob
        refs = [task.remote(run, ref, int(lo), int(hi - lo), seed, rest)
                for lo, hi in zip(edges[:-1], edges[1:], strict=True) if hi > lo]
        parts: list[dict[str, Any]] = _gather(ray, refs)
    finally:
        if started:
            ray.shutdown()
    return parts
