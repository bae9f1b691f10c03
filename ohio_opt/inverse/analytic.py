"""Closed-form inverses of maps that are affine in the goal.

When ``y = M(z, p) u + c(z, p)``, the least-squares goal is the Moore-Penrose solution
``u = (L^T M)^+ L^T (y - c)`` with ``L L^T = Sigma^{-1}`` for a noise covariance ``Sigma``
(identity by default); among all goals that fit equally well it is the one of least norm.
A ridge ``lambda`` gives ``u = (M^T W M + lambda I)^{-1} M^T W (y - c)`` instead.

"Regularised analytic" follows the paper's research code: no explicit penalty, only Adam
(lr 0.01, at most 1000 steps) on the analytic least-squares objective started from the
observed target, stopped early when the loss stalls; early stopping is the regulariser.

For a time-invariant map (constant ``M``, ``c = Phi z + c0``) everything is one matrix
product over the batch; otherwise ``M`` and ``c`` are evaluated per transition by a
mapped CasADi function and solved with batched SVDs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validation import real
from .adam import AdamFields, batched_adam
from .contract import Batch, InverseMethod, MethodSettings, initial_goals, tolerance_of
from .identifiability import jacobian_rank, stationary_converged
from .priors import goal_uncertainty, prior_converged, whitener
from .result import InverseResult

__all__ = ["Analytic", "RegularisedAnalytic", "AnalyticSettings", "RegularisedAnalyticSettings"]

# Singular values below this fraction of the largest are treated as zero by the pseudo-inverse.
PINV_RCOND = 1e-12


@dataclass(frozen=True)
class AnalyticSettings(MethodSettings):
    """Settings of the analytic (Moore-Penrose) inverse."""

    covariance: Any = None
    """Noise covariance of the target, ``(ny, ny)`` or its diagonal; weights the fit."""
    ridge: float = 0.0
    """Tikhonov weight ``lambda >= 0`` on ``|u|^2``; 0 gives the minimum-norm solution."""
    tolerance: float = 1e-6
    """A goal counts as converged when its residual is below ``tolerance * (1 + |y|)``, or
    (no prior, no ridge) when noise keeps it above that and the least-squares goal is
    consistent with the batch's noise level (see ``InverseResult.converged``)."""

    def validate(self) -> None:
        real(self.ridge, "ridge", minimum=0.0, strict=False)
        real(self.tolerance, "tolerance", minimum=0.0)


def _affine_parts(fmap: Any, batch: Batch) -> tuple[np.ndarray, np.ndarray]:
    """Per-transition ``M (N, ny, nu)`` and ``c (N, ny)``."""
    M_cols, c_cols = fmap.affine_parts(batch.z, *batch.p)
    n, ny, nu = batch.n, fmap.n_target, fmap.n_goal
    M = M_cols.reshape(ny, n, nu).transpose(1, 0, 2)
    return M, c_cols.T


def _weighted_rank(M: np.ndarray, Lt: np.ndarray | None) -> np.ndarray:
    """Rank of each ``(ny, nu)`` matrix of ``M``, whitened by ``Lt`` as the fit is."""
    return jacobian_rank(M if Lt is None else np.einsum("ij,njk->nik", Lt, M))


