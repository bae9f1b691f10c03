"""A batched dense primal-dual interior-point method for many small QPs at once.

Solves, for every batch element, ::

    minimise 1/2 x^T P x + q^T x   s.t.  A x = b,  G x <= h

with Mehrotra's predictor-corrector method, all instances advancing together through
stacked ``numpy.linalg`` calls (one reduced KKT system ``[[P + G^T W G, A^T], [A, 0]]``
per instance and iteration). For batches of small QPs this removes the per-instance cost
of a general solver; instances that do not converge (infeasible, unbounded or badly
conditioned) are reported so that the caller can hand them to proxsuite, which diagnoses
them (:class:`~ohio_opt.solvers.torch_layers.QPLayer` does this).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .sensitivity import _single_thread_blas

__all__ = ["BatchIPMResult", "solve_dense_qp_batch", "ActiveSetQPResult", "KKTInverseCache",
           "solve_qp_batch", "active_set_jacobian", "active_set_derivatives",
           "fix_active_set"]

STEP_FRACTION = 0.99
"""Fraction of the distance to the boundary of the positive orthant taken per step."""
_DIVERGED = 1e12
"""Iterates beyond this magnitude mark an instance as diverging (infeasible/unbounded)."""


@dataclass
class BatchIPMResult:
    """Output of :func:`solve_dense_qp_batch`; leading dimension ``N``."""

    x: np.ndarray
    """``(N, n)`` primal solutions."""
    y: np.ndarray
    """``(N, me)`` equality multipliers (``P x + q + A^T y + G^T z = 0``)."""
    z: np.ndarray
    """``(N, mi)`` inequality multipliers, ``>= 0``."""
    converged: np.ndarray
    """``(N,)`` bool: residuals and complementarity below the tolerance."""
    iterations: np.ndarray
    """``(N,)`` iterations each instance needed."""


def _max_step(v: np.ndarray, dv: np.ndarray) -> np.ndarray:
    """Largest ``a <= 1`` with ``v + a dv >= 0`` per row."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(dv < 0, -v / dv, np.inf)
    return np.minimum(1.0, ratio.min(axis=1, initial=np.inf))


def solve_dense_qp_batch(
    P: np.ndarray,
    q: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    G: np.ndarray,
    h: np.ndarray,
    *,
    tol: float = 1e-9,
    max_iter: int = 50,
) -> BatchIPMResult:
    """Solve ``N`` dense QPs with a batched Mehrotra interior-point method.

    Parameters
    ----------
    P : (N, n, n)
    q : (N, n)
    A : (N, me, n);  b : (N, me)
    G : (N, mi, n);  h : (N, mi)
    tol : float
        Tolerance on the scaled residuals and the complementarity gap.
    max_iter : int
        Iteration limit; instances still above the tolerance are not converged.

    Returns
    -------
    BatchIPMResult
    """
    # Diverging (infeasible or unbounded) instances overflow; they are frozen and reported.
    with _single_thread_blas(), np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return _ipm(P, q, A, b, G, h, tol, max_iter)


