"""Solving a relabelling's windows in chunks: sizes from the measured rate, checkpoints.

Inverse solves run in chunks so progress can be shown, an interrupted run can resume and
memory stays bounded. Without a ``chunk_size`` the first chunk is small and the next ones
are sized from the measured rate so each takes about ``TARGET_CHUNK_S``. A checkpoint
directory keeps every completed chunk, keyed to the run's inputs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import time
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .._files import atomic_write
from .._version import __version__
from ..errors import DatasetError
from ..inverse import Inverse, InverseResult

__all__ = ["Checkpoint", "checkpoint_key", "concat", "next_chunk_size", "solve_chunked",
           "solve_trajectories", "FIRST_CHUNK", "MAX_CHUNK", "TARGET_CHUNK_S",
           "PROGRESS_DELAY_S"]

# The logger of relabel, whose messages these are.
log = logging.getLogger("ohio_opt.relabel")

FIRST_CHUNK = 64
MAX_CHUNK = 65_536
TARGET_CHUNK_S = 0.5
# The bar appears once a run has taken this long (short runs stay quiet).
PROGRESS_DELAY_S = 2.0
_CHECKPOINT_FORMAT = 1


def next_chunk_size(seconds_per_window: float, previous: int) -> int:
    """Windows for the next chunk: about ``TARGET_CHUNK_S`` of work at the measured rate.

    A power of two (so batched maps are reused), at most 8 times the previous chunk (one
    fast measurement does not jump to a huge chunk), between 16 and ``MAX_CHUNK``.
    """
    if not np.isfinite(seconds_per_window) or seconds_per_window <= 0:
        want = float(previous * 8)
    else:
        want = TARGET_CHUNK_S / seconds_per_window
    want = min(want, previous * 8.0, float(MAX_CHUNK))
    return int(max(16, 1 << max(0, int(np.floor(np.log2(max(want, 1.0)))))))


def concat(parts: list[InverseResult]) -> InverseResult:
    """The chunks' results as one, in order."""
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


def checkpoint_key(inverse: Inverse, solve_kwargs: Mapping[str, Any], *, horizon: int,
                   stride: int, windows: int, chunk_size: int | None, prior: bool,
                   prior_weight: Any, noise_variance: float | None,
                   goal_covariance: bool) -> dict[str, Any]:
    """What a checkpoint is keyed to: every input that changes the chunks' solutions."""
    key: dict[str, Any] = {
        "format": _CHECKPOINT_FORMAT,
        "ohio_opt": __version__,
        "inputs": _hash_inputs({k: v for k, v in solve_kwargs.items() if v is not None}),
        "inverse": json.loads(json.dumps(inverse.describe(), default=repr)),
        "horizon": int(horizon),
        "stride": int(stride),
        "windows": int(windows),
        "chunk_size": "auto" if chunk_size is None else int(chunk_size),
    }
    if prior:
        key["prior_weight"] = _hash_inputs({"w": np.asarray(
            1.0 if prior_weight is None else prior_weight, dtype=float)})
    if noise_variance is not None:
        key["noise_variance"] = float(noise_variance)
    if goal_covariance:
        key["goal_covariance"] = True
    return key


class Checkpoint:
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


def rows(v: Any, lo: int, hi: int) -> Any:
    """Rows ``lo:hi`` of an array, of every array of a mapping, or None."""
    if v is None:
        return None
    if isinstance(v, Mapping):
        return {k: np.asarray(x)[lo:hi] for k, x in v.items()}
    return np.asarray(v)[lo:hi]


def solve_chunked(
    inverse: Inverse,
    kwargs: dict[str, Any],
    m: int,
    chunk_size: int | None,
    progress: bool,
    checkpoint: Checkpoint | None,
    fixed: dict[str, Any] | None = None,
    delay: float = PROGRESS_DELAY_S,
) -> InverseResult:
    """``inverse.solve`` of ``m`` windows chunk by chunk, resuming ``checkpoint``.

    ``kwargs`` are the per-window inputs (sliced per chunk), ``fixed`` the other arguments;
    the progress bar shows once the run has taken ``delay`` seconds.
    """
    from tqdm.auto import tqdm

    parts: list[InverseResult] = checkpoint.load() if checkpoint is not None else []
    lo = checkpoint.done if checkpoint is not None else 0
    if checkpoint is not None and lo:
        log.info("relabel: resuming from %s at window %d of %d", checkpoint.dir, lo, m)
    size = chunk_size or FIRST_CHUNK
    bar = tqdm(total=m, initial=lo, desc=f"relabel ({inverse.method})", unit="win",
               delay=delay, mininterval=0.5, disable=not progress)
    try:
        while lo < m:
            hi = min(m, lo + size)
            sub = {k: rows(v, lo, hi) for k, v in kwargs.items()}
            t0 = time.perf_counter()
            part = inverse.solve(**sub, **(fixed or {}))
            elapsed = time.perf_counter() - t0
            parts.append(part)
            if checkpoint is not None:
                checkpoint.add(lo, hi, part)
            bar.update(hi - lo)
            if chunk_size is None:
                size = next_chunk_size(elapsed / (hi - lo), size)
            lo = hi
    finally:
        bar.close()
    return parts[0] if len(parts) == 1 else concat(parts)


def solve_trajectories(
    inverse: Inverse, solve_kwargs: dict[str, Any], fixed: dict[str, Any],
    episode: np.ndarray, lam: float, m: int, chunk: int | None,
    progress: bool, store: Checkpoint | None, delay: float = PROGRESS_DELAY_S,
) -> tuple[InverseResult, dict[str, Any]]:
    """The trajectory-level relabelling: every episode's windows solved jointly.

    ``episode`` is each window's episode; returns the result and its metadata record.
    """
    affine = bool(getattr(inverse._fmap, "is_affine", False)) and not inverse._has_bounds()
    init = None
    if not affine:  # Levenberg-Marquardt starts from the per-window goals
        init = solve_chunked(inverse, solve_kwargs, m, chunk, progress, store, fixed,
                             delay).goals
        init = np.where(np.isfinite(init), init, 0.0)
    kwargs = {k: v for k, v in solve_kwargs.items()
              if k != "init" and (k != "params" or v is not None)}
    result = inverse.solve_trajectory(**kwargs, **fixed, episodes=episode,
                                      temporal_prior=lam, init=init)
    meta = {"temporal_prior": lam,
            "solver": "banded_cholesky" if affine else "levenberg_marquardt_banded",
            "episodes": int(np.unique(episode).size)}
    return result, meta
