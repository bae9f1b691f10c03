"""Relabelling a low-level dataset into a high-level one (the paper's Algorithm 1).

Each episode is cut into windows of ``horizon`` low-level steps, ``stride`` apart, that
never cross an episode end (a trailing partial window is dropped and counted). For each
window the inverse recovers the goal from the start and end states (with dynamics) or
from the observed states and actions (without); the high-level reward is the sum of the
window's rewards. Goals are scaled to ``[-1, 1]`` with recorded bounds (by default the
range of the converged goals, gross outliers left out and counted); windows whose
residual exceeds ``max_residual`` are dropped and counted in the metadata. In the state
case, rows whose ``next_observations`` do not continue into the next row's observation
inside an episode are counted (``metadata["next_observation_breaks"]``) and named in a
warning when some goals did not converge or are not determined. Extra
per-transition fields named in ``carry`` are copied from each kept window's first row.
Goal priors (``prior=``, ``prior_weight=``) and the trajectory-level inverse
(``temporal_prior=``) are passed to the inverse; the goals' Laplace standard deviations
become the field ``goal_std`` (the noise variance pooled over the whole dataset).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import time
import warnings
import zipfile
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ._batch import as_real_array, check_threads, thread_limit
from ._files import atomic_write
from ._version import __version__
from .datasets import FIELDS, HighLevelDataset, Trajectories, scale
from .errors import DatasetError, IdentifiabilityWarning, InputError
from .inverse import Inverse, InverseResult, warn_if_unidentifiable

__all__ = ["relabel", "window_starts"]

log = logging.getLogger(__name__)

# Inverse solves run in chunks so progress can be shown, an interrupted run can resume
# and memory stays bounded. Without a chunk_size the first chunk is small and the next
# ones are sized from the measured rate so each takes about _TARGET_CHUNK_S.
_FIRST_CHUNK = 64
_MAX_CHUNK = 65_536
_TARGET_CHUNK_S = 0.5
# The bar appears once a run has taken this long (short runs stay quiet).
_PROGRESS_DELAY_S = 2.0
_CHECKPOINT_FORMAT = 1
# The fields relabel gives every high-level dataset; a carried field may not reuse them.
_OWN_FIELDS = (*FIELDS, "goals", "residual", "converged", "start_index", "goal_std",
               "goal_covariance")


def window_starts(episode_ends: np.ndarray, horizon: int, stride: int) -> tuple[np.ndarray, int]:
    """Start rows of the windows, and the number of low-level steps left uncovered.

    ``episode_ends`` marks the last row of each episode (the final row must be marked).
    """
    n = episode_ends.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64), 0
    idx = np.arange(n)
    ends = np.flatnonzero(episode_ends)
    # For every row: the first and last row of its episode.
    episode = np.searchsorted(ends, idx)
    first = np.concatenate([[0], ends[:-1] + 1])[episode]
    last = ends[episode]
    ok = ((idx - first) % stride == 0) & (idx + horizon - 1 <= last)
    starts = idx[ok]
    covered = np.zeros(n, dtype=bool)
    if starts.size:
        covered[(starts[:, None] + np.arange(horizon)[None, :]).reshape(-1)] = True
    uncovered = int(n - covered.sum())
    return starts, uncovered


def _next_chunk_size(seconds_per_window: float, previous: int) -> int:
    """Windows for the next chunk: about ``_TARGET_CHUNK_S`` of work at the measured rate.

    A power of two (so batched maps are reused), at most 8 times the previous chunk (one
    fast measurement does not jump to a huge chunk), between 16 and ``_MAX_CHUNK``.
    """
    if not np.isfinite(seconds_per_window) or seconds_per_window <= 0:
        want = float(previous * 8)
    else:
        want = _TARGET_CHUNK_S / seconds_per_window
    want = min(want, previous * 8.0, float(_MAX_CHUNK))
    return int(max(16, 1 << max(0, int(np.floor(np.log2(max(want, 1.0)))))))


def _concat(parts: list[InverseResult]) -> InverseResult:
    kw: dict[str, Any] = {}
    for f in dataclasses.fields(InverseResult):
        first = getattr(parts[0], f.name)
        if isinstance(first, np.ndarray):
            kw[f.name] = np.concatenate([getattr(p, f.name) for p in parts])
        else:
            kw[f.name] = first
    return InverseResult(**kw)


def _hash_inputs(kwargs: Mapping[str, Any]) -> str:
    h = hashlib.sha256()
    for name in sorted(kwargs):
        value = kwargs[name]
        items = sorted(value.items()) if isinstance(value, Mapping) else [("", value)]
        for sub, x in items:
            a = np.ascontiguousarray(np.asarray(x))
            h.update(f"{name}/{sub}|{a.dtype.str}|{a.shape}".encode())
            h.update(a.tobytes())
    return h.hexdigest()


class _Checkpoint:
    """Completed chunks of one relabelling run, on disk, keyed to its inputs.

    ``DIR/manifest.json`` holds the key and the completed chunks' row ranges; each chunk's
    arrays are ``DIR/chunk-LO-HI.npz``. Every file is written atomically and the manifest
    last, so an interrupted run leaves a consistent checkpoint.
    """

    def __init__(self, directory: str | os.PathLike[str], key: dict[str, Any]) -> None:
        self.dir = Path(directory)
        self.key = key
        self.chunks: list[tuple[int, int]] = []
        self.method = ""
        manifest = self.dir / "manifest.json"
        if self.dir.exists() and not self.dir.is_dir():
            raise DatasetError(
                f"checkpoint {str(self.dir)!r} is a file, not a directory; pass a directory."
            )
        if not manifest.exists():
            return
        try:
            stored = json.loads(manifest.read_text())
            old_key, chunks = stored["key"], stored["chunks"]
            self.method = str(stored.get("method", ""))
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise DatasetError(
                f"checkpoint {str(manifest)!r} is unreadable ({err}); delete the directory "
                f"{str(self.dir)!r} to start over."
            ) from err
        if old_key != key:
            differs = sorted(k for k in set(old_key) | set(key) if old_key.get(k) != key.get(k))
            raise DatasetError(
                f"checkpoint {str(self.dir)!r} belongs to a different run (it differs in "
                f"{', '.join(differs)}); its chunks cannot be mixed into this one. Delete the "
                f"directory to start over, or pass another checkpoint directory."
            )
        self.chunks = [(int(lo), int(hi)) for lo, hi in chunks]

    @property
    def done(self) -> int:
        return self.chunks[-1][1] if self.chunks else 0

    def _file(self, lo: int, hi: int) -> Path:
        return self.dir / f"chunk-{lo:012d}-{hi:012d}.npz"

    def load(self) -> list[InverseResult]:
        parts = []
        for lo, hi in self.chunks:
            path = self._file(lo, hi)
            try:
                with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
                    arrays = {k: z[k] for k in z.files}
                part = InverseResult(method=self.method, **arrays)
            except (OSError, ValueError, TypeError, EOFError, zipfile.BadZipFile) as err:
                raise DatasetError(
                    f"checkpoint chunk {str(path)!r} is missing or corrupt ({err}); delete "
                    f"the directory {str(self.dir)!r} to start over."
                ) from err
            if len(part) != hi - lo:
                raise DatasetError(
                    f"checkpoint chunk {str(path)!r} holds {len(part)} windows, not "
                    f"{hi - lo}; delete the directory {str(self.dir)!r} to start over."
                )
            parts.append(part)
        return parts

    def add(self, lo: int, hi: int, part: InverseResult) -> None:
        arrays = {
            f.name: getattr(part, f.name)
            for f in dataclasses.fields(InverseResult)
            if isinstance(getattr(part, f.name), np.ndarray)
        }
        with atomic_write(self._file(lo, hi)) as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]
        self.chunks.append((lo, hi))
        self.method = part.method
        manifest = {"key": self.key, "method": self.method, "chunks": self.chunks}
        with atomic_write(self.dir / "manifest.json") as fh:
            fh.write(json.dumps(manifest, sort_keys=True, indent=1).encode())


def _solve_chunked(
    inverse: Inverse,
    kwargs: dict[str, Any],
    m: int,
    chunk_size: int | None,
    progress: bool,
    checkpoint: _Checkpoint | None,
    fixed: dict[str, Any] | None = None,
) -> InverseResult:
    from tqdm.auto import tqdm

    parts: list[InverseResult] = checkpoint.load() if checkpoint is not None else []
    lo = checkpoint.done if checkpoint is not None else 0
    if checkpoint is not None and lo:
        log.info("relabel: resuming from %s at window %d of %d", checkpoint.dir, lo, m)
    size = chunk_size or _FIRST_CHUNK
    bar = tqdm(total=m, initial=lo, desc=f"relabel ({inverse.method})", unit="win",
               delay=_PROGRESS_DELAY_S, mininterval=0.5, disable=not progress)
    try:
        while lo < m:
            hi = min(m, lo + size)
            sub = {k: _rows(v, lo, hi) for k, v in kwargs.items()}
            t0 = time.perf_counter()
            part = inverse.solve(**sub, **(fixed or {}))
            elapsed = time.perf_counter() - t0
            parts.append(part)
            if checkpoint is not None:
                checkpoint.add(lo, hi, part)
            bar.update(hi - lo)
            if chunk_size is None:
                size = _next_chunk_size(elapsed / (hi - lo), size)
            lo = hi
    finally:
        bar.close()
    return parts[0] if len(parts) == 1 else _concat(parts)


def _rows(v: Any, lo: int, hi: int) -> Any:
    if v is None:
        return None
    if isinstance(v, Mapping):
        return {k: np.asarray(x)[lo:hi] for k, x in v.items()}
    return np.asarray(v)[lo:hi]


def _controller_states(
    x: np.ndarray, state_fn: Callable[[np.ndarray], Any] | None, lead: int, n_state: int
) -> np.ndarray:
    """Controller states of observations with ``lead`` leading batch axes.

    ``state_fn`` receives whole observations, ``(K, *observation_shape)``, and returns
    ``(K, n_state)``; without it observations must already be flat controller states.
    """
    lead_shape = x.shape[:lead]
    k = int(np.prod(lead_shape))
    flat = x.reshape(k, *x.shape[lead:])
    if state_fn is None:
        out = flat.reshape(k, -1)
        if out.shape[1] != n_state:
            raise InputError(
                f"observations of shape {tuple(x.shape[lead:])} flatten to width "
                f"{out.shape[1]} but the controller's state has width {n_state}; pass "
                f"state_fn=(observations (K, *observation_shape)) -> (K, {n_state}) to "
                f"extract the controller's state."
            )
    else:
        out = as_real_array(state_fn(flat), "state_fn's output", expected="(K, n_state) array")
        if out.ndim != 2 or out.shape[0] != k:
            raise InputError(
                f"state_fn must map (K, *observation_shape) observations to (K, n_state) "
                f"controller states; for K={k} it returned shape {out.shape}."
            )
        if out.shape[1] != n_state:
            raise InputError(
                f"state_fn returned states of width {out.shape[1]} but the controller's state "
                f"has width {n_state}; it must return shape (K, {n_state})."
            )
    return out.reshape(*lead_shape, out.shape[1])


def _goal_bounds(goal_bounds: Any, n_goal: int) -> tuple[np.ndarray, np.ndarray]:
    if not (isinstance(goal_bounds, tuple | list) and len(goal_bounds) == 2):
        raise InputError(
            f"goal_bounds must be a pair (low, high) of scalars or arrays of length {n_goal}, "
            f"got {type(goal_bounds).__name__}"
            + (f" of length {len(goal_bounds)}." if isinstance(goal_bounds, tuple | list)
               else ".")
        )
    out = []
    for name, b in zip(("low", "high"), goal_bounds, strict=True):
        arr = as_real_array(b, f"goal_bounds {name}", expected=f"scalar or length-{n_goal} array")
        if arr.ndim == 0:
            arr = np.full(n_goal, float(arr))
        if arr.shape != (n_goal,):
            raise InputError(
                f"goal_bounds {name} has shape {arr.shape} but the goal has {n_goal} "
                f"component(s); pass a scalar or an array of length {n_goal}."
            )
        out.append(arr.copy())
    lo, hi = out
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi >= lo)):
        raise InputError(f"goal_bounds need finite low <= high, got {lo} and {hi}.")
    return lo, hi


def _carry_names(trajectories: Trajectories, carry: Iterable[str] | None) -> list[str]:
    """The extra fields to copy into the high-level dataset, checked against the data."""
    if carry is None:
        return []
    if isinstance(carry, str) or not isinstance(carry, Iterable):
        raise InputError(
            f"carry must be a list of field names of the trajectories, for instance "
            f"carry=['episode'], got {carry!r}."
        )
    names = list(carry)
    bad = [nm for nm in names if not isinstance(nm, str)]
    if bad:
        raise InputError(f"carry must hold field names (strings), got {bad[0]!r}.")
    available = sorted(trajectories.extras)
    taken = [nm for nm in names if nm in _OWN_FIELDS]
    if taken:
        raise InputError(
            f"carry names {taken}, which the high-level dataset has itself (its fields are "
            f"{list(_OWN_FIELDS)}); carry only extra fields of the trajectories: "
            f"{available or 'it has none'}."
        )
    unknown = [nm for nm in names if nm not in trajectories]
    if unknown:
        raise DatasetError(
            f"carry names {unknown}, which the trajectories do not have; their extra "
            f"fields are {available or 'none'}."
        )
    return list(dict.fromkeys(names))


def _default_params(trajectories: Trajectories, inverse: Inverse, starts: np.ndarray) -> Any:
    names = inverse.param_names
    if not names:
        return None
    if "params" in trajectories:
        return trajectories["params"][starts]
    if all(nm in trajectories for nm in names):
        return {nm: trajectories[nm][starts] for nm in names}
    missing = [nm for nm in names if nm not in trajectories]
    raise DatasetError(
        f"the inverse needs the params {list(names)} per window, but the trajectories have "
        f"no field 'params' and no field(s) {missing}. Add them to the data, either as one "
        f"field params=array (one row per transition, the params in the order "
        f"{list(names)}, matrices flattened column-major) or one field per param by name, "
        f"e.g. Trajectories(..., {names[0]}=array); or pass "
        f"params_fn=(trajectories, starts) -> params for the windows starting at rows starts."
    )


# Goals beyond this many interquartile ranges outside the quartiles set no scaling bound.
_SCALE_FENCE_IQR = 10.0


def _scaling_bounds(goals: np.ndarray, converged: np.ndarray, n_goal: int
                    ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """``relabel``'s default goal scaling: the range of the converged, non-outlying goals.

    Returns ``(low, high, record)``; the record (``metadata["goal_scaling"]``) says which
    goals set the range and how many kept windows were left out, and why.
    """
    n = goals.shape[0]
    use = np.asarray(converged, dtype=bool).copy()
    source = "converged"
    if not use.any():  # nothing converged (for instance noisy targets): all kept goals
        use = np.ones(n, dtype=bool)
        source = "kept (no kept window converged)"
    unconverged = int(n - use.sum())
    cand = goals[use]
    outliers = 0
    if cand.shape[0]:
        q1, q3 = np.quantile(cand, [0.25, 0.75], axis=0)
        iqr = q3 - q1
        fence_lo = np.where(iqr > 0, q1 - _SCALE_FENCE_IQR * iqr, -np.inf)
        fence_hi = np.where(iqr > 0, q3 + _SCALE_FENCE_IQR * iqr, np.inf)
        inside = np.all((cand >= fence_lo) & (cand <= fence_hi), axis=1)
        outliers = int((~inside).sum())
        cand = cand[inside]
    if cand.shape[0]:
        lo, hi = cand.min(axis=0), cand.max(axis=0)
    else:
        lo = hi = np.zeros(n_goal)
    record = {"source": source, "windows": int(cand.shape[0]),
              "left_out_unconverged": unconverged, "left_out_outliers": outliers,
              "outlier_fence_iqr": _SCALE_FENCE_IQR}
    return lo, hi, record


def _next_observation_breaks(trajectories: Trajectories) -> np.ndarray:
    """Rows ``t`` whose ``next_observations[t]`` is not ``observations[t+1]`` in one episode.

    Compared with a relative tolerance of 1e-8 (and 1e-10 absolute); the last row of an
    episode is never a break.
    """
    obs, nxt = trajectories.observations, trajectories.next_observations
    n = len(trajectories)
    out = np.zeros(n, dtype=bool)
    if n > 1:
        same = ~trajectories.episode_ends[:-1]
        close = np.isclose(nxt[:-1], obs[1:], rtol=1e-8, atol=1e-10)
        out[:-1] = same & ~close.reshape(n - 1, -1).all(axis=1)
    return out


def _warn_breaks(breaks: np.ndarray, steps: np.ndarray, result: InverseResult,
                 n_goal: int) -> None:
    """Say that misaligned next_observations, not the controller, may explain bad goals.

    Only where some windows' goals did not converge or are not determined: with noisy
    observations rows need not chain, and nothing is said while every goal fits.
    """
    rank = np.asarray(result.rank)
    doubtful = ~np.asarray(result.converged, dtype=bool) | ((rank >= 0) & (rank < n_goal))
    if not doubtful.any():
        return
    first = int(np.flatnonzero(breaks)[0])
    inside = breaks[steps[:, :-1]].any(axis=1) if steps.shape[1] > 1 else np.zeros(
        steps.shape[0], dtype=bool)
    where = (f"; {int((inside & doubtful).sum())} of those windows do not chain inside "
             f"(their first state and last next state are then not {steps.shape[1]} steps "
             f"of one trajectory)" if inside.any() else "")
    warnings.warn(
        f"{int(doubtful.sum())} of {len(result)} windows have a goal that did not converge "
        f"or is not determined, and next_observations[t] differs from observations[t+1] "
        f"at {int(breaks.sum())} rows inside episodes (first at row {first}){where}. "
        f"Unless the observations are noisy, next_observations are misaligned (each must "
        f"be the observation after actions[t], within one episode; mark episode ends with "
        f"terminals/timeouts), and that, not the controller, explains those goals; see "
        f"metadata['next_observation_breaks'].",
        UserWarning,
        stacklevel=3,
    )


def relabel(
    trajectories: Trajectories,
    inverse: Inverse,
    horizon: int | None = None,
    reward_fn: Callable[[np.ndarray, np.ndarray], Any] | None = None,
    max_residual: float | None = None,
    *,
    stride: int | None = None,
    goal_bounds: tuple[Any, Any] | None = None,
    state_fn: Callable[[np.ndarray], Any] | None = None,
    action_fn: Callable[[np.ndarray, np.ndarray], Any] | None = None,
    params_fn: Callable[[Trajectories, np.ndarray], Any] | None = None,
    progress: bool = True,
    chunk_size: int | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    threads: int | None = None,
    carry: Iterable[str] | None = None,
    prior: Any = None,
    prior_weight: Any = None,
    init: Any = None,
    temporal_prior: float | None = None,
    noise_variance: float | None = None,
    goal_covariance: bool = False,
    backend: str = "local",
    address: str | None = None,
) -> HighLevelDataset:
    """Turn low-level trajectories into a high-level dataset of recovered goals.

    Parameters
    ----------
    trajectories : Trajectories
        Low-level transitions in episode order.
    inverse : Inverse
        From ``derive_inverse``; its case decides what is read from each window.
    horizon : int, optional
        Low-level steps per high-level step; defaults to (and must equal) the inverse's.
    reward_fn : callable ``(observations (K, d), actions (K, na)) -> (K,)``, optional
        Recomputes the low-level rewards (needed where the data has none).
    max_residual : float, optional
        Windows whose inverse residual exceeds it are dropped and counted.
    stride : int, optional
        Rows between window starts; defaults to ``horizon`` (non-overlapping windows).
    goal_bounds : (low, high), optional
        Bounds for scaling goals to ``[-1, 1]``. By default the range of the kept goals
        that converged, without gross outliers: a goal more than 10 interquartile ranges
        beyond the quartiles (per component, where that range is not zero) sets no bound.
        Where no kept window converged, all kept goals are used, outliers still left out.
        The windows left out of the scaling stay in the dataset (their actions fall
        outside ``[-1, 1]``, counted in ``metadata["goals_outside_bounds"]``);
        ``metadata["goal_scaling"]`` records how many were left out and why, and the
        module's logger says so at INFO level.
    state_fn : callable ``(K, *observation_shape) -> (K, n_state)``, optional
        Maps observations (graph-shaped ones included) to the controller's state;
        by default observations are the (flattened) controller state.
    action_fn : callable ``(observations, actions) -> (K, n_action)``, optional
        Observed-action case: maps the logged actions to the controller's decision
        vector (for instance adding the LP's slack variables); identity by default.
    params_fn : callable ``(trajectories, starts) -> params``, optional
        The inverse's params for windows starting at rows ``starts``; by default the
        field ``params`` at those rows, or else one field per param named as in
        ``inverse.param_names``.
    progress : bool
        Show a progress bar (tqdm, on stderr) once the run has taken about 2 s; it
        updates after every chunk.
    chunk_size : int, optional
        Windows per inverse solve. By default the first chunk has 64 windows and each
        next one is sized from the measured rate to take about half a second (a power
        of two, at most 65,536), so the bar updates at least about once a second for
        every method. The explicit-policy methods give every window the same goal in any
        chunking (each window is solved on its own; CEM's samples are keyed to the
        window's data). The implicit ones (``dual_lp``, ``kkt``) solve groups of windows
        together and may differ in the last bits between chunkings; a fixed
        ``chunk_size`` fixes the chunk boundaries, and with them every method's results
        bit for bit.
    checkpoint : path, optional
        A directory where every completed chunk is saved. A later call with the same
        directory and the same inputs (the windows' states, targets/actions and params,
        the inverse's method and settings, horizon, stride and ``chunk_size``) resumes
        after the last completed chunk and, with a fixed ``chunk_size``, returns the same
        dataset as an uninterrupted run; a checkpoint of different inputs is refused
        (DatasetError).
        The directory is kept afterwards; delete it when done.
    threads : int, optional
        Threads for the batched evaluation of the controller's maps; by default
        ``OMP_NUM_THREADS`` if set, else all cores. With ``backend="ray"``: the threads
        of each shard, a Ray task of that many CPUs (default 1).
    carry : list of str, optional
        Extra fields of the trajectories (beyond the six core ones) to copy into the
        high-level dataset under the same names, taken at each kept window's first row
        (the row ``start_index`` points to, whose observation the high-level transition
        starts from). Unknown names are refused (DatasetError, listing the extra fields
        there are), and so are names the high-level dataset has itself (InputError):
        the six core fields, ``goals``, ``residual``, ``converged``, ``start_index``,
        ``goal_std`` and ``goal_covariance``.
        A checkpoint holds only the inverse's solutions, which ``carry`` does not change,
        so a run may resume another's checkpoint with a different ``carry``.
    prior : array or callable, optional
        Prior goals ``g0`` for ``Inverse.solve(prior=)``: a ``(n_goal,)`` array (the same
        for every window), a ``(len(trajectories), n_goal)`` array (taken at each window's
        first row), or a callable receiving a dict of the windows' fields and returning
        ``(n_windows, n_goal)``: ``observations`` (each window's first observation),
        ``next_observations`` (its last next observation), ``start_index``, and what the
        inverse is given, ``states`` and ``targets`` (state case) or ``actions``, and
        ``params``. For instance ``prior=lambda w: w["targets"]`` pulls each goal toward
        the observed end state.
    prior_weight : scalar, (n_goal,) or (n_goal, n_goal) array, optional
        ``W`` of the prior's penalty ``|W (g - g0)|^2`` (default 1 with a prior).
    init : array or callable, optional
        Starting goals of the iterative methods, passed to ``Inverse.solve(init=)`` chunk
        by chunk: a ``(n_goal,)`` array (the same for every window), a
        ``(len(trajectories), n_goal)`` array (taken at each window's first row), or a
        callable, as ``Inverse.solve`` takes it, of the controller state where each window
        begins ``(n_windows, n_state)`` returning ``(n_windows, n_goal)`` (called once for
        all windows); for instance ``init=lambda s: s[:, :2]`` starts a position goal at
        the robot. Part of the ``checkpoint``'s inputs. Without it the inverse starts at
        its own ``init`` setting (and its multi-start).
    temporal_prior : float, optional
        ``lambda >= 0``: the windows of each episode are solved jointly with
        ``lambda * sum |g_k - g_{k-1}|^2`` over consecutive windows
        (``Inverse.solve_trajectory``): for maps affine in the goal one banded solve for
        all episodes, otherwise Levenberg-Marquardt on the same structure started from the
        per-window goals (which the ``checkpoint`` holds; the joint step runs after them).
        Recorded in ``metadata["trajectory"]``.
    noise_variance : float, optional
        A known ``sigma^2`` of the target noise for ``goal_std``; by default it is pooled
        over the whole dataset, ``sum residual^2 / sum residual_dof`` (or 1 where the
        inverse's ``covariance`` setting gives the target noise).
    goal_covariance : bool
        Also export the full ``(N, n_goal, n_goal)`` goal covariance as the field
        ``goal_covariance`` (``goal_std`` is exported whenever the method reports it).
    backend : ``"local"`` or ``"ray"``
        ``"ray"`` solves the windows as Ray tasks, sharded by episode (by whole chunks
        when ``chunk_size`` is fixed), with the same result as the local run, byte for
        byte where the chunking does not change it (see ``chunk_size``); Ray is started
        on this machine's cores unless it is running already. Not combined with
        ``checkpoint`` or ``temporal_prior``. Needs the ``ray`` extra.
    address : str, optional
        With ``backend="ray"``: the Ray cluster to join.

    Returns
    -------
    HighLevelDataset
        Its metadata records, besides the counts above, ``goal_scaling`` (which goals set
        ``goal_low``/``goal_high`` and how many kept windows were left out of the scaling:
        unconverged, outlying), ``init`` (the kind of starting goals given, or None) and,
        in the state case, ``next_observation_breaks``: the rows ``t`` inside an episode
        whose ``next_observations[t]`` is not ``observations[t+1]``. Where there are such
        rows and some goals did not converge or are not determined, a ``UserWarning``
        says that misaligned next observations may explain them.
    """
    if not isinstance(trajectories, Trajectories):
        raise DatasetError(
            f"trajectories must be an ohio_opt.Trajectories, got {type(trajectories).__name__}."
        )
    if not isinstance(inverse, Inverse):
        raise InputError(
            f"inverse must come from ohio_opt.derive_inverse, got {type(inverse).__name__}."
        )
    T = inverse.horizon
    if horizon is not None and horizon != T:
        raise InputError(
            f"horizon={horizon} but the inverse was derived for horizon={T}; derive it with "
            f"horizon={horizon} or leave horizon out."
        )
    stride = T if stride is None else stride
    if isinstance(stride, bool) or not isinstance(stride, int | np.integer) or stride < 1:
        raise InputError(f"stride must be a positive integer, got {stride!r}.")
    if max_residual is not None and not (np.isfinite(max_residual) and max_residual >= 0):
        raise InputError(f"max_residual must be a finite number >= 0, got {max_residual!r}.")
    if chunk_size is not None and (
        isinstance(chunk_size, bool) or not isinstance(chunk_size, int | np.integer)
        or chunk_size < 1
    ):
        raise InputError(
            f"chunk_size must be a positive integer (or None to size chunks from the measured "
            f"rate), got {chunk_size!r}."
        )
    threads = check_threads(threads)
    if backend not in ("local", "ray"):
        raise InputError(f"backend must be 'local' or 'ray', got {backend!r}.")
    if backend == "ray" and (checkpoint is not None or temporal_prior is not None):
        raise InputError(
            "backend='ray' shards the windows over workers and keeps no checkpoint and no "
            "temporal prior; drop checkpoint= / temporal_prior=, or use backend='local'.")
    if address is not None and backend != "ray":
        raise InputError("address joins a Ray cluster; pass backend='ray' with it.")
    carried = _carry_names(trajectories, carry)
    if temporal_prior is not None and not (
        isinstance(temporal_prior, int | float | np.integer | np.floating)
        and not isinstance(temporal_prior, bool) and np.isfinite(temporal_prior)
        and temporal_prior >= 0
    ):
        raise InputError(
            f"temporal_prior must be a finite number >= 0 (the weight of |g_k - g_(k-1)|^2), "
            f"got {temporal_prior!r}."
        )
    if not isinstance(goal_covariance, bool | np.bool_):
        raise InputError(f"goal_covariance must be True or False, got {goal_covariance!r}.")
    if goal_bounds is not None:
        bounds = _goal_bounds(goal_bounds, inverse.n_goal)
    if reward_fn is None and trajectories.rewards is None:
        raise DatasetError(
            "the trajectories have no rewards; pass reward_fn(observations, actions) to "
            "recompute them."
        )

    if action_fn is not None and inverse.case == "state":
        raise InputError(
            "action_fn applies to the observed-action case; this inverse recovers goals from "
            "states (it was derived with dynamics), so drop action_fn."
        )

    obs = trajectories.observations
    act = trajectories.actions
    nxt = trajectories.next_observations
    starts, uncovered = window_starts(trajectories.episode_ends, T, stride)
    m = starts.size
    if m == 0:
        raise DatasetError(
            f"no window of {T} steps fits inside any episode ({len(trajectories)} rows); "
            f"use a shorter horizon or longer episodes."
        )
    steps = starts[:, None] + np.arange(T)[None, :]
    last = starts + T - 1

    solve_kwargs: dict[str, Any] = {}
    if inverse.case == "state":
        ns = inverse.n_state
        solve_kwargs["states"] = _controller_states(obs[starts], state_fn, 1, ns)
        solve_kwargs["targets"] = _controller_states(nxt[last], state_fn, 1, ns)
    else:
        states = _controller_states(obs[steps], state_fn, 2, inverse.n_state)
        solve_kwargs["states"] = states[:, 0] if T == 1 else states
        if action_fn is None:
            a = act[steps].reshape(m, T, -1)
        else:
            flat_o = obs[steps].reshape(m * T, *obs.shape[1:])
            flat_a = act[steps].reshape(m * T, *act.shape[1:])
            lifted = as_real_array(action_fn(flat_o, flat_a), "action_fn's output",
                                   expected="(K, n_action) array")
            if lifted.ndim != 2 or lifted.shape[0] != m * T:
                raise InputError(
                    f"action_fn must map K observations and actions to (K, n_action) "
                    f"controller actions; for K={m * T} it returned shape {lifted.shape}."
                )
            a = lifted.reshape(m, T, -1)
        solve_kwargs["actions"] = a[:, 0] if T == 1 else a
    if params_fn is not None:
        solve_kwargs["params"] = params_fn(trajectories, starts)
    else:
        solve_kwargs["params"] = _default_params(trajectories, inverse, starts)
    prior_kind = None
    if prior is not None:
        prior_kind, solve_kwargs["prior"] = _window_prior(
            prior, trajectories, inverse.n_goal, starts, obs[starts], nxt[last], solve_kwargs)
    elif prior_weight is not None:
        raise InputError(
            "prior_weight was given without prior; pass prior= as well, or drop prior_weight."
        )
    init_kind = None
    if init is not None:
        first = solve_kwargs["states"]
        init_kind, solve_kwargs["init"] = _window_init(
            init, len(trajectories), inverse.n_goal, starts, first[:, 0] if first.ndim == 3
            else first)
    breaks = _next_observation_breaks(trajectories) if inverse.case == "state" else None
    # Without a known noise variance the chunks report unit-variance spreads, scaled by
    # the variance pooled over the whole dataset below.
    whitened = getattr(inverse.settings, "covariance", None) is not None
    pool = noise_variance is None and not whitened
    fixed: dict[str, Any] = {
        "prior_weight": prior_weight,
        "noise_variance": 1.0 if pool else noise_variance,
        "return_covariance": bool(goal_covariance),
    }
    if prior is None:
        del fixed["prior_weight"]

    store = None
    if checkpoint is not None:
        key = {
            "format": _CHECKPOINT_FORMAT,
            "ohio_opt": __version__,
            "inputs": _hash_inputs({k: v for k, v in solve_kwargs.items() if v is not None}),
            "inverse": json.loads(json.dumps(inverse.describe(), default=repr)),
            "horizon": int(T),
            "stride": int(stride),
            "windows": int(m),
            "chunk_size": "auto" if chunk_size is None else int(chunk_size),
        }
        if prior is not None:
            key["prior_weight"] = _hash_inputs({"w": np.asarray(
                1.0 if prior_weight is None else prior_weight, dtype=float)})
        if noise_variance is not None:
            key["noise_variance"] = float(noise_variance)
        if goal_covariance:
            key["goal_covariance"] = True
        store = _Checkpoint(checkpoint, key)
    chunk = None if chunk_size is None else int(chunk_size)
    trajectory_meta = None
    with thread_limit(threads), warnings.catch_warnings():
        # One IdentifiabilityWarning for the whole dataset, not one per chunk.
        warnings.simplefilter("ignore", IdentifiabilityWarning)
        if backend == "ray":
            from .experiments.sharding import solve_sharded

            result = solve_sharded(inverse, solve_kwargs, fixed,
                                   np.searchsorted(np.flatnonzero(trajectories.episode_ends),
                                                   starts), chunk, address=address,
                                   cpus_per_shard=threads or 1,
                                   progress=bool(progress), solve=_solve_chunked,
                                   concat=_concat)
        elif temporal_prior is None:
            result = _solve_chunked(inverse, solve_kwargs, m, chunk, bool(progress), store,
                                    fixed)
        else:
            result, trajectory_meta = _solve_trajectories(
                inverse, solve_kwargs, fixed, trajectories.episode_ends, starts,
                float(temporal_prior), m, chunk, bool(progress), store)
    if breaks is not None and breaks.any():
        _warn_breaks(breaks, steps, result, inverse.n_goal)
    if prior is None and temporal_prior is None:
        warn_if_unidentifiable(result, inverse.n_goal)
    result, uncertainty_meta = _pooled_uncertainty(result, pool, noise_variance, whitened,
                                                   bool(goal_covariance))

    if reward_fn is not None:
        flat_obs = obs[steps].reshape(m * T, *obs.shape[1:])
        flat_act = act[steps].reshape(m * T, *act.shape[1:])
        r = as_real_array(reward_fn(flat_obs, flat_act), "reward_fn's output",
                          expected="(K,) array").reshape(-1)
        if r.shape != (m * T,):
            raise InputError(
                f"reward_fn must return one reward per (observation, action) row: expected "
                f"{m * T}, got {r.shape}."
            )
        rewards = r.reshape(m, T).sum(axis=1)
    else:
        rewards = trajectories.rewards[steps].sum(axis=1)

    finite = np.isfinite(result.goals).all(axis=1) & np.isfinite(result.residual)
    keep = finite.copy()
    dropped_residual = 0
    if max_residual is not None:
        over = finite & (result.residual > max_residual)
        dropped_residual = int(over.sum())
        keep &= ~over
    goals = result.goals[keep]
    if goal_bounds is not None:
        lo, hi = bounds
        scaling: dict[str, Any] = {"source": "goal_bounds", "windows": int(keep.sum()),
                                   "left_out_unconverged": 0, "left_out_outliers": 0}
    else:
        lo, hi, scaling = _scaling_bounds(goals, np.asarray(result.converged)[keep],
                                          inverse.n_goal)
        left = scaling["left_out_unconverged"] + scaling["left_out_outliers"]
        if left:
            log.info(
                "relabel: goal scaling (goal_low/goal_high) from %d of %d kept windows; left "
                "out: %d unconverged, %d outlying (beyond %g interquartile ranges); their "
                "scaled goals may fall outside [-1, 1]",
                scaling["windows"], goals.shape[0], scaling["left_out_unconverged"],
                scaling["left_out_outliers"], _SCALE_FENCE_IQR,
            )

    meta = {
        "source": dict(trajectories.metadata),
        "inverse": inverse.describe(),
        "horizon": T,
        "stride": int(stride),
        "windows": int(m),
        "kept": int(keep.sum()),
        "dropped_residual": dropped_residual,
        "dropped_nonfinite": int((~finite).sum()),
        "uncovered_steps": uncovered,
        "max_residual": max_residual,
        "converged_rate": float(np.mean(result.converged)),
        "goal_low": lo.tolist(),
        "goal_high": hi.tolist(),
        # Given bounds may not cover every goal; those scale beyond [-1, 1].
        "goals_outside_bounds": int(np.any((goals < lo) | (goals > hi), axis=1).sum()),
        "goal_scaling": scaling,
        "next_observation_breaks": None if breaks is None else int(breaks.sum()),
        "init": init_kind,
        "prior": None if prior is None else {
            "kind": prior_kind,
            "weight": np.asarray(1.0 if prior_weight is None else prior_weight,
                                 dtype=float).tolist(),
        },
        "trajectory": trajectory_meta,
        "uncertainty": uncertainty_meta,
    }
    if dropped_residual or (~finite).any():
        log.info(
            "relabel: dropped %d of %d windows (residual > %s: %d, non-finite: %d)",
            m - int(keep.sum()), m, max_residual, dropped_residual, int((~finite).sum()),
        )
    k = keep
    return HighLevelDataset(
        observations=obs[starts][k],
        actions=scale(goals, lo, hi),
        rewards=rewards[k],
        terminals=trajectories.terminals[last][k],
        timeouts=trajectories.timeouts[last][k],
        next_observations=nxt[last][k],
        metadata=meta,
        goals=goals,
        residual=result.residual[k],
        converged=result.converged[k],
        start_index=starts[k],
        **_uncertainty_fields(result, k),
        **{nm: trajectories[nm][starts[k]] for nm in carried},
    )


def _window_prior(prior: Any, trajectories: Trajectories, n_goal: int, starts: np.ndarray,
                  first_obs: np.ndarray, last_next: np.ndarray,
                  solve_kwargs: Mapping[str, Any]) -> tuple[str, np.ndarray]:
    """``relabel``'s prior goals of every window ``(m, n_goal)``, and their kind."""
    m = starts.size
    if callable(prior):
        fields = {"observations": first_obs, "next_observations": last_next,
                  "start_index": starts, **solve_kwargs}
        out = as_real_array(prior(fields), "prior's output",
                            expected=f"({m}, {n_goal}) array")
        if out.shape != (m, n_goal):
            raise InputError(
                f"prior must return one prior goal per window, shape ({m}, {n_goal}); it "
                f"returned shape {out.shape}."
            )
        return "callable", out
    arr = as_real_array(prior, "prior", expected=f"({n_goal},) or (N, {n_goal}) array")
    if arr.shape == (n_goal,):
        return "constant", np.broadcast_to(arr, (m, n_goal)).copy()
    if arr.shape == (len(trajectories), n_goal):
        return "per_row", arr[starts]
    raise InputError(
        f"prior must be a ({n_goal},) goal, a ({len(trajectories)}, {n_goal}) array (one "
        f"per low-level row, taken at each window's first row), or a callable of the "
        f"windows' fields; got shape {arr.shape}."
    )


def _window_init(init: Any, n_rows: int, n_goal: int, starts: np.ndarray,
                 start_states: np.ndarray) -> tuple[str, np.ndarray]:
    """``relabel``'s starting goals of every window ``(m, n_goal)``, and their kind.

    A callable is called once, as ``Inverse.solve(init=)`` calls it, with the controller
    state where each window begins ``(m, n_state)``; the array is then sliced per chunk.
    """
    m = starts.size
    if callable(init):
        arr = as_real_array(init(start_states), "init's output",
                            expected=f"({m}, {n_goal}) array")
        if arr.shape != (m, n_goal):
            raise InputError(
                f"init must return one starting goal per window, shape ({m}, {n_goal}), "
                f"from the windows' start states ({m}, {start_states.shape[1]}); it returned "
                f"shape {arr.shape}."
            )
        kind = "callable"
    else:
        arr = as_real_array(init, "init", expected=f"({n_goal},) or (N, {n_goal}) array")
        if arr.shape == (n_goal,):
            kind, arr = "constant", np.broadcast_to(arr, (m, n_goal)).copy()
        elif arr.shape == (n_rows, n_goal):
            kind, arr = "per_row", arr[starts]
        else:
            raise InputError(
                f"init must be a ({n_goal},) goal, a ({n_rows}, {n_goal}) array (one per "
                f"low-level row, taken at each window's first row), or a callable of the "
                f"windows' start states; got shape {arr.shape}."
            )
    if not np.all(np.isfinite(arr)):
        row = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise InputError(
            f"init holds non-finite starting goals (first for window {row}, starting at row "
            f"{int(starts[row])}); give finite starting goals."
        )
    return kind, arr


def _solve_trajectories(
    inverse: Inverse, solve_kwargs: dict[str, Any], fixed: dict[str, Any],
    episode_ends: np.ndarray, starts: np.ndarray, lam: float, m: int, chunk: int | None,
    progress: bool, store: _Checkpoint | None,
) -> tuple[InverseResult, dict[str, Any]]:
    """The trajectory-level relabelling: every episode's windows solved jointly."""
    ends = np.flatnonzero(episode_ends)
    episode = np.searchsorted(ends, starts)
    affine = bool(getattr(inverse._fmap, "is_affine", False)) and not inverse._has_bounds()
    init = None
    if not affine:  # Levenberg-Marquardt starts from the per-window goals
        init = _solve_chunked(inverse, solve_kwargs, m, chunk, progress, store, fixed).goals
        init = np.where(np.isfinite(init), init, 0.0)
    kwargs = {k: v for k, v in solve_kwargs.items()
              if k != "init" and (k != "params" or v is not None)}
    result = inverse.solve_trajectory(**kwargs, **fixed, episodes=episode,
                                      temporal_prior=lam, init=init)
    meta = {"temporal_prior": lam,
            "solver": "banded_cholesky" if affine else "levenberg_marquardt_banded",
            "episodes": int(np.unique(episode).size)}
    return result, meta


def _pooled_uncertainty(result: InverseResult, pool: bool, given: float | None,
                        whitened: bool, covariance: bool
                        ) -> tuple[InverseResult, dict[str, Any] | None]:
    """Scale unit-variance goal spreads by the noise variance pooled over the dataset."""
    if result.goal_std is None:
        return result, None
    sigma2 = 1.0 if whitened else (given if given is not None else float("nan"))
    source = "target covariance" if whitened else "given"
    if pool:
        res, dof = np.asarray(result.residual), np.asarray(result.residual_dof)
        fin = np.isfinite(res)
        denom = float(np.sum(dof[fin]))
        sigma2 = (float(np.sum(res[fin] ** 2)) / denom if denom > 1e-9 * max(1, res.size)
                  else float("nan"))
        source = "estimated"
        std = result.goal_std * np.sqrt(sigma2)
        cov = None if result.goal_covariance is None else result.goal_covariance * sigma2
        # inf stays inf (undetermined); NaN where nothing can be estimated.
        std = np.where(np.isinf(result.goal_std), np.inf, std)
        result = dataclasses.replace(result, goal_std=std, goal_covariance=cov,
                                     noise_variance=np.full(len(result), sigma2))
    meta = {
        "method": "laplace",
        "noise_variance": None if not np.isfinite(sigma2) else float(sigma2),
        "noise_variance_source": source,
        "covariance": bool(covariance),
    }
    return result, meta


def _uncertainty_fields(result: InverseResult, keep: np.ndarray) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    if result.goal_std is not None:
        out["goal_std"] = result.goal_std[keep]
    if result.goal_covariance is not None:
        out["goal_covariance"] = result.goal_covariance[keep]
    return out
