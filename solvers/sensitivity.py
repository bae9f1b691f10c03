"""KKT sensitivities: derivatives of optimal solutions by the implicit function theorem.

QP (and LP in the same form with ``P = 0``)::

    min 1/2 x^T P x + q^T x   s.t.  A x = b,  l <= C x <= u,
    KKT:  P x + q + A^T y + C^T z = 0,  A x = b,  C_i x = u_i (z_i > 0) or l_i (z_i < 0).

At a solution with active set ``S`` the KKT system is a linear system in ``(x, y, z_S)``;
differentiating it gives the Jacobians. Every batch element keeps the full size: inactive
multipliers get an identity row (``dz_i = 0``), so one stacked ``numpy.linalg`` call
serves the whole batch. Where the active constraints are linearly dependent (LICQ fails)
the KKT matrix is singular and the least-squares (pseudo-inverse) solution is used;
constraints with zero multiplier at their bound (no strict complementarity) are treated
as inactive, which gives the derivative of the branch that releases them. Both facts are
reported in :class:`SensitivityStatus` instead of being hidden.

LP: :func:`lp_sensitivity` uses the optimal basis from HiGHS; the nonbasic rows and columns
define a square system ``M x = r`` whose inverse gives ``dx/db`` and, transposed, the
derivatives of the duals with respect to the costs.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from typing import Any

import numpy as np

from .lp import Basis, LinearProgram, LPBatchResult, LPResult
from .qp import QPBatchResult, QPResult, QuadraticProgram
from .status import SolverInputError

__all__ = [
    "SensitivityStatus",
    "QPSensitivity",
    "LPSensitivity",
    "active_set",
    "kkt_matrix",
    "kkt_vjp",
    "qp_sensitivity",
    "lp_sensitivity",
    "polish",
    "ACTIVE_TOL",
    "SINGULAR_RCOND",
]

ACTIVE_TOL = 1e-7
"""A multiplier above this magnitude marks its constraint active."""
SINGULAR_RCOND = 1e-10
"""Reciprocal condition number below which a KKT matrix counts as singular."""


@dataclass
class SensitivityStatus:
    """How trustworthy a batch of sensitivities is; every field has shape ``(N,)``."""

    rank: np.ndarray
    """Rank of the active constraint matrix ``[A; C_S]`` (or the LP basis matrix)."""
    licq: np.ndarray
    """Whether the active constraint gradients are linearly independent."""
    strict_complementarity: np.ndarray
    """Whether no constraint sits at its bound with a zero multiplier."""
    residual: np.ndarray
    """Max-norm residual of the linear solve (large when least squares was needed)."""
    least_squares: np.ndarray
    """Whether the pseudo-inverse fallback was used."""
    n_active: np.ndarray
    """Number of active inequality constraints."""

    @property
    def ok(self) -> np.ndarray:
        """LICQ and strict complementarity hold, so the Jacobian is exact (and unique)."""
        return self.licq & self.strict_complementarity


def active_set(
    C: np.ndarray, x: np.ndarray, z: np.ndarray, l: np.ndarray, u: np.ndarray,
    tol: float = ACTIVE_TOL,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Active inequality constraints of a batch.

    Parameters
    ----------
    C : (N, m, n) or (m, n)
    x : (N, n);  z, l, u : (N, m) or (m,)

    Returns
    -------
    upper, lower, weak : (N, m) bool
        ``z > tol`` and ``z > u - C x`` (upper bound active), the mirror image for the lower
        bound, and weakly active rows (at a bound within ``sqrt(tol)`` but not active).
    """
    Cx = np.einsum("...mn,...n->...m", C, x)
    # A multiplier of the wrong sign for an absent (infinite) bound is solver noise; and a
    # multiplier smaller than its constraint's slack is an interior-point residue
    # (z_i s_i = mu), not an active constraint.
    with np.errstate(invalid="ignore"):
        upper = (z > tol) & np.isfinite(u) & (z > u - Cx)
        lower = (z < -tol) & np.isfinite(l) & (-z > Cx - l)
    gap_tol = np.sqrt(tol)
    at_bound = (np.abs(Cx - u) <= gap_tol * (1 + np.abs(u))) | (
        np.abs(Cx - l) <= gap_tol * (1 + np.abs(l))
    )
    weak = at_bound & ~upper & ~lower
    return upper, lower, weak


