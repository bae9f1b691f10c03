"""Batched evaluation of CasADi functions and validation of the arrays fed to them.

Arrays cross the user boundary as ``(N, width)`` (one row per transition); CasADi works
column-wise, so inside the library batches are ``(width, N)``. Parameters that are
matrices travel per transition as ``(N, rows, cols)`` or flattened ``(N, rows*cols)`` in
CasADi's column-major order.
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ._validation import as_real_array, positive_int
from .errors import InputError

__all__ = [
    "ParamLayout",
    "BatchedFunction",
    "as_batch",
    "evaluate_batched",
    "merge_params",
]

# CasADi's messages for a function that could not be evaluated at some inputs (a solver
# inside it that failed, with error_on_fail, or the derivatives of such a solve).
_FAILED = re.compile(r"Evaluation failed|process failed")

# Below this many columns a serial map is faster than spawning threads.
_THREAD_MIN_COLUMNS = 4096
#: Columns one map evaluates at a time: a map holds sparsity patterns and buffers in
#: proportion to its columns (one over the 1M windows of a robosuite replay, 335 outputs
#: each, peaked near 20 GB), so :class:`BatchedFunction` evaluates longer batches in
#: blocks of this many, into one output array (the same values: columns are independent).
MAX_BLOCK_COLUMNS = 8_192


def as_batch(x: Any, name: str, width: int, n: int | None = None) -> np.ndarray:
    """Validate a user batch ``(N, width)`` (a 1-D array counts as one column if width 1)."""
    arr = as_real_array(x, name, expected=f"array of shape (N, {width})")
    if arr.ndim == 1 and width == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise InputError(
            f"{name} must be a 2-D array of shape (N, {width}), got shape {arr.shape}."
        )
    if arr.shape[1] != width:
        raise InputError(
            f"{name} has width {arr.shape[1]} but the declaration expects {width}; "
            f"pass an array of shape (N, {width})."
        )
    if n is not None and arr.shape[0] != n:
        raise InputError(
            f"{name} has {arr.shape[0]} rows but the states have {n}; pass one row per "
            f"transition."
        )
    bad = ~np.isfinite(arr)
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise InputError(
            f"{name} contains {int(bad.sum())} non-finite value(s) (first in row {row}); "
            f"drop or repair those transitions before solving."
        )
    return arr


@dataclass(frozen=True)
class ParamLayout:
    """The per-transition parameters of a composed map, deduplicated by identity."""

    symbols: tuple[Any, ...]

    @classmethod
    def from_groups(cls, groups: Sequence[Sequence[Any]]) -> ParamLayout:
        return cls(tuple(merge_params(groups)))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(_symbol_name(s) for s in self.symbols)

    @property
    def shapes(self) -> tuple[tuple[int, int], ...]:
        return tuple((int(s.shape[0]), int(s.shape[1])) for s in self.symbols)

    @property
    def size(self) -> int:
        return int(sum(r * c for r, c in self.shapes))

    def to_columns(self, params: Any, n: int) -> list[np.ndarray]:
        """User params -> one ``(rows, N*cols)`` float array per symbol."""
        if not self.symbols:
            if params is not None and not _is_empty(params):
                raise InputError(
                    "params were given but the declarations have no params symbols; "
                    "declare them with params=... or drop the argument."
                )
            return []
        if params is None:
            raise InputError(
                f"the declarations have params {list(self.names)}; pass their values per "
                f"transition as params=array of shape (N, {self.size}) or a dict by name."
            )
        blocks: list[np.ndarray]
        if isinstance(params, Mapping):
            missing = [nm for nm in self.names if nm not in params]
            extra = [k for k in params if k not in self.names]
            if missing or extra:
                raise InputError(
                    f"params dict must have exactly the keys {list(self.names)}; "
                    f"missing {missing}, unexpected {extra}."
                )
            blocks = [
                _param_block(params[nm], nm, shape, n)
                for nm, shape in zip(self.names, self.shapes, strict=True)
            ]
        else:
            flat = as_batch(params, "params", self.size, n)
            blocks = []
            start = 0
            for nm, (r, c) in zip(self.names, self.shapes, strict=True):
                blocks.append(_param_block(flat[:, start : start + r * c], nm, (r, c), n))
                start += r * c
        return blocks


def _is_empty(params: Any) -> bool:
    if isinstance(params, Mapping):
        return len(params) == 0
    return np.asarray(params).size == 0


def _symbol_name(s: Any) -> str:
    prims = ca.symvar(s)
    if len(prims) == 1 or isinstance(s, ca.MX):
        return str(prims[0].name())
    # An SX vector's elements are named base_0, base_1, ...: report the base name.
    first = str(prims[0].name())
    return first.rsplit("_", 1)[0] if "_" in first else first


def _param_block(x: Any, name: str, shape: tuple[int, int], n: int) -> np.ndarray:
    r, c = shape
    arr = as_real_array(x, f"param {name!r}", expected=f"array of shape ({n}, {r * c})")
    if arr.ndim == 1 and r * c == 1:
        arr = arr[:, None]
    if arr.ndim == 2 and arr.shape == (n, r * c):
        # Flattened per transition in CasADi's column-major order.
        arr = arr.reshape(n, c, r).transpose(0, 2, 1)
    elif arr.ndim == 2 and c == 1 and arr.shape == (n, r):
        arr = arr[:, :, None]
    if arr.shape != (n, r, c):
        raise InputError(
            f"param {name!r} must have shape ({n}, {r}, {c}) or ({n}, {r * c}), "
            f"got {arr.shape}."
        )
    if not np.all(np.isfinite(arr)):
        raise InputError(f"param {name!r} contains non-finite values.")
    return np.ascontiguousarray(arr.transpose(1, 0, 2).reshape(r, n * c))


def merge_params(groups: Sequence[Sequence[Any]]) -> list[Any]:
    """Concatenate param symbol lists, keeping the first occurrence of each symbol."""
    out: list[Any] = []
    for group in groups:
        for p in group:
            if not any(
                type(p) is type(q) and p.shape == q.shape and ca.is_equal(p, q) for q in out
            ):
                out.append(p)
    names = [_symbol_name(p) for p in out]
    dupes = sorted({nm for nm in names if names.count(nm) > 1})
    if dupes:
        raise InputError(
            f"distinct params symbols share the name(s) {dupes}; give each its own name "
            f"(or reuse the same symbol object where the quantity is the same)."
        )
    return out


_THREAD_LIMIT: ContextVar[int | None] = ContextVar("ohio_opt_threads", default=None)


def default_threads() -> int:
    """Threads for batched evaluation when a ``BatchedFunction`` is given none.

    In order: the innermost ``thread_limit(n)`` block, the ``OMP_NUM_THREADS``
    environment variable (its first entry, read at each evaluation), all cores.
    """
    limit = _THREAD_LIMIT.get()
    if limit is not None:
        return limit
    env = os.environ.get("OMP_NUM_THREADS", "").split(",")[0].strip()
    if env.isdigit() and int(env) >= 1:
        return int(env)
    return max(1, os.cpu_count() or 1)


def check_threads(threads: Any) -> int | None:
    """``threads`` as a positive int (None passes through), or an InputError."""
    if threads is None:
        return None
    return positive_int(threads, "threads",
                        hint=" (or None for OMP_NUM_THREADS / all cores)")


@contextlib.contextmanager
def thread_limit(threads: int | None) -> Iterator[None]:
    """Within the block, batched functions built without ``threads`` use ``threads``."""
    token = _THREAD_LIMIT.set(check_threads(threads))
    try:
        yield
    finally:
        _THREAD_LIMIT.reset(token)


class BatchedFunction:
    """A ``casadi.Function`` evaluated over many columns at once, maps cached by size.

    ``threads`` fixes the thread count; None uses ``default_threads()`` at each call
    (``OMP_NUM_THREADS`` or all cores).
    """

    def __init__(self, f: ca.Function, threads: int | None = None) -> None:
        self.f = f
        self._threads = check_threads(threads)
        self._maps: dict[tuple[int, int], ca.Function] = {}

    @property
    def threads(self) -> int:
        return self._threads if self._threads is not None else default_threads()

    def _map(self, n: int) -> ca.Function:
        threads = self.threads if n >= _THREAD_MIN_COLUMNS else 1
        m = self._maps.get((n, threads))
        if m is None:
            if threads > 1:
                m = self.f.map(n, "thread", threads)
            else:
                m = self.f.map(n, "serial")
            if len(self._maps) > 16:
                self._maps.clear()
            self._maps[(n, threads)] = m
        return m

    def __call__(self, *columns: np.ndarray) -> list[np.ndarray]:
        """Evaluate with inputs of shape ``(rows, N*cols)``; outputs ``(rows, N*cols)``.

        Where CasADi reports that the evaluation failed (a solver inside the function that
        found no solution, and the derivatives of such a solve), the batch is split in
        halves until the failing columns are isolated: those get NaN outputs, the others
        their values, so that one bad transition never costs the batch.
        """
        n = _batch_size(self.f, columns)
        if n == 0:
            return [np.zeros((self.f.size1_out(i), 0)) for i in range(self.f.n_out())]
        if n > MAX_BLOCK_COLUMNS:
            return self._blocks(n, columns)
        try:
            return self._evaluate(n, columns)
        except RuntimeError as err:
            if not _FAILED.search(str(err)):
                raise
        if n == 1:
            return [np.full((self.f.size1_out(i), self.f.size2_out(i)), np.nan)
                    for i in range(self.f.n_out())]
        h = n // 2
        parts = [[c[:, : h * self.f.size2_in(i)] for i, c in enumerate(columns)],
                 [c[:, h * self.f.size2_in(i) :] for i, c in enumerate(columns)]]
        first, second = (self(*part) for part in parts)
        return [np.concatenate([a, b], axis=1) for a, b in zip(first, second, strict=True)]

    def rows(self, *arrays: np.ndarray) -> list[np.ndarray]:
        """Evaluate a function of column vectors on row-major batches: ``arrays[i]`` is
        ``(N, size1_in(i))``, outputs ``(N, size1_out(j))``, block by block
        (:data:`MAX_BLOCK_COLUMNS` rows each), so that no full-size transposed copy is held
        beside the outputs."""
        f = self.f
        if any(f.size2_in(i) != 1 for i in range(f.n_in())) or any(
                f.size2_out(j) != 1 for j in range(f.n_out())):
            raise InputError("BatchedFunction.rows takes functions of column vectors; call "
                             "the BatchedFunction with (rows, N * cols) columns instead.")
        sizes = {int(np.shape(a)[0]) for a in arrays}
        if len(sizes) != 1:
            raise InputError(f"inputs disagree on the batch size: {sorted(sizes)}.")
        n = sizes.pop()
        outs = [np.empty((n, f.size1_out(j))) for j in range(f.n_out())]
        for lo in range(0, n, MAX_BLOCK_COLUMNS):
            hi = min(n, lo + MAX_BLOCK_COLUMNS)
            part = self(*(np.asarray(a, dtype=float)[lo:hi].T for a in arrays))
            for out, p in zip(outs, part, strict=True):
                out[lo:hi] = p.T
        return outs

    def _blocks(self, n: int, columns: Sequence[np.ndarray]) -> list[np.ndarray]:
        """``self(*columns)`` block by block (:data:`MAX_BLOCK_COLUMNS` columns each)."""
        f = self.f
        outs = [np.empty((f.size1_out(i), n * f.size2_out(i))) for i in range(f.n_out())]
        for lo in range(0, n, MAX_BLOCK_COLUMNS):
            hi = min(n, lo + MAX_BLOCK_COLUMNS)
            part = self(*(c[:, lo * f.size2_in(i): hi * f.size2_in(i)]
                          for i, c in enumerate(columns)))
            for i, (out, p) in enumerate(zip(outs, part, strict=True)):
                out[:, lo * f.size2_out(i): hi * f.size2_out(i)] = p
        return outs

    def _evaluate(self, n: int, columns: Sequence[np.ndarray]) -> list[np.ndarray]:
        # Iterative methods shrink their active set every iteration; rounding the batch up
        # to a few sizes per octave (<= 12.5 % padding) lets them reuse the built maps.
        m = _bucket(n)
        if m > n:
            columns = tuple(
                np.concatenate([c, np.repeat(c[:, -self.f.size2_in(i) :], m - n, axis=1)],
                               axis=1)
                for i, c in enumerate(columns)
            )
        return [o[:, : n * self.f.size2_out(i)]
                for i, o in enumerate(_call_buffered(self._map(m), columns))]


def _call_buffered(f: ca.Function, columns: Sequence[np.ndarray]) -> list[np.ndarray]:
    """``f`` at dense ``columns`` through CasADi's zero-copy ``Function.buffer``.

    Converting numpy arrays to and from ``DM`` costs about 0.1 us per entry, far more
    than evaluating the map itself (16x on a 200-row, 1,000-column parameter batch), so
    the arrays are handed over as memory: CasADi reads column-major data, which is the
    C-order buffer of the transpose. Sparse inputs and outputs are gathered and scattered
    through their sparsity patterns. A nonzero return code (a solver inside ``f`` that
    failed) raises the ``RuntimeError`` that ``DM`` evaluation raises.
    """
    buf, run = f.buffer()
    args, outs = [], []
    for i, c in enumerate(columns):
        sp = f.sparsity_in(i)
        a = np.ascontiguousarray(np.asarray(c, dtype=float).T)
        if not sp.is_dense():
            rows, cols = sp.get_triplet()
            a = np.ascontiguousarray(a[np.asarray(cols), np.asarray(rows)])
        args.append(a)
        # casadi's stubs name a size argument that its Python binding does not take.
        buf.set_arg(i, memoryview(a))  # type: ignore[call-arg, arg-type]
    for i in range(f.n_out()):
        o = np.zeros(f.nnz_out(i))
        outs.append(o)
        buf.set_res(i, memoryview(o))  # type: ignore[call-arg, arg-type]
    run()
    if buf.ret() != 0:
        raise RuntimeError(f"Evaluation failed: {f.name()} returned {buf.ret()}.")
    dense = []
    for i, o in enumerate(outs):
        sp = f.sparsity_out(i)
        if sp.is_dense():
            dense.append(o.reshape(sp.size2(), sp.size1()).T)
        else:
            full = np.zeros((sp.size1(), sp.size2()))
            rows, cols = sp.get_triplet()
            full[np.asarray(rows), np.asarray(cols)] = o
            dense.append(full)
    return dense


def _bucket(n: int) -> int:
    if n <= 64:
        return n
    step = 1 << (n.bit_length() - 4)
    return -(-n // step) * step


def _batch_size(f: ca.Function, columns: Sequence[np.ndarray]) -> int:
    sizes = set()
    for i, c in enumerate(columns):
        cols = f.size2_in(i)
        sizes.add(c.shape[1] // max(cols, 1))
    if len(sizes) != 1:
        raise InputError(f"inputs disagree on the batch size: {sorted(sizes)}.")
    return sizes.pop()


def evaluate_batched(
    f: ca.Function,
    arrays: Sequence[Any],
    params: Any,
    param_symbols: Sequence[Any],
    names: Sequence[str],
) -> np.ndarray:
    """Evaluate ``f(x1, x2, *params)`` row-wise: each ``xi`` is ``(N, width_i)``."""
    first = as_batch(arrays[0], names[0], f.size1_in(0))
    n = first.shape[0]
    cols = [first.T]
    for i, (a, nm) in enumerate(zip(arrays[1:], names[1:], strict=True), start=1):
        cols.append(as_batch(a, nm, f.size1_in(i), n).T)
    layout = ParamLayout(tuple(param_symbols))
    cols.extend(layout.to_columns(params, n))
    return BatchedFunction(f)(*cols)[0].T
