"""Identifiability: how many directions of the goal the data determine, per transition.

``jacobian_rank`` (explicit policies and the KKT sensitivities), ``tight_constraint_rank``,
``lp_tight_rank`` and ``lp_auxiliary_rank`` (inverse LPs, from the constraints tight at the
observed action) fill ``InverseResult.rank``; ``stationary_converged`` tells a noisy but
solved least-squares fit from a wrong local minimum.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["RANK_RTOL", "NOISE_OUTLIER_RATIO", "jacobian_rank", "stationary_converged",
           "tight_constraint_rank", "lp_tight_rank", "lp_auxiliary_rank"]

# Singular values of the goal Jacobian at or below this fraction of its largest one count
# as zero when the numerical rank is taken (``InverseResult.rank``).
RANK_RTOL = 1e-10


def jacobian_rank(J: np.ndarray) -> np.ndarray:
    """Numerical rank of each ``(ny, nu)`` Jacobian in ``J`` of shape ``(N, ny, nu)``.

    Counts the singular values above ``RANK_RTOL`` times the largest of the same
    matrix (non-finite Jacobians give -1, "not computed").
    """
    J = np.asarray(J, dtype=float)
    n = J.shape[0]
    out = np.full(n, -1, dtype=int)
    if n == 0:
        return out
    if min(J.shape[1], J.shape[2]) == 0:
        out[:] = 0
        return out
    ok = np.isfinite(J).all(axis=(1, 2))
    if ok.any():
        sv = np.linalg.svd(J[ok], compute_uv=False)
        top = sv[:, :1]
        out[ok] = np.sum(sv > RANK_RTOL * top, axis=1) * (top[:, 0] > 0)
    return out


# A stationary goal whose squared residual per degree of freedom is above this multiple of
# the batch's median (over full-rank solutions) is a wrong local minimum, not noise: for one
# degree of freedom a chi-square beyond 25 medians (11.4 sigma^2) has probability 7e-4.
NOISE_OUTLIER_RATIO = 25.0


def stationary_converged(
    J: np.ndarray,
    r_w: np.ndarray,
    fit: np.ndarray,
    rank: np.ndarray,
    tolerance: float,
) -> np.ndarray:
    """Rows that solve the least-squares fit although noise keeps the residual above zero.

    ``J`` ``(N or 1, ny, nu)`` and ``r_w`` ``(N, ny)`` are the whitened Jacobian and
    residual at the goals, ``fit`` the rows whose residual is within the tolerance and
    ``rank`` the Jacobian's rank. A row is stationary when ``|J^T r| <= tolerance * |J|_F
    |r|`` with ``0 < rank < ny`` (residual degrees of freedom left for noise); it counts
    when ``|r|^2 / (ny - rank)`` is at most ``NOISE_OUTLIER_RATIO`` times the median of
    ``|r|^2 / max(ny - rank, 1)`` over the rows that fit and the full-rank stationary ones
    (over the stationary ones where there are none; see ``InverseResult.converged``).
    """
    n = int(r_w.shape[0])
    out = np.zeros(n, dtype=bool)
    if n == 0:
        return out
    J = np.broadcast_to(np.asarray(J, dtype=float), (n, *np.shape(J)[1:]))
    ny, nu = J.shape[1], J.shape[2]
    rank = np.asarray(rank)
    with np.errstate(invalid="ignore", over="ignore"):
        grad = np.linalg.norm(np.einsum("nji,nj->ni", J, r_w), axis=1)
        jn = np.linalg.norm(J.reshape(n, -1), axis=1)
        rn = np.linalg.norm(r_w, axis=1)
        dof = ny - rank
        finite = np.isfinite(grad) & np.isfinite(jn) & np.isfinite(rn)
        stationary = finite & (rank > 0) & (dof > 0) & (grad <= tolerance * jn * rn)
        ratio = rn * rn / np.maximum(dof, 1)
    # The noise level comes from the rows that fit (a batch that mostly fits is clean) and
    # the full-rank stationary ones; a rank-deficient row is judged against them.
    ref = (np.asarray(fit, dtype=bool) & finite) | (stationary & (rank == nu))
    if not ref.any():
        ref = stationary
    if not ref.any():
        return out
    level = float(np.median(ratio[ref]))
    return stationary & (ratio <= NOISE_OUTLIER_RATIO * level)


# Largest number of matrix entries one batched SVD of ``tight_constraint_rank`` holds.
_RANK_CHUNK_ENTRIES = 4_000_000


def tight_constraint_rank(B: Any, tight: np.ndarray) -> np.ndarray:
    """Rank of ``B`` restricted to each transition's tight rows.

    ``B`` is the ``(m, nu)`` matrix through which the goal enters the constraints'
    right-hand side (dense or scipy sparse), ``tight`` an ``(N, m)`` bool array of the
    constraints tight at each observed action (equalities always are). Transitions
    sharing a tight pattern share one SVD; rows of ``B`` that are zero are dropped first.
    Returns ``(N,)`` ints, with the same tolerance as ``jacobian_rank``.
    """
    Bd = B.toarray() if hasattr(B, "toarray") else np.asarray(B, dtype=float)
    tight = np.asarray(tight, dtype=bool)
    n, nu = tight.shape[0], Bd.shape[1]
    if n == 0:
        return np.zeros(0, dtype=int)
    controlled = np.flatnonzero(np.any(Bd != 0, axis=1))
    if controlled.size == 0 or nu == 0:
        return np.zeros(n, dtype=int)
    Bc = Bd[controlled]
    patterns, inverse = np.unique(tight[:, controlled], axis=0, return_inverse=True)
    ranks = np.empty(patterns.shape[0], dtype=int)
    per = max(1, _RANK_CHUNK_ENTRIES // max(1, Bc.size))
    for start in range(0, patterns.shape[0], per):
        mask = patterns[start:start + per]
        ranks[start:start + per] = jacobian_rank(mask[:, :, None] * Bc[None])
    return ranks[np.asarray(inverse).reshape(-1)]


def lp_tight_rank(
    A_ub: Any,
    B_ub: Any,
    B_eq: Any,
    X: np.ndarray,
    b0_ub: np.ndarray,
    goals: np.ndarray,
    tol: float,
) -> np.ndarray:
    """``InverseResult.rank`` of an inverse LP: the goal's effect on the tight constraints.

    The forward LP is ``A_ub x <= b0_ub + B_ub u`` and ``A_eq x = b0_eq + B_eq u`` (``B_eq``
    None or with no rows when there are no equalities; matrices dense or scipy sparse).
    At an observed ``x`` (rows of ``X``) and recovered ``u`` (rows of ``goals``),
    inequality rows with slack at most ``tol * (1 + |A_ub x|)`` are tight, equalities
    always are. The observed ``x`` stays optimal for every goal that keeps those rows
    tight (and the others slack), so the directions in the null space of ``B`` restricted
    to them are not determined by the data. Rows with non-finite goals get -1 ("not
    computed").
    """
    n = X.shape[0]
    ax_ub = np.asarray(A_ub @ X.T).T.reshape(n, -1)
    slack = b0_ub + np.asarray(B_ub @ np.nan_to_num(goals).T).T.reshape(n, -1) - ax_ub
    tight = slack <= tol * (1.0 + np.abs(ax_ub))
    B = B_ub
    if B_eq is not None and B_eq.shape[0]:
        import scipy.sparse as sp

        B = sp.vstack([sp.csr_matrix(B_ub), sp.csr_matrix(B_eq)], format="csr")
        tight = np.hstack([tight, np.ones((n, B_eq.shape[0]), dtype=bool)])
    rank = tight_constraint_rank(B, tight)
    return np.where(np.isfinite(goals).all(axis=1), rank, -1)


def lp_auxiliary_rank(B: Any, A_aux: Any, tight: np.ndarray, movable: np.ndarray) -> np.ndarray:
    """``InverseResult.rank`` of an inverse LP whose auxiliaries ``z`` are not observed.

    The constraints are ``A_obs a + A_aux z <= b0 + B u`` (with equalities among the rows),
    ``tight`` ``(N, m)`` marks the rows tight at each solution (equalities always are)
    and ``movable`` ``(N, n_aux)`` the auxiliaries that may move both ways there (free
    ones, and nonnegative ones away from their bound). A goal step ``du`` is invisible in
    the data when an auxiliary step ``dz`` absorbs it on the tight rows, ``A_aux,T dz =
    B_T du``, so the identifiable rank is ``rank([B_T, A_aux,T]) - rank(A_aux,T)`` over the
    tight rows and movable columns. Transitions sharing a pattern share one pair of SVDs.
    Returns ``(N,)`` ints (the tolerance of ``jacobian_rank``).
    """
    Bd = B.toarray() if hasattr(B, "toarray") else np.asarray(B, dtype=float)
    Ad = A_aux.toarray() if hasattr(A_aux, "toarray") else np.asarray(A_aux, dtype=float)
    tight = np.asarray(tight, dtype=bool)
    movable = np.asarray(movable, dtype=bool)
    n, nu = tight.shape[0], Bd.shape[1]
    if n == 0:
        return np.zeros(0, dtype=int)
    # Rows tight nowhere and auxiliaries movable nowhere play no part: drop them first.
    rows = np.flatnonzero((np.any(Bd != 0, axis=1) | np.any(Ad != 0, axis=1))
                          & tight.any(axis=0))
    cols = np.flatnonzero(movable.any(axis=0))
    if rows.size == 0 or nu == 0:
        return np.zeros(n, dtype=int)
    M = np.hstack([Bd[rows], Ad[np.ix_(rows, cols)]])
    nz = cols.size
    keys = np.hstack([tight[:, rows], movable[:, cols]])
    patterns, inverse = np.unique(keys, axis=0, return_inverse=True)
    ranks = np.empty(patterns.shape[0], dtype=int)
    per = max(1, _RANK_CHUNK_ENTRIES // max(1, M.size))
    for start in range(0, patterns.shape[0], per):
        pat = patterns[start:start + per]
        row_mask = pat[:, : rows.size, None]
        col_mask = np.hstack([np.ones((pat.shape[0], nu), dtype=bool), pat[:, rows.size:]])
        masked = row_mask * M[None] * col_mask[:, None, :]
        full = jacobian_rank(masked)
        aux = jacobian_rank(masked[:, :, nu:]) if nz else np.zeros(pat.shape[0], dtype=int)
        ranks[start:start + per] = full - aux
    return ranks[np.asarray(inverse).reshape(-1)]
