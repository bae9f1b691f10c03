"""The windows of a relabelling: where they start, and what the inverse is given for each.

Each episode is cut into windows of ``horizon`` low-level steps, ``stride`` apart, that
never cross an episode end (a trailing partial window is dropped and counted). For each
window the inverse is given the controller states at its start and end (state case) or
its observed states and actions (observed-action case), the params at its first row, and
optionally prior and starting goals; its high-level reward is the sum of its rewards.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validation import as_real_array
from ..datasets import FIELDS, Trajectories
from ..errors import DatasetError, InputError
from ..inverse import Inverse, InverseResult

__all__ = ["OWN_FIELDS", "Windows", "carry_names", "window_starts"]

# The fields relabel gives every high-level dataset; a carried field may not reuse them.
OWN_FIELDS = (*FIELDS, "goals", "residual", "converged", "start_index", "goal_std",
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


class _RowFields(Mapping[str, np.ndarray]):
    """The fields of the trajectories other than ``observations``, at the rows ``starts``.

    Sliced when read, so a params function pays only for the fields it uses.
    """

    def __init__(self, trajectories: Trajectories, starts: np.ndarray) -> None:
        self._trajectories = trajectories
        self._starts = starts
        self._names = tuple(nm for nm in trajectories.fields if nm != "observations")

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._names:
            raise KeyError(f"no field {name!r} at the windows' first rows; the fields are "
                           f"{list(self._names)}")
        return self._trajectories[name][self._starts]

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)


@dataclass(frozen=True)
class Windows:
    """The windows of ``horizon`` steps of ``trajectories`` that start at rows ``starts``."""

    trajectories: Trajectories
    horizon: int
    starts: np.ndarray
    uncovered: int

    @classmethod
    def cut(cls, trajectories: Trajectories, horizon: int, stride: int) -> Windows:
        """Every window that fits inside an episode; refused where none does."""
        starts, uncovered = window_starts(trajectories.episode_ends, horizon, stride)
        if starts.size == 0:
            raise DatasetError(
                f"no window of {horizon} steps fits inside any episode ({len(trajectories)} "
                f"rows); use a shorter horizon or longer episodes."
            )
        return cls(trajectories, horizon, starts, uncovered)

    @property
    def m(self) -> int:
        """The number of windows."""
        return int(self.starts.size)

    @property
    def steps(self) -> np.ndarray:
        """``(m, horizon)`` rows of every window."""
        return self.starts[:, None] + np.arange(self.horizon)[None, :]

    @property
    def last(self) -> np.ndarray:
        """The last row of every window."""
        return self.starts + self.horizon - 1

    def episode(self) -> np.ndarray:
        """The episode (counted from 0) every window lies in."""
        return np.searchsorted(np.flatnonzero(self.trajectories.episode_ends), self.starts)

    def first_rows(self) -> Mapping[str, np.ndarray]:
        """The other fields of each window's first row, by name (read lazily)."""
        return _RowFields(self.trajectories, self.starts)

    def solve_inputs(
        self,
        inverse: Inverse,
        state_fn: Callable[[np.ndarray], Any] | None,
        action_fn: Callable[[np.ndarray, np.ndarray], Any] | None,
        params: Callable[[Windows], Any] | None,
    ) -> dict[str, Any]:
        """What ``inverse.solve`` is given for every window: states and targets or actions,
        and params (``params(self)``, else the trajectories' own params fields)."""
        tr, T, m = self.trajectories, self.horizon, self.m
        obs, act, nxt = tr.observations, tr.actions, tr.next_observations
        steps = self.steps
        out: dict[str, Any] = {}
        if inverse.case == "state":
            ns = inverse.n_state
            out["states"] = controller_states(obs[self.starts], state_fn, 1, ns)
            out["targets"] = controller_states(nxt[self.last], state_fn, 1, ns)
        else:
            states = controller_states(obs[steps], state_fn, 2, inverse.n_state)
            out["states"] = states[:, 0] if T == 1 else states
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
            out["actions"] = a[:, 0] if T == 1 else a
        out["params"] = params(self) if params is not None else self._default_params(inverse)
        return out

    def _default_params(self, inverse: Inverse) -> Any:
        names, tr, starts = inverse.param_names, self.trajectories, self.starts
        if not names:
            return None
        if "params" in tr:
            return tr["params"][starts]
        if all(nm in tr for nm in names):
            return {nm: tr[nm][starts] for nm in names}
        missing = [nm for nm in names if nm not in tr]
        raise DatasetError(
            f"the inverse needs the params {list(names)} per window, but the trajectories "
            f"have no field 'params' and no field(s) {missing}. Add them to the data, either "
            f"as one field params=array (one row per transition, the params in the order "
            f"{list(names)}, matrices flattened column-major) or one field per param by "
            f"name, e.g. Trajectories(..., {names[0]}=array); or pass "
            f"params_fn=(trajectories, starts) -> params for the windows starting at rows "
            f"starts (with a Hierarchy: params_fn=(observations, info) -> params)."
        )

    def rewards(self, reward_fn: Callable[[np.ndarray, np.ndarray], Any] | None) -> np.ndarray:
        """Each window's reward: the sum of its rewards (recomputed by ``reward_fn``)."""
        tr, T, m, steps = self.trajectories, self.horizon, self.m, self.steps
        if reward_fn is None:
            return tr.rewards[steps].sum(axis=1)
        obs, act = tr.observations, tr.actions
        flat_obs = obs[steps].reshape(m * T, *obs.shape[1:])
        flat_act = act[steps].reshape(m * T, *act.shape[1:])
        r = as_real_array(reward_fn(flat_obs, flat_act), "reward_fn's output",
                          expected="(K,) array").reshape(-1)
        if r.shape != (m * T,):
            raise InputError(
                f"reward_fn must return one reward per (observation, action) row: expected "
                f"{m * T}, got {r.shape}."
            )
        return r.reshape(m, T).sum(axis=1)

    def prior(self, prior: Any, n_goal: int, solve_kwargs: Mapping[str, Any]
              ) -> tuple[str, np.ndarray]:
        """The prior goals of every window ``(m, n_goal)``, and their kind."""
        tr, starts, m = self.trajectories, self.starts, self.m
        if callable(prior):
            fields = {"observations": tr.observations[starts],
                      "next_observations": tr.next_observations[self.last],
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
        if arr.shape == (len(tr), n_goal):
            return "per_row", arr[starts]
        raise InputError(
            f"prior must be a ({n_goal},) goal, a ({len(tr)}, {n_goal}) array (one "
            f"per low-level row, taken at each window's first row), or a callable of the "
            f"windows' fields; got shape {arr.shape}."
        )

    def init(self, init: Any, n_goal: int, start_states: np.ndarray) -> tuple[str, np.ndarray]:
        """The starting goals of every window ``(m, n_goal)``, and their kind.

        A callable is called once, as ``Inverse.solve(init=)`` calls it, with the controller
        state where each window begins ``(m, n_state)``; the array is then sliced per chunk.
        """
        n_rows, starts, m = len(self.trajectories), self.starts, self.m
        if callable(init):
            arr = as_real_array(init(start_states), "init's output",
                                expected=f"({m}, {n_goal}) array")
            if arr.shape != (m, n_goal):
                raise InputError(
                    f"init must return one starting goal per window, shape ({m}, {n_goal}), "
                    f"from the windows' start states ({m}, {start_states.shape[1]}); it "
                    f"returned shape {arr.shape}."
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
                f"init holds non-finite starting goals (first for window {row}, starting at "
                f"row {int(starts[row])}); give finite starting goals."
            )
        return kind, arr

    def warn_breaks(self, breaks: np.ndarray, result: InverseResult, n_goal: int) -> None:
        """Say that misaligned next_observations, not the controller, may explain bad goals.

        Only where some windows' goals did not converge or are not determined: with noisy
        observations rows need not chain, and nothing is said while every goal fits.
        """
        steps = self.steps
        rank = np.asarray(result.rank)
        doubtful = ~np.asarray(result.converged, dtype=bool) | ((rank >= 0) & (rank < n_goal))
        if not doubtful.any():
            return
        first = int(np.flatnonzero(breaks)[0])
        inside = breaks[steps[:, :-1]].any(axis=1) if steps.shape[1] > 1 else np.zeros(
            steps.shape[0], dtype=bool)
        where = (f"; {int((inside & doubtful).sum())} of those windows do not chain inside "
                 f"(their first state and last next state are then not {steps.shape[1]} "
                 f"steps of one trajectory)" if inside.any() else "")
        warnings.warn(
            f"{int(doubtful.sum())} of {len(result)} windows have a goal that did not "
            f"converge or is not determined, and next_observations[t] differs from "
            f"observations[t+1] at {int(breaks.sum())} rows inside episodes (first at row "
            f"{first}){where}. Unless the observations are noisy, next_observations are "
            f"misaligned (each must be the observation after actions[t], within one "
            f"episode; mark episode ends with terminals/timeouts), and that, not the "
            f"controller, explains those goals; see metadata['next_observation_breaks'].",
            UserWarning,
            stacklevel=3,
        )


def controller_states(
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


def next_observation_breaks(trajectories: Trajectories) -> np.ndarray:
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


def carry_names(trajectories: Trajectories, carry: Iterable[str] | None) -> list[str]:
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
    taken = [nm for nm in names if nm in OWN_FIELDS]
    if taken:
        raise InputError(
            f"carry names {taken}, which the high-level dataset has itself (its fields are "
            f"{list(OWN_FIELDS)}); carry only extra fields of the trajectories: "
            f"{available or 'it has none'}."
        )
    unknown = [nm for nm in names if nm not in trajectories]
    if unknown:
        raise DatasetError(
            f"carry names {unknown}, which the trajectories do not have; their extra "
            f"fields are {available or 'none'}."
        )
    return list(dict.fromkeys(names))
