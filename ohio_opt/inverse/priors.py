"""Goal priors, the noise weighting, and the Laplace uncertainty of the recovered goals.

``prior_terms`` validates a prior ``|W (g - g0)|^2``; ``prior_converged`` is
``InverseResult.converged`` under it (a stationary point of the regularised problem counts);
``whitener`` turns a target covariance into the weighting of the fit; ``goal_uncertainty``
gives ``goal_std`` / ``goal_covariance`` / ``noise_variance`` / ``residual_dof``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .._validation import as_real_array
from ..errors import InputError
from .contract import Batch
from .identifiability import RANK_RTOL

__all__ = ["prior_terms", "prior_converged", "whitener", "goal_uncertainty"]


def whitener(covariance: Any, n: int) -> np.ndarray | None:
    """``L^T`` with ``L L^T = covariance^{-1}``, so ``|L^T r|^2`` is the weighted cost."""
    if covariance is None:
        return None
    cov = as_real_array(covariance, "covariance", expected="matrix")
    if cov.ndim == 1:
        cov = np.diag(cov)
    if cov.shape != (n, n) or not np.all(np.isfinite(cov)):
        raise InputError(
            f"covariance must be a finite ({n}, {n}) matrix or a length-{n} diagonal, "
            f"got shape {cov.shape}."
        )
    if not np.allclose(cov, cov.T, atol=1e-12 * max(1.0, float(np.abs(cov).max()))):
        raise InputError("covariance must be symmetric.")
    try:
        L = np.linalg.cholesky(np.linalg.inv(cov))
    except np.linalg.LinAlgError as err:
        raise InputError("covariance must be positive definite.") from err
    return np.ascontiguousarray(L.T)


def prior_terms(prior: Any, prior_weight: Any, n: int, nu: int
                ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Validated ``(g0 (n, nu), W (nu, nu))`` of a goal prior ``|W (g - g0)|^2``.

    ``prior`` is ``(n, nu)`` or ``(nu,)`` (one prior goal for every transition);
    ``prior_weight`` a scalar (``w I``), a ``(nu,)`` diagonal or a ``(nu, nu)`` matrix,
    default 1. Both None: no prior. Refuses a weight without a prior, wrong shapes,
    non-finite values and negative scalar or diagonal weights (``InputError``).
    """
    if prior is None:
        if prior_weight is not None:
            raise InputError(
                "prior_weight was given without prior; pass prior=(N, n_goal) or (n_goal,) "
                "prior goals as well, or drop prior_weight."
            )
        return None, None
    g0 = as_real_array(prior, "prior", expected=f"array of shape (N, {nu}) or ({nu},)")
    if g0.ndim == 1 and g0.shape == (nu,):
        g0 = np.broadcast_to(g0, (n, nu))
    if g0.shape != (n, nu):
        raise InputError(
            f"prior must have shape ({n}, {nu}) (one prior goal per transition) or ({nu},) "
            f"(the same for all), got {g0.shape}."
        )
    if not np.all(np.isfinite(g0)):
        row = int(np.argwhere(~np.isfinite(g0))[0][0])
        raise InputError(
            f"prior contains non-finite values (first in row {row}); give a finite prior "
            f"goal for every transition."
        )
    w = 1.0 if prior_weight is None else prior_weight
    W = as_real_array(w, "prior_weight", expected=f"scalar, ({nu},) or ({nu}, {nu}) array")
    if not np.all(np.isfinite(W)):
        raise InputError("prior_weight must be finite.")
    if W.ndim == 0 or W.shape == (nu,):
        if np.any(W < 0):
            raise InputError(
                f"prior_weight must be >= 0 (a scalar or a diagonal), got {w!r}; the "
                f"penalty is |W (g - g0)|^2."
            )
        W = np.diag(np.broadcast_to(W, (nu,)).astype(float))
    elif W.shape != (nu, nu):
        raise InputError(
            f"prior_weight must be a scalar, a length-{nu} diagonal or a ({nu}, {nu}) matrix, "
            f"got shape {W.shape}."
        )
    return np.ascontiguousarray(g0, dtype=float), np.ascontiguousarray(W, dtype=float)


def prior_converged(
    batch: Batch,
    goals: np.ndarray,
    J: np.ndarray,
    r_w: np.ndarray,
    residual: np.ndarray,
    tol: np.ndarray,
    rank: np.ndarray,
    extra: np.ndarray | None = None,
) -> np.ndarray:
    """``InverseResult.converged``, with the regularised-problem rule under a prior.

    ``J`` ``(N or 1, ny, nu)`` and ``r_w`` ``(N, ny)`` are the whitened Jacobian and
    residual at ``goals``, ``residual`` the data residual and ``tol`` its per-transition
    tolerance; ``extra`` an added ``(nu, nu)`` precision (a ridge, toward zero).
    """
    ok = np.isfinite(goals).all(axis=1) & (residual <= tol)
    pr = batch.prior_residual(goals)
    if pr is None or batch.prior_weight is None:
        return ok
    W = batch.prior_weight
    grad = np.einsum("nji,nj->ni", np.broadcast_to(J, (goals.shape[0], *J.shape[1:])), r_w)
    grad = grad + pr @ W
    jn = np.linalg.norm(J.reshape(J.shape[0], -1), axis=1)
    scale = jn + np.linalg.norm(W)
    if extra is not None:
        grad = grad + goals @ extra.T
        scale = scale + np.linalg.norm(extra)
    stationary = np.linalg.norm(grad, axis=1) <= tol * scale
    stationary &= np.isfinite(grad).all(axis=1)
    return ok | (stationary & (np.asarray(rank) > 0) & np.isfinite(goals).all(axis=1))


