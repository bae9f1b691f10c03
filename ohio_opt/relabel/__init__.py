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
become the field ``goal_std`` (the noise variance pooled over the dataset's converged
windows).

:func:`relabel` orchestrates; the ideas live beside it: the windows and what the inverse
is given for each (``_windows``), solving them in chunks with checkpoints (``_chunks``),
the goal scaling (``_scaling``) and the pooled uncertainty (``_uncertainty``). On Ray the
windows are sharded by ``ohio_opt._sharding``, below the core.
"""

from __future__ import annotations

import logging
import os
import warnings
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from .._batch import check_threads, thread_limit
from .._validation import is_real, positive_int
from ..datasets import HighLevelDataset, Trajectories, scale
from ..errors import DatasetError, IdentifiabilityWarning, InputError
from ..hierarchy import Hierarchy
from ..inverse import Inverse, InverseResult, warn_if_unidentifiable
from . import _uncertainty
from ._chunks import MAX_CHUNK as _MAX_CHUNK  # noqa: F401 - read by the tests
from ._chunks import (
    PROGRESS_DELAY_S,
    Checkpoint,
    checkpoint_key,
    concat,
    solve_chunked,
    solve_trajectories,
)
from ._chunks import next_chunk_size as _next_chunk_size  # noqa: F401 - read by the tests
from ._scaling import check_goal_bounds, goal_scaling
from ._scaling import scaling_bounds as _scaling_bounds  # noqa: F401 - read by the tests
from ._windows import Windows, carry_names, next_observation_breaks, window_starts

__all__ = ["relabel", "window_starts"]

log = logging.getLogger(__name__)

# Read at every call, so that a caller (a test) may set it on this module.
_PROGRESS_DELAY_S = PROGRESS_DELAY_S


def relabel(
    trajectories: Trajectories,
    inverse: Inverse | Hierarchy,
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
    inverse : Inverse or Hierarchy
        From ``derive_inverse``; its case decides what is read from each window. A
        :class:`~ohio_opt.Hierarchy` (the documented way) brings its inverse
        (``hierarchy.inverse()``), horizon, ``state_fn``, ``params_fn``, ``action_fn`` and
        goal bounds, which are then not given here; its ``params_fn(observations, info)``
        gets each window's first observation and the other fields of that row.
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
        With an ``Inverse``: the inverse's params for windows starting at rows ``starts``;
        by default the field ``params`` at those rows, or else one field per param named
        as in ``inverse.param_names``. (A ``Hierarchy``'s ``params_fn`` takes
        ``(observations, info)``, the form deployment uses too.)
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
        over the whole dataset's converged windows, ``sum residual^2 / sum residual_dof``
        (over every finite one where none converged; 1 where the inverse's ``covariance``
        setting gives the target noise).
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
    inverse, horizon, goal_bounds, state_fn, action_fn, window_params = _read_hierarchy(
        inverse, horizon, goal_bounds, state_fn, action_fn, params_fn)
    inverse = _check_inputs(trajectories, inverse, horizon)
    T = inverse.horizon
    stride = T if stride is None else stride
    threads = check_threads(threads)
    _check_options(inverse, stride=stride, max_residual=max_residual, chunk_size=chunk_size,
                   backend=backend, checkpoint=checkpoint, temporal_prior=temporal_prior,
                   address=address, goal_covariance=goal_covariance, prior=prior,
                   prior_weight=prior_weight, action_fn=action_fn)
    carried = carry_names(trajectories, carry)
    bounds = None if goal_bounds is None else check_goal_bounds(goal_bounds, inverse.n_goal)
    if reward_fn is None and trajectories.rewards is None:
        raise DatasetError("the trajectories have no rewards; pass reward_fn(observations, "
                           "actions) to recompute them.")
    windows = Windows.cut(trajectories, T, int(stride))
    m = windows.m
    solve_kwargs = windows.solve_inputs(inverse, state_fn, action_fn, window_params)
    prior_kind = init_kind = None
    if prior is not None:
        prior_kind, solve_kwargs["prior"] = windows.prior(prior, inverse.n_goal, solve_kwargs)
    if init is not None:
        first = solve_kwargs["states"]
        init_kind, solve_kwargs["init"] = windows.init(
            init, inverse.n_goal, first[:, 0] if first.ndim == 3 else first)
    breaks = next_observation_breaks(trajectories) if inverse.case == "state" else None
    uncertainty = _uncertainty.Uncertainty.of(inverse, noise_variance, bool(goal_covariance))
    fixed = uncertainty.solve_arguments(prior_weight, prior is not None)
    store = None if checkpoint is None else Checkpoint(checkpoint, checkpoint_key(
        inverse, solve_kwargs, horizon=T, stride=stride, windows=m, chunk_size=chunk_size,
        prior=prior is not None, prior_weight=prior_weight, noise_variance=noise_variance,
        goal_covariance=bool(goal_covariance)))
    with thread_limit(threads), warnings.catch_warnings():
        # One IdentifiabilityWarning for the whole dataset, not one per chunk.
        warnings.simplefilter("ignore", IdentifiabilityWarning)
        result, trajectory_meta = _solve(
            inverse, solve_kwargs, fixed, windows, None if chunk_size is None else int(chunk_size),
            bool(progress), store, temporal_prior, backend, address, threads)
    if breaks is not None and breaks.any():
        windows.warn_breaks(breaks, result, inverse.n_goal)
    if prior is None and temporal_prior is None:
        warn_if_unidentifiable(result, inverse.n_goal)
    result, uncertainty_meta = uncertainty.pooled(result)
    rewards = windows.rewards(reward_fn)

    keep, counts = _kept(result, max_residual)
    goals = result.goals[keep]
    lo, hi, scaling = goal_scaling(goals, np.asarray(result.converged)[keep], inverse.n_goal,
                                   bounds)
    meta = {
        "source": dict(trajectories.metadata),
        "inverse": inverse.describe(),
        "horizon": T,
        "stride": int(stride),
        "windows": int(m),
        **counts,
        "uncovered_steps": windows.uncovered,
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
    return _dataset(windows, result, rewards, keep, lo, hi, meta, carried)


def _kept(result: InverseResult, max_residual: float | None
          ) -> tuple[np.ndarray, dict[str, int]]:
    """The windows kept (finite goals and residual, residual within ``max_residual``) and
    the counts the metadata records; the dropped ones are logged at INFO."""
    finite = np.isfinite(result.goals).all(axis=1) & np.isfinite(result.residual)
    keep = finite.copy()
    dropped_residual = 0
    if max_residual is not None:
        over = finite & (result.residual > max_residual)
        dropped_residual = int(over.sum())
        keep &= ~over
    m, nonfinite = len(result), int((~finite).sum())
    if dropped_residual or nonfinite:
        log.info(
            "relabel: dropped %d of %d windows (residual > %s: %d, non-finite: %d)",
            m - int(keep.sum()), m, max_residual, dropped_residual, nonfinite,
        )
    return keep, {"kept": int(keep.sum()), "dropped_residual": dropped_residual,
                  "dropped_nonfinite": nonfinite}


def _dataset(windows: Windows, result: InverseResult, rewards: np.ndarray, keep: np.ndarray,
             lo: np.ndarray, hi: np.ndarray, meta: dict[str, Any], carried: list[str]
             ) -> HighLevelDataset:
    """The high-level dataset of the kept windows: each window's first observation, its
    scaled goal, summed reward and last step's flags and next observation."""
    tr, starts, last, k = windows.trajectories, windows.starts, windows.last, keep
    goals = result.goals[k]
    return HighLevelDataset(
        observations=tr.observations[starts][k],
        actions=scale(goals, lo, hi),
        rewards=rewards[k],
        terminals=tr.terminals[last][k],
        timeouts=tr.timeouts[last][k],
        next_observations=tr.next_observations[last][k],
        metadata=meta,
        goal_low=lo,
        goal_high=hi,
        goals=goals,
        residual=result.residual[k],
        converged=result.converged[k],
        start_index=starts[k],
        **_uncertainty.fields(result, k),
        **{nm: tr[nm][starts[k]] for nm in carried},
    )


