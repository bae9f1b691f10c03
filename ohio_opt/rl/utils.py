"""Pieces shared by every offline-RL algorithm.

Seeding, polyak targets with fused ``torch._foreach`` kernels, gradient clipping, observation
normalisation, the on-device transition buffer, atomic checkpoints and the metrics CSV live
here so each algorithm file only holds its networks and its losses.
"""

from __future__ import annotations

import contextlib
import csv
import logging
import math
import os
import random
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ohio_opt._files import atomic_write
from ohio_opt._validation import is_int, positive_int
from ohio_opt.errors import DatasetError, InputError

__all__ = [
    "TRANSITION_FIELDS",
    "seed_everything",
    "seeded_torch",
    "torch_threads",
    "polyak_update",
    "clip_grad_norm",
    "ObservationNormalizer",
    "TransitionBuffer",
    "discounted_returns_to_go",
    "atomic_torch_save",
    "MetricsWriter",
    "as_shape",
]

logger = logging.getLogger(__name__)

#: The fields a dataset passed to ``fit`` must carry (attributes or mapping keys).
TRANSITION_FIELDS = (
    "observations",
    "actions",
    "rewards",
    "next_observations",
    "terminals",
    "timeouts",
)

#: A feature whose standard deviation is below this times max(|mean|, 1) is constant.
MIN_OBSERVATION_STD = 1e-6
#: ``ObservationNormalizer`` statistics: per observation entry, or per last-axis feature
#: pooled over the other axes (the nodes of a graph observation).
OBSERVATION_STATISTICS = ("entry", "feature")


def as_shape(shape_or_space: Any, name: str) -> tuple[int, ...]:
    """Return a shape tuple from an int, a sequence of ints or a gymnasium ``Box``."""
    shape = getattr(shape_or_space, "shape", shape_or_space)
    if isinstance(shape, int | np.integer):
        shape = (int(shape),)
    try:
        result = tuple(int(d) for d in shape)
    except TypeError as exc:
        raise InputError(
            f"{name} must be an int, a tuple of ints or a gymnasium Box; got {shape_or_space!r}"
        ) from exc
    if not result or any(d <= 0 for d in result):
        raise InputError(f"{name} must have positive dimensions; got {result}")
    return result


def seed_everything(seed: int) -> torch.Generator:
    """Seed Python, NumPy and torch, and return a torch generator for batch sampling."""
    random.seed(seed)
    np.random.seed(seed % (2**32))  # noqa: NPY002 - legacy global seed for third-party code
    torch.manual_seed(seed)
    generator = torch.Generator()
    generator.manual_seed(seed)
    return generator


@contextlib.contextmanager
def seeded_torch(seed: int) -> Iterator[None]:
    """Within the block torch's global generator is seeded with ``seed``; it is restored
    after, so a sampled policy's actions are reproducible and training draws outside are
    left as they were (``torch.random.fork_rng`` on the CPU generator). ``seed`` is an
    integer (Python or numpy); a float or a bool is refused, not truncated."""
    if not is_int(seed):
        raise InputError(f"seed must be an integer, got {seed!r} of type "
                         f"{type(seed).__name__}.")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        yield


@contextlib.contextmanager
def torch_threads(threads: int) -> Iterator[int]:
    """Within the block torch runs its CPU operators on ``threads`` threads.

    ``torch.set_num_threads(threads)`` on entry and the previous count restored on exit;
    yields the previous count. The experiment runner wraps every cell in it, whatever
    ``OMP_NUM_THREADS`` says.
    """
    threads = positive_int(threads, "threads")
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield previous
    finally:
        torch.set_num_threads(previous)


@torch.no_grad()
def polyak_update(
    target: Sequence[torch.Tensor], source: Sequence[torch.Tensor], rate: float
) -> None:
    """Move ``target`` toward ``source`` by ``rate`` (``θ' ← (1 - rate) θ' + rate θ``).

    One fused ``_foreach_lerp_`` call over every tensor instead of a Python loop.
    """
    torch._foreach_lerp_(list(target), list(source), rate)


