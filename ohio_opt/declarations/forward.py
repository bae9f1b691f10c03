"""The forward solves of ``ImplicitPolicy`` controllers, batched.

The controller's action is the solution of its optimisation problem. This module reads
the problem's structure off a declaration and solves it for batches of states and goals:

- LPs through ``ohio_opt.solvers`` (HiGHS, ``LinearProgram.solve_many``) on the LP's
  sparse matrices (``lp_data``, ``LPForward``);
- QPs with constant Hessian and constraint matrix through the batched active-set solver
  ``ohio_opt.solvers.batch_qp.solve_qp_batch`` (``QPStep``, which also gives the KKT
  sensitivities);
- other QPs and NLPs through CasADi (``qrqp`` / ``sqpmethod``, ``solver_function``).

``ImplicitPolicy.evaluate`` and the inverse methods of ``ohio_opt.inverse.implicit``
(``dual_lp``, ``kkt``) share these. Failed or infeasible solves give NaN rows.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import tempfile
import threading
import warnings
import weakref
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import casadi as ca
import numpy as np
import scipy.sparse as sp

from .._batch import BatchedFunction, ParamLayout, as_batch
from ..errors import MethodNotApplicableError

__all__ = ["LPData", "LPForward", "QPStep", "lp_data", "lp_structure_reason",
           "solver_function", "forward_solver", "evaluate_implicit", "solver_output",
           "captured", "QuietFunction", "warn_failed_rows"]


class ImplicitDeclaration(Protocol):
    """What the forward solves read of a declared controller (``ImplicitPolicy``).

    Typed by its shape, not by the class: ``implicit`` imports this module (lazily, for
    ``ImplicitPolicy.evaluate``), so this module does not import ``implicit`` back.
    """

    @property
    def state(self) -> Any: ...
    @property
    def goal(self) -> Any: ...
    @property
    def action(self) -> Any: ...
    @property
    def objective(self) -> Any: ...
    @property
    def params(self) -> tuple[Any, ...]: ...
    @property
    def decision(self) -> Any: ...
    @property
    def constraint_expr(self) -> Any: ...
    @property
    def constraint_bounds(self) -> tuple[np.ndarray, np.ndarray]: ...
    @property
    def problem_class(self) -> str: ...
    @property
    def n_state(self) -> int: ...
    @property
    def n_goal(self) -> int: ...
    @property
    def n_action(self) -> int: ...
    @property
    def n_decision(self) -> int: ...


# Solver settings for the forward solves (quiet, tight). A failed solve (an infeasible
# QP, an SQP that does not converge) raises inside CasADi, and the batched evaluation
# turns exactly those transitions into NaN rows (flagged, never a crash).
_QRQP_OPTIONS: dict[str, Any] = {"print_iter": False, "print_header": False,
                                 "print_info": False, "error_on_fail": True}
_SQP_OPTIONS: dict[str, Any] = {
    "qpsol": "qrqp",
    "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                      "error_on_fail": False},
    "print_time": False,
    "print_header": False,
    "print_iteration": False,
    "print_status": False,
    "error_on_fail": True,
    "tol_pr": 1e-12,
    "tol_du": 1e-12,
    "max_iter": 200,
}
class _Output(threading.local):
    """The solver output captured in the current scope (see ``solver_output``)."""

    depth = 0
    file: Any = None
    texts: list[str] = []  # noqa: RUF012 - per thread, reset by each outermost scope


_OUTPUT = _Output()
_OUTPUT_LOCK = threading.RLock()


def _flush_c_stdio() -> None:
    """Flush C's stdio buffers (where CasADi's C++ streams write), so that what a solver
    printed lands in the file the descriptors point to now."""
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # pragma: no cover - no libc symbol table
        pass


@contextlib.contextmanager
def solver_output(what: str) -> Iterator[None]:
    """One call's scope for solver output: what ``captured`` collects inside it is
    summarised once, as one ``RuntimeWarning``, when the outermost scope ends."""
    state = _OUTPUT
    state.depth += 1
    if state.depth == 1:
        state.file = tempfile.TemporaryFile(buffering=0)
        state.texts = []
    try:
        yield
    finally:
        state.depth -= 1
        if state.depth == 0:
            f, state.file = state.file, None
            f.seek(0)
            text = f.read().decode("utf-8", "replace") + "".join(state.texts)
            f.close()
            lines = [ln for ln in text.splitlines() if ln.strip()]
            if lines:
                first = next((ln for ln in lines if "WARNING" in ln or "rror" in ln),
                             lines[0])
                warnings.warn(
                    f"{what}: the controller's solver (CasADi) printed {len(lines)} lines, "
                    f"captured; the first: {first.strip()[:300]!r}. Rows whose solve "
                    f"failed are NaN.",
                    RuntimeWarning,
                    stacklevel=3,
                )


@contextlib.contextmanager
def captured() -> Iterator[None]:
    """Send what a solver prints to the file descriptors 1 and 2 into the current
    ``solver_output`` scope (its own one-call scope where there is none)."""
    if _OUTPUT.file is None:
        with solver_output("a solver call"), captured():
            yield
        return
    with _OUTPUT_LOCK:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        _flush_c_stdio()
        saved: list[int] = []
        try:
            saved.append(os.dup(1))
            saved.append(os.dup(2))
        except OSError:  # no standard descriptors (a daemon): nothing to protect
            for fd in saved:
                os.close(fd)
            yield
            return
        # CasADi's Python module writes through sys.stdout / sys.stderr (which a host
        # such as pytest or Jupyter may have replaced), C code to the descriptors.
        text = io.StringIO()
        try:
            os.dup2(_OUTPUT.file.fileno(), 1)
            os.dup2(_OUTPUT.file.fileno(), 2)
            with contextlib.redirect_stdout(text), contextlib.redirect_stderr(text):
                yield
        finally:
            _flush_c_stdio()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            if text.tell():
                _OUTPUT.texts.append(text.getvalue())


class QuietFunction:
    """A batched CasADi function whose calls print nothing (``captured``)."""

    def __init__(self, fn: Any) -> None:
        self._fn = fn

    def __call__(self, *args: Any) -> Any:
        with captured():
            return self._fn(*args)


def _flat_params(policy: ImplicitDeclaration) -> tuple[list[Any], list[Any]]:
    """Pure-symbol vectors standing for each param, and the expressions they replace."""
    flats, originals = [], []
    for i, q in enumerate(policy.params):
        if q.shape[1] == 1:
            flats.append(q)
        else:
            flats.append(type(q).sym(f"_p{i}", q.numel()))
        originals.append(q)
    return flats, originals


def solver_function(policy: ImplicitDeclaration) -> ca.Function:
    """``(s, u, *params) -> a``: the controller's optimisation problem as a CasADi function.

    The problem is solved over the full decision vector ``(action, *auxiliaries)`` (an
    MPC's plan and predicted states) and only the applied action is returned. QPs use
    ``qrqp``, NLPs ``sqpmethod``, both through CasADi, so that the function can be
    differentiated (parametric sensitivities). LPs are not built here: their inverse
    and forward solves work on the LP's matrices through ``ohio_opt.solvers``.
    """
    flats, originals = _flat_params(policy)
    subst_from = [q for q, f in zip(originals, flats, strict=True) if q is not f]
    subst_to = [ca.reshape(f, q.shape) for q, f in zip(originals, flats, strict=True)
                if q is not f]
    f = policy.objective
    g = policy.constraint_expr
    if subst_from:
        f = ca.substitute([f], subst_from, subst_to)[0]
        g = ca.substitute([g], subst_from, subst_to)[0]
    p = ca.vertcat(policy.state, policy.goal, *flats)
    problem = {"x": policy.decision, "p": p, "f": f, "g": g}
    cls = policy.problem_class
    if cls == "lp":
        raise MethodNotApplicableError(
            "LP controllers are inverted with method='dual_lp' on their matrices; no "
            "differentiable solver is built for them."
        )
    if cls == "qp":
        solver = ca.qpsol("action_qp", "qrqp", problem, _QRQP_OPTIONS)
    else:
        solver = ca.nlpsol("action_nlp", "sqpmethod", problem, _SQP_OPTIONS)
    lbg, ubg = policy.constraint_bounds
    s_mx = ca.MX.sym("s", policy.n_state)
    u_mx = ca.MX.sym("u", policy.n_goal)
    p_mx = [ca.MX.sym(f"param{i}", *q.shape) for i, q in enumerate(originals)]
    sol = solver(
        x0=ca.DM.zeros(policy.n_decision),
        p=ca.vertcat(s_mx, u_mx, *[ca.vec(q) for q in p_mx]),
        lbg=ca.DM(lbg),
        ubg=ca.DM(ubg),
    )
    action = sol["x"][: policy.n_action]
    return ca.Function("implicit_policy", [s_mx, u_mx, *p_mx], [action])




@dataclass(frozen=True)
class LPData:
    """``G a + H u + e(s, p)`` rows and cost ``c(s, p)`` of one step's LP (sparse)."""

    G: sp.csr_matrix
    H: sp.csr_matrix
    is_eq: np.ndarray
    nonneg: np.ndarray
    keep_rows: np.ndarray
    c_and_e: BatchedFunction


def _to_csr(m: Any) -> sp.csr_matrix:
    dm = ca.DM(m)
    colind, row = dm.sparsity().get_ccs()
    return sp.csc_matrix((np.asarray(dm.nonzeros(), dtype=float), row, colind),
                         shape=dm.shape).tocsr()


def lp_data(policy: ImplicitDeclaration) -> LPData:
    """Read the LP's matrices off the declaration; refuse what the inverse LP cannot take.

    The columns are the full decision vector ``(action, *auxiliaries)``.
    """
    a, u = policy.decision, policy.goal
    g = policy.constraint_expr
    lo, hi = policy.constraint_bounds
    reason = lp_structure_reason(policy)
    if reason is not None:
        raise MethodNotApplicableError(f"method='dual_lp' does not apply: {reason}.")
    c = ca.gradient(policy.objective, a)
    G = ca.jacobian(g, a)
    H = ca.jacobian(g, u)
    known = ca.vertcat(policy.state, *[ca.vec(q) for q in policy.params])
    e = ca.substitute(
        ca.substitute(g, a, ca.DM.zeros(policy.n_decision)), u, ca.DM.zeros(policy.n_goal)
    )
    G_, H_ = (_to_csr(m) for m in ca.Function("lp_const", [], [G, H]).call([]))
    is_eq = lo == hi
    # Rows "-a_j <= 0" are the non-negativity the inverse LP assumes: drop them and mark a_j.
    rows_known, _ = ca.jacobian_sparsity(e, known).get_triplet() if known.numel() else ([], [])
    e_fixed = np.ones(G_.shape[0], dtype=bool)
    e_fixed[np.asarray(rows_known, dtype=int)] = False
    e_at_zero = ca.Function("e0", [policy.state, *policy.params], [e])
    zeros = [ca.DM.zeros(*x.shape) for x in (policy.state, *policy.params)]
    e_val = np.asarray(e_at_zero.call(zeros)[0].full()).reshape(-1)
    single = np.diff(G_.indptr) == 1
    first = G_.indices[np.minimum(G_.indptr[:-1], max(G_.nnz - 1, 0))]
    value = G_.data[np.minimum(G_.indptr[:-1], max(G_.nnz - 1, 0))] if G_.nnz else np.zeros(0)
    bound_row = (
        single & (value < 0) & (np.diff(H_.indptr) == 0) & ~is_eq & e_fixed & (e_val == 0)
    )
    nonneg = np.zeros(policy.n_decision, dtype=bool)
    nonneg[first[bound_row]] = True
    fn = ca.Function("lp_vectors", [policy.state, *policy.params], [c, e])
    return LPData(G_, H_, is_eq, nonneg, ~bound_row, BatchedFunction(fn))




def lp_structure_reason(policy: ImplicitDeclaration) -> str | None:
    """Why the inverse LP cannot take this LP's structure, or None.

    The goal must enter the constraints' right-hand side only, through matrices that do
    not change with the state, goal or params.
    """
    a, u = policy.decision, policy.goal
    if ca.depends_on(ca.gradient(policy.objective, a), u):
        return ("it needs the goal in the constraints' right-hand side only, but the LP's "
                "cost depends on the goal; use method='kkt' on a QP formulation")
    g = policy.constraint_expr
    inputs = ca.vertcat(policy.state, *[ca.vec(q) for q in policy.params], u)
    for name, M in (("constraint matrix in the action", ca.jacobian(g, a)),
                    ("goal matrix", ca.jacobian(g, u))):
        if ca.depends_on(M, inputs):
            return (f"it needs a constant {name} (the inverse LP shares its structure over "
                    f"the dataset), but it depends on the state, goal or params; write those "
                    f"terms into the right-hand side or use method='kkt'")
    return None


class LPForward:
    """Batched forward solves of one step's LP: the decision vectors for given goals."""

    def __init__(self, data: LPData) -> None:
        from ohio_opt.solvers import LinearProgram

        d = data
        G, eq = d.G[d.keep_rows], d.is_eq[d.keep_rows]
        self._data = d
        self._eq = eq
        self._lp = LinearProgram(
            c=np.zeros(d.G.shape[1]),
            A_ub=G[~eq] if (~eq).any() else None,
            b_ub=np.zeros(int((~eq).sum())) if (~eq).any() else None,
            A_eq=G[eq] if eq.any() else None,
            b_eq=np.zeros(int(eq.sum())) if eq.any() else None,
            lb=np.where(d.nonneg, 0.0, -np.inf),
        )

    def solve(self, states: np.ndarray, goals: np.ndarray, params: list[np.ndarray]
              ) -> np.ndarray:
        """``(N, n_decision)`` solutions; ``states`` is ``(ns, N)``, ``goals`` ``(N, nu)``,
        ``params`` one ``(rows, N * cols)`` block per param. NaN rows where the LP is
        infeasible or unbounded."""
        d, eq = self._data, self._eq
        c, e = d.c_and_e(states, *params)
        rhs = -(e.T[:, d.keep_rows] + goals @ d.H[d.keep_rows].T)
        res = self._lp.solve_many(
            c=c.T,
            b_ub=rhs[:, ~eq] if (~eq).any() else None,
            b_eq=rhs[:, eq] if eq.any() else None,
        )
        return np.where(res.ok[:, None], res.x, np.nan)


class _Affine:
    """``expr(w, p)`` evaluated batched: numpy ``M w + c`` when it is affine in ``w`` with
    constant coefficients and free of params, else a batched CasADi function."""

    def __init__(self, exprs: list[Any], w: Any, params: list[Any], name: str) -> None:
        out = ca.vertcat(*[ca.vec(e) for e in exprs])
        self.sizes = [int(e.numel()) for e in exprs]
        pv = ca.vertcat(*[ca.vec(q) for q in params]) if params else None
        M = ca.jacobian(out, w)
        const = bool(ca.is_linear(out, w)) and not ca.depends_on(M, w) and (
            pv is None or not ca.depends_on(out, pv))
        self.const = const
        if const:
            c0 = ca.substitute(out, w, ca.DM.zeros(w.numel()))
            M_, c_ = ca.Function(name, [], [M, c0]).call([])
            self.M = np.asarray(M_.full(), dtype=float)
            self.c = np.asarray(c_.full(), dtype=float).reshape(-1)
        else:
            f = ca.Function(name, [w, *params], [out])
            if isinstance(w, ca.MX):
                try:
                    f = f.expand()
                except RuntimeError:
                    pass
            self.fn = BatchedFunction(f)

    def __call__(self, W: np.ndarray, P: list[np.ndarray]) -> list[np.ndarray]:
        """``W`` is ``(N, nw)``; returns one ``(N, size)`` block per expression."""
        if self.const:
            full = W @ self.M.T + self.c
        else:
            (full,) = self.fn(W.T, *P)
            full = full.T
        return np.split(full, np.cumsum(self.sizes)[:-1], axis=1)


def _pure(exprs: list[Any], groups: list[Any], name: str) -> tuple[Any, list[Any]]:
    """One pure symbol standing for the stacked ``groups`` (MX needs one to differentiate
    with respect to), and ``exprs`` rewritten in it."""
    kind = type(groups[0])
    sizes = [int(g.numel()) for g in groups]
    w = kind.sym(name, sum(sizes))
    parts, start = [], 0
    for g, k in zip(groups, sizes, strict=True):
        parts.append(ca.reshape(w[start : start + k], g.shape))
        start += k
    return w, list(ca.substitute(list(exprs), list(groups), parts))


class QPStep:
    """One step's QP ``min 1/2 x^T P x + q^T x, lbg <= C x + e <= ubg`` over the decision
    vector ``x = (a, aux)``, with the data and sensitivities as batched functions of
    ``w = (s, u)`` (and the step's params)."""

    def __init__(self, policy: ImplicitDeclaration) -> None:
        decision = [policy.action, *getattr(policy, "auxiliaries", ())]
        self.na = policy.n_action
        params = list(policy.params)
        f, g = policy.objective, policy.constraint_expr
        x, (f, g) = _pure([f, g], decision, "x")
        w, (f, g) = _pure([f, g], [policy.state, policy.goal], "w")
        self.n = int(x.numel())
        self.nw = int(w.numel())
        lbg, ubg = policy.constraint_bounds
        self.lbg, self.ubg = np.asarray(lbg, float), np.asarray(ubg, float)
        self.m = int(g.numel())
        self.ns = policy.n_state
        x0 = ca.DM.zeros(self.n)
        grad = ca.gradient(f, x)
        Pm = ca.hessian(f, x)[0]
        Cm = ca.jacobian(g, x) if self.m else ca.DM.zeros(0, self.n)
        q = ca.substitute(grad, x, x0)
        e = ca.substitute(g, x, x0) if self.m else ca.DM.zeros(0, 1)
        inputs = ca.vertcat(w, *[ca.vec(q_) for q_ in params])
        if ca.depends_on(ca.vertcat(ca.vec(Pm), ca.vec(Cm)), inputs):
            raise MethodNotApplicableError(
                "qp_solver='batched' needs the QP's Hessian and constraint matrix to be "
                "constant; use qp_solver='casadi' for this controller."
            )
        P_, C_ = ca.Function("qp_mats", [], [ca.densify(Pm), ca.densify(Cm)]).call([])
        self.P = np.asarray(P_.full(), dtype=float).reshape(self.n, self.n)
        self.C = np.asarray(C_.full(), dtype=float).reshape(self.m, self.n)
        # Rows an observed action decides: they involve no auxiliary (unobserved) and
        # their right-hand side does not move with the goal, so whether the observed
        # action leaves them slack is known before any goal is.
        e_goal = np.zeros(self.m, dtype=bool)
        if self.m:
            r_list, c_list = ca.jacobian_sparsity(e, w).get_triplet()
            r_arr, c_arr = np.asarray(r_list, dtype=int), np.asarray(c_list, dtype=int)
            e_goal[r_arr[c_arr >= self.ns]] = True
        self.observed_rows = ~e_goal & ~np.any(self.C[:, self.na:] != 0, axis=1) & (
            self.lbg != self.ubg)
        self.q_e = _Affine([q, e], w, params, "qp_vectors")
        # At fixed (x, z) the KKT residual's derivative in w: d grad_x L/dw, d g/dw.
        self.Lw_gw = _Affine([ca.jacobian(q, w), ca.jacobian(e, w)], w, params, "qp_dw")
        self.params = params
        # Data affine in w with constant coefficients (the usual MPC): the derivatives are
        # the same for every transition, and the Jacobian is one matrix per active set.
        self.shared_dw: tuple[np.ndarray, np.ndarray] | None = None
        if self.Lw_gw.const and not np.any(self.Lw_gw.M):
            Lw, gw = np.split(self.Lw_gw.c, [self.n * self.nw])
            self.shared_dw = (Lw.reshape(self.nw, self.n).T.copy(),
                              gw.reshape(self.nw, self.m).T.copy())
        from ohio_opt.solvers.batch_qp import KKTInverseCache

        # The KKT inverses depend on the active set only: kept over the whole inverse.
        self.cache = KKTInverseCache(self.P, self.C)

    def observed_slack(self, S: np.ndarray, A: np.ndarray, P: list[np.ndarray], tol: float
                       ) -> np.ndarray:
        """``(N, m)`` bool: the ``observed_rows`` that the observed actions ``A`` ``(N,
        na)`` at states ``S`` leave slack by more than ``tol`` (relative to ``1 +`` the
        bound): no goal that reproduces the action has them active."""
        N = S.shape[0]
        out = np.zeros((N, self.m), dtype=bool)
        if not self.observed_rows.any() or N == 0:
            return out
        # Those rows do not involve the goal: any goal gives their right-hand side.
        _, e = self.q_e(np.hstack([S, np.zeros((N, self.nw - self.ns))]), P)
        rows = np.flatnonzero(self.observed_rows)
        g = A @ self.C[rows, : self.na].T + e[:, rows]
        lo, hi = self.lbg[rows], self.ubg[rows]
        with np.errstate(invalid="ignore"):
            slack = np.minimum(np.where(np.isfinite(lo), g - lo, np.inf),
                               np.where(np.isfinite(hi), hi - g, np.inf))
            scale = 1.0 + np.maximum(np.where(np.isfinite(lo), np.abs(lo), 0.0),
                                     np.where(np.isfinite(hi), np.abs(hi), 0.0))
            out[:, rows] = slack > tol * scale
        return out

    def derivatives_w(self, W: np.ndarray, P: list[np.ndarray], cols: slice
                      ) -> tuple[np.ndarray, np.ndarray]:
        """The KKT residual's partial derivatives in ``w[cols]``: shared ``(n, k)`` and
        ``(m, k)`` where the data are affine in ``w``, else per row ``(N, n, k)`` and
        ``(N, m, k)``."""
        if self.shared_dw is not None:
            Lw, gw = self.shared_dw
            return Lw[:, cols], gw[:, cols]
        N = W.shape[0]
        Lw, gw = self.Lw_gw(W, P)
        Lw = Lw.reshape(N, self.nw, self.n).transpose(0, 2, 1)[:, :, cols]
        gw = gw.reshape(N, self.nw, self.m).transpose(0, 2, 1)[:, :, cols]
        return Lw, gw

    def bounds(self, W: np.ndarray, P: list[np.ndarray]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``q`` ``(N, n)`` and the bounds ``lbg - e``, ``ubg - e`` ``(N, m)`` on ``C x``."""
        q, e = self.q_e(W, P)
        return q, self.lbg - e, self.ubg - e

    def solve(self, W: np.ndarray, P: list[np.ndarray], jacobian: bool,
              active: np.ndarray | None = None, cols: slice = slice(None),
              relax: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """Decision vectors ``(N, n)``, if asked ``dx/dw[..., cols]`` ``(N, n, k)``, and
        the final active sets (``active``: a starting guess for them). ``relax`` ``(N,
        m)`` bool drops those rows of those transitions (their bounds become infinite)."""
        from ohio_opt.solvers.batch_qp import active_set_jacobian, solve_qp_batch

        q, lo, hi = self.bounds(W, P)
        if relax is not None and relax.any():
            lo, hi = np.where(relax, -np.inf, lo), np.where(relax, np.inf, hi)
            if active is not None:
                active = np.where(relax, 0, active).astype(np.int8)
        res = solve_qp_batch(self.P, q, self.C, lo, hi, active=active, cache=self.cache)
        if not jacobian:
            return res.x, None, res.active
        Lw, gw = self.derivatives_w(W, P, cols)
        return res.x, active_set_jacobian(res, Lw, gw), res.active




# One forward solver per declaration, built on its first evaluate (declarations are
# immutable, so it stays valid) and dropped with it.
_SOLVERS: weakref.WeakKeyDictionary[Any, Any] = weakref.WeakKeyDictionary()


def forward_solver(policy: ImplicitDeclaration) -> Any:
    """``(S (N, ns), U (N, nu), P blocks) -> (N, na)``: the controller's batched solve.

    LPs through ``LPForward``, QPs with constant matrices through ``QPStep`` (batched
    active set), other QPs and NLPs through ``solver_function`` (CasADi); the auxiliaries
    are solved for and dropped. Built once per declaration.
    """
    solve = _SOLVERS.get(policy)
    if solve is None:
        solve = _SOLVERS[policy] = _build_forward_solver(policy)
    return solve


def _build_forward_solver(policy: ImplicitDeclaration) -> Any:
    cls = policy.problem_class
    na = policy.n_action
    if cls == "lp":
        reason = lp_structure_reason(policy)
        if reason is not None:
            raise MethodNotApplicableError(
                f"this LP cannot be solved on its matrices: {reason}."
            )
        lp = LPForward(lp_data(policy))
        return lambda S, U, P: lp.solve(S.T, U, P)[:, :na]
    if cls == "qp":
        try:
            step = QPStep(policy)
        except MethodNotApplicableError:
            pass  # matrices that move with the state or goal: CasADi per transition
        else:
            return lambda S, U, P: step.solve(np.hstack([S, U]), P, False)[0][:, :na]
    fn = QuietFunction(BatchedFunction(solver_function(policy), 1))  # plugins: one thread
    return lambda S, U, P: np.asarray(fn(S.T, U.T, *P)[0]).T


def evaluate_implicit(policy: ImplicitDeclaration, states: Any, goals: Any, params: Any
                      ) -> np.ndarray:
    """``ImplicitPolicy.evaluate``: validate a batch and solve the controller on it."""
    solve = forward_solver(policy)
    S = as_batch(states, "states", policy.n_state)
    n = S.shape[0]
    U = as_batch(goals, "goals", policy.n_goal, n)
    P = ParamLayout(tuple(policy.params)).to_columns(params, n)
    if n == 0:
        return np.zeros((0, policy.n_action))
    with solver_output("ImplicitPolicy.evaluate"):
        out = np.asarray(solve(S, U, P), dtype=float).reshape(n, policy.n_action)
    warn_failed_rows(out, "ImplicitPolicy.evaluate")
    return out


def warn_failed_rows(out: np.ndarray, what: str) -> None:
    """Say once which rows of ``out`` ``(N, k)`` are NaN: their problem is infeasible or
    unbounded, or its solve failed."""
    bad = np.flatnonzero(np.isnan(out).any(axis=1)) if out.ndim == 2 else np.zeros(0, int)
    if bad.size:
        shown = ", ".join(str(int(i)) for i in bad[:5]) + (", ..." if bad.size > 5 else "")
        warnings.warn(
            f"{what}: the controller has no solution for {bad.size} of {out.shape[0]} rows "
            f"(rows {shown}): their problem is infeasible or unbounded at those states and "
            f"goals, or the solve failed; those rows are NaN.",
            RuntimeWarning,
            stacklevel=3,
        )