def kkt_matrix(P: np.ndarray, A: np.ndarray, C: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Stacked symmetric KKT matrices ``[[P, A^T, C^T D], [A, 0, 0], [D C, 0, I - D]]``.

    ``D = diag(active)``; shapes ``P (N,n,n)``, ``A (N,me,n)``, ``C (N,mi,n)``,
    ``active (N,mi)``.
    """
    N, n = P.shape[0], P.shape[-1]
    me, mi = A.shape[-2], C.shape[-2]
    d = n + me + mi
    K = np.zeros((N, d, d))
    K[:, :n, :n] = P
    K[:, n : n + me, :n] = A
    K[:, :n, n : n + me] = np.swapaxes(A, -1, -2)
    DC = C * active[..., None]
    K[:, n + me :, :n] = DC
    K[:, :n, n + me :] = np.swapaxes(DC, -1, -2)
    idx = np.arange(n + me, d)
    K[:, idx, idx] = (~active).astype(float)
    return K


def _broadcast(arr: np.ndarray, N: int, ndim: int) -> np.ndarray:
    arr = np.asarray(arr, dtype=float)
    if arr.ndim == ndim - 1:
        arr = np.broadcast_to(arr, (N, *arr.shape))
    return arr


_BLAS_CONTROLLER: Any = None


def _single_thread_blas() -> AbstractContextManager[Any]:
    """Limit BLAS to one thread when ``threadpoolctl`` is installed (optional).

    Stacks of small factorisations run several times slower when OpenBLAS splits each
    one over threads; without threadpoolctl this is a no-op, and so it is when BLAS ran on
    one thread when this was first called (``OMP_NUM_THREADS=1``), which is then assumed
    to stay so.
    """
    global _BLAS_CONTROLLER
    if _BLAS_CONTROLLER is None:
        try:
            from threadpoolctl import ThreadpoolController
        except ImportError:
            _BLAS_CONTROLLER = False
        else:
            _BLAS_CONTROLLER = ThreadpoolController()
            # BLAS already on one thread (OMP_NUM_THREADS=1, a single core): nothing to
            # limit, and entering the limit costs more than the small solves it guards.
            blas = _BLAS_CONTROLLER.select(user_api="blas").lib_controllers
            if all(lib.num_threads <= 1 for lib in blas):
                _BLAS_CONTROLLER = False
    if _BLAS_CONTROLLER is False:
        return nullcontext()
    limited: AbstractContextManager[Any] = _BLAS_CONTROLLER.limit(limits=1, user_api="blas")
    return limited


def _solve_stack(K: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    with _single_thread_blas():
        return _solve_stack_impl(K, rhs)


def _solve_stack_impl(K: np.ndarray, rhs: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Solve ``K X = rhs`` per batch element; pseudo-inverse where ``K`` is singular.

    ``rhs`` is ``(N, d, k)``. A batched LU solve is tried first; elements where it fails
    or leaves a residual above :data:`SINGULAR_RCOND` (relative) are redone with the
    pseudo-inverse (minimum-norm least squares). Returns the solutions, the least-squares
    flags and the max-norm residuals.
    """
    N = K.shape[0]
    if K.shape[-1] == 0:
        return rhs.copy(), np.zeros(N, bool), np.zeros(N)
    out = np.empty_like(rhs)
    try:
        out[:] = np.linalg.solve(K, rhs)
    except np.linalg.LinAlgError:
        for i in range(N):
            try:
                out[i] = np.linalg.solve(K[i], rhs[i])
            except np.linalg.LinAlgError:
                out[i] = np.nan
    scale = 1.0 + np.abs(rhs).reshape(N, -1).max(axis=1) + (
        np.abs(K).reshape(N, -1).max(axis=1) * np.abs(out).reshape(N, -1).max(axis=1))
    resid = np.abs(K @ out - rhs).reshape(N, -1).max(axis=1)
    big = np.abs(out).reshape(N, -1).max(axis=1) > 1.0 / SINGULAR_RCOND
    singular = ~np.isfinite(resid) | (resid > 1e-9 * scale) | big
    singular |= ~np.isfinite(out).reshape(N, -1).all(axis=1)
    if np.any(singular):
        out[singular] = np.linalg.pinv(K[singular], rcond=SINGULAR_RCOND) @ rhs[singular]
        resid[singular] = np.abs(K[singular] @ out[singular] - rhs[singular]).reshape(
            int(singular.sum()), -1).max(axis=1)
    return out, singular, resid


def _status(
    A: np.ndarray, C: np.ndarray, active: np.ndarray, weak: np.ndarray,
    singular: np.ndarray, resid: np.ndarray,
) -> SensitivityStatus:
    G = np.concatenate([A, C * active[..., None]], axis=1)
    n_act = active.sum(axis=1)
    rank = np.linalg.matrix_rank(G) if G.shape[1] else np.zeros(G.shape[0], dtype=int)
    rank = np.broadcast_to(rank, n_act.shape).astype(int)
    licq = rank == A.shape[1] + n_act
    return SensitivityStatus(
        rank=rank,
        licq=licq,
        strict_complementarity=np.asarray(~weak.any(axis=1)),
        residual=resid,
        least_squares=singular,
        n_active=n_act,
    )


@dataclass
class QPSensitivity:
    """Jacobians of a QP solution, leading batch dimension ``N``.

    ``dx_dq[k, i, j] = d x_i / d q_j`` for instance ``k``, and so on. Parameters that enter
    through ``q = q0 + Q theta`` chain as ``dx_dq @ Q``.
    """

    dx_dq: np.ndarray
    """``(N, n, n)``."""
    dx_db: np.ndarray
    """``(N, n, n_eq)``."""
    dx_dl: np.ndarray
    """``(N, n, n_in)`` (nonzero only in columns of active lower bounds)."""
    dx_du: np.ndarray
    """``(N, n, n_in)`` (nonzero only in columns of active upper bounds)."""
    dy_dq: np.ndarray
    """``(N, n_eq, n)``."""
    dz_dq: np.ndarray
    """``(N, n_in, n)``."""
    dy_db: np.ndarray
    """``(N, n_eq, n_eq)``."""
    dz_du: np.ndarray
    """``(N, n_in, n_in)``."""
    status: SensitivityStatus
    """Rank, LICQ, strict complementarity and residual per instance."""


def _qp_jacobians(
    P: np.ndarray, A: np.ndarray, C: np.ndarray, x: np.ndarray, z: np.ndarray,
    l: np.ndarray, u: np.ndarray, tol: float,
) -> QPSensitivity:
    N, n = x.shape
    P = _broadcast(P, N, 3)
    A = _broadcast(A, N, 3)
    C = _broadcast(C, N, 3)
    l = _broadcast(l, N, 2)
    u = _broadcast(u, N, 2)
    me, mi = A.shape[1], C.shape[1]
    upper, lower, weak = active_set(C, x, z, l, u, tol)
    active = upper | lower
    K = kkt_matrix(P, A, C, active)
    d = n + me + mi
    eye = np.broadcast_to(np.eye(d), (N, d, d)).copy()
    Kinv, singular, resid = _solve_stack(K, eye)
    # d(x,y,z) = -Kinv @ [dq; -db; -D dbound]  (see module docstring).
    J_q = -Kinv[:, :, :n]
    J_b = Kinv[:, :, n : n + me]
    J_bound = Kinv[:, :, n + me :]
    J_u = J_bound * upper[:, None, :]
    J_l = J_bound * lower[:, None, :]
    bad = ~np.isfinite(x).all(axis=1)
    for J in (J_q, J_b, J_u, J_l):
        J[bad] = np.nan
    stat = _status(A, C, active, weak, singular, resid)
    stat.licq = stat.licq & ~bad
    return QPSensitivity(
        dx_dq=J_q[:, :n],
        dx_db=J_b[:, :n],
        dx_dl=J_l[:, :n],
        dx_du=J_u[:, :n],
        dy_dq=J_q[:, n : n + me],
        dz_dq=J_q[:, n + me :],
        dy_db=J_b[:, n : n + me],
        dz_du=J_u[:, n + me :],
        status=stat,
    )


def qp_sensitivity(
    qp: QuadraticProgram,
    result: QPResult | QPBatchResult,
    *,
    l: Any = None,
    u: Any = None,
    P: Any = None,
    A: Any = None,
    C: Any = None,
    tol: float = ACTIVE_TOL,
) -> QPSensitivity:
    """Jacobians of ``x`` (and multipliers) w.r.t. ``q``, ``b``, ``l``, ``u`` of a solved QP.

    Parameters
    ----------
    qp : QuadraticProgram
        The problem; its matrices and bounds are used unless overridden.
    result : QPResult or QPBatchResult
        Optimal solution(s); non-optimal instances give NaN Jacobians and ``licq=False``.
    l, u : array_like (N, n_in) or (n_in,), optional
        The bounds the batch was solved with, when they were passed to ``solve_many``.
    P, A, C : array_like (N, ·, ·), optional
        Per-instance matrices, when they were passed to ``solve_many``.
    tol : float
        Multiplier magnitude that marks a constraint active.

    Returns
    -------
    QPSensitivity
        Always with a leading batch dimension (``N = 1`` for a single result).
    """
    x = np.atleast_2d(result.x)
    z = np.atleast_2d(result.z)

    def dense(M: Any) -> np.ndarray:
        return np.asarray(M.toarray() if hasattr(M, "toarray") else M, dtype=float)

    return _qp_jacobians(
        dense(qp.P if P is None else P), dense(qp.A if A is None else A),
        dense(qp.C if C is None else C), x, z,
        np.asarray(qp.l if l is None else l, dtype=float),
        np.asarray(qp.u if u is None else u, dtype=float), tol,
    )


def _compact(C: np.ndarray, act: np.ndarray, *arrays: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """Keep only the rows that are active somewhere in the batch (padded per instance).

    Returns the row indices ``(N, k)`` (active rows first), the selected rows of ``C``,
    the selected activity mask, and the other ``(N, m)`` arrays selected alike. ``k`` is
    the largest active count in the batch, so the stacked KKT systems shrink from
    ``n + me + m`` to ``n + me + k``.
    """
    N, m = act.shape
    k = int(act.sum(axis=1).max(initial=0))
    idx = np.argsort(~act, axis=1, kind="stable")[:, :k]
    C_sel = np.take_along_axis(C, idx[:, :, None], axis=1)
    act_sel = np.take_along_axis(act, idx, axis=1)
    rest = [np.take_along_axis(a, idx, axis=1) for a in arrays]
    return idx, C_sel, act_sel, rest


def _scatter(values: np.ndarray, idx: np.ndarray, m: int) -> np.ndarray:
    out = np.zeros((values.shape[0], m))
    np.put_along_axis(out, idx, values, axis=1)
    return out


def kkt_vjp(
    grad_x: np.ndarray,
    P: np.ndarray,
    A: np.ndarray,
    C: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    l: np.ndarray,
    u: np.ndarray,
    *,
    tol: float = ACTIVE_TOL,
    active: np.ndarray | None = None,
    compute_status: bool = True,
) -> tuple[dict[str, np.ndarray], SensitivityStatus | None]:
    """Vector-Jacobian product of the QP solution map (the backward pass of a QP layer).

    Given ``grad_x = dL/dx`` for a batch, returns ``dL/dP, dL/dq, dL/dA, dL/db, dL/dC,
    dL/dl, dL/du`` (each with the batch dimension) by one stacked adjoint KKT solve.

    Parameters
    ----------
    grad_x : (N, n)
    P, A, C : (N, ·, ·) or shared 2-D matrices
    x, y, z : (N, n), (N, n_eq), (N, n_in) optimal primal and multipliers
    l, u : (N, n_in) or (n_in,)
    active : (N, n_in) bool, optional
        Active set to use (e.g. from an LP basis); by default from the multipliers.
        Without ``l``/``u`` information an active row is taken as its upper bound.
    compute_status : bool
        Also compute ranks for the :class:`SensitivityStatus` (an SVD per instance); the
        torch layers skip it.
    """
    N, n = x.shape
    P = _broadcast(P, N, 3)
    A = _broadcast(A, N, 3)
    C = _broadcast(C, N, 3)
    l = _broadcast(l, N, 2)
    u = _broadcast(u, N, 2)
    me, mi = A.shape[1], C.shape[1]
    upper, lower, weak = active_set(C, x, z, l, u, tol)
    if active is not None:
        upper = active & (z >= 0)
        lower = active & (z < 0)
        weak = np.zeros_like(active)
    act = upper | lower
    C = np.broadcast_to(C, (N, mi, n))
    idx, C_sel, act_sel, _ = _compact(C, act)
    k = idx.shape[1]
    K = kkt_matrix(P, A, C_sel, act_sel)
    rhs = np.zeros((N, n + me + k, 1))
    rhs[:, :n, 0] = grad_x
    w, singular, resid = _solve_stack(K, rhs)
    w = w[..., 0]
    wx, wy = w[:, :n], w[:, n : n + me]
    wz = _scatter(w[:, n + me :] * act_sel, idx, mi)
    z_act = z * act
    grads = {
        "q": -wx,
        "b": wy,
        "u": wz * upper,
        "l": wz * lower,
        "P": -0.5 * (wx[:, :, None] * x[:, None, :] + x[:, :, None] * wx[:, None, :]),
        "A": -(y[:, :, None] * wx[:, None, :] + wy[:, :, None] * x[:, None, :]),
        "C": -(z_act[:, :, None] * wx[:, None, :] + wz[:, :, None] * x[:, None, :]),
    }
    status = _status(A, C, act, weak, singular, resid) if compute_status else None
    return grads, status


@dataclass
class LPSensitivity:
    """Basis-based Jacobians of an LP solution, leading batch dimension ``N``."""

    dx_db_ub: np.ndarray
    """``(N, n, m_ub)``: ``d x / d b_ub``."""
    dx_db_eq: np.ndarray
    """``(N, n, m_eq)``: ``d x / d b_eq``."""
    dx_dlb: np.ndarray
    """``(N, n, n)``: ``d x / d lb``."""
    dx_dub: np.ndarray
    """``(N, n, n)``: ``d x / d ub``."""
    dduals_ub_dc: np.ndarray
    """``(N, m_ub, n)``: derivative of ``duals_ub`` (HiGHS sign) w.r.t. ``c``."""
    dduals_eq_dc: np.ndarray
    """``(N, m_eq, n)``."""
    status: SensitivityStatus
    """``licq``: the basis matrix is nonsingular; ``strict_complementarity``: the basis
    is primal and dual nondegenerate, so the Jacobians are two-sided derivatives."""


def lp_sensitivity(
    lp: LinearProgram, result: LPResult | LPBatchResult, *, tol: float = 1e-9
) -> LPSensitivity:
    """Jacobians of an LP's solution from its optimal basis (implicit function theorem).

    The solution ``x`` is locally affine in ``b`` and bounds and constant in ``c``; the
    duals are affine in ``c``. Non-optimal instances (or bases HiGHS did not report) give
    NaN Jacobians with ``licq = False``.
    """
    if result.col_basis is None or result.row_basis is None:
        raise SolverInputError(
            "the result has no basis (network-flow or interior-point path); solve with "
            "LinearProgram and LPSettings(method='simplex') to get sensitivities."
        )
    col_b = np.atleast_2d(result.col_basis)
    row_b = np.atleast_2d(result.row_basis)
    x = np.atleast_2d(result.x)
    N, n = x.shape
    m = lp.m_ub + lp.m_eq
    full = np.vstack([lp.A.toarray(), np.eye(n)])  # rows then column bounds
    mask = np.concatenate([row_b, col_b], axis=1)
    nonbasic = (mask != Basis.BASIC) & (mask != Basis.UNKNOWN)
    valid = (nonbasic.sum(axis=1) == n) & np.all(mask != Basis.UNKNOWN, axis=1)
    idx = np.argsort(~nonbasic, axis=1, kind="stable")[:, :n]
    M = full[idx]  # (N, n, n)
    M[~valid] = np.eye(n)
    Minv, singular, resid = _solve_stack(M, np.broadcast_to(np.eye(n), (N, n, n)).copy())
    J = np.zeros((N, n, m + n))
    np.put_along_axis(J, idx[:, None, :].repeat(n, axis=1), Minv, axis=2)
    # Column k of the active set corresponds to a lower or an upper column bound.
    at_upper = np.concatenate([np.zeros((N, m), bool), col_b == Basis.UPPER], axis=1)
    at_lower = nonbasic & ~at_upper
    J_cols = J[:, :, m:]
    dx_dlb = J_cols * at_lower[:, None, m:]
    dx_dub = J_cols * at_upper[:, None, m:]
    # Duals: M^T w = c with w = (row duals, reduced costs) of the nonbasic set.
    D = np.zeros((N, m + n, n))
    np.put_along_axis(D, idx[:, :, None].repeat(n, axis=2), np.swapaxes(Minv, 1, 2), axis=1)
    J[~valid] = np.nan
    D[~valid] = np.nan
    # Degeneracy checks for the status.
    lb, ub = lp.lb, lp.ub
    basic_cols = col_b == Basis.BASIC
    primal_deg = basic_cols & ((np.abs(x - lb) <= 1e-9) | (np.abs(x - ub) <= 1e-9))
    row_val = (lp.A @ x.T).T
    rhs_hi = np.concatenate([lp.b_ub, lp.b_eq])
    basic_rows = row_b == Basis.BASIC
    primal_deg_rows = basic_rows & (np.abs(row_val - rhs_hi) <= 1e-9)
    parts = [result.duals_ub, result.duals_eq, result.reduced_costs]
    duals = np.concatenate([np.atleast_2d(np.asarray(v)) for v in parts], axis=1)
    dual_deg = nonbasic & (np.abs(duals) <= tol)
    rank = np.linalg.matrix_rank(M)
    status = SensitivityStatus(
        rank=np.broadcast_to(rank, (N,)).astype(int),
        licq=valid & ~singular,
        strict_complementarity=np.asarray(
            valid & ~(primal_deg.any(1) | primal_deg_rows.any(1) | dual_deg.any(1))),
        residual=resid,
        least_squares=singular,
        n_active=nonbasic[:, :m].sum(axis=1),
    )
    return LPSensitivity(
        dx_db_ub=J[:, :, : lp.m_ub],
        dx_db_eq=J[:, :, lp.m_ub : m],
        dx_dlb=dx_dlb,
        dx_dub=dx_dub,
        dduals_ub_dc=D[:, : lp.m_ub],
        dduals_eq_dc=D[:, lp.m_ub : m],
        status=status,
    )




def polish(
    P: np.ndarray,
    q: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    C: np.ndarray,
    l: np.ndarray,
    u: np.ndarray,
    x: np.ndarray,
    z: np.ndarray,
    *,
    tol: float = ACTIVE_TOL,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Refine approximate QP solutions by solving the KKT system of their active set.

    An iterative solver's answer is accurate to its tolerance; once the active set is
    identified, one linear solve gives the solution to machine precision. The refined point
    is kept only where it stays primal feasible and its multipliers keep their signs.

    Returns
    -------
    x, y, z, accepted : (N, n), (N, n_eq), (N, n_in), (N,) bool
    """
    N, n = x.shape
    P = _broadcast(P, N, 3)
    A = _broadcast(A, N, 3)
    C = _broadcast(C, N, 3)
    q = _broadcast(q, N, 2)
    b = _broadcast(b, N, 2)
    l = _broadcast(l, N, 2)
    u = _broadcast(u, N, 2)
    me = A.shape[1]
    upper, lower, _ = active_set(C, x, z, l, u, tol)
    act = upper | lower
    bound = np.where(upper, u, np.where(lower, l, 0.0))
    idx, C_sel, act_sel, (bound_sel,) = _compact(C, act, bound)
    K = kkt_matrix(P, A, C_sel, act_sel)
    rhs = np.concatenate([-q, b, bound_sel], axis=1)[..., None]
    sol, singular, _ = _solve_stack(K, rhs)
    sol = sol[..., 0]
    xp, yp = sol[:, :n], sol[:, n : n + me]
    zp = _scatter(sol[:, n + me :] * act_sel, idx, C.shape[1])
    Cx = np.einsum("kmn,kn->km", C, xp)
    feas_tol = 1e-9 * (1 + np.abs(sol).max(axis=1, initial=0.0))
    ok = ~singular & np.isfinite(sol).all(axis=1)
    ok &= np.all(Cx <= u + feas_tol[:, None], axis=1) & np.all(Cx >= l - feas_tol[:, None], axis=1)
    ok &= np.all(np.where(upper, zp >= -feas_tol[:, None], True), axis=1)
    ok &= np.all(np.where(lower, zp <= feas_tol[:, None], True), axis=1)
    return xp, yp, zp, ok