def clip_grad_norm(parameters: Iterable[torch.Tensor], max_norm: float | None) -> None:
    """Clip the global gradient norm of ``parameters`` (no-op when ``max_norm`` is None
    or infinite)."""
    if max_norm is None or math.isinf(max_norm):
        return
    params = [p for p in parameters if p.grad is not None]
    if params:
        # foreach=True keeps it to a few fused kernels and, unlike .item(), no host sync.
        torch.nn.utils.clip_grad_norm_(params, max_norm, foreach=True)


class ObservationNormalizer(nn.Module):
    """Standardise observations with statistics fitted on a dataset.

    The statistics are buffers, so they travel with ``state_dict`` (checkpoints) and the
    policy sees the same inputs at ``act`` time as during training.

    ``statistics="entry"`` keeps one mean and standard deviation per observation entry.
    ``statistics="feature"`` pools them over every axis but the last, i.e. one pair per
    feature of ``(..., nodes, features)`` node observations: graph encoders share their
    weights over nodes, and pooled statistics neither depend on the number of nodes (a
    policy moves to another graph with them) nor blow up an entry that one node never
    varies.

    A feature that is constant in the data (standard deviation at most
    ``MIN_OBSERVATION_STD`` times its magnitude) is scaled, not centred: its mean is 0 and
    its scale ``max(|value|, 1)``. Centred, it would be 0 on every training row, its
    first-layer weights would get no gradient and the network could not respond when it
    changes at deployment (a store capacity of 15 in the data and 10 at test); scaled, it
    is ``value / max(|value|, 1)`` on the data (1 for the capacity) and keeps its ratio to
    the training value after a shift. A checkpoint fitted before keeps its own statistics
    (they are buffers), so its network sees the inputs it was trained on.
    """

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, shape: tuple[int, ...], enabled: bool = True,
                 statistics: str = "entry") -> None:
        super().__init__()
        if statistics not in OBSERVATION_STATISTICS:
            raise InputError(
                f"observation statistics must be one of {OBSERVATION_STATISTICS}; got "
                f"{statistics!r}"
            )
        if statistics == "feature" and len(shape) < 1:
            raise InputError("statistics='feature' needs observations with a feature axis")
        self.enabled = enabled
        self.statistics = statistics
        self.observation_shape = tuple(shape)
        stats_shape = self.observation_shape[-1:] if statistics == "feature" else shape
        self.register_buffer("mean", torch.zeros(stats_shape))
        self.register_buffer("std", torch.ones(stats_shape))

    def fit(self, observations: np.ndarray) -> None:
        """Fit mean and standard deviation over the batch axis (and the node axes when
        ``statistics="feature"``)."""
        if not self.enabled:
            return
        obs = torch.as_tensor(np.asarray(observations, dtype=np.float64))
        if tuple(obs.shape[1:]) != self.observation_shape:
            raise DatasetError(
                f"observations have shape {tuple(obs.shape[1:])} per row; the normaliser "
                f"was built for {self.observation_shape}"
            )
        if self.statistics == "feature":
            obs = obs.reshape(-1, self.observation_shape[-1])
        mean, std = obs.mean(0), obs.std(0)
        magnitude = mean.abs().clamp_min(1.0)
        constant = std <= MIN_OBSERVATION_STD * magnitude
        self.mean.copy_(torch.where(constant, torch.zeros_like(mean), mean).float())
        self.std.copy_(torch.where(constant, magnitude, std).float())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        if not self.enabled:
            return observations
        return (observations - self.mean) / self.std


def _field(dataset: Any, name: str) -> np.ndarray:
    if isinstance(dataset, Mapping):
        if name not in dataset:
            raise DatasetError(
                f"dataset has no '{name}'; a dataset needs the keys {TRANSITION_FIELDS}"
            )
        value = dataset[name]
    else:
        if not hasattr(dataset, name):
            raise DatasetError(
                f"dataset {type(dataset).__name__} has no attribute '{name}'; "
                f"a dataset needs {TRANSITION_FIELDS}"
            )
        value = getattr(dataset, name)
    return np.asarray(value)