_STATED = ("goal_bounds", "state_fn", "action_fn", "params_fn")


def _read_hierarchy(
    inverse: Any, horizon: int | None, goal_bounds: Any, state_fn: Any, action_fn: Any,
    params_fn: Any,
) -> tuple[Any, int | None, Any, Any, Any, Callable[[Windows], Any] | None]:
    """The inverse, horizon, bounds and functions, from a Hierarchy or as given.

    Also the windows' params as one callable of the windows, whichever form was given.
    """
    if not isinstance(inverse, Hierarchy):
        by_start = (None if params_fn is None
                    else lambda w: params_fn(w.trajectories, w.starts))
        return inverse, horizon, goal_bounds, state_fn, action_fn, by_start
    h = inverse
    given = dict(zip(_STATED, (goal_bounds, state_fn, action_fn, params_fn), strict=True))
    twice = [nm for nm, v in given.items() if v is not None]
    if twice:
        stated = "goal_low/goal_high" if twice[0] == "goal_bounds" else twice[0]
        raise InputError(
            f"relabel was given a Hierarchy and {twice[0]}=; the hierarchy states {stated} "
            f"itself. Drop {twice[0]}= here, or build the Hierarchy with it."
        )
    if horizon is not None and horizon != h.horizon:
        raise InputError(
            f"horizon={horizon} but the Hierarchy has horizon={h.horizon}; leave horizon out "
            f"(the hierarchy states it)."
        )
    hp = h.params_fn
    by_rows = (None if hp is None
               else lambda w: hp(w.trajectories.observations[w.starts], w.first_rows()))
    return h.inverse(), h.horizon, h.goal_bounds, h.state_fn, h.action_fn, by_rows


