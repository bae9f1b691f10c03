"""Low-level trajectories and high-level (relabelled) datasets.

Both hold named arrays with one row per transition, validated on construction:
``observations, actions, rewards, terminals, timeouts, next_observations`` plus any
domain fields. ``terminals`` (the MDP ended) and ``timeouts`` (the episode was cut off)
are kept apart, as d3rlpy and Minari do: a timeout is not a terminal state.

Files are ``.npz`` archives written atomically (temporary file, then rename) holding the
arrays, a JSON metadata record (which policy, which inverse, which horizon, package
versions) and a SHA-256 checksum over both, verified on load.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import zipfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np

from ._files import atomic_write
from ._validation import is_real
from .errors import DatasetError

__all__ = ["Trajectories", "HighLevelDataset"]

FIELDS = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")
_FLAGS = ("terminals", "timeouts")
# Fields that hold states or controls: never boolean.
_REAL_FIELDS = ("observations", "actions", "next_observations")
# The first bytes of a zip archive (an .npz): a local file header or an empty archive.
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
_FORMAT_VERSION = 1

D = TypeVar("D", bound="_Dataset")


def _versions() -> dict[str, str]:
    import casadi

    from ._version import __version__

    return {
        "ohio_opt": __version__,
        "numpy": np.__version__,
        "casadi": str(getattr(casadi, "__version__", "unknown")),
        "python": platform.python_version(),
    }


def _as_flags(x: Any, name: str, n: int) -> np.ndarray:
    arr = np.asarray(x)
    if arr.shape != (n,):
        raise DatasetError(f"{name} must have shape ({n},), got {arr.shape}.")
    if arr.dtype == bool:
        return arr.copy()
    if arr.dtype.kind in "iuf" and np.all((arr == 0) | (arr == 1)):
        return arr.astype(bool)
    raise DatasetError(
        f"{name} must be boolean flags (True/False or 0/1), got dtype {arr.dtype} with other "
        f"values."
    )


def _as_numeric(x: Any, name: str, n: int | None, nonfinite_ok: bool = False) -> np.ndarray:
    try:
        arr = np.array(x)
    except (TypeError, ValueError) as err:  # pragma: no cover - numpy accepts nearly all
        raise DatasetError(f"{name} must be an array.") from err
    if arr.dtype.kind not in "biuf":
        raise DatasetError(f"{name} must be numeric, got dtype {arr.dtype}.")
    if arr.dtype.kind == "b" and name in _REAL_FIELDS:
        raise DatasetError(
            f"{name} is a boolean array, but {name} are real-valued states or controls; if "
            f"True/False are meant as 1/0, pass {name}.astype(float)."
        )
    if arr.ndim == 0:
        raise DatasetError(f"{name} must have one row per transition, got a scalar.")
    if n is not None and arr.shape[0] != n:
        raise DatasetError(
            f"{name} has {arr.shape[0]} rows but observations have {n}; every field needs "
            f"one row per transition."
        )
    if arr.dtype.kind == "f" and not nonfinite_ok and not np.all(np.isfinite(arr)):
        bad = int(np.argwhere(~np.isfinite(arr.reshape(arr.shape[0], -1)))[0][0])
        raise DatasetError(
            f"{name} contains non-finite values (first in row {bad}); drop or repair those "
            f"transitions first."
        )
    if arr.dtype.kind in "iu" and name in ("observations", "actions", "next_observations"):
        arr = arr.astype(float)
    return arr


def npz_path(path: str | os.PathLike[str]) -> Path:
    """The file ``save`` writes for ``path``: ``.npz`` appended unless already there.

    Refuses a path that names an existing directory (``save("data")`` with a folder
    ``data/``), which would otherwise silently write ``data.npz`` beside it.
    """
    given = Path(path)
    if given.is_dir():
        raise DatasetError(
            f"{str(given)!r} is a directory; pass a file path inside it, for instance "
            f"{str(given / 'dataset.npz')!r}."
        )
    out = given if given.suffix == ".npz" else given.with_name(given.name + ".npz")
    if out.is_dir():
        raise DatasetError(
            f"{str(out)!r} is a directory, so the dataset cannot be written there; choose "
            f"another file name."
        )
    return out


def read_npz(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` archive ``path``, refusing anything else clearly.

    The file is opened (and closed) here, so a truncated archive leaks no file handle, and
    a file that is not a zip archive at all is named as such (numpy would try to read it
    as a pickle and advise ``allow_pickle``). Raises ``DatasetError``.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
            if head not in _ZIP_MAGIC:
                what = "an empty file" if not head else f"its first bytes are {head!r}"
                raise DatasetError(
                    f"{str(path)!r} is not a readable ohio-opt dataset: it is not an .npz "
                    f"archive at all ({what}, not a zip header), so the file is corrupt or "
                    f"of another kind; regenerate it or restore it from a backup."
                )
            fh.seek(0)
            with np.load(fh, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as err:
        if isinstance(err, DatasetError):
            raise
        raise DatasetError(
            f"{str(path)!r} is not a readable ohio-opt dataset (corrupt or truncated "
            f"file: {err}); regenerate it or restore it from a backup."
        ) from err


def _jsonable(meta: Any, where: str = "metadata") -> Any:
    try:
        return json.loads(json.dumps(meta))
    except (TypeError, ValueError) as err:
        raise DatasetError(
            f"{where} must be JSON-serialisable (numbers, strings, lists, dicts): {err}."
        ) from err


def _checksum(kind: str, arrays: Mapping[str, np.ndarray], meta_json: str) -> str:
    h = hashlib.sha256()
    h.update(kind.encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}".encode())
        h.update(a.tobytes())
    h.update(meta_json.encode())
    return h.hexdigest()


class _Dataset:
    """Named arrays with equal first dimension, validated on construction."""

    KIND: ClassVar[str] = ""
    OPTIONAL: ClassVar[tuple[str, ...]] = ()
    # Extra fields that may hold inf / NaN (with a documented meaning).
    NONFINITE: ClassVar[tuple[str, ...]] = ()

    def __init__(
        self,
        observations: Any,
        actions: Any,
        rewards: Any,
        terminals: Any,
        timeouts: Any,
        next_observations: Any,
        *,
        metadata: Mapping[str, Any] | None = None,
        **extras: Any,
    ) -> None:
        obs = _as_numeric(observations, "observations", None)
        n = obs.shape[0]
        data: dict[str, np.ndarray] = {"observations": obs}
        given = {
            "actions": actions,
            "rewards": rewards,
            "next_observations": next_observations,
        }
        for name, value in given.items():
            if value is None:
                if name in self.OPTIONAL:
                    continue
                raise DatasetError(f"{name} is required for {self.KIND}.")
            data[name] = _as_numeric(value, name, n)
        if "rewards" in data:
            data["rewards"] = data["rewards"].astype(float)
            if data["rewards"].shape != (n,):
                raise DatasetError(
                    f"rewards must have shape ({n},), got {data['rewards'].shape}."
                )
        for flag, value in (("terminals", terminals), ("timeouts", timeouts)):
            data[flag] = _as_flags(value, flag, n)
        if data["next_observations"].shape != obs.shape:
            raise DatasetError(
                f"next_observations has shape {data['next_observations'].shape} but "
                f"observations have {obs.shape}; they must match."
            )
        for name, value in extras.items():
            if name in FIELDS:  # pragma: no cover - caught by Python's keyword rules
                raise DatasetError(f"{name} given twice.")
            if not name.isidentifier() or name.startswith("_"):
                raise DatasetError(f"extra field name {name!r} must be a plain identifier.")
            data[name] = _as_numeric(value, name, n, nonfinite_ok=name in self.NONFINITE)
        if metadata is not None and not isinstance(metadata, Mapping):
            raise DatasetError(
                f"metadata must be a mapping (a dict of JSON-serialisable values, for "
                f"instance {{'policy': 'lqr'}}), got {type(metadata).__name__}."
            )
        self._data = data
        self.metadata: dict[str, Any] = _jsonable(dict(metadata or {}))

    # ----------------------------------------------------------------- access
    def __len__(self) -> int:
        return int(self._data["observations"].shape[0])

    def __getattr__(self, name: str) -> np.ndarray:
        data = self.__dict__.get("_data")
        if data is not None and name in data:
            return data[name]
        if name in FIELDS:
            return None  # type: ignore[return-value]
        raise AttributeError(f"{type(self).__name__} has no field {name!r}")

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self._data[name]
        except KeyError:
            raise KeyError(
                f"no field {name!r}; fields are {sorted(self._data)}"
            ) from None

    def __contains__(self, name: object) -> bool:
        return name in self._data

    @property
    def fields(self) -> tuple[str, ...]:
        return tuple(self._data)

    @property
    def extras(self) -> dict[str, np.ndarray]:
        return {k: v for k, v in self._data.items() if k not in FIELDS}

    def as_dict(self) -> dict[str, np.ndarray]:
        """The arrays by name (views, not copies)."""
        return dict(self._data)

    @property
    def episode_ends(self) -> np.ndarray:
        """Boolean mask of the last transition of each episode.

        An episode ends at a terminal or a timeout; the final row always closes one.
        """
        ends = self._data["terminals"] | self._data["timeouts"]
        if len(self):
            ends = ends.copy()
            ends[-1] = True
        return ends

    def episodes(self) -> Iterator[slice]:
        """Slices of the rows of each episode, in order."""
        ends = np.flatnonzero(self.episode_ends)
        start = 0
        for e in ends:
            yield slice(start, int(e) + 1)
            start = int(e) + 1

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}{tuple(v.shape)}" for k, v in self._data.items())
        return f"{type(self).__name__}(n={len(self)}, {fields})"

    # ----------------------------------------------------------------- files
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the dataset to an ``.npz`` file atomically; returns the path written.

        ``.npz`` is appended to a path without that suffix. The file is created with the
        process umask (mode ``0644`` under umask ``022``); an interrupted write (an
        exception, Ctrl-C, SIGTERM) leaves no temporary file and keeps any previous file.
        Equal datasets (arrays and metadata) give byte-identical files.
        """
        path = npz_path(path)
        meta = dict(self.metadata)
        meta.setdefault("versions", _versions())
        meta_json = json.dumps(meta, sort_keys=True)
        arrays = {f"field__{k}": v for k, v in self._data.items()}
        checksum = _checksum(self.KIND, self._data, meta_json)
        entries = {
            "__kind__": np.array(self.KIND),
            "__format__": np.array(_FORMAT_VERSION),
            "__meta__": np.array(meta_json),
            "__checksum__": np.array(checksum),
            **arrays,
        }
        with atomic_write(path) as fh, zipfile.ZipFile(fh, "w", allowZip64=True) as zf:
            # np.savez's layout with a fixed timestamp: equal datasets give equal bytes.
            for name, arr in entries.items():
                info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.external_attr = 0o644 << 16
                with zf.open(info, "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, np.asanyarray(arr), allow_pickle=False)
        return path

    @classmethod
    def load(cls: type[D], path: str | os.PathLike[str]) -> D:
        """Read a file written by ``save``, verifying its kind and checksum."""
        path = Path(path)
        if not path.exists():
            raise DatasetError(f"no dataset file at {str(path)!r}.")
        contents = read_npz(path)
        for key in ("__kind__", "__meta__", "__checksum__"):
            if key not in contents:
                raise DatasetError(
                    f"{str(path)!r} lacks {key}; it was not written by ohio-opt's save()."
                )
        kind = str(contents["__kind__"])
        if kind != cls.KIND:
            raise DatasetError(
                f"{str(path)!r} holds a {kind}, not a {cls.KIND}; load it with {kind}.load."
            )
        meta_json = str(contents["__meta__"])
        data = {k[len("field__") :]: v for k, v in contents.items() if k.startswith("field__")}
        if _checksum(kind, data, meta_json) != str(contents["__checksum__"]):
            raise DatasetError(
                f"checksum mismatch in {str(path)!r}: the file was modified or corrupted "
                f"after it was written; regenerate it."
            )
        meta = json.loads(meta_json)
        core = {k: data.pop(k, None) for k in FIELDS}
        return cls(**core, metadata=meta, **data)

    # ----------------------------------------------------------------- export
    def to_minari(
        self,
        dataset_id: str,
        *,
        observation_space: Any = None,
        action_space: Any = None,
        env: Any = None,
        algorithm_name: str | None = None,
        description: str | None = None,
    ) -> Any:
        """Export as a Minari dataset (stored under Minari's datasets path).

        Episodes are split at terminals, timeouts and wherever ``next_observations`` does
        not continue into the next row (windows dropped by relabelling); such cuts are
        recorded as truncations. Spaces default to unbounded boxes of the data's shapes.

        Returns
        -------
        minari.MinariDataset
        """
        import gymnasium as gym
        import minari
        from minari.data_collector import EpisodeBuffer

        if "rewards" not in self._data:
            raise DatasetError("to_minari needs rewards; relabel with a reward_fn first.")
        obs, act = self._data["observations"], self._data["actions"]
        nxt = self._data["next_observations"]
        n = len(self)
        if n == 0:
            raise DatasetError("cannot export an empty dataset to Minari.")
        cont = np.zeros(n, dtype=bool)
        if n > 1:
            cont[:-1] = np.all(np.isclose(nxt[:-1], obs[1:], rtol=0, atol=0), axis=tuple(
                range(1, obs.ndim)))
        cut = self.episode_ends | ~cont
        cut[-1] = True
        buffers = []
        start = 0
        for i, e in enumerate(np.flatnonzero(cut)):
            sl = slice(start, int(e) + 1)
            truncs = self._data["timeouts"][sl].copy()
            terms = self._data["terminals"][sl].copy()
            if not (terms[-1] or truncs[-1]):
                truncs[-1] = True
            buffers.append(
                EpisodeBuffer(
                    id=i,
                    observations=np.concatenate([obs[sl], nxt[int(e) : int(e) + 1]]),
                    actions=act[sl],
                    rewards=self._data["rewards"][sl].tolist(),
                    terminations=terms.tolist(),
                    truncations=truncs.tolist(),
                )
            )
            start = int(e) + 1
        if observation_space is None:
            observation_space = gym.spaces.Box(-np.inf, np.inf, obs.shape[1:], np.float64)
        if action_space is None:
            action_space = gym.spaces.Box(-np.inf, np.inf, act.shape[1:], np.float64)
        return minari.create_dataset_from_buffers(
            dataset_id=dataset_id,
            buffer=buffers,
            env=env,
            algorithm_name=algorithm_name or self.metadata.get("inverse", {}).get("method"),
            observation_space=observation_space,
            action_space=action_space,
            description=description or f"exported from ohio-opt {self.KIND}",
        )


class Trajectories(_Dataset):
    """Low-level transitions ``(s, a, r, s')`` in episode order.

    ``rewards`` may be None when the data has none; ``relabel`` then needs a
    ``reward_fn``. Extra keyword arrays (for instance per-step ``params``) are kept as
    fields.
    """

    KIND = "Trajectories"
    OPTIONAL = ("rewards",)

    @classmethod
    def from_rollout(
        cls,
        observations: Any,
        actions: Any,
        rewards: Any,
        next_observations: Any,
        *,
        terminals: Any = None,
        metadata: Mapping[str, Any] | None = None,
        **fields: Any,
    ) -> Trajectories:
        """The transitions of ``E`` episodes of ``T`` steps each, rolled out side by side.

        Every array has the episode and the step as its first two axes, ``(E, T, ...)``
        (``rewards`` ``(E, T)``, or None); the rows are episode by episode, in step order.
        ``terminals`` ``(E, T)`` marks terminal states (default: none, every episode ends
        in a time limit); only an episode's last step can be terminal, and it is a timeout
        unless it is.
        Extra ``fields`` (``(E, T, ...)`` arrays) are kept, and the fields ``episode`` and
        ``step`` hold each row's episode and step index.
        """
        obs = np.asarray(observations)
        if obs.ndim < 2:
            raise DatasetError(
                f"from_rollout takes arrays of shape (episodes, steps, ...); observations "
                f"have shape {obs.shape}."
            )
        e, t = obs.shape[:2]
        if e < 1 or t < 1:
            raise DatasetError(f"from_rollout needs at least one episode of one step; got "
                               f"observations of shape {obs.shape}.")
        named = {"observations": obs, "actions": actions, "rewards": rewards,
                 "next_observations": next_observations, **fields}
        if "episode" in fields or "step" in fields:
            raise DatasetError("from_rollout sets the fields 'episode' and 'step' itself; "
                               "leave them out.")
        flat: dict[str, Any] = {}
        for name, value in named.items():
            if value is None:
                flat[name] = None
                continue
            arr = np.asarray(value)
            if arr.shape[:2] != (e, t):
                raise DatasetError(
                    f"{name} has shape {arr.shape}; from_rollout needs ({e}, {t}, ...) as "
                    f"observations have: one row per episode, one column per step."
                )
            flat[name] = arr.reshape(e * t, *arr.shape[2:])
        ends = np.zeros((e, t), dtype=bool)
        if terminals is None:
            terminal = np.zeros((e, t), dtype=bool)
        else:
            terminal = np.asarray(terminals, dtype=bool)
            if terminal.shape != (e, t):
                raise DatasetError(f"terminals must have shape ({e}, {t}), got "
                                   f"{terminal.shape}.")
            early = np.argwhere(terminal[:, :-1])
            if early.size:
                i, j = (int(v) for v in early[0])
                raise DatasetError(
                    f"{len(early)} terminal(s) before an episode's last step (first: episode "
                    f"{i}, step {j} of {t}); a row of from_rollout is one episode, so a "
                    f"terminal can only be its last step. Cut each episode at its terminal "
                    f"and build Trajectories(...) from the concatenated rows instead."
                )
        ends[:, -1] = ~terminal[:, -1]
        core = ("observations", "actions", "rewards", "next_observations")
        return cls(
            **{name: flat[name] for name in core},
            terminals=terminal.reshape(-1),
            timeouts=ends.reshape(-1),
            metadata=metadata,
            **{name: v for name, v in flat.items() if name not in core},
            episode=np.repeat(np.arange(e), t),
            step=np.tile(np.arange(t), e),
        )


class HighLevelDataset(_Dataset):
    """Relabelled high-level transitions ``(s, u, r_hat, s_T)``.

    ``actions`` are the recovered goals scaled to ``[-1, 1]`` with the bounds
    ``goal_low``/``goal_high`` (arrays of the actions' width, ``low <= high``); the raw
    goals are the field ``goals`` and the inverse's residual the field ``residual``. The
    bounds are given to the constructor (``relabel`` does) and kept in the file's
    metadata record as well (``metadata["goal_low"]``/``["goal_high"]``), so a file saved
    before they were constructor arguments loads as it did; a dataset built from such a
    metadata record alone takes them from there.

    Where the inverse reports the uncertainty of its goals, ``relabel`` adds the field
    ``goal_std`` ``(N, n_goal)`` (the Laplace standard deviation of each raw goal
    component: ``inf`` where neither the data nor a prior determine it, NaN where the
    noise variance is unknown) and, when asked, ``goal_covariance`` ``(N, n_goal,
    n_goal)``; ``metadata["uncertainty"]`` records how they were computed.
    ``confidence_weights()`` turns them into per-sample weights for offline RL.
    """

    KIND = "HighLevelDataset"
    NONFINITE = ("goal_std", "goal_covariance")

    def __init__(self, *args: Any, goal_low: Any = None, goal_high: Any = None,
                 **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        given = {"goal_low": goal_low, "goal_high": goal_high}
        if (goal_low is None) != (goal_high is None):
            raise DatasetError("HighLevelDataset needs both goal_low and goal_high, or "
                               "neither (then the metadata must record them).")
        bounds = {}
        for key, value in given.items():
            stored = self.metadata.get(key)
            if value is None and stored is None:
                raise DatasetError(
                    f"HighLevelDataset needs its goal scaling: pass {key}= (or a metadata "
                    f"record holding {key!r}); build it with ohio_opt.relabel."
                )
            arr = np.asarray(stored if value is None else value, dtype=float)
            if value is not None and stored is not None and not np.array_equal(
                    arr, np.asarray(stored, dtype=float)):
                raise DatasetError(
                    f"{key}={arr.tolist()} differs from the metadata's {key} {stored}; give "
                    f"the bounds in one place (or make them agree)."
                )
            bounds[key] = arr
        lo, hi = bounds["goal_low"], bounds["goal_high"]
        width = self._data["actions"].shape[1:]
        if lo.shape != width or hi.shape != width or np.any(hi < lo):
            raise DatasetError(
                f"goal bounds must have the actions' shape {width} with low <= high, got "
                f"{lo.shape} and {hi.shape}."
            )
        lo.setflags(write=False)
        hi.setflags(write=False)
        self._goal_low, self._goal_high = lo, hi
        # The file format keeps them in the metadata record (files stay as they were).
        for key, value in given.items():
            if value is not None:
                self.metadata[key] = bounds[key].tolist()

    @property
    def goal_low(self) -> np.ndarray:
        """The goal's lower scaling bound (``actions`` -1 maps to it)."""
        return self._goal_low

    @property
    def goal_high(self) -> np.ndarray:
        """The goal's upper scaling bound (``actions`` +1 maps to it)."""
        return self._goal_high

    def unscale_goals(self, actions: Any) -> np.ndarray:
        """Map policy outputs in ``[-1, 1]`` back to goals."""
        return unscale(np.asarray(actions, dtype=float), self.goal_low, self.goal_high)

    def scale_goals(self, goals: Any) -> np.ndarray:
        """Map goals to ``[-1, 1]`` with the dataset's bounds."""
        return scale(np.asarray(goals, dtype=float), self.goal_low, self.goal_high)

    def confidence_weights(self, floor: float = 1e-3) -> np.ndarray:
        """Per-sample weights from the goals' uncertainty, mean 1 over the dataset.

        ``w_i = 1 / (floor + mean_j (goal_std_ij / half_width_j)^2)``: the inverse of the
        mean variance of the sample's scaled goal (``actions`` units), so that dimensions
        are compared on the policy's scale; ``floor`` bounds the weight of a near-exact
        goal. A goal with an undetermined component (``inf``) gets weight 0. Without a
        ``goal_std`` field, or where every variance is unknown (NaN), the weights are all 1.
        """
        if not (is_real(floor) and np.isfinite(floor) and floor > 0):
            raise DatasetError(f"floor must be a positive finite number, got {floor!r}.")
        n = len(self)
        if "goal_std" not in self._data or n == 0:
            return np.ones(n)
        std = np.asarray(self._data["goal_std"], dtype=float).reshape(n, -1)
        half = _half_width(self.goal_low, self.goal_high).reshape(-1)
        var = np.mean((std / half) ** 2, axis=1)
        known = ~np.isnan(var)
        if not known.any():
            return np.ones(n)
        w = np.where(np.isinf(var), 0.0, 1.0 / (floor + np.where(np.isfinite(var), var, 0.0)))
        mean = float(np.mean(w[known])) if np.any(w[known] > 0) else 1.0
        w = np.where(known, w / mean, 1.0)
        return w


def _half_width(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    # A dimension the data never varies in keeps unit width so scaling stays invertible.
    return np.where(hi > lo, (hi - lo) / 2.0, 1.0)


def scale(goals: Any, lo: Any, hi: Any) -> np.ndarray:
    """Map values in ``[lo, hi]`` to ``[-1, 1]`` (the package's one implementation).

    A dimension with ``hi == lo`` keeps unit half-width (it is shifted, not divided by
    zero), so :func:`unscale` inverts it exactly.
    """
    goals, lo, hi = (np.asarray(x, dtype=np.float64) for x in (goals, lo, hi))
    return (goals - (lo + hi) / 2.0) / _half_width(lo, hi)


def unscale(actions: Any, lo: Any, hi: Any) -> np.ndarray:
    """Map values in ``[-1, 1]`` to ``[lo, hi]`` (the inverse of :func:`scale`)."""
    actions, lo, hi = (np.asarray(x, dtype=np.float64) for x in (actions, lo, hi))
    return actions * _half_width(lo, hi) + (lo + hi) / 2.0