def _flags(values: np.ndarray, name: str) -> np.ndarray:
    """A dataset's ``terminals`` / ``timeouts`` ``(N,)`` as booleans: True/False or 0/1,
    anything else (NaN, inf, 0.5, 2, text) refused naming the rows that hold it."""
    if values.dtype == bool:
        return values
    if values.dtype.kind not in "iuf":
        raise DatasetError(f"dataset field '{name}' must be True/False or 0/1 flags, got "
                           f"dtype {values.dtype}; convert it with .astype(bool).")
    bad = np.flatnonzero((values != 0) & (values != 1))
    if bad.size:
        shown = ", ".join(f"{i} ({v!r})" for i, v in zip(bad[:5].tolist(),
                                                          values[bad[:5]].tolist(), strict=True))
        more = f" and {bad.size - 5} more" if bad.size > 5 else ""
        raise DatasetError(
            f"dataset field '{name}' must be True/False or 0/1 flags; rows {shown}{more} "
            f"are not (NaN would read as True): fix or drop those transitions.")
    return values.astype(bool)


def discounted_returns_to_go(
    rewards: np.ndarray, terminals: np.ndarray, timeouts: np.ndarray, discount: float
) -> np.ndarray:
    """Monte-Carlo discounted returns-to-go of a dataset stored episode after episode.

    An episode ends where ``terminals`` or ``timeouts`` is set (or at the end of the arrays).
    Used by Cal-QL as the reference value of the behaviour policy.
    """
    n = len(rewards)
    out = np.zeros(n, dtype=np.float64)
    running = 0.0
    ends = np.logical_or(terminals, timeouts)
    for i in range(n - 1, -1, -1):
        if ends[i] or i == n - 1:
            running = 0.0
        running = float(rewards[i]) + discount * running
        out[i] = running
    return out


