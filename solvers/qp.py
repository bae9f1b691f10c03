"""Convex quadratic programs solved with proxsuite (ProxQP), dense or sparse, batched.

Form (proxsuite's)::

    minimise    1/2 x^T P x + q^T x
    subject to  A x  = b
                l <= C x <= u          (entries of l, u may be -inf / inf)

Multipliers follow proxsuite: ``P x + q + A^T y + C^T z = 0`` at the optimum, with
``z_i > 0`` where the upper bound ``u_i`` is active and ``z_i < 0`` where ``l_i`` is.

Batched solves (:meth:`QuadraticProgram.solve_many`) go through proxsuite's ``BatchQP``
and ``solve_in_parallel`` (OpenMP threads in C++), so no Python loop runs the solver.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from ._threads import available_threads
from ._validation import as_batch, as_vector, batch_size_of
from .status import SolveFailedError, SolverInputError, Status

__all__ = ["QPSettings", "QPResult", "QPBatchResult", "QuadraticProgram"]

logger = logging.getLogger(__name__)

_INF = 1e20
"""proxsuite treats bounds beyond this magnitude as absent."""
_MIN_PARALLEL_BATCH = 32
"""Smallest batch solved with several threads when ``num_threads`` is None."""


@dataclass(frozen=True)
class QPSettings:
    """Settings of :class:`QuadraticProgram` (passed to proxsuite)."""

    eps_abs: float = 1e-9
    """Absolute tolerance on the primal and dual residuals."""
    eps_rel: float = 0.0
    """Relative tolerance on the residuals."""
    max_iter: int = 10_000
    """Iteration limit per solve."""
    backend: str = "auto"
    """``"dense"``, ``"sparse"`` or ``"auto"`` (sparse when a matrix given is sparse)."""
    num_threads: int | None = None
    """Threads for batched solves; None uses ``OMP_NUM_THREADS`` if set, else all cores,
    for batches of 32 or more, and one thread below."""
    check_duality_gap: bool = True
    """Also require the duality gap below ``eps_abs`` before declaring optimality."""
    verbose: bool = False
    """Let proxsuite print its iterations."""
    compute_preconditioner: bool = True
    """Ruiz equilibration at set-up; turning it off saves set-up time on well-scaled
    problems."""


@dataclass
class QPResult:
    """Solution of one QP; arrays are NaN when ``status`` is not optimal."""

    status: Status
    """Outcome of the solve."""
    x: np.ndarray
    """Primal solution ``(n,)``."""
    y: np.ndarray
    """Multipliers of ``A x = b``, ``(n_eq,)``."""
    z: np.ndarray
    """Multipliers of ``l <= C x <= u``, ``(n_in,)`` (sign says which side is active)."""
    objective: float
    """``1/2 x^T P x + q^T x``."""
    iterations: int = 0
    """proxsuite iterations."""
    primal_residual: float = float("nan")
    """Final primal residual reported by proxsuite."""
    dual_residual: float = float("nan")
    """Final dual residual reported by proxsuite."""


@dataclass
class QPBatchResult:
    """Solutions of a batch of QPs; leading dimension ``N``."""

    status: list[Status]
    """Per-instance outcome."""
    x: np.ndarray
    """``(N, n)``."""
    y: np.ndarray
    """``(N, n_eq)``."""
    z: np.ndarray
    """``(N, n_in)``."""
    objective: np.ndarray
    """``(N,)``."""
    iterations: np.ndarray
    """``(N,)``."""

    @property
    def ok(self) -> np.ndarray:
        """Boolean mask of the instances solved to optimality."""
        return np.array([s is Status.OPTIMAL for s in self.status], dtype=bool)

    def __len__(self) -> int:
        return len(self.status)


def _map_status(code: Any) -> Status:
    import proxsuite

    out = proxsuite.proxqp.QPSolverOutput
    table = {
        out.PROXQP_SOLVED: Status.OPTIMAL,
        out.PROXQP_MAX_ITER_REACHED: Status.ITERATION_LIMIT,
        out.PROXQP_PRIMAL_INFEASIBLE: Status.INFEASIBLE,
        out.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: Status.INFEASIBLE,
        out.PROXQP_DUAL_INFEASIBLE: Status.UNBOUNDED,
        out.PROXQP_NOT_RUN: Status.NOT_SOLVED,
    }
    return table.get(code, Status.NUMERICAL_ERROR)


def _clip_inf(v: np.ndarray | None) -> np.ndarray | None:
    return None if v is None else np.clip(v, -_INF, _INF)


class QuadraticProgram:
    """A convex QP built once and solved repeatedly (warm-started) or in batches.

    Parameters
    ----------
    P : array_like or sparse, shape (n, n)
        Symmetric positive semidefinite Hessian.
    q : array_like, shape (n,)
        Linear cost.
    A, b : matrix (n_eq, n), vector (n_eq,), optional
        Equality constraints.
    C, l, u : matrix (n_in, n), vectors (n_in,), optional
        Two-sided inequality constraints; a missing ``l`` means ``-inf``, ``u`` ``+inf``.
    settings : QPSettings, optional

    Examples
    --------
    >>> qp = QuadraticProgram(P=np.eye(2), q=[-1.0, -1.0], C=[[1.0, 1.0]], u=[1.0])
    >>> qp.solve().x.round(6).tolist()
    [0.5, 0.5]
    """

    def __init__(
        self,
        P: Any,
        q: Any,
        A: Any = None,
        b: Any = None,
        C: Any = None,
        l: Any = None,
        u: Any = None,
        settings: QPSettings | None = None,
    ) -> None:
        self.settings = settings or QPSettings()
        any_sparse = any(sp.issparse(m) for m in (P, A, C) if m is not None)
        backend = self.settings.backend
        if backend not in ("auto", "dense", "sparse"):
            raise SolverInputError(
                f"settings.backend must be 'auto', 'dense' or 'sparse', got {backend!r}."
            )
        self.sparse = backend == "sparse" or (backend == "auto" and any_sparse)
        self.P = self._mat(P, "P")
        n = self.P.shape[0]
        if self.P.shape != (n, n):
            raise SolverInputError(f"P must be square, got shape {self.P.shape}.")
        self.n = n
        self.q = as_vector(q, "q", n)
        self.A = self._mat(A, "A") if A is not None else self._empty(0, n)
        self.C = self._mat(C, "C") if C is not None else self._empty(0, n)
        for name, M in (("A", self.A), ("C", self.C)):
            if M.shape[1] != n:
                raise SolverInputError(
                    f"{name} has {M.shape[1]} columns but P is {n}x{n}; they must agree."
                )
        self.n_eq, self.n_in = self.A.shape[0], self.C.shape[0]
        self.b = as_vector(b, "b", self.n_eq, default=0.0 if self.n_eq == 0 else None)
        self.l = as_vector(l, "l", self.n_in, allow_inf=True, default=-np.inf)
        self.u = as_vector(u, "u", self.n_in, allow_inf=True, default=np.inf)
        if np.any(self.l > self.u):
            raise SolverInputError("l exceeds u for some inequality rows; check the bounds.")
        self._qp: Any = None
        self._solved_once = False
        self._batch: Any = None
        self._batch_size = -1

    def _empty(self, m: int, n: int) -> Any:
        return sp.csc_matrix((m, n)) if self.sparse else np.zeros((m, n))

    def _mat(self, M: Any, name: str) -> Any:
        if sp.issparse(M):
            out = sp.csc_matrix(M, dtype=float)
            data = out.data
        else:
            out = np.asarray(M, dtype=float)
            if out.ndim != 2:
                raise SolverInputError(f"{name} must be a matrix, got shape {out.shape}.")
            data = out
            if self.sparse:
                out = sp.csc_matrix(out)
        if not np.all(np.isfinite(data)):
            raise SolverInputError(f"{name} contains NaN or infinite entries.")
        if self.sparse and not sp.issparse(out):
            out = sp.csc_matrix(out)
        if not self.sparse and sp.issparse(out):
            out = out.toarray()
        return out

    def _module(self) -> Any:
        import proxsuite

        return proxsuite.proxqp.sparse if self.sparse else proxsuite.proxqp.dense

    def _configure(self, qp: Any) -> None:
        import proxsuite

        s = self.settings
        # proxsuite's default (equality-constrained initial guess) misreports some feasible
        # problems as primal infeasible; a cold start does not.
        qp.settings.initial_guess = proxsuite.proxqp.NO_INITIAL_GUESS
        qp.settings.eps_abs = s.eps_abs
        qp.settings.eps_rel = s.eps_rel
        qp.settings.max_iter = s.max_iter
        qp.settings.verbose = s.verbose
        qp.settings.check_duality_gap = s.check_duality_gap
        qp.settings.eps_duality_gap_abs = s.eps_abs
        qp.settings.eps_duality_gap_rel = 0.0

    def _init(self, qp: Any, P: Any, q: Any, A: Any, b: Any, C: Any, l: Any, u: Any) -> None:
        has_eq, has_in = self.n_eq > 0, self.n_in > 0
        qp.init(
            P,
            q,
            A if has_eq else None,
            b if has_eq else None,
            C if has_in else None,
            _clip_inf(l) if has_in else None,
            _clip_inf(u) if has_in else None,
            compute_preconditioner=self.settings.compute_preconditioner,
        )

    def _result(self, qp: Any, q: np.ndarray, P: Any) -> QPResult:
        r = qp.results
        status = _map_status(r.info.status)
        if status is not Status.OPTIMAL:
            nan = float("nan")
            return QPResult(status, np.full(self.n, nan), np.full(self.n_eq, nan),
                            np.full(self.n_in, nan), nan, int(r.info.iter))
        x = np.array(r.x)
        obj = float(0.5 * x @ (P @ x) + q @ x)
        return QPResult(status, x, np.array(r.y), np.array(r.z), obj, int(r.info.iter),
                        float(r.info.pri_res), float(r.info.dua_res))

    def solve(
        self,
        *,
        q: Any = None,
        b: Any = None,
        l: Any = None,
        u: Any = None,
        warm_start: bool = False,
        raise_on_failure: bool = False,
    ) -> QPResult:
        """Solve once, optionally with new vectors; the matrices stay those built.

        Parameters
        ----------
        q, b, l, u : array_like, optional
            Replacement data; omitted ones keep their current values.
        warm_start : bool
            Start from the previous solution (proxsuite ``WARM_START_WITH_PREVIOUS_RESULT``).
            Off by default: proxsuite restarts its penalty parameters from the previous
            run as well, which pays off only when the data changed little.
        raise_on_failure : bool
            Raise :class:`SolveFailedError` when not optimal.
        """
        if q is not None:
            self.q = as_vector(q, "q", self.n)
        if b is not None:
            self.b = as_vector(b, "b", self.n_eq)
        if l is not None:
            self.l = as_vector(l, "l", self.n_in, allow_inf=True)
        if u is not None:
            self.u = as_vector(u, "u", self.n_in, allow_inf=True)
        import proxsuite

        if self._qp is None:
            self._qp = self._module().QP(self.n, self.n_eq, self.n_in)
            self._configure(self._qp)
            self._init(self._qp, self.P, self.q, self.A, self.b, self.C, self.l, self.u)
        else:
            kw: dict[str, Any] = {"g": self.q}
            if self.n_eq:
                kw["b"] = self.b
            if self.n_in:
                kw["l"], kw["u"] = _clip_inf(self.l), _clip_inf(self.u)
            self._qp.update(**kw)
        # proxsuite crashes if asked to reuse a previous result before the first solve.
        self._qp.settings.initial_guess = (
            proxsuite.proxqp.WARM_START_WITH_PREVIOUS_RESULT
            if warm_start and self._solved_once
            else proxsuite.proxqp.NO_INITIAL_GUESS
        )
        self._qp.solve()
        self._solved_once = True
        res = self._result(self._qp, self.q, self.P)
        if raise_on_failure and res.status is not Status.OPTIMAL:
            raise SolveFailedError(f"the QP is {res.status.value}; check the data.", res.status)
        return res

    def solve_many(
        self,
        *,
        q: Any = None,
        b: Any = None,
        l: Any = None,
        u: Any = None,
        P: Any = None,
        A: Any = None,
        C: Any = None,
    ) -> QPBatchResult:
        """Solve ``N`` instances in parallel (proxsuite ``BatchQP``).

        Vectors are ``(N, ·)`` or broadcast; matrices ``P``, ``A``, ``C`` may be given per
        instance as ``(N, ·, ·)`` dense stacks (dense backend only). Instances with NaN
        data are marked :attr:`Status.INVALID_INPUT` and not solved.
        """
        N = batch_size_of(q=q, b=b, l=l, u=u)
        for name, M in (("P", P), ("A", A), ("C", C)):
            if M is not None:
                if self.sparse:
                    raise SolverInputError(
                        f"per-instance {name} needs the dense backend; build the QP with "
                        "QPSettings(backend='dense')."
                    )
                arr = np.asarray(M)
                if arr.ndim == 3:
                    if N not in (1, arr.shape[0]):
                        raise SolverInputError(
                            f"{name} has batch size {arr.shape[0]}, the vectors have {N}."
                        )
                    N = arr.shape[0]
        qs = as_batch(self.q if q is None else q, "q", self.n, N)
        bs = as_batch(self.b if b is None else b, "b", self.n_eq, N)
        ls = as_batch(self.l if l is None else l, "l", self.n_in, N, allow_inf=True)
        us = as_batch(self.u if u is None else u, "u", self.n_in, N, allow_inf=True)
        mats = {}
        for name, M, base in (("P", P, self.P), ("A", A, self.A), ("C", C, self.C)):
            arr = base if M is None else np.asarray(M, dtype=float)
            if not sp.issparse(arr) and arr.ndim == 2:
                arr = arr[None]
            mats[name] = arr
        bad = np.zeros(N, dtype=bool)
        for arr in (qs, bs, ls, us):
            bad |= np.isnan(arr).any(axis=1) if arr.shape[0] == N else bool(np.isnan(arr).any())
        for name in ("P", "A", "C"):
            arr = mats[name]
            if not sp.issparse(arr):
                nonfinite = ~np.isfinite(arr).reshape(arr.shape[0], -1).all(axis=1)
                bad |= nonfinite if arr.shape[0] == N else bool(nonfinite.any())

        def pick(arr: Any, i: int) -> Any:
            if sp.issparse(arr):
                return arr
            return arr[i if arr.shape[0] == N else 0]

        good = np.flatnonzero(~bad)
        mod = self._module()
        batch = mod.BatchQP(len(good))
        for i in map(int, good):
            qp = batch.init_qp_in_place(self.n, self.n_eq, self.n_in)
            self._configure(qp)
            self._init(qp, pick(mats["P"], i), pick(qs, i), pick(mats["A"], i), pick(bs, i),
                       pick(mats["C"], i), pick(ls, i), pick(us, i))
        if len(good):
            # proxsuite's own default runs one thread; use the cores unless told otherwise,
            # except for small batches where starting threads costs more than it saves.
            threads = self.settings.num_threads or (
                available_threads() if len(good) >= _MIN_PARALLEL_BATCH else 1)
            mod.solve_in_parallel(batch, num_threads=int(threads))
        out = QPBatchResult(
            status=[Status.INVALID_INPUT] * N,
            x=np.full((N, self.n), np.nan),
            y=np.full((N, self.n_eq), np.nan),
            z=np.full((N, self.n_in), np.nan),
            objective=np.full(N, np.nan),
            iterations=np.zeros(N, dtype=int),
        )
        for k, i in enumerate(map(int, good)):
            res = self._result(batch.get(k), pick(qs, i), pick(mats["P"], i))
            out.status[i] = res.status
            out.iterations[i] = res.iterations
            if res.status is Status.OPTIMAL:
                out.x[i], out.y[i], out.z[i], out.objective[i] = res.x, res.y, res.z, res.objective
        self._batch = batch  # keep alive: results reference its memory
        return out