class Analytic(InverseMethod):
    """Moore-Penrose (optionally weighted or ridge-regularised) inverse of an affine map."""

    name = "analytic"
    Settings = AnalyticSettings

    auto = True

    @classmethod
    def check(cls, fmap: Any) -> str | None:
        if getattr(fmap, "is_affine", False):
            return None
        return (
            "the map from the goal to the target is not affine in the goal (the controller "
            "or the dynamics are nonlinear in it), so no closed form exists; use "
            "method='gauss_newton', 'adam' or 'cem'"
        )

    def __init__(self, fmap: Any, settings: AnalyticSettings) -> None:
        super().__init__(fmap, settings)
        self.Lt = whitener(settings.covariance, fmap.n_target)
        const = fmap.constant_affine
        self._operator: np.ndarray | None = None
        self._rank: int | None = None
        self._prior_cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        if const is not None:
            self._operator = self._solve_operator(const[0][None])[0]
            # The same map for every transition: its rank is computed once.
            self._rank = int(_weighted_rank(const[0][None], self.Lt)[0])

    def _solve_operator(self, M: np.ndarray) -> np.ndarray:
        """``(N, nu, ny)`` linear operators mapping ``y - c`` to the goal."""
        W_half = self.Lt
        Mw = M if W_half is None else np.einsum("ij,njk->nik", W_half, M)
        ridge = self.settings.ridge
        if ridge > 0:
            nu = M.shape[2]
            H = np.einsum("nji,njk->nik", Mw, Mw) + ridge * np.eye(nu)
            rhs = np.swapaxes(Mw, 1, 2)
            op = np.linalg.solve(H, rhs)
        else:
            op = np.linalg.pinv(Mw, rcond=PINV_RCOND)
        return op if W_half is None else np.einsum("nij,jk->nik", op, W_half)

    def _prior_operators(self, M: np.ndarray, W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(N, nu, ny)`` and ``(N, nu, nu)`` operators of the goal under a prior.

        The goal minimising ``|L^T (M u + c - y)|^2 + ridge |u|^2 + |W (u - g0)|^2`` is the
        least-squares solution of the stacked system ``[L^T M; sqrt(ridge) I; W] u =
        [L^T (y - c); 0; W g0]``, so ``u = D (y - c) + P g0``. The Moore-Penrose solution
        of the stack keeps this continuous as ``W -> 0`` (today's least-norm goal).
        """
        k, ny, nu = M.shape
        Mw = M if self.Lt is None else np.einsum("ij,njk->nik", self.Lt, M)
        blocks = [Mw]
        if self.settings.ridge > 0:
            blocks.append(np.broadcast_to(np.sqrt(self.settings.ridge) * np.eye(nu),
                                          (k, nu, nu)))
        blocks.append(np.broadcast_to(W, (k, nu, nu)))
        P = np.linalg.pinv(np.concatenate(blocks, axis=1), rcond=PINV_RCOND)
        data = P[:, :, :ny]
        if self.Lt is not None:
            data = data @ self.Lt
        return data, P[:, :, -nu:] @ W

    def _constant_prior_operators(self, M: np.ndarray, W: np.ndarray
                                  ) -> tuple[np.ndarray, np.ndarray]:
        """The prior operators of a constant map, computed once per weight."""
        key = W.tobytes()
        ops = self._prior_cache.get(key)
        if ops is None:
            d, p = self._prior_operators(M[None], W)
            ops = (d[0], p[0])
            if len(self._prior_cache) >= 8:
                self._prior_cache.clear()
            self._prior_cache[key] = ops
        return ops

    def solve(self, batch: Batch) -> InverseResult:
        n = batch.n
        y = batch.y.T
        const = self.fmap.constant_affine
        W = batch.prior_weight
        g0 = batch.prior
        if const is not None and self._operator is not None:
            M, Phi, c0 = const
            offset = batch.z.T @ Phi.T + c0
            if g0 is not None and W is not None:
                D, P = self._constant_prior_operators(M, W)
                goals = (y - offset) @ D.T + g0 @ P.T
            else:
                goals = (y - offset) @ self._operator.T
            pred = goals @ M.T + offset
            rank = np.full(n, self._rank, dtype=int)
            J = M[None]
        else:
            Mb, c = _affine_parts(self.fmap, batch)
            if g0 is not None and W is not None:
                D, P = self._prior_operators(Mb, W)
                goals = np.einsum("nij,nj->ni", D, y - c) + np.einsum("nij,nj->ni", P, g0)
            else:
                op = self._solve_operator(Mb)
                goals = np.einsum("nij,nj->ni", op, y - c)
            pred = np.einsum("nij,nj->ni", Mb, goals) + c
            rank = _weighted_rank(Mb, self.Lt)
            J = Mb
        residual = np.linalg.norm(pred - y, axis=1)
        ok = np.isfinite(goals).all(axis=1)
        Jw = J if self.Lt is None else np.einsum("ij,njk->nik", self.Lt, J)
        r_w = (pred - y) if self.Lt is None else (pred - y) @ self.Lt.T
        ridge = self.settings.ridge
        extra = ridge * np.eye(self.fmap.n_goal) if ridge > 0 else None
        tol = tolerance_of(batch, self.settings.tolerance)
        converged = prior_converged(batch, goals, Jw, r_w, residual, tol, rank, extra)
        if g0 is None and extra is None:
            # Noise the goal cannot remove: the least-squares goal is stationary.
            converged |= ok & stationary_converged(Jw, r_w, converged, rank,
                                                   self.settings.tolerance)
        residual = np.where(ok, residual, np.inf)
        return self.result(goals, residual, converged, rank=rank,
                           uncertainty=goal_uncertainty(batch, Jw, residual,
                                                        self.Lt is not None, extra,
                                                        pool=converged))


@dataclass(frozen=True)
class RegularisedAnalyticSettings(AdamFields):
    """Settings of the paper's early-stopped "regularised analytic" inverse: Adam's
    (``AdamFields``: lr 0.01, at most 1000 steps, the research code's values)."""


class RegularisedAnalytic(InverseMethod):
    """Early-stopped Adam on the analytic least-squares objective (the paper's variant)."""

    name = "regularised_analytic"
    Settings = RegularisedAnalyticSettings

    @classmethod
    def check(cls, fmap: Any) -> str | None:
        return Analytic.check(fmap)

    def __init__(self, fmap: Any, settings: RegularisedAnalyticSettings) -> None:
        super().__init__(fmap, settings)
        self.Lt = whitener(settings.covariance, fmap.n_target)

    def solve(self, batch: Batch) -> InverseResult:
        fmap, s = self.fmap, self.settings
        const = fmap.constant_affine
        if const is not None:
            M = np.broadcast_to(const[0], (batch.n, *const[0].shape))
            c = batch.z.T @ const[1].T + const[2]
            rank = np.full(batch.n, _weighted_rank(const[0][None], self.Lt)[0], dtype=int)
        else:
            M, c = _affine_parts(fmap, batch)
            rank = _weighted_rank(M, self.Lt)
        y = batch.y.T
        W = None if self.Lt is None else self.Lt.T @ self.Lt
        ny = fmap.n_target

        def grad_and_loss(u: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            r = np.einsum("nij,nj->ni", M[rows], u) + c[rows] - y[rows]
            wr = r if W is None else r @ W
            # Mean squared error, as torch's MSELoss in the research code.
            loss = np.einsum("ni,ni->n", r, wr) / ny
            grad = 2.0 / ny * np.einsum("nij,ni->nj", M[rows], wr)
            pr = batch.prior_residual(u, rows)
            if pr is not None and batch.prior_weight is not None:
                # The prior term |W (u - g0)|^2 on the same (mean) scale as the fit.
                loss = loss + np.einsum("ni,ni->n", pr, pr) / ny
                grad = grad + 2.0 / ny * pr @ batch.prior_weight
            return grad, loss

        u0 = initial_goals(s.init, batch, fmap, np.full(fmap.n_goal, -np.inf), np.full(
            fmap.n_goal, np.inf))
        goals, iters = batched_adam(grad_and_loss, u0, s)
        pred = np.einsum("nij,nj->ni", M, goals) + c
        residual = np.linalg.norm(pred - y, axis=1)
        Jw = M if self.Lt is None else np.einsum("ij,njk->nik", self.Lt, M)
        r_w = (pred - y) if self.Lt is None else (pred - y) @ self.Lt.T
        tol = tolerance_of(batch, s.tolerance)
        return self.result(goals, residual,
                           prior_converged(batch, goals, Jw, r_w, residual, tol, rank),
                           iterations=iters, rank=rank,
                           uncertainty=goal_uncertainty(batch, Jw, residual,
                                                        self.Lt is not None))
