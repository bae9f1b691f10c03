"""Inverse linear programming for right-hand-side parameters (Chan et al. 2021; Chan and
Kaw 2020).

Forward problem, parameterised by ``u`` (the goal)::

    minimise    c^T x
    subject to  A_ub x <= b0_ub + B_ub u
                A_eq x  = b0_eq + B_eq u
                x >= 0

Given an observed solution ``x*`` (and per-observation ``c``, ``b0``), find ``u`` such that
``x*`` is feasible and optimal, minimising the absolute duality gap

    gap(u, lam, mu) = c^T x* + b(u)^T lam + b_eq(u)^T mu  >=  0

over dual-feasible ``(lam >= 0, mu)`` with ``c + A_ub^T lam + A_eq^T mu >= 0``. The gap is
zero exactly when ``x*`` is optimal for ``u``; it is returned as the residual.

Closed form (tight constraints). For feasible ``u`` the gap equals
``sum_j d_j x*_j + sum_r lam_r s_r(u)`` with slacks ``s(u) >= 0`` and reduced costs ``d``,
so making every constraint that ``u`` controls tight (``s_r = 0``) can only lower it. When
``B_c u = A_c x* - b0_c`` (the controlled rows) is solvable, ``u`` is its least-squares
solution, for the whole batch at once, and the minimal gap is that of the best dual
certificate. Most observations get it in closed form too: complementary slackness fixes
the support of the certificate (multipliers only on the tight rows ``T``, zero reduced
costs on the columns ``P`` where ``x* > 0``), so ``A_TP^T lam_T = -c_P`` determines it;
observations sharing ``(T, P)`` are solved together with one pseudo-inverse, and where
``lam >= 0`` and the reduced costs are ``>= 0`` the gap is ``x*^T rc + lam^T s = 0`` (up to
rounding). The rest (degenerate or non-optimal observations) get the LP over the duals,
which is the dual of the forward LP with right-hand side ``A x* + s(u)``: HiGHS solves
that forward LP for up to ``block_size`` observations at once, stacked block-diagonally
into one model, and its row duals are the certificate; ``gap = c^T x* - OPT``.

Residual. ``residual = primal_violation + gap / (1 + |c^T x*|)``: how far ``x*`` is from
being a solution the forward LP can return for ``u`` (0 exactly when it is). An
observation that breaks a row ``u`` does not control is infeasible for every ``u`` and
keeps the violation in its residual. ``residual = inf`` means the forward LP is unbounded
below under the observation's cost (no ``u`` makes any point optimal; status
``UNBOUNDED``).

General formulation. Otherwise (``u`` shared between rows, bounds on ``u``) the problem is
bilinear in ``(u, lam)``; it is solved by alternating two LPs (duals for fixed ``u``; ``u``
for fixed duals, keeping ``x*`` feasible), each with HiGHS. Every step lowers the gap; the
result is a partial optimum, flagged by ``method == "alternating_lp"``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from ._validation import as_batch, as_matrix, batch_size_of
from .batch_qp import group_rows
from .lp import LinearProgram
from .status import SolverInputError, Status

__all__ = ["InverseLP", "InverseLPSettings", "InverseLPResult"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class InverseLPSettings:
    """Settings of :class:`InverseLP`."""

    feasibility_tol: float = 1e-7
    """Largest constraint violation of ``x*`` still counted as feasible."""
    gap_tol: float = 1e-6
    """Duality gap (relative to ``1 + |c^T x*|``) below which ``x*`` counts as optimal."""
    max_alternations: int = 20
    """Iterations of the alternating-LP general formulation."""
    consistency_tol: float = 1e-8
    """Residual of the tight system ``B_c u = A_c x* - b0_c`` below which it is solvable."""
    certificate_tol: float = 1e-9
    """Tolerance (relative to ``1 + |c|``) of the closed-form dual certificate: sign of the
    multipliers and reduced costs, and residual of ``A_TP^T lam_T = -c_P``."""
    closed_form_certificate: bool = True
    """Look for closed-form dual certificates first; ``False`` sends every tight
    observation to the HiGHS LPs (the reference path)."""
    block_size: int = 256
    """Observations stacked into one HiGHS model where the certificate needs an LP."""


@dataclass
class InverseLPResult:
    """Recovered parameters for a batch of observations; leading dimension ``N``."""

    u: np.ndarray
    """``(N, k)`` recovered parameters (goals)."""
    residual: np.ndarray
    """``(N,)`` ``primal_violation + duality_gap / (1 + |c^T x*|)``: 0 when ``x*`` is
    optimal for ``u``; ``inf`` where the forward LP is unbounded under the observation's
    cost; NaN only for observations with non-finite data (``INVALID_INPUT``)."""
    duality_gap: np.ndarray
    """``(N,)`` absolute duality gap ``c^T x* - OPT(u)`` (``inf`` where unbounded)."""
    primal_violation: np.ndarray
    """``(N,)`` largest violation of the constraints (and ``x >= 0``) by ``x*`` at ``u``."""
    duals_ub: np.ndarray
    """``(N, m_ub)`` multipliers ``lam >= 0`` certifying optimality."""
    duals_eq: np.ndarray
    """``(N, m_eq)`` multipliers ``mu``."""
    reduced_costs: np.ndarray
    """``(N, n)`` reduced costs ``c + A_ub^T lam + A_eq^T mu``."""
    status: list[Status]
    """Per-observation outcome of the dual LP (``OPTIMAL`` when it solved)."""
    method: np.ndarray
    """``(N,)`` strings: ``"tight"`` or ``"alternating_lp"``."""
    certificate: np.ndarray
    """``(N,)`` strings: how the dual certificate was found, ``"closed_form"`` (grouped
    complementary-slackness solve) or ``"lp"`` (HiGHS)."""
    converged: np.ndarray
    """``(N,)`` bool: solved, feasible within tolerance and gap within tolerance."""


class InverseLP:
    """Inverse LP for right-hand-side parameters, shared structure, batched observations.

    Parameters
    ----------
    A_ub : matrix (m_ub, n)
        Inequality rows of the forward LP.
    B_ub : matrix (m_ub, k)
        How ``u`` enters their right-hand side.
    A_eq, B_eq : matrices (m_eq, n), (m_eq, k), optional
        Equality rows and their parameter matrix.
    u_lower, u_upper : array_like (k,), optional
        Bounds on ``u`` (they force the general formulation when the tight solution
        violates them).
    settings : InverseLPSettings, optional

    Examples
    --------
    >>> inv = InverseLP(A_ub=A, B_ub=B)                    # doctest: +SKIP
    >>> res = inv.solve(x_obs, c=c, b0_ub=b0)              # doctest: +SKIP
    >>> res.u, res.residual, res.converged                 # doctest: +SKIP
    """

    def __init__(
        self,
        A_ub: Any,
        B_ub: Any,
        A_eq: Any = None,
        B_eq: Any = None,
        u_lower: Any = None,
        u_upper: Any = None,
        settings: InverseLPSettings | None = None,
    ) -> None:
        self.A_ub = as_matrix(A_ub, "A_ub")
        self.n = self.A_ub.shape[1]
        self.B_ub = as_matrix(B_ub, "B_ub")
        self.k = self.B_ub.shape[1]
        if self.B_ub.shape[0] != self.A_ub.shape[0]:
            raise SolverInputError(
                f"B_ub has {self.B_ub.shape[0]} rows but A_ub has {self.A_ub.shape[0]}."
            )
        if (A_eq is None) != (B_eq is None):
            raise SolverInputError("give A_eq and B_eq together (B_eq may be zeros).")
        self.A_eq = as_matrix(A_eq, "A_eq") if A_eq is not None else sp.csr_matrix((0, self.n))
        self.B_eq = as_matrix(B_eq, "B_eq") if B_eq is not None else sp.csr_matrix((0, self.k))
        if self.A_eq.shape[1] != self.n or self.B_eq.shape != (self.A_eq.shape[0], self.k):
            raise SolverInputError(
                f"A_eq must be (m_eq, {self.n}) and B_eq (m_eq, {self.k}); got "
                f"{self.A_eq.shape} and {self.B_eq.shape}."
            )
        self.m_ub, self.m_eq = self.A_ub.shape[0], self.A_eq.shape[0]
        self.u_lower = None if u_lower is None else np.broadcast_to(
            np.asarray(u_lower, float), (self.k,)).copy()
        self.u_upper = None if u_upper is None else np.broadcast_to(
            np.asarray(u_upper, float), (self.k,)).copy()
        self.settings = settings or InverseLPSettings()
        # Controlled rows: those whose right-hand side depends on u.
        B_all = sp.vstack([self.B_ub, self.B_eq], format="csr")
        self._ctrl = np.flatnonzero(np.diff(B_all.indptr) > 0)
        self._B_c = B_all[self._ctrl].toarray()
        self._B_c_pinv = np.linalg.pinv(self._B_c) if self._ctrl.size else np.zeros((self.k, 0))
        self._A_all = sp.vstack([self.A_ub, self.A_eq], format="csr")
        self._B_all = B_all
        # The LP over the duals that minimises the gap for fixed u is the dual of the forward
        # LP with right-hand side A x* + s(u); solving that primal with HiGHS gives the same
        # value and its duals, and hot-starts well because only the right-hand side changes.
        self._primal = LinearProgram(
            c=np.zeros(self.n),
            A_ub=self.A_ub if self.m_ub else None,
            b_ub=np.zeros(self.m_ub) if self.m_ub else None,
            A_eq=self.A_eq if self.m_eq else None,
            b_eq=np.zeros(self.m_eq) if self.m_eq else None,
            lb=0.0,
        )
        self._goal_lp: LinearProgram | None = None

    def solve(
        self, x_obs: Any, *, c: Any, b0_ub: Any = None, b0_eq: Any = None
    ) -> InverseLPResult:
        """Recover ``u`` for each observed solution.

        Parameters
        ----------
        x_obs : (N, n) or (n,)
            Observed optimal solutions.
        c : (N, n) or (n,)
            Costs of the forward LP.
        b0_ub : (N, m_ub) or (m_ub,), optional (default 0)
        b0_eq : (N, m_eq) or (m_eq,), optional (default 0)

        Returns
        -------
        InverseLPResult
        """
        N = batch_size_of(x_obs=x_obs, c=c, b0_ub=b0_ub, b0_eq=b0_eq)
        X = as_batch(x_obs, "x_obs", self.n, N)
        Cb = np.broadcast_to(as_batch(c, "c", self.n, N), (N, self.n))
        b0u = np.zeros((N, self.m_ub)) if b0_ub is None else np.broadcast_to(
            as_batch(b0_ub, "b0_ub", self.m_ub, N), (N, self.m_ub))
        b0e = np.zeros((N, self.m_eq)) if b0_eq is None else np.broadcast_to(
            as_batch(b0_eq, "b0_eq", self.m_eq, N), (N, self.m_eq))
        X = np.broadcast_to(X, (N, self.n)).copy()
        b0 = np.concatenate([b0u, b0e], axis=1)
        bad = ~(np.isfinite(X).all(1) & np.isfinite(Cb).all(1) & np.isfinite(b0).all(1))
        X[bad] = 0.0
        Cb = np.where(bad[:, None], 0.0, Cb)
        b0 = np.where(bad[:, None], 0.0, b0)
        # Negative entries break x >= 0 for every u: they count in the violation, and the
        # gap is that of the nearest point of the orthant.
        Xg = np.maximum(X, 0.0)
        AX = (self._A_all @ Xg.T).T  # (N, m)
        # Closed form: make every controlled row tight.
        target = AX[:, self._ctrl] - b0[:, self._ctrl]
        U = target @ self._B_c_pinv.T
        tight_res = np.abs(U @ self._B_c.T - target).max(axis=1, initial=0.0)
        tol = self.settings.consistency_tol * (1 + np.abs(target).max(axis=1, initial=0.0))
        tight_ok = tight_res <= tol
        if self.u_lower is not None:
            tight_ok &= np.all(U >= self.u_lower - tol[:, None], axis=1)
        if self.u_upper is not None:
            tight_ok &= np.all(U <= self.u_upper + tol[:, None], axis=1)
        method = np.where(tight_ok, "tight", "alternating_lp").astype(object)
        gap = np.full(N, np.nan)
        lam = np.zeros((N, self.m_ub + self.m_eq))
        rc = np.zeros((N, self.n))
        status: list[Status] = [Status.NOT_SOLVED] * N
        certified = np.zeros(N, dtype=bool)
        if self.settings.closed_form_certificate:
            certified = self._certify(Xg, Cb, b0, AX, U, tight_ok & ~bad, gap, lam, rc)
        for i in np.flatnonzero(certified):
            status[i] = Status.OPTIMAL
        rest = np.flatnonzero(tight_ok & ~bad & ~certified)
        if rest.size:
            g_, l_, r_, st_ = self._dual_gap(Xg[rest], Cb[rest], b0[rest], AX[rest], U[rest])
            gap[rest], lam[rest], rc[rest] = g_, l_, r_
            for j, i in enumerate(rest):
                status[i] = st_[j]
        for i in np.flatnonzero(~tight_ok & ~bad):
            U[i], gap[i], lam[i], rc[i], status[i] = self._alternate(
                Xg[i], Cb[i], b0[i], AX[i])
        certificate = np.where(certified, "closed_form", "lp").astype(object)
        viol = self._violation(X, b0, (self._A_all @ X.T).T, U)
        scale = 1 + np.abs(np.einsum("ij,ij->i", Cb, Xg))
        unbounded = np.array([s in (Status.UNBOUNDED, Status.INFEASIBLE_OR_UNBOUNDED)
                              for s in status], dtype=bool)
        gap[unbounded] = np.inf
        for i in np.flatnonzero(bad):
            status[i] = Status.INVALID_INPUT
        U[bad] = np.nan
        gap[bad] = np.nan
        ok = np.array([s is Status.OPTIMAL for s in status], dtype=bool)
        # A gap that could not be computed (a failed LP) is unknown: never "reproducible".
        gap[~ok & ~bad & ~unbounded] = np.inf
        residual = viol + gap / scale
        converged = ok & (viol <= self.settings.feasibility_tol) & (
            gap <= self.settings.gap_tol * scale)
        n_fail = int((~converged).sum())
        if n_fail:
            logger.info("inverse LP: %d of %d observations not recovered", n_fail, N)
        return InverseLPResult(
            u=U,
            residual=residual,
            duality_gap=gap,
            primal_violation=viol,
            duals_ub=lam[:, : self.m_ub],
            duals_eq=lam[:, self.m_ub :],
            reduced_costs=rc,
            status=status,
            method=method,
            certificate=certificate,
            converged=converged,
        )

    def _certify(
        self, X: np.ndarray, Cb: np.ndarray, b0: np.ndarray, AX: np.ndarray, U: np.ndarray,
        rows: np.ndarray, gap: np.ndarray, lam: np.ndarray, rc: np.ndarray,
    ) -> np.ndarray:
        """Closed-form dual certificates, grouped by complementary-slackness pattern.

        For each observation in ``rows`` the certificate must put multipliers only on the
        rows tight at ``x*`` (every equality, the inequalities with zero slack) and have
        zero reduced cost where ``x* > 0``; observations with the same pattern share the
        pseudo-inverse of ``A_TP^T``. Fills ``gap``, ``lam``, ``rc`` where a certificate is
        found (``lam >= 0`` on inequalities, ``rc >= 0``, the system solved) and returns
        that mask.
        """
        N = X.shape[0]
        done = np.zeros(N, dtype=bool)
        idx = np.flatnonzero(rows)
        if idx.size == 0:
            return done
        m = self.m_ub + self.m_eq
        rhs = b0[idx] + (self._B_all @ U[idx].T).T
        slack = rhs - AX[idx]
        stol = 1e-9 * (1 + np.abs(rhs))
        tight = np.abs(slack) <= stol
        tight[:, self.m_ub :] = True
        xs = X[idx]
        pos = xs > 1e-9 * (1 + np.abs(xs).max(axis=1, keepdims=True))
        first, group = group_rows(np.concatenate([tight, pos], axis=1))
        A = self._A_all.toarray()
        is_ub = np.arange(m) < self.m_ub
        ctol = self.settings.certificate_tol
        # One pseudo-inverse per pattern, stacked: rows P and columns T of A^T, zero
        # elsewhere, so the masked system is M lam = -c_P with lam = 0 off T.
        Tg, Pg = tight[first], pos[first]
        Mg = A.T[None] * Pg[:, :, None] * Tg[:, None, :]
        pinv = np.linalg.pinv(Mg)  # (G, m, n)
        c = Cb[idx]
        lam_g = -np.einsum("imn,in->im", pinv[group], c * Pg[group])
        rc_g = c + lam_g @ A
        scale = 1 + np.abs(c).max(axis=1)
        okg = np.abs(np.where(pos, rc_g, 0.0)).max(axis=1, initial=0.0) <= ctol * scale
        okg &= rc_g.min(axis=1, initial=0.0) >= -ctol * scale
        okg &= np.where(is_ub, lam_g, 0.0).min(axis=1, initial=0.0) >= -ctol * scale
        sel = idx[okg]
        lam[sel] = np.where(is_ub, np.maximum(lam_g[okg], 0.0), lam_g[okg])
        rc[sel] = np.maximum(rc_g[okg], 0.0)
        gap[sel] = np.maximum(
            np.einsum("ij,ij->i", xs[okg], rc[sel])
            + np.einsum("ij,ij->i", lam[sel], np.maximum(slack[okg], 0.0)), 0.0)
        done[sel] = True
        return done

    def _violation(self, X: np.ndarray, b0: np.ndarray, AX: np.ndarray, U: np.ndarray
                   ) -> np.ndarray:
        rhs = b0 + (self._B_all @ U.T).T
        r = AX - rhs
        v_ub = np.clip(r[:, : self.m_ub], 0, None).max(axis=1, initial=0.0)
        v_eq = np.abs(r[:, self.m_ub :]).max(axis=1, initial=0.0)
        v_x = np.clip(-X, 0, None).max(axis=1, initial=0.0)
        return np.maximum(np.maximum(v_ub, v_eq), v_x)

    def _dual_gap(
        self, X: np.ndarray, Cb: np.ndarray, b0: np.ndarray, AX: np.ndarray, U: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[Status]]:
        """Minimal duality gap for fixed ``u`` by LPs.

        ``gap = c^T x* - min{c^T x : A_ub x <= A_ub x* + s(u), A_eq x = A_eq x*, x >= 0}``
        by strong duality; the multipliers of that LP are the optimal ``(lam, mu)``. Up to
        ``block_size`` observations are stacked block-diagonally into one HiGHS model; a
        block that is not optimal as a whole (one unbounded member makes it so) is
        re-solved one observation at a time, hot-started, to tell its members apart.
        """
        rhs = b0 + (self._B_all @ U.T).T
        slack = np.clip(rhs - AX, 0, None)
        tight_rhs = AX + slack
        N = X.shape[0]
        m = self.m_ub + self.m_eq
        lam = np.zeros((N, m))
        obj = np.full(N, np.nan)
        status: list[Status] = [Status.NOT_SOLVED] * N
        K = max(int(self.settings.block_size), 1)
        for lo in range(0, N, K):
            sl = slice(lo, min(lo + K, N))
            k = sl.stop - sl.start
            solved = False
            if k > 1:
                blk = LinearProgram(
                    c=Cb[sl].reshape(-1),
                    A_ub=sp.kron(sp.eye(k), self.A_ub, format="csr") if self.m_ub else None,
                    b_ub=tight_rhs[sl, : self.m_ub].reshape(-1) if self.m_ub else None,
                    A_eq=sp.kron(sp.eye(k), self.A_eq, format="csr") if self.m_eq else None,
                    b_eq=AX[sl, self.m_ub :].reshape(-1) if self.m_eq else None,
                    lb=0.0,
                )
                r = blk.solve()
                if r.status is Status.OPTIMAL and r.duals_ub is not None:
                    x = r.x.reshape(k, self.n)
                    obj[sl] = np.einsum("ij,ij->i", Cb[sl], x)
                    du = r.duals_ub.reshape(k, self.m_ub)
                    de = (r.duals_eq if r.duals_eq is not None else np.zeros(0)).reshape(
                        k, self.m_eq)
                    lam[sl] = -np.concatenate([du, de], axis=1)
                    status[sl] = [Status.OPTIMAL] * k
                    solved = True
            if not solved:
                batch = self._primal.solve_many(
                    c=Cb[sl],
                    b_ub=tight_rhs[sl, : self.m_ub] if self.m_ub else None,
                    b_eq=AX[sl, self.m_ub :] if self.m_eq else None,
                    basis=False,
                )
                lam[sl] = np.nan_to_num(np.concatenate(
                    [-batch.duals_ub, -batch.duals_eq], axis=1), nan=0.0)
                obj[sl] = batch.objective
                status[sl] = list(batch.status)
        gap = np.einsum("ij,ij->i", Cb, X) - obj
        rc = Cb + (self._A_all.T @ lam.T).T
        return np.maximum(gap, 0.0), lam, rc, status

    def _alternate(
        self, x: np.ndarray, c: np.ndarray, b0: np.ndarray, ax: np.ndarray
    ) -> tuple[np.ndarray, float, np.ndarray, np.ndarray, Status]:
        """General formulation: alternate the dual LP and the goal LP (see module doc)."""
        if self._goal_lp is None:
            # Goal LP over u: -B_ub u <= b0_ub - A_ub x*, B_eq u = A_eq x* - b0_eq.
            self._goal_lp = LinearProgram(
                c=np.zeros(self.k),
                A_ub=-self.B_ub,
                b_ub=np.zeros(self.m_ub),
                A_eq=self.B_eq if self.m_eq else None,
                b_eq=np.zeros(self.m_eq) if self.m_eq else None,
                lb=-np.inf if self.u_lower is None else self.u_lower,
                ub=np.inf if self.u_upper is None else self.u_upper,
            )
        glp = self._goal_lp
        b_ub = b0[: self.m_ub] - ax[: self.m_ub]
        b_eq = ax[self.m_ub :] - b0[self.m_ub :]
        # Start from the feasible u with the least total slack on the controlled rows.
        weights = np.ones(self.m_ub + self.m_eq)
        best: tuple[np.ndarray, float, np.ndarray, np.ndarray, Status] | None = None
        for _ in range(self.settings.max_alternations):
            cost_u = self._B_all[: self.m_ub].T @ weights[: self.m_ub]
            g = glp.solve(c=cost_u, b_ub=b_ub, b_eq=b_eq if self.m_eq else None)
            if g.status is not Status.OPTIMAL:
                u_ls = (ax - b0)[self._ctrl] @ self._B_c_pinv.T
                gap_i, lam_i, rc_i, st = self._dual_gap(
                    x[None], c[None], b0[None], ax[None], u_ls[None])
                return u_ls, float(gap_i[0]), lam_i[0], rc_i[0], (
                    Status.INFEASIBLE if g.status is Status.INFEASIBLE else g.status)
            u = g.x
            gap_i, lam_i, rc_i, st = self._dual_gap(x[None], c[None], b0[None], ax[None], u[None])
            cand = (u, float(gap_i[0]), lam_i[0], rc_i[0], st[0])
            if best is not None and cand[1] >= best[1] - 1e-12 * (1 + abs(best[1])):
                break
            best = cand
            weights = np.abs(lam_i[0]) + 1e-12
        if best is None:  # pragma: no cover - max_alternations >= 1
            raise SolverInputError("settings.max_alternations must be at least 1.")
        return best
