"""The trajectory-level inverse: the windows of one episode solved jointly.

Consecutive windows of an episode are coupled by a smoothness prior, and all goals of a
batch minimise together

    sum_k |L^T (f_k(g_k) - y_k)|^2 + |W (g_k - g0_k)|^2 + lambda sum_{k linked to k-1}
    |g_k - g_{k-1}|^2,

where ``link[k]`` says that window ``k`` follows window ``k - 1`` in the same episode. The
normal equations are block tridiagonal (blocks of the goal's width), so every episode of
the batch is solved at once by one banded Cholesky factorisation
(``scipy.linalg.solveh_banded``) of the whole stacked system, episodes being independent
blocks of it:

- maps affine in the goal (``analytic``): one banded solve, exact;
- nonlinear maps: Levenberg-Marquardt on the same structure (each iteration one batched
  Jacobian evaluation and one banded solve; damping adapted per episode, a step kept for
  the episodes whose joint objective it lowers), started from the per-window goals.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.linalg import solveh_banded

from ..errors import MethodNotApplicableError
from .contract import Batch, InverseMethod, goal_box, tolerance_of
from .identifiability import jacobian_rank
from .numerical import DAMPING_DECREASE, DAMPING_INCREASE, DAMPING_MAX, _Evaluator
from .priors import goal_uncertainty, whitener
from .result import InverseResult

__all__ = ["solve_joint", "block_tridiagonal_solve", "marginal_precision"]

# Relative jitter on the diagonal: keeps the factorisation defined where neither the data,
# a prior nor a neighbour determine a direction (it then tends to the least-norm goal).
_JITTER = 1e-12


def block_tridiagonal_solve(D: np.ndarray, link: np.ndarray, lam: float, rhs: np.ndarray
                            ) -> np.ndarray:
    """Solve ``A g = rhs`` for the symmetric block-tridiagonal ``A`` of the joint problem.

    ``D`` ``(N, nu, nu)`` are the diagonal blocks (the temporal term included), ``link``
    ``(N,)`` marks the rows whose off-diagonal block with the previous row is ``-lam I``,
    ``rhs`` is ``(N, nu)``. One banded Cholesky solve of bandwidth ``2 nu - 1``.
    """
    n, nu = rhs.shape
    if n == 0:
        return np.zeros((0, nu))
    bw = 2 * nu - 1 if n > 1 else nu - 1
    ab = np.zeros((bw + 1, n * nu))
    base = np.arange(n) * nu
    for a in range(nu):
        for b in range(a + 1):
            ab[a - b, base + b] = D[:, a, b]
    if n > 1 and lam > 0:
        # A[(k+1) nu + a, k nu + a] = -lam where row k+1 follows row k: band offset nu.
        nxt = np.flatnonzero(link[1:])
        for a in range(nu):
            ab[nu, base[nxt] + a] = -lam
    x = solveh_banded(ab, rhs.reshape(-1), lower=True, check_finite=False)
    return np.asarray(x).reshape(n, nu)


def marginal_precision(D: np.ndarray, link: np.ndarray, lam: float) -> np.ndarray:
    """Precision of each goal's marginal under the joint Gaussian ``N(., A^-1)``.

    ``A`` is the block-tridiagonal matrix of ``block_tridiagonal_solve`` (diagonal blocks
    ``D``, ``-lam I`` between linked rows). Along each chain, the messages from the left,
    ``S_k = D_k - lam^2 S_{k-1}^-1``, and from the right, ``T_k = D_k - lam^2 T_{k+1}^-1``,
    give ``((A^-1)_kk)^-1 = S_k + T_k - D_k``. The loop runs over the position within an
    episode, every episode at once.
    """
    n = D.shape[0]
    if n == 0 or lam == 0:
        return np.array(D, dtype=float)
    idx = np.arange(n)
    first = np.maximum.accumulate(np.where(~link, idx, 0))
    nxt_link = np.zeros(n, dtype=bool)
    nxt_link[:-1] = link[1:]
    last = np.minimum.accumulate(np.where(~nxt_link, idx, n - 1)[::-1])[::-1]
    pos, rpos = idx - first, last - idx
    S = np.array(D, dtype=float)
    T = np.array(D, dtype=float)
    lam2 = lam * lam
    for p in range(1, int(pos.max()) + 1):
        rows = np.flatnonzero(pos == p)
        S[rows] = D[rows] - lam2 * np.linalg.inv(S[rows - 1])
    for p in range(1, int(rpos.max()) + 1):
        rows = np.flatnonzero(rpos == p)
        T[rows] = D[rows] - lam2 * np.linalg.inv(T[rows + 1])
    return S + T - D


def _laplacian(g: np.ndarray, link: np.ndarray) -> np.ndarray:
    """``(L g)_k = sum over linked neighbours j of (g_k - g_j)``."""
    out = np.zeros_like(g)
    if g.shape[0] > 1:
        d = np.where(link[1:, None], g[1:] - g[:-1], 0.0)
        out[1:] += d
        out[:-1] -= d
    return out


def _degree(link: np.ndarray) -> np.ndarray:
    deg = link.astype(float).copy()
    deg[:-1] += link[1:]
    return deg


def _episodes(link: np.ndarray) -> np.ndarray:
    """Episode index of each row (a new episode wherever ``link`` is False)."""
    return np.cumsum(~link) - 1


def _objective(r_w: np.ndarray, pr: np.ndarray | None, g: np.ndarray, link: np.ndarray,
               lam: float, ep: np.ndarray, n_ep: int) -> np.ndarray:
    """The joint objective of every episode."""
    row = np.sum(r_w * r_w, axis=1)
    if pr is not None:
        row = row + np.sum(pr * pr, axis=1)
    row = np.where(np.isfinite(row), row, np.inf)
    out = np.asarray(np.bincount(ep, weights=row, minlength=n_ep), dtype=float)
    if g.shape[0] > 1 and lam > 0:
        d = np.sum((g[1:] - g[:-1]) ** 2, axis=1) * link[1:]
        out += lam * np.bincount(ep[1:], weights=d, minlength=n_ep)
    return out


def solve_joint(
    impl: InverseMethod,
    batch: Batch,
    link: np.ndarray,
    lam: float,
    init: np.ndarray | None,
    max_iterations: int = 50,
) -> InverseResult:
    """Goals of every window of ``batch`` with the temporal prior ``lam`` (module doc).

    ``impl`` is the inverse's method: its forward map, target covariance, tolerance,
    ridge (analytic) and goal bounds (numerical) are used. ``init`` are the per-window
    goals that start the nonlinear iteration (required there). The result's
    ``goal_std`` is the Laplace standard deviation of each goal's marginal in the joint
    problem (``marginal_precision``), and ``residual_dof`` sums to the joint problem's
    ``n_target * N - tr(hat matrix)``.
    """
    if getattr(impl.fmap, "implicit", False) and impl.name == "dual_lp":
        raise MethodNotApplicableError(
            "temporal_prior needs a differentiable forward map; method='dual_lp' has none "
            "(its action is piecewise constant in the goal). Relabel without temporal_prior."
        )
    fmap = impl.fmap
    s = impl.settings
    n, nu = batch.n, fmap.n_goal
    Lt = whitener(getattr(s, "covariance", None), fmap.n_target)
    tol = tolerance_of(batch, s.tolerance)
    link = np.asarray(link, dtype=bool).copy()
    if n:
        link[0] = False
    deg = _degree(link)
    ridge = float(getattr(s, "ridge", 0.0) or 0.0)
    W = batch.prior_weight
    WtW = np.zeros((nu, nu)) if W is None else W.T @ W
    eye = np.eye(nu)
    base_prec = WtW + ridge * eye  # the prior's (and ridge's) precision, every row
    ep = _episodes(link) if n else np.zeros(0, dtype=int)
    n_ep = int(ep[-1]) + 1 if n else 0
    ev = _Evaluator(fmap, batch, Lt)
    lo, hi = goal_box(getattr(s, "lower", None), getattr(s, "upper", None), nu)
    bounded = bool(np.any(np.isfinite(lo)) or np.any(np.isfinite(hi)))
    iters = np.zeros(n, dtype=int)

    def prior_rhs() -> np.ndarray:
        return np.zeros((n, nu)) if batch.prior is None else batch.prior @ WtW.T

    if getattr(fmap, "is_affine", False) and not bounded:
        const = fmap.constant_affine
        y = batch.y.T
        if const is not None:
            M = const[0][None]
            c = batch.z.T @ const[1].T + const[2]
        else:
            from .analytic import _affine_parts

            M, c = _affine_parts(fmap, batch)
        Mw = M if Lt is None else np.einsum("ij,njk->nik", Lt, M)
        b = (y - c) if Lt is None else (y - c) @ Lt.T
        JtJ = np.swapaxes(Mw, 1, 2) @ Mw
        D = np.broadcast_to(JtJ + base_prec, (n, nu, nu)) + (lam * deg)[:, None, None] * eye
        scale = np.maximum(np.einsum("nii->n", D) / max(nu, 1), 1.0)
        D = D + (_JITTER * scale)[:, None, None] * eye
        rhs = np.einsum("nji,nj->ni", np.broadcast_to(Mw, (n, *Mw.shape[1:])), b) + prior_rhs()
        goals = block_tridiagonal_solve(D, link, lam, rhs)
        J = Mw
        pred = np.einsum("nij,nj->ni", np.broadcast_to(M, (n, *M.shape[1:])), goals) + c
        pred_res = np.linalg.norm(pred - y, axis=1)
        r_w = (pred - y) if Lt is None else (pred - y) @ Lt.T
    else:
        if init is None:
            raise MethodNotApplicableError(
                "the trajectory-level inverse of a nonlinear map starts from per-window "
                "goals; pass init= (relabel does this itself)."
            )
        goals = np.clip(np.asarray(init, dtype=float).copy(), lo, hi)
        goals = np.where(np.isfinite(goals), goals, 0.0)
        r_w, J = ev.residual_and_jacobian(goals)
        obj = _objective(r_w, batch.prior_residual(goals), goals, link, lam, ep, n_ep)
        mu = np.full(n_ep, float(getattr(s, "damping", 1e-3)))
        active = np.ones(n_ep, dtype=bool)
        for _ in range(max_iterations):
            if not active.any():
                break
            Jf = np.nan_to_num(J)
            JtJ = np.swapaxes(Jf, 1, 2) @ Jf
            pr = batch.prior_residual(goals)
            grad = np.einsum("nji,nj->ni", Jf, np.nan_to_num(r_w))
            if pr is not None and W is not None:
                grad = grad + pr @ W
            grad = grad + ridge * goals + lam * _laplacian(goals, link)
            H = JtJ + base_prec + (lam * deg)[:, None, None] * eye
            diag_scale = np.maximum(np.einsum("nii->n", H) / max(nu, 1), 1e-9)
            D = H + (mu[ep] * diag_scale)[:, None, None] * eye
            step = -block_tridiagonal_solve(D, link, lam, grad)
            step = np.where(active[ep][:, None], step, 0.0)
            trial = np.clip(goals + step, lo, hi)
            r_t, J_t = ev.residual_and_jacobian(trial)
            obj_t = _objective(r_t, batch.prior_residual(trial), trial, link, lam, ep, n_ep)
            accept = active & np.isfinite(obj_t) & (obj_t < obj)
            rows = accept[ep]
            goals[rows], r_w[rows], J[rows] = trial[rows], r_t[rows], J_t[rows]
            gain = np.where(accept, obj - obj_t, 0.0)
            obj = np.where(accept, obj_t, obj)
            iters[active[ep]] += 1
            mu = np.where(accept, np.maximum(mu * DAMPING_DECREASE, 1e-12),
                          mu * DAMPING_INCREASE)
            small = accept & (gain <= 1e-14 * (1.0 + obj))
            active &= ~small & (mu < DAMPING_MAX)
        pred_res = ev.raw_residual_norm(goals) if n else np.zeros(0)
        r_w = ev.residual(goals) if n else np.zeros((0, fmap.n_target))
    rank = (np.full(n, jacobian_rank(J)[0]) if J.shape[0] == 1 and n
            else jacobian_rank(np.broadcast_to(J, (n, *J.shape[1:]))))
    # Converged: the data fit within tolerance, or the joint objective stationary (and
    # the data acting on the goal there).
    Jb = np.broadcast_to(J, (n, *J.shape[1:]))
    grad = np.einsum("nji,nj->ni", Jb, r_w) + ridge * goals + lam * _laplacian(goals, link)
    pr = batch.prior_residual(goals)
    if pr is not None and W is not None:
        grad = grad + pr @ W
    scale = (np.linalg.norm(Jb.reshape(n, -1), axis=1) + np.linalg.norm(WtW) ** 0.5
             + ridge + lam * deg)
    stationary = np.linalg.norm(grad, axis=1) <= tol * scale
    finite = np.isfinite(goals).all(axis=1)
    converged = finite & ((pred_res <= tol) | (stationary & (rank > 0)))
    # The goals' marginal precision in the joint problem (the Laplace approximation at the
    # solution); what it adds to each window's own J^T J + W^T W enters as ``extra``.
    Jf = np.nan_to_num(np.broadcast_to(J, (n, *J.shape[1:])))
    JtJ = np.swapaxes(Jf, 1, 2) @ Jf
    D = JtJ + base_prec + (lam * deg)[:, None, None] * eye
    extra = marginal_precision(D, link, lam) - JtJ - WtW
    extra = (extra + np.swapaxes(extra, 1, 2)) / 2.0
    uncertainty = goal_uncertainty(batch, J, pred_res, Lt is not None, extra)
    return impl.result(goals, np.where(finite, pred_res, np.inf), converged,
                       iterations=iters, rank=rank, uncertainty=uncertainty)


def describe_temporal(lam: float, nonlinear: bool) -> dict[str, Any]:
    """The metadata record of a trajectory-level relabelling."""
    return {"temporal_prior": float(lam),
            "solver": "levenberg_marquardt_banded" if nonlinear else "banded_cholesky"}