def goal_uncertainty(
    batch: Batch,
    J: np.ndarray,
    residual: np.ndarray,
    whitened: bool,
    extra: np.ndarray | None = None,
    pool: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]:
    """Laplace covariance of the recovered goals: ``sigma^2 (J^T J + W^T W + extra)^{-1}``.

    ``J`` is the whitened ``(N, ny, nu)`` Jacobian at the goals (or ``(1, ny, nu)``
    shared by all), ``residual`` the ``(N,)`` data residual, ``whitened`` whether the
    method weights the fit by a given target covariance (then ``sigma^2 = 1``), ``extra``
    an added precision, ``(nu, nu)`` or one per transition ``(N, nu, nu)`` (a ridge, a
    temporal prior), ``pool`` the ``(N,)`` rows whose residuals enter the pooled noise
    estimate (default every finite one; the numerical methods pass the converged ones).
    Returns ``(std (N, nu), covariance or None,
    noise_variance (N,), residual_dof (N,))`` as documented on ``InverseResult``.
    """
    n = int(residual.shape[0])
    J = np.asarray(J, dtype=float)
    nu = J.shape[2]
    ny = J.shape[1]
    if extra is not None and extra.ndim == 3 and J.shape[0] != extra.shape[0]:
        J = np.broadcast_to(J, (extra.shape[0], ny, nu))
    rows = [np.nan_to_num(J, nan=0.0, posinf=0.0, neginf=0.0)]
    if batch.prior_weight is not None:
        rows.append(np.broadcast_to(batch.prior_weight, (J.shape[0], nu, nu)))
    if extra is not None:
        # A precision P = R^T R enters as the rows R (its symmetric square root).
        vals, vecs = np.linalg.eigh(extra)
        root = (vecs * np.sqrt(np.maximum(vals, 0.0))[..., None, :]) @ np.swapaxes(
            vecs, -1, -2)
        rows.append(np.broadcast_to(root, (J.shape[0], nu, nu)))
    stacked = np.concatenate(rows, axis=1) if len(rows) > 1 else rows[0]
    if J.shape[0] == 0 or nu == 0:
        empty = np.zeros((n, nu))
        return (empty, np.zeros((n, nu, nu)) if batch.return_covariance else None,
                np.full(n, np.nan), np.zeros(n))
    _, sv, vt = np.linalg.svd(stacked, full_matrices=False)
    top = sv[:, :1]
    good = sv > RANK_RTOL * np.maximum(top, 1e-300)
    inv_sq = np.where(good, 1.0 / np.where(good, sv, 1.0) ** 2, 0.0)  # (K, nu)
    V = np.swapaxes(vt, 1, 2)  # columns are the right singular vectors
    # Components with weight on an undetermined direction have infinite variance.
    free = np.einsum("kjm,km->kj", V * V, (~good).astype(float)) > 1e-12
    C = np.einsum("kjm,km,klm->kjl", V, inv_sq, V)
    JtJ = np.swapaxes(rows[0], 1, 2) @ rows[0]
    dof = ny - np.einsum("kjl,kjl->k", C, JtJ)
    dof = np.maximum(dof, 0.0)
    shared = J.shape[0] == 1 and n != 1  # one map for the whole batch: broadcast views
    if shared:
        dof = np.broadcast_to(dof, (n,))
    if batch.noise_variance is not None:
        sigma2 = float(batch.noise_variance)
    elif whitened:
        sigma2 = 1.0
    else:
        fin = np.isfinite(residual)
        if pool is not None and np.any(fin & pool):
            fin = fin & np.asarray(pool, dtype=bool)
        denom = float(np.sum(dof[fin]))
        sigma2 = (float(np.sum(residual[fin] ** 2)) / denom
                  if denom > 1e-9 * max(1, n) else float("nan"))
    var = sigma2 * np.einsum("nii->ni", C)
    std = np.where(free, np.inf, np.sqrt(np.maximum(var, 0.0)))
    cov = None
    if batch.return_covariance:
        cov = sigma2 * np.array(C, dtype=float)
        cov = np.where(free[:, :, None] | free[:, None, :], 0.0, cov)
        idx = np.arange(nu)
        cov[:, idx, idx] = np.where(free, np.inf, cov[:, idx, idx])
    if shared:
        std = np.broadcast_to(std, (n, nu))
        cov = None if cov is None else np.broadcast_to(cov, (n, nu, nu))
    return std, cov, np.broadcast_to(np.float64(sigma2), (n,)), dof