def _ipm(P: np.ndarray, q: np.ndarray, A: np.ndarray, b: np.ndarray, G: np.ndarray,
         h: np.ndarray, tol: float, max_iter: int) -> BatchIPMResult:
    N, n = q.shape
    me, mi = b.shape[1], h.shape[1]
    At = np.swapaxes(A, 1, 2)
    Gt = np.swapaxes(G, 1, 2)
    d = n + me
    K = np.zeros((N, d, d))
    K[:, n:, :n] = A
    K[:, :n, n:] = At
    # Regularisation of the equality block keeps K solvable if A is rank deficient.
    eq_idx = np.arange(n, d)
    K[:, eq_idx, eq_idx] = -1e-12

    def set_weights(W: np.ndarray) -> None:
        K[:, :n, :n] = P + Gt @ (W[:, :, None] * G)

    def solve(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
        rhs = np.concatenate([r1, r2], axis=1)[..., None]
        try:
            return np.linalg.solve(K, rhs)[..., 0]
        except np.linalg.LinAlgError:
            out = np.empty_like(rhs[..., 0])
            for i in range(N):
                out[i] = np.linalg.lstsq(K[i], rhs[i, :, 0], rcond=None)[0]
            return out

    # Initial point: least squares with unit weights, slacks pushed inside.
    set_weights(np.ones((N, mi)))
    sol = solve(-q + np.einsum("kmn,km->kn", G, h), b)
    x, y = sol[:, :n], sol[:, n:]
    s = h - np.einsum("kmn,kn->km", G, x)
    s = np.maximum(s, 1.0)
    z = np.ones((N, mi))
    scale_d = 1.0 + np.abs(q).max(axis=1, initial=0.0)
    scale_p = 1.0 + np.maximum(np.abs(h).max(axis=1, initial=0.0),
                               np.abs(b).max(axis=1, initial=0.0))
    active = np.ones(N, dtype=bool)
    failed = np.zeros(N, dtype=bool)
    iters = np.zeros(N, dtype=int)
    converged = np.zeros(N, dtype=bool)
    for _ in range(max_iter):
        r_d = (np.einsum("kij,kj->ki", P, x) + q + np.einsum("kmn,km->kn", A, y)
               + np.einsum("kmn,km->kn", G, z))
        r_eq = np.einsum("kmn,kn->km", A, x) - b
        r_in = np.einsum("kmn,kn->km", G, x) + s - h
        mu = (s * z).sum(axis=1) / max(mi, 1)
        res = np.maximum(
            np.abs(r_d).max(axis=1, initial=0.0) / scale_d,
            np.maximum(np.abs(r_eq).max(axis=1, initial=0.0),
                       np.abs(r_in).max(axis=1, initial=0.0)) / scale_p,
        )
        converged = (res <= tol) & (mu <= tol) & ~failed
        active = ~converged & ~failed
        if not active.any():
            break
        iters += active
        W = z / s
        set_weights(W)

        def direction(
            rc: np.ndarray, r_d: np.ndarray = r_d, r_eq: np.ndarray = r_eq,
            r_in: np.ndarray = r_in, W: np.ndarray = W, s: np.ndarray = s,
        ) -> tuple[np.ndarray, ...]:
            # rc: right-hand side of  Z ds + S dz = rc; ds eliminated, then dz.
            r1 = -r_d - np.einsum("kmn,km->kn", G, W * r_in + rc / s)
            sol = solve(r1, -r_eq)
            dx, dy = sol[:, :n], sol[:, n:]
            dz = W * (np.einsum("kmn,kn->km", G, dx) + r_in) + rc / s
            ds = -r_in - np.einsum("kmn,kn->km", G, dx)
            return dx, dy, dz, ds

        dx_a, dy_a, dz_a, ds_a = direction(-s * z)
        a_aff = np.minimum(_max_step(s, ds_a), _max_step(z, dz_a))
        mu_aff = ((s + a_aff[:, None] * ds_a) * (z + a_aff[:, None] * dz_a)).sum(axis=1) / max(
            mi, 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            sigma = np.where(mu > 0, (mu_aff / mu) ** 3, 0.0)
        sigma = np.clip(np.nan_to_num(sigma, nan=1.0), 0.0, 1.0)
        rc = -s * z + (sigma * mu)[:, None] - ds_a * dz_a
        dx, dy, dz, ds = direction(rc)
        alpha = STEP_FRACTION * np.minimum(_max_step(s, ds), _max_step(z, dz))
        alpha = np.where(active, np.minimum(alpha, 1.0), 0.0)[:, None]
        x = x + alpha * dx
        y = y + alpha * dy
        z = z + alpha * dz
        s = s + alpha * ds
        bad = ~(np.isfinite(x).all(axis=1) & np.isfinite(z).all(axis=1)
                & np.isfinite(s).all(axis=1) & np.isfinite(y).all(axis=1))
        bad |= (np.abs(x).max(axis=1, initial=0.0) > _DIVERGED) | (
            z.max(axis=1, initial=0.0) > _DIVERGED)
        if bad.any():
            # Park diverged instances at a harmless point; they stay not converged.
            failed |= bad
            x[bad], y[bad], z[bad], s[bad] = 0.0, 0.0, 1.0, 1.0
    return BatchIPMResult(x=x, y=y, z=z, converged=converged, iterations=iters)


@dataclass
class ActiveSetQPResult:
    """Output of :func:`solve_qp_batch`; leading dimension ``N``.

    Keeps what :func:`active_set_jacobian` needs to differentiate the solutions: the
    final active sets and, per distinct KKT matrix, its inverse.
    """

    x: np.ndarray
    """``(N, n)`` primal solutions (NaN where not converged)."""
    z: np.ndarray
    """``(N, m)`` signed multipliers of ``l <= C x <= u`` (``> 0`` at the upper bound,
    ``< 0`` at the lower one): ``P x + q + C^T z = 0``."""
    active: np.ndarray
    """``(N, m)`` int8: ``1`` upper bound active, ``-1`` lower, ``0`` inactive."""
    converged: np.ndarray
    """``(N,)`` bool: feasible, multipliers of the right sign, KKT system solved."""
    iterations: np.ndarray
    """``(N,)`` active-set iterations (plus interior-point ones where it was needed)."""
    used_ipm: np.ndarray
    """``(N,)`` bool: the active-set iteration did not settle and the interior-point
    method of :func:`solve_dense_qp_batch` supplied the active set."""
    kkt_inverse: np.ndarray
    """``(G, n + m, n + m)`` inverses of the distinct KKT matrices (with shared ``P`` and
    ``C``: one per distinct set of active rows, whichever bound is active)."""
    group: np.ndarray
    """``(N,)`` index into ``kkt_inverse`` (``-1`` where not converged)."""


def _kkt_stack(P: np.ndarray, C: np.ndarray, act: np.ndarray) -> np.ndarray:
    """``[[P, C^T D], [D C, I - D]]`` per row of ``act`` (``D = diag(act != 0)``)."""
    N = act.shape[0]
    n, m = P.shape[-1], C.shape[-2]
    D = (act != 0).astype(float)
    K = np.zeros((N, n + m, n + m))
    K[:, :n, :n] = P
    DC = C * D[:, :, None]
    K[:, n:, :n] = DC
    K[:, :n, n:] = np.swapaxes(DC, 1, 2)
    idx = np.arange(n, n + m)
    K[:, idx, idx] = 1.0 - D
    return K


def _finite_abs_max(v: np.ndarray) -> np.ndarray:
    """Row maxima of ``|v|`` over its finite entries (0 where there are none)."""
    a = np.abs(v)
    np.putmask(a, ~(a < np.inf), 0.0)
    return _row_max(a)


def _pattern_keys(D: np.ndarray) -> np.ndarray:
    """One comparable key per row of a boolean ``(N, m)`` array (its bits packed)."""
    N = D.shape[0]
    packed = np.packbits(D, axis=1)
    width = packed.shape[1]
    if width == 1:
        keys: np.ndarray = packed.reshape(N)
        return keys
    if width <= 8:  # up to 64 rows of constraints: one unsigned integer
        size = 2 if width == 2 else (4 if width <= 4 else 8)
        padded = np.zeros((N, size), dtype=np.uint8)
        padded[:, :width] = packed
        keys = padded.view(f"<u{size}").reshape(N)
        return keys
    return np.ascontiguousarray(packed).view(np.dtype((np.void, width))).reshape(N)


def group_rows(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct rows of a boolean ``(N, k)`` array: ``(first index of each, group of each
    row)``, fast (the rows are packed into bits and compared as one value each)."""
    N = mask.shape[0]
    if mask.shape[1] == 0:
        return np.zeros(min(N, 1), dtype=int), np.zeros(N, dtype=int)
    _, first, group = np.unique(_pattern_keys(mask), return_index=True, return_inverse=True)
    return first, group.reshape(-1)


def _invert(K: np.ndarray) -> np.ndarray:
    """Inverses of a stack; the pseudo-inverse where a matrix is singular (LICQ fails)."""
    try:
        inv = np.linalg.inv(K)
        ok = np.isfinite(inv).reshape(K.shape[0], -1).all(axis=1)
        eye = np.eye(K.shape[-1])
        ok &= np.abs(K @ inv - eye).reshape(K.shape[0], -1).max(axis=1) <= 1e-8
    except np.linalg.LinAlgError:
        inv = np.empty_like(K)
        ok = np.zeros(K.shape[0], dtype=bool)
    if not ok.all():
        inv[~ok] = np.linalg.pinv(K[~ok], rcond=1e-12)
    return inv


class KKTInverseCache:
    """Inverses of the KKT matrices of one QP structure, kept across solves.

    With shared ``P`` and ``C`` the KKT matrix ``[[P, C^T D], [D C, I - D]]`` of an active
    set depends only on which rows are active (``D``), not on ``q``, the bounds or which
    bound is active. Passed to :func:`solve_qp_batch` as ``cache=``, it inverts each such
    pattern once over all the solves that share ``P`` and ``C`` (the iterations of an
    outer Gauss-Newton loop, whose goal moves only ``q`` and the bounds), and the
    solutions and :func:`active_set_jacobian` use the same inverse. When more than
    ``max_entries`` patterns are stored the cache starts afresh at the next solve.
    """

    def __init__(self, P: np.ndarray, C: np.ndarray, max_entries: int = 4096) -> None:
        self.P = np.array(P, dtype=float)
        self.C = np.array(C, dtype=float)
        if self.P.ndim != 2 or self.C.ndim != 2 or self.P.shape[0] != self.P.shape[1] or (
                self.C.shape[1] != self.P.shape[0]):
            raise ValueError(
                f"KKTInverseCache needs a square P (n, n) and C (m, n), got {self.P.shape} "
                f"and {self.C.shape}.")
        self.max_entries = int(max_entries)
        d = self.P.shape[0] + self.C.shape[0]
        self._slot: dict[bytes, int] = {}
        self._inv = np.empty((0, d, d))
        self._count = 0

    def __len__(self) -> int:
        return self._count

    def matches(self, P: np.ndarray, C: np.ndarray) -> bool:
        """Whether ``P`` and ``C`` are the matrices this cache was built for."""
        return (P is self.P or (P.shape == self.P.shape and np.array_equal(P, self.P))) and (
            C is self.C or (C.shape == self.C.shape and np.array_equal(C, self.C)))

    def clear_if_full(self) -> None:
        if self._count > self.max_entries:
            self._slot.clear()
            self._count = 0
            self._inv = self._inv[:0]

    @property
    def inverses(self) -> np.ndarray:
        """``(len(self), n + m, n + m)`` the stored inverses, indexed by slot."""
        return self._inv[: self._count]

    def slots(self, patterns: np.ndarray) -> np.ndarray:
        """Slots of the inverses for boolean ``(G, m)`` active patterns, inverting (in one
        stacked call) those not stored yet."""
        keys = [row.tobytes() for row in np.packbits(patterns, axis=1)]
        out = np.empty(len(keys), dtype=int)
        missing: list[int] = []
        for i, k in enumerate(keys):
            slot = self._slot.get(k)
            if slot is None:
                missing.append(i)
            else:
                out[i] = slot
        if missing:
            new: dict[bytes, int] = {}  # a pattern may repeat within the call
            fresh: list[int] = []
            for i in missing:
                if keys[i] not in new:
                    new[keys[i]] = self._count + len(fresh)
                    fresh.append(i)
                out[i] = new[keys[i]]
            inv = _invert(_kkt_stack(self.P, self.C, patterns[fresh]))
            need = self._count + len(fresh)
            if need > self._inv.shape[0]:
                grown = np.empty((max(need, 2 * self._inv.shape[0], 8), *inv.shape[1:]))
                grown[: self._count] = self._inv[: self._count]
                self._inv = grown
            self._inv[self._count : need] = inv
            self._count = need
            self._slot.update(new)
        return out


def solve_qp_batch(
    P: np.ndarray,
    q: np.ndarray,
    C: np.ndarray,
    l: np.ndarray,
    u: np.ndarray,
    *,
    active: np.ndarray | None = None,
    cache: KKTInverseCache | None = None,
    tol: float = 1e-9,
    max_iter: int = 20,
) -> ActiveSetQPResult:
    """Solve ``N`` small QPs ``min 1/2 x^T P x + q^T x  s.t.  l <= C x <= u`` at once.

    A primal-dual active-set iteration (Hintermueller, Ito and Kunisch): solve the
    equality-constrained KKT system of the current active set, then activate the violated
    bounds and release the bounds whose multiplier has the wrong sign, until nothing
    changes. Rows with ``l == u`` are equalities, always active. When ``P`` and ``C`` are
    shared (2-D) the KKT matrix depends only on which rows are active, so instances with
    the same active rows share one inverse: a batch costs one small inversion per
    distinct pattern plus matrix products, which is what makes repeated solves in an
    outer loop (a Gauss-Newton inverse) cheap, the more so with the previous solve's
    ``active`` sets as the start and a ``cache`` that keeps the inverses between solves.
    Instances where the iteration does not settle within ``max_iter`` go to
    :func:`solve_dense_qp_batch` (interior point), whose active set is then polished the
    same way; what still fails is reported in ``converged``.

    Parameters
    ----------
    P : (n, n) or (N, n, n), positive semi-definite
    q : (N, n)
    C : (m, n) or (N, m, n)
    l, u : (N, m) or (m,); ``-inf`` / ``inf`` for absent bounds
    active : (N, m) int, optional
        Starting active set (``1`` upper, ``-1`` lower, ``0`` inactive), e.g. the previous
        solve's in an outer iteration; by default the equalities only. Only a hint: the
        result does not depend on it where the solution's active set is unique.
    cache : KKTInverseCache, optional
        Inverses kept across solves with the same shared ``P`` and ``C`` (ignored for
        per-instance matrices; refused when built for other matrices).
    tol : float
        Feasibility and multiplier-sign tolerance, relative to ``1 +`` the data's size.
    max_iter : int
        Active-set iterations before the interior-point fallback.

    Returns
    -------
    ActiveSetQPResult
    """
    P, C = np.asarray(P, dtype=float), np.asarray(C, dtype=float)
    shared = P.ndim == 2 and C.ndim == 2
    if shared:
        if cache is None:
            cache = KKTInverseCache(P, C)
        elif not cache.matches(P, C):
            raise ValueError("solve_qp_batch: the cache was built for other P and C.")
        cache.clear_if_full()
    with _single_thread_blas(), np.errstate(invalid="ignore", over="ignore"):
        return _active_set(P, q, C, l, u, active, tol, max_iter, cache if shared else None,
                           True)


def _row_max(v: np.ndarray) -> np.ndarray:
    """``v.max(axis=1)`` of a C-ordered ``(N, k)`` array, fast for small ``k`` (numpy
    reduces along the leading axis much faster than along a short trailing one)."""
    if v.shape[1] == 0:
        return np.zeros(v.shape[0])
    out: np.ndarray = np.ascontiguousarray(v.T).max(axis=0)
    return out


def _iterate_shared(cache: KKTInverseCache, q: np.ndarray, l: np.ndarray, u: np.ndarray,
                    act: np.ndarray, eq: np.ndarray, ftol: np.ndarray, dtol: np.ndarray,
                    max_iter: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The active-set passes with shared ``P`` and ``C``: ``x, z, done, iterations`` and
    each row's cache slot (``act`` is updated in place).

    Each pass sorts its rows by active pattern, so that every pattern's rows are solved
    by one product with the cached inverse on a contiguous block. Constraints that are
    equalities for every row are always active and never checked.
    """
    N, n = q.shape
    C = cache.C
    m = C.shape[0]
    work = np.flatnonzero(~eq.all(axis=0)) if N else np.arange(m)
    Cw = C[work]
    hi_w = u[:, work] + ftol[:, None]
    lo_w = l[:, work] - ftol[:, None]
    eq_w = eq[:, work]
    mixed_eq = bool(eq_w.any())
    ones_w = np.ones(work.size)
    ones_n = np.ones(n)
    # Pattern keys: the active work rows as bits of one float (exact up to 52 rows).
    pow2 = 2.0 ** np.arange(work.size) if work.size <= 52 else None
    iters = np.zeros(N, dtype=int)
    done_rows: list[np.ndarray] = []
    done_sol: list[np.ndarray] = []
    done_slot: list[np.ndarray] = []
    rows: np.ndarray | None = None  # None: every row, in order
    for _ in range(max_iter):
        a = act if rows is None else act[rows]
        k = a.shape[0]
        if k == 0:
            break
        a_w = a[:, work]
        keys = np.abs(a_w) @ pow2 if pow2 is not None else _pattern_keys(a_w != 0)
        order = np.argsort(keys, kind="stable")
        sk = keys[order]
        starts = np.flatnonzero(np.concatenate([[True], sk[1:] != sk[:-1]]))
        srt = order if rows is None else rows[order]
        a_s = np.take(a, order, axis=0)
        D_s = a_s != 0
        slots = cache.slots(D_s[starts])
        Kinv = cache.inverses
        rhs = np.empty((k, n + m))
        np.negative(np.take(q, srt, axis=0), out=rhs[:, :n])
        rhs[:, n:] = np.where(a_s > 0, np.take(u, srt, axis=0),
                              np.where(a_s < 0, np.take(l, srt, axis=0), 0.0))
        sol = np.empty_like(rhs)
        ends = np.append(starts[1:], k)
        for slot, lo_, hi_ in zip(slots.tolist(), starts.tolist(), ends.tolist(), strict=True):
            np.matmul(rhs[lo_:hi_], Kinv[slot].T, out=sol[lo_:hi_])
        x, z = sol[:, :n], sol[:, n:]
        z *= D_s
        iters[srt] += 1
        Cx = x @ Cw.T
        hi_s, lo_s = np.take(hi_w, srt, axis=0), np.take(lo_w, srt, axis=0)
        aw_s = a_s[:, work]
        if mixed_eq:  # equalities take either sign
            aw_s = np.where(np.take(eq_w, srt, axis=0), 0, aw_s)
        zw = z[:, work]
        # z > 0 at an upper bound, z < 0 at a lower one; violations summed per row.
        viol = np.maximum(np.maximum(Cx - hi_s, lo_s - Cx),
                          -(zw * aw_s) - np.take(dtol, srt)[:, None])
        np.maximum(viol, 0.0, out=viol)
        finite = np.isfinite(x @ ones_n)
        ok = finite & ~(viol @ ones_w > 0)
        if ok.all():
            done_rows.append(srt)
            done_sol.append(sol)
            done_slot.append(np.repeat(slots, ends - starts))
            break
        done_rows.append(srt[ok])
        done_sol.append(sol[ok])
        done_slot.append(np.repeat(slots, ends - starts)[ok])
        redo = np.flatnonzero(~ok & finite)
        if redo.size == 0:
            break
        cx, zr, ar = Cx[redo], zw[redo], aw_s[redo]
        new = a_s[redo][:, work]
        new[zr * ar < -np.take(dtol, srt[redo])[:, None]] = 0
        new[cx > hi_s[redo]] = 1
        new[cx < lo_s[redo]] = -1
        rows = srt[redo]
        sub = act[rows]
        sub[:, work] = new
        act[rows] = sub
    # One gather puts the finished rows back in order; the others point at a NaN row.
    ids = np.concatenate(done_rows) if done_rows else np.zeros(0, dtype=int)
    sols = np.concatenate(done_sol + [np.full((1, n + m), np.nan)])
    where = np.full(N, ids.size)
    where[ids] = np.arange(ids.size)
    sol = np.take(sols, where, axis=0)
    slot = np.concatenate(done_slot + [np.array([-1])])[where]
    done = where < ids.size
    z = sol[:, n:]
    z[~done] = 0.0
    return sol[:, :n], z, done, iters, slot


def _solve_each(P: np.ndarray, q: np.ndarray, C: np.ndarray, l: np.ndarray, u: np.ndarray,
                act: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """KKT solves with per-instance matrices: ``x, z`` and the inverses."""
    n = q.shape[1]
    bound = np.where(act > 0, u, np.where(act < 0, l, 0.0))
    rhs = np.concatenate([-q, bound], axis=1)
    Kinv = _invert(_kkt_stack(P, C, act))
    sol = np.einsum("kij,kj->ki", Kinv, rhs)
    return sol[:, :n], sol[:, n:], Kinv


def _active_set(P: np.ndarray, q: np.ndarray, C: np.ndarray, l: np.ndarray, u: np.ndarray,
                active: np.ndarray | None, tol: float, max_iter: int,
                cache: KKTInverseCache | None, compact: bool, polish: bool = False
                ) -> ActiveSetQPResult:
    """The iteration of :func:`solve_qp_batch`; with a cache and ``compact=False`` the
    groups are the cache's slots; ``polish``: the passes after the interior-point method,
    which is not called again."""
    q = np.asarray(q, dtype=float)
    N, n = q.shape
    shared = cache is not None
    m = C.shape[-2]
    l = np.broadcast_to(np.asarray(l, dtype=float), (N, m))
    u = np.broadcast_to(np.asarray(u, dtype=float), (N, m))
    eq = l == u
    if active is None:
        act = np.zeros((N, m), dtype=np.int8)
    else:
        act = np.asarray(active, dtype=np.int8).copy()
        np.putmask(act, (act > 0) & ~np.isfinite(u), 0)
        np.putmask(act, (act < 0) & ~np.isfinite(l), 0)
    np.putmask(act, eq, 1)
    Cn = np.abs(C).max() if C.size else 0.0
    ftol = tol * (1 + np.maximum(_finite_abs_max(l), _finite_abs_max(u)))
    dtol = tol * (1 + _row_max(np.abs(q)) + Cn)
    Pfull = P if P.ndim == 3 else np.broadcast_to(P, (N, n, n))
    Cfull = C if C.ndim == 3 else np.broadcast_to(C, (N, m, n))
    inverses: list[np.ndarray] = []
    offset = 0
    if cache is not None:
        x, z, done, iters, group = _iterate_shared(cache, q, l, u, act, eq, ftol, dtol,
                                                   max_iter)
        max_passes = 0
    else:
        x = np.full((N, n), np.nan)
        z = np.zeros((N, m))
        done = np.zeros(N, dtype=bool)
        iters = np.zeros(N, dtype=int)
        group = np.full(N, -1, dtype=int)
        max_passes = max_iter
    todo: np.ndarray | slice = slice(None)  # all rows, without copies, on the first pass
    idx = np.arange(N)
    for _ in range(max_passes):
        rows = idx[todo]
        if rows.size == 0:
            break
        a = act[todo]
        xt, zt, Kinv = _solve_each(Pfull[todo], q[todo], Cfull[todo], l[todo], u[todo], a)
        grp = np.arange(rows.size) + offset
        inverses.append(Kinv)
        offset += rows.size
        Cx = np.einsum("kmn,kn->km", Cfull[todo], xt)
        iters[todo] += 1
        zt *= a != 0
        above = Cx > u[todo] + ftol[todo, None]
        below = Cx < l[todo] - ftol[todo, None]
        # z > 0 at an upper bound, z < 0 at a lower one (equalities take either sign).
        wrong = (zt * a < -dtol[todo, None]) & ~eq[todo]
        finite = np.isfinite(xt).all(axis=1)
        ok = finite & ~(above | below | wrong).any(axis=1)
        good = rows[ok]
        x[good], z[good] = xt[ok], zt[ok]
        done[good] = True
        group[good] = grp[ok]
        if ok.all():
            break
        new = a.copy()
        new[wrong] = 0
        new[above] = 1
        new[below] = -1
        act[todo] = new
        todo = rows[~ok & finite]
    used_ipm = np.zeros(N, dtype=bool)
    rest = np.flatnonzero(~done)
    if rest.size and not polish:
        used_ipm[rest] = True
        Pr, Cr = Pfull[rest], Cfull[rest]
        lr, ur, eqr = l[rest], u[rest], eq[rest]
        # Interior point form: A x = b (equalities), G x <= h (finite one-sided bounds).
        # An absent bound becomes the row 0 <= 1, never tight (0 <= 0 would be always
        # tight, and its arbitrary multiplier would hide the real ones).
        rows_eq = np.flatnonzero(eqr.all(axis=0))
        hi = np.isfinite(ur) & ~eqr
        lo = np.isfinite(lr) & ~eqr
        ipm = solve_dense_qp_batch(
            Pr, q[rest], Cr[:, rows_eq], lr[:, rows_eq],
            np.concatenate([Cr * hi[:, :, None], -Cr * lo[:, :, None]], axis=1),
            np.concatenate([np.where(hi, ur, 1.0), np.where(lo, -lr, 1.0)], axis=1),
            tol=tol,
        )
        # A bound is active where its multiplier exceeds its slack (complementarity makes
        # one of the two vanish), which no fixed threshold on the multiplier decides.
        Cx = np.einsum("kmn,kn->km", Cr, ipm.x)
        z_hi, z_lo = ipm.z[:, :m] * hi, ipm.z[:, m:] * lo
        up = hi & (z_hi > np.where(hi, ur - Cx, np.inf)) & (z_hi >= z_lo)
        down = lo & (z_lo > np.where(lo, Cx - lr, np.inf)) & ~up
        a = np.zeros((rest.size, m), dtype=np.int8)
        a[up] = 1
        a[down] = -1
        a[eqr] = 1
        act[rest] = a
        if max_iter > 2:
            sub = _active_set(P if shared else Pr, q[rest], C if shared else Cr, lr, ur, a,
                              tol, 2, cache, False, polish=True)
            x[rest], z[rest] = sub.x, sub.z
            act[rest] = sub.active
            done[rest] = sub.converged & ~sub.used_ipm
            iters[rest] += sub.iterations + ipm.iterations
            if cache is not None:
                group[rest] = sub.group  # slots of the cache
            else:
                group[rest] = np.where(sub.group >= 0, sub.group + offset, -1)
                inverses.append(sub.kkt_inverse)
    group[~done] = -1
    x[~done] = np.nan
    if cache is not None and not compact:
        Kinv = cache.inverses
    elif cache is not None:
        # One inverse per distinct final pattern, renumbered from the cache's slots.
        present = np.zeros(len(cache), dtype=bool)
        present[group[done]] = True
        Kinv = cache.inverses[present]
        group[done] = (np.cumsum(present) - 1)[group[done]]
    else:
        Kinv = np.concatenate(inverses) if inverses else np.zeros((0, n + m, n + m))
    return ActiveSetQPResult(x=x, z=z, active=act, converged=done, iterations=iters,
                             used_ipm=used_ipm, kkt_inverse=Kinv, group=group)


def active_set_jacobian(res: ActiveSetQPResult, L_theta: np.ndarray, g_theta: np.ndarray
                        ) -> np.ndarray:
    """``dx/dtheta`` of solutions from :func:`solve_qp_batch` (implicit function theorem).

    With the KKT residual ``F = [P x + q + C^T z; D (C x - bound)]`` of the final active
    sets, ``d(x, z)/dtheta = -K^{-1} dF/dtheta``. The caller gives the partial derivatives
    at fixed ``(x, z)``: ``L_theta`` of the Lagrangian's gradient ``P x + q + C^T z`` and
    ``g_theta`` of ``C x - bound``, either per instance ``(N, n, k)`` and ``(N, m, k)``
    or, when they are the same for every instance (data affine in ``theta``), shared
    ``(n, k)`` and ``(m, k)``: then the derivative is one matrix per distinct KKT matrix,
    and the instances only gather it. Rows of inactive constraints are ignored. Where an
    active constraint holds the solution the derivative is that of the active branch.
    Non-converged instances give NaN.

    Returns
    -------
    (N, n, k) ndarray
    """
    return _derivatives(res, L_theta, g_theta, res.x.shape[1])


def active_set_derivatives(res: ActiveSetQPResult, L_theta: np.ndarray, g_theta: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
    """``(dx/dtheta, dz/dtheta)`` with the active sets of ``res`` held fixed.

    As :func:`active_set_jacobian` (same arguments), and also the derivative of the
    signed multipliers ``z`` (zero on inactive rows): how far ``theta`` can move before
    an active multiplier changes sign is what bounds the active set's validity.

    Returns
    -------
    (N, n, k) and (N, m, k) ndarrays
    """
    n = res.x.shape[1]
    d = _derivatives(res, L_theta, g_theta, None)
    return d[:, :n], d[:, n:]


def fix_active_set(cache: KKTInverseCache, x: np.ndarray, active: np.ndarray
                   ) -> ActiveSetQPResult:
    """An ``ActiveSetQPResult`` at given points ``x`` ``(N, n)`` with the active sets
    ``active`` ``(N, m)`` imposed (``1`` upper, ``-1`` lower, ``0`` inactive), its KKT
    inverses from ``cache`` (shared ``P`` and ``C``): the input of
    :func:`active_set_jacobian` / :func:`active_set_derivatives` for a branch other than
    the one a solve ended on, such as the rows an observation shows tight. Instances with
    non-finite ``x`` are marked not converged."""
    active = np.asarray(active, dtype=np.int8)
    N = active.shape[0]
    ok = np.isfinite(x).all(axis=1)
    group = np.full(N, -1, dtype=int)
    if ok.any():
        first, grp = group_rows(active[ok] != 0)
        slots = cache.slots(active[ok][first] != 0)
        group[ok] = slots[grp]
    return ActiveSetQPResult(x=x, z=np.zeros(active.shape), active=active, converged=ok,
                             iterations=np.zeros(N, dtype=int),
                             used_ipm=np.zeros(N, dtype=bool),
                             kkt_inverse=cache.inverses, group=group)


def _derivatives(res: ActiveSetQPResult, L_theta: np.ndarray, g_theta: np.ndarray,
                 n_out: int | None) -> np.ndarray:
    """``-K^{-1} dF/dtheta`` per instance: the first ``n_out`` rows (all where None)."""
    N = res.group.shape[0]
    n = res.x.shape[1]
    k = L_theta.shape[-1]
    G = res.kkt_inverse.shape[0]
    width = res.kkt_inverse.shape[1] if n_out is None else n_out
    out = np.full((N, width, k), np.nan)
    rows = np.flatnonzero(res.group >= 0)
    if rows.size == 0:
        return out
    with _single_thread_blas():
        if L_theta.ndim == 2 and g_theta.ndim == 2:
            first = np.zeros(G, dtype=int)
            first[res.group[rows]] = rows  # any instance of each group: its pattern
            used = np.unique(res.group[rows])
            D = (res.active[first[used]] != 0)[:, :, None]
            rhs = np.concatenate([np.broadcast_to(L_theta, (used.size, n, k)),
                                  g_theta * D], axis=1)
            Jg = np.empty((G, width, k))
            Jg[used] = -(res.kkt_inverse[used][:, :width] @ rhs)
            out[rows] = Jg[res.group[rows]]
            return out
        L_theta = np.broadcast_to(L_theta, (N, n, k))
        g_theta = np.broadcast_to(g_theta, (N, res.active.shape[1], k))
        D = (res.active != 0)[:, :, None]
        rhs = np.concatenate([L_theta, g_theta * D], axis=1)
        if G > 64:  # per-instance matrices: one stacked product
            out[rows] = -(res.kkt_inverse[res.group[rows]][:, :width] @ rhs[rows])
            return out
        order = np.argsort(res.group, kind="stable")
        counts = np.bincount(res.group[rows], minlength=G)
        starts = np.concatenate([[0], np.cumsum(counts)]) + (N - rows.size)
        for g in range(G):
            sel = order[starts[g] : starts[g + 1]]
            if sel.size:
                out[sel] = -(res.kkt_inverse[g][:width] @ rhs[sel])
    return out