def _check_inputs(trajectories: Any, inverse: Any, horizon: int | None) -> Inverse:
    """The inverse, once the trajectories, it and the horizon are found usable."""
    if not isinstance(trajectories, Trajectories):
        raise DatasetError(
            f"trajectories must be an ohio_opt.Trajectories, got {type(trajectories).__name__}."
        )
    if not isinstance(inverse, Inverse):
        raise InputError(
            f"inverse must come from ohio_opt.derive_inverse (or be an ohio_opt.Hierarchy), "
            f"got {type(inverse).__name__}."
        )
    if horizon is not None and horizon != inverse.horizon:
        raise InputError(
            f"horizon={horizon} but the inverse was derived for horizon={inverse.horizon}; "
            f"derive it with horizon={horizon} or leave horizon out."
        )
    return inverse


def _check_options(inverse: Inverse, *, stride: Any, max_residual: Any, chunk_size: Any,
                   backend: Any, checkpoint: Any, temporal_prior: Any, address: Any,
                   goal_covariance: Any, prior: Any, prior_weight: Any, action_fn: Any
                   ) -> None:
    """Refuse relabel options that cannot be used, saying what to do instead."""
    positive_int(stride, "stride")
    if max_residual is not None and not (np.isfinite(max_residual) and max_residual >= 0):
        raise InputError(f"max_residual must be a finite number >= 0, got {max_residual!r}.")
    if chunk_size is not None:
        positive_int(chunk_size, "chunk_size",
                     hint=" (or None to size chunks from the measured rate)")
    if backend not in ("local", "ray"):
        raise InputError(f"backend must be 'local' or 'ray', got {backend!r}.")
    if backend == "ray" and (checkpoint is not None or temporal_prior is not None):
        raise InputError(
            "backend='ray' shards the windows over workers and keeps no checkpoint and no "
            "temporal prior; drop checkpoint= / temporal_prior=, or use backend='local'.")
    if address is not None and backend != "ray":
        raise InputError("address joins a Ray cluster; pass backend='ray' with it.")
    if temporal_prior is not None and not (
        is_real(temporal_prior) and np.isfinite(temporal_prior) and temporal_prior >= 0
    ):
        raise InputError(
            f"temporal_prior must be a finite number >= 0 (the weight of |g_k - g_(k-1)|^2), "
            f"got {temporal_prior!r}."
        )
    if not isinstance(goal_covariance, bool | np.bool_):
        raise InputError(f"goal_covariance must be True or False, got {goal_covariance!r}.")
    if action_fn is not None and inverse.case == "state":
        raise InputError(
            "action_fn applies to the observed-action case; this inverse recovers goals from "
            "states (it was derived with dynamics), so drop action_fn."
        )
    if prior is None and prior_weight is not None:
        raise InputError(
            "prior_weight was given without prior; pass prior= as well, or drop prior_weight."
        )


def _solve(inverse: Inverse, solve_kwargs: dict[str, Any], fixed: dict[str, Any],
           windows: Windows, chunk: int | None, progress: bool, store: Checkpoint | None,
           temporal_prior: float | None, backend: str, address: str | None,
           threads: int | None) -> tuple[InverseResult, dict[str, Any] | None]:
    """Every window's inverse: on Ray, chunk by chunk, or jointly per episode."""
    if backend == "ray":
        from .._sharding import solve_sharded

        result = solve_sharded(inverse, solve_kwargs, fixed, windows.episode(), chunk,
                               address=address, cpus_per_shard=threads or 1,
                               progress=progress, desc=f"relabel ({inverse.method})",
                               solve=solve_chunked, concat=concat)
        return result, None
    if temporal_prior is None:
        return solve_chunked(inverse, solve_kwargs, windows.m, chunk, progress, store, fixed,
                             _PROGRESS_DELAY_S), None
    return solve_trajectories(inverse, solve_kwargs, fixed, windows.episode(),
                              float(temporal_prior), windows.m, chunk, progress, store,
                              _PROGRESS_DELAY_S)
