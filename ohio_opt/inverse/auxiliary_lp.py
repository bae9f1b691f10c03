"""Inverse LP for LP controllers with auxiliary decision variables (an LP MPC).

The LP decides ``x = (a, z)``: the applied action ``a``, which the data hold, and the
auxiliaries ``z`` (predicted states, the rest of the plan, epigraph variables), which
they do not. A goal ``u`` explains an observed ``a`` when some ``z`` makes ``(a, z)``
optimal for the LP under ``u``. With ``z`` known this is the inverse LP of
``ohio_opt.solvers.InverseLP`` on the full primal; with ``z`` unknown the duality gap

    gap(z, u, lam) = c^T (a, z) + b(u)^T lam      (lam dual feasible, (a, z) feasible at u)

is bilinear in ``(z, u)`` and ``lam``, and is minimised by alternating two batched steps:

1. for fixed ``z``, ``InverseLP`` on the full primal ``(a, z)`` gives ``u`` and the duals
   ``lam`` of the smallest gap (and the certificate);
2. for fixed ``lam``, the gap is linear in ``(z, u)``: one LP over ``(z, u)`` per
   transition (batched through ``LinearProgram.solve_many``) keeps ``(a, z)`` feasible at
   ``u`` and lowers the gap; it is bounded below by 0 (weak duality).

It starts from ``z = 0`` and stops per transition once converged, when the gap no longer
decreases, or after ``max_alternations`` rounds. The result is a certificate, not a
guess: ``converged`` means that ``(a, z)`` is feasible and optimal (gap within tolerance)
at the recovered goal, so the observed action is the action part of an optimal solution.
The alternation can stop at a partial optimum with a positive gap; such transitions are
flagged, never reported as recovered.

With a goal prior (``solve(..., prior=)``), the auxiliaries are held at the values that
certified each transition and the L1 prior of the plain inverse LP runs on the full
primal ``(a, z)``: the goal nearest the prior among those keeping ``(a, z)`` optimal.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..declarations.forward import LPForward, warn_failed_rows
from ..errors import InverseError
from .contract import Batch
from .identifiability import lp_auxiliary_rank
from .implicit import DualLPSettings, InverseLPMethod, lp_forward, lp_steps, with_ranges
from .problem import ImplicitMap, _index_of
from .result import InverseResult

__all__ = ["AuxiliaryDualLP"]


class AuxiliaryDualLP(InverseLPMethod):
    """``dual_lp`` for LPs whose decision vector has auxiliaries (see the module doc)."""

    auxiliaries = True

    def __init__(self, fmap: ImplicitMap, settings: DualLPSettings) -> None:
        super().__init__(fmap, settings)
        from ohio_opt.solvers import InverseLP, InverseLPSettings, LinearProgram

        policies = fmap.policies
        self._steps = lp_steps(policies)
        self._params = [list(p.params) for p in policies]
        self._na = [p.n_action for p in policies]
        self._nx = [p.n_decision for p in policies]
        n_dec = self._nx[0]
        if any(n != n_dec for n in self._nx):
            raise InverseError(
                "every step's LP must have the same decision width (action and auxiliaries)."
            )
        # The forward LPs over the full decision vector, whose solutions are cut to the action.
        self._forward_lps: dict[int, LPForward] = {}
        # Split-space layout (x = x+ - x- for free columns), step after step.
        obs_cols, aux_cols, blocks_ub, blocks_eq, bu, be = [], [], [], [], [], []
        free_cols = []  # split columns of free variables (no bound at 0)
        offset = 0
        for d, na in zip(self._steps, self._na, strict=True):
            free = np.flatnonzero(~d.nonneg)
            n_split = d.G.shape[1] + free.size
            observed = np.concatenate([np.arange(d.G.shape[1]) < na, free < na])
            obs_cols.append(offset + np.flatnonzero(observed))
            free_cols.append(np.concatenate([~d.nonneg, np.ones(free.size, dtype=bool)]))
            aux_cols.append(offset + np.flatnonzero(~observed))
            offset += n_split
            G, H = d.G[d.keep_rows], d.H[d.keep_rows]
            eq = d.is_eq[d.keep_rows]
            Gx = sp.hstack([G, -G[:, free]], format="csr")
            blocks_ub.append(Gx[~eq])
            blocks_eq.append(Gx[eq])
            bu.append(-H[~eq])
            be.append(-H[eq])
        self._obs = np.concatenate(obs_cols)
        self._aux = np.concatenate(aux_cols)
        self._aux_free = np.concatenate(free_cols)[self._aux]
        self._n_split = offset
        A_ub = sp.block_diag(blocks_ub, format="csr")
        A_eq = sp.block_diag(blocks_eq, format="csr")
        B_ub = sp.vstack(bu, format="csr")
        B_eq = sp.vstack(be, format="csr")
        self._A_ub, self._A_eq, self._B_ub, self._B_eq = A_ub, A_eq, B_ub, B_eq
        has_eq = A_eq.shape[0] > 0
        self._inverse = InverseLP(
            A_ub=A_ub, B_ub=B_ub, A_eq=A_eq if has_eq else None, B_eq=B_eq if has_eq else None,
            u_lower=settings.lower, u_upper=settings.upper,
            settings=InverseLPSettings(feasibility_tol=settings.feasibility_tol,
                                       gap_tol=settings.gap_tol,
                                       max_alternations=settings.max_alternations),
        )
        k = fmap.n_goal
        lower = np.full(k, -np.inf) if settings.lower is None else np.broadcast_to(
            np.asarray(settings.lower, float), (k,))
        upper = np.full(k, np.inf) if settings.upper is None else np.broadcast_to(
            np.asarray(settings.upper, float), (k,))
        # Step 2's LP over (z, u): A_z z - B u <= b0 - A_a a  (and the equalities).
        self._zu_lp = LinearProgram(
            c=np.zeros(self._aux.size + k),
            A_ub=sp.hstack([A_ub[:, self._aux], -B_ub], format="csr") if A_ub.shape[0]
            else None,
            b_ub=np.zeros(A_ub.shape[0]) if A_ub.shape[0] else None,
            A_eq=sp.hstack([A_eq[:, self._aux], -B_eq], format="csr") if has_eq else None,
            b_eq=np.zeros(A_eq.shape[0]) if has_eq else None,
            lb=np.concatenate([np.zeros(self._aux.size), lower]),
            ub=np.concatenate([np.full(self._aux.size, np.inf), upper]),
        )

    def forward(self, z: np.ndarray, u: np.ndarray, p: list[np.ndarray]) -> np.ndarray:
        """The applied actions ``(N, horizon * na)`` of the LPs' solutions under goals ``u``.

        The LP is solved over the full decision vector; infeasible or unbounded instances
        give NaN rows.
        """
        xs = lp_forward(self.fmap, self._steps, z, u, p, self._forward_lps)
        out = np.hstack([x[:, :na] for x, na in zip(xs, self._na, strict=True)])
        warn_failed_rows(out, "forward")
        return out

    def _split_data(self, batch: Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                   np.ndarray]:
        """Observed split-space values, costs and right-hand sides ``b0`` of the batch."""
        fm = self.fmap
        ns = fm.n_state
        obs, cs, b_ub, b_eq = [], [], [], []
        start = 0
        for t, d in enumerate(self._steps):
            na = self._na[t]
            z_t = batch.z[t * ns : (t + 1) * ns]
            p_t = [batch.p[_index_of(q, fm.layout.symbols)] for q in self._params[t]]
            c, e = d.c_and_e(z_t, *p_t)
            c, e = c.T, e.T
            a = batch.y[start : start + na].T
            start += na
            free = ~d.nonneg
            a_pos = np.where(d.nonneg[:na], a, np.maximum(a, 0))
            a_neg = np.maximum(-a[:, free[:na]], 0)
            obs.append(np.hstack([a_pos, a_neg]))
            cs.append(np.hstack([c, -c[:, free]]))
            e = e[:, d.keep_rows]
            eq = d.is_eq[d.keep_rows]
            b_ub.append(-e[:, ~eq])
            b_eq.append(-e[:, eq])
        return np.hstack(obs), np.hstack(cs), np.hstack(b_ub), np.hstack(b_eq)

    def solve(self, batch: Batch) -> InverseResult:
        from ohio_opt.solvers import Status

        s = self.settings
        A_obs, C, b0_ub, b0_eq = self._split_data(batch)
        N = batch.n
        has_eq = self._A_eq.shape[0] > 0
        Z = np.zeros((N, self._aux.size))
        X = np.zeros((N, self._n_split))
        X[:, self._obs] = A_obs
        best = X.copy()  # the primal of each transition's best goal so far
        goals = np.full((N, self.fmap.n_goal), np.nan)
        residual = np.full(N, np.inf)
        converged = np.zeros(N, dtype=bool)
        rounds = np.zeros(N, dtype=int)
        active = np.arange(N)
        rhs_ub = b0_ub - (self._A_ub[:, self._obs] @ A_obs.T).T
        rhs_eq = b0_eq - (self._A_eq[:, self._obs] @ A_obs.T).T
        for _ in range(max(1, s.max_alternations)):
            # Step 1: goals and duals for the current auxiliaries (the certificate).
            X[active[:, None], self._aux[None, :]] = Z[active]
            res = self._inverse.solve(X[active], c=C[active], b0_ub=b0_ub[active],
                                      b0_eq=b0_eq[active] if has_eq else None)
            rounds[active] += 1
            better = res.residual < residual[active]
            idx = active[better]
            goals[idx] = res.u[better]
            best[idx] = X[idx]
            residual[idx] = res.residual[better]
            converged[idx] = res.converged[better]
            # Stop where converged or no longer improving.
            keep = better & ~res.converged
            if not keep.any():
                break
            active, lam_ub, lam_eq = active[keep], res.duals_ub[keep], res.duals_eq[keep]
            # Step 2: for those duals, the gap is linear in (z, u): solve one LP each.
            cost_u = (self._B_ub.T @ lam_ub.T).T + (
                (self._B_eq.T @ lam_eq.T).T if has_eq else 0.0)
            cost = np.hstack([C[active][:, self._aux], cost_u])
            zu = self._zu_lp.solve_many(
                c=cost,
                b_ub=rhs_ub[active] if self._A_ub.shape[0] else None,
                b_eq=rhs_eq[active] if has_eq else None,
                basis=False,
            )
            ok = np.array([st is Status.OPTIMAL for st in zu.status], dtype=bool)
            if not ok.any():
                break
            active = active[ok]
            Z[active] = np.maximum(zu.x[ok, : self._aux.size], 0.0)
        if batch.prior is not None and batch.prior_weight is not None:
            # With the auxiliaries held at their completed values, the plain inverse LP's
            # L1 prior applies to the full primal.
            goals, residual, converged = self._l1_prior(
                batch.prior, batch.prior_weight, best, C, b0_ub, b0_eq, goals, residual,
                converged, None)
        rank = self._rank(best, goals, b0_ub)
        res = self.result(goals, residual, converged, iterations=rounds, rank=rank)
        if not s.goal_ranges:
            return res
        n_aux = self._aux.size
        c_aux = C[:, self._aux]
        c_obs = np.einsum("ij,ij->i", C[:, self._obs], A_obs)

        def restricted(rows: np.ndarray, U: np.ndarray) -> np.ndarray:
            # The observed action's best completion at U: the LP over the auxiliaries
            # with the goal fixed (its bounds pinned to U).
            sol = self._zu_lp.solve_many(
                c=np.hstack([c_aux[rows], np.zeros_like(U)]),
                b_ub=rhs_ub[rows] if self._A_ub.shape[0] else None,
                b_eq=rhs_eq[rows] if has_eq else None,
                lb=np.hstack([np.zeros((rows.size, n_aux)), U]),
                ub=np.hstack([np.full((rows.size, n_aux), np.inf), U]),
                basis=False,
            )
            ok = np.array([st is Status.OPTIMAL for st in sol.status], dtype=bool)
            return np.where(ok, c_obs[rows] + np.nan_to_num(sol.objective), np.inf)

        full = converged & (rank >= goals.shape[1])  # elsewhere the rank already tells
        return with_ranges(res, self.goal_ranges(batch, goals, full, restricted))

    def _rank(self, X: np.ndarray, goals: np.ndarray, b0_ub: np.ndarray) -> np.ndarray:
        """Identifiable rank of the goal with the auxiliaries unobserved (-1: no goal).

        Rows tight at ``(a, z)`` and the recovered goal (slack within ``feasibility_tol *
        (1 + |A x|)``, equalities always) and the auxiliaries free to move (free ones, and
        nonnegative ones above that tolerance) define the local problem; see
        ``lp_auxiliary_rank``.
        """
        n = X.shape[0]
        tol = self.settings.feasibility_tol
        ax = np.asarray(self._A_ub @ X.T).T.reshape(n, -1)
        u = np.nan_to_num(goals)
        slack = b0_ub + np.asarray(self._B_ub @ u.T).T.reshape(n, -1) - ax
        tight = np.hstack([slack <= tol * (1.0 + np.abs(ax)),
                           np.ones((n, self._A_eq.shape[0]), dtype=bool)])
        movable = self._aux_free[None, :] | (X[:, self._aux] > tol)
        A_aux = sp.vstack([self._A_ub[:, self._aux], self._A_eq[:, self._aux]], format="csr")
        B = sp.vstack([self._B_ub, self._B_eq], format="csr")
        rank = lp_auxiliary_rank(B, A_aux, tight, movable)
        return np.where(np.isfinite(goals).all(axis=1), rank, -1)