class TransitionBuffer:
    """Dataset arrays held as torch tensors, with uniform batch sampling on the device.

    Parameters
    ----------
    dataset
        An object with the attributes ``observations, actions, rewards, next_observations,
        terminals, timeouts`` (a ``HighLevelDataset``), or a mapping with those keys; only
        ``fields`` are read.
    observation_shape, action_shape
        The shapes one transition must have; checked here so errors name the field.
    extra
        Additional per-transition arrays to keep (for example ``mc_returns``).
    fields
        The transition fields to read and hold (default all of ``TRANSITION_FIELDS``;
        ``observations`` and ``actions`` always): an algorithm that samples fewer
        (``batch_fields``, BC's observations and actions) needs no others in its dataset.
    """

    def __init__(
        self,
        dataset: Any,
        observation_shape: tuple[int, ...],
        action_shape: tuple[int, ...],
        device: torch.device | str = "cpu",
        extra: Mapping[str, np.ndarray] | None = None,
        fields: Sequence[str] = TRANSITION_FIELDS,
    ) -> None:
        unknown = [name for name in fields if name not in TRANSITION_FIELDS]
        if unknown:
            raise InputError(f"unknown transition field(s) {unknown}; the fields are "
                             f"{TRANSITION_FIELDS}")
        wanted = [name for name in TRANSITION_FIELDS
                  if name in fields or name in ("observations", "actions")]
        arrays = {name: _field(dataset, name) for name in wanted}
        n = len(arrays["observations"])
        if n == 0:
            raise DatasetError("dataset is empty; fit needs at least one transition")
        for name, arr in arrays.items():
            if len(arr) != n:
                raise DatasetError(
                    f"dataset field '{name}' has {len(arr)} rows but 'observations' has {n}"
                )
        expected = {
            "observations": observation_shape,
            "next_observations": observation_shape,
            "actions": action_shape,
        }
        for name, shape in expected.items():
            if name not in arrays:
                continue
            got = tuple(arrays[name].shape[1:])
            if got != shape:
                raise DatasetError(
                    f"dataset field '{name}' has per-transition shape {got}, the algorithm "
                    f"was built for {shape}; rebuild it with matching shapes"
                )
            if not np.all(np.isfinite(arrays[name])):
                raise DatasetError(f"dataset field '{name}' contains NaN or inf")
        for name in ("rewards", "terminals", "timeouts"):
            if name in arrays:
                arrays[name] = arrays[name].reshape(n)
        if "rewards" in arrays and not np.all(np.isfinite(arrays["rewards"])):
            raise DatasetError("dataset field 'rewards' contains NaN or inf")
        for name in ("terminals", "timeouts"):
            if name in arrays:
                arrays[name] = _flags(arrays[name], name)
        self.numpy = arrays
        self.size = n
        self._weights: torch.Tensor | None = None
        self.device = torch.device(device)
        # Only true terminal states stop bootstrapping; timeouts are not held.
        self.tensors: dict[str, torch.Tensor] = {
            name: self._float(arr) for name, arr in arrays.items() if name != "timeouts"}
        for name, arr in (extra or {}).items():
            self.add_field(name, arr)

    def add_field(self, name: str, arr: Any) -> None:
        """Hold one more per-transition array (e.g. Cal-QL's returns-to-go) as a tensor;
        :meth:`sample` draws it with the transition fields."""
        arr = np.asarray(arr)
        if len(arr) != self.size:
            raise DatasetError(
                f"extra field '{name}' has {len(arr)} rows, expected {self.size}")
        self.tensors[name] = self._float(arr)

    def _float(self, arr: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(arr, dtype=np.float32), device=self.device)

    def __len__(self) -> int:
        return self.size

    def set_sample_weights(self, weights: Any) -> None:
        """Draw transitions in proportion to ``weights`` ``(N,)`` (None: uniformly again).

        Weighted sampling weights every loss term of a sample by its weight in
        expectation (the weights are normalised to a distribution). Weights must be finite,
        non-negative and not all zero (``DatasetError`` otherwise).
        """
        if weights is None:
            self._weights = None
            return
        w = np.asarray(weights, dtype=float).reshape(-1)
        if w.shape != (self.size,):
            raise DatasetError(
                f"sample_weights must have one weight per transition, shape ({self.size},), "
                f"got {np.shape(weights)}")
        if not np.all(np.isfinite(w)) or np.any(w < 0) or not np.any(w > 0):
            raise DatasetError(
                "sample_weights must be finite and >= 0, with at least one positive weight "
                "(for instance HighLevelDataset.confidence_weights())")
        self._weights = torch.as_tensor(w / w.sum(), dtype=torch.float64)

    def sample(self, batch_size: int, generator: torch.Generator | None = None,
               fields: Sequence[str] | None = None) -> dict[str, Any]:
        """Draw ``batch_size`` transitions with replacement: uniformly, or in proportion to
        the weights of :meth:`set_sample_weights`. ``fields`` names the fields to gather
        (None: all); the same transitions are drawn whichever fields are asked for."""
        if self._weights is None:
            idx = torch.randint(self.size, (batch_size,), generator=generator)
        else:
            idx = torch.multinomial(self._weights, batch_size, replacement=True,
                                    generator=generator)
        idx = idx.to(self.device)
        if fields is None:
            return {k: v.index_select(0, idx) for k, v in self.tensors.items()}
        missing = [k for k in fields if k not in self.tensors]
        if missing:
            raise InputError(f"the buffer has no field(s) {missing}; it holds "
                             f"{sorted(self.tensors)}")
        return {k: self.tensors[k].index_select(0, idx) for k in fields}


def atomic_torch_save(obj: Any, path: str | os.PathLike[str]) -> None:
    """Write ``obj`` with ``torch.save`` to a temporary file, then ``os.replace`` it.

    A crash or interrupt mid-write leaves the previous checkpoint intact instead of a
    truncated file, and no temporary file behind.
    """
    with atomic_write(path) as fh:
        torch.save(obj, fh)


class MetricsWriter:
    """Append metric rows to a CSV file; new metric names extend the header.

    Parameters
    ----------
    path
        The CSV file. An existing file is appended to (resumed runs keep their history).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rows: list[dict[str, float]] = []
        if self.path.exists():
            with open(self.path, newline="") as fh:
                self.rows = [
                    {k: float(v) for k, v in row.items() if v not in ("", None)}
                    for row in csv.DictReader(fh)
                ]

    def write(self, row: Mapping[str, float]) -> None:
        """Add one row and rewrite the file (rows are few: one per logging interval)."""
        self.rows.append(dict(row))
        fields: list[str] = []
        for r in self.rows:
            fields.extend(k for k in r if k not in fields)
        tmp = self.path.with_suffix(self.path.suffix + ".tmp")
        with open(tmp, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=fields)
            writer.writeheader()
            writer.writerows(self.rows)
        os.replace(tmp, self.path)
