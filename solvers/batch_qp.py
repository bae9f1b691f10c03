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

__all__ = ["BatchIPMResult", "solve_dense_qp_batch", "ActiveSetQPResult", "solve_qp_batch",
           "active_set_jacobian"]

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
    """``(G, n + m, n + m)`` inverses of the distinct KKT matrices."""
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


def group_rows(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct rows of a boolean ``(N, k)`` array: ``(first index of each, group of each
    row)``, fast (the rows are packed into bytes and compared as one value each)."""
    N = mask.shape[0]
    packed = np.ascontiguousarray(np.packbits(mask, axis=1))
    if packed.shape[1] == 0:
        return np.zeros(min(N, 1), dtype=int), np.zeros(N, dtype=int)
    keys = packed.view(np.dtype((np.void, packed.shape[1]))).reshape(N)
    _, first, group = np.unique(keys, return_index=True, return_inverse=True)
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


def solve_qp_batch(
    P: np.ndarray,
    q: np.ndarray,
    C: np.ndarray,
    l: np.ndarray,
    u: np.ndarray,
    *,
    active: np.ndarray | None = None,
    tol: float = 1e-9,
    max_iter: int = 20,
) -> ActiveSetQPResult:
    """Solve ``N`` small QPs ``min 1/2 x^T P x + q^T x  s.t.  l <= C x <= u`` at once.

    A primal-dual active-set iteration (Hintermueller, Ito and Kunisch): solve the
    equality-constrained KKT system of the current active set, then activate the violated
    bounds and release the bounds whose multiplier has the wrong sign, until nothing
    changes. Rows with ``l == u`` are equalities, always active. When ``P`` and ``C`` are
    shared (2-D) the KKT matrix depends only on the active set, so instances with the same
    active set share one inverse: a batch costs one small inversion per distinct active
    set plus matrix products, which is what makes repeated solves in an outer loop (a
    Gauss-Newton inverse) cheap. Instances where the iteration does not settle within
    ``max_iter`` go to :func:`solve_dense_qp_batch` (interior point), whose active set is
    then polished the same way; what still fails is reported in ``converged``.

    Parameters
    ----------
    P : (n, n) or (N, n, n), positive semi-definite
    q : (N, n)
    C : (m, n) or (N, m, n)
    l, u : (N, m) or (m,); ``-inf`` / ``inf`` for absent bounds
    active : (N, m) int, optional
        Starting active set (``1`` upper, ``-1`` lower, ``0`` inactive), e.g. the previous
        solve's in an outer iteration; by default the equalities only.
    tol : float
        Feasibility and multiplier-sign tolerance, relative to ``1 +`` the data's size.
    max_iter : int
        Active-set iterations before the interior-point fallback.

    Returns
    -------
    ActiveSetQPResult
    """
    with _single_thread_blas(), np.errstate(invalid="ignore", over="ignore"):
        return _active_set(P, q, C, l, u, active, tol, max_iter)


def _solve_active(
    P: np.ndarray, q: np.ndarray, C: np.ndarray, l: np.ndarray, u: np.ndarray,
    act: np.ndarray, shared: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """KKT solve for fixed active sets: ``x, z`` plus group indices and inverses."""
    N, n = q.shape
    m = act.shape[1]
    bound = np.where(act > 0, u, np.where(act < 0, l, 0.0))
    rhs = np.concatenate([-q, bound], axis=1)
    if shared:
        first, group = group_rows(np.concatenate([act > 0, act < 0], axis=1))
        keys = act[first]
        Kinv = _invert(_kkt_stack(P, C, keys))
        sol = np.empty((N, n + m))
        order = np.argsort(group, kind="stable")
        counts = np.bincount(group, minlength=keys.shape[0])
        starts = np.concatenate([[0], np.cumsum(counts)])
        for g in range(keys.shape[0]):
            rows = order[starts[g] : starts[g + 1]]
            sol[rows] = rhs[rows] @ Kinv[g].T
    else:
        group = np.arange(N)
        Kinv = _invert(_kkt_stack(P, C, act))
        sol = np.einsum("kij,kj->ki", Kinv, rhs)
    return sol[:, :n], sol[:, n:], group, Kinv


def _active_set(P: np.ndarray, q: np.ndarray, C: np.ndarray, l: np.ndarray, u: np.ndarray,
                active: np.ndarray | None, tol: float, max_iter: int) -> ActiveSetQPResult:
    q = np.asarray(q, dtype=float)
    N, n = q.shape
    shared = P.ndim == 2 and C.ndim == 2
    m = C.shape[-2]
    l = np.broadcast_to(np.asarray(l, dtype=float), (N, m))
    u = np.broadcast_to(np.asarray(u, dtype=float), (N, m))
    eq = l == u
    if active is None:
        act = np.zeros((N, m), dtype=np.int8)
    else:
        act = np.asarray(active, dtype=np.int8).copy()
        act[(act > 0) & ~np.isfinite(u)] = 0
        act[(act < 0) & ~np.isfinite(l)] = 0
    act[eq] = 1
    Cn = np.abs(C).max() if C.size else 0.0
    ftol = tol * (1 + np.maximum(np.where(np.isfinite(l), np.abs(l), 0).max(1, initial=0.0),
                                 np.where(np.isfinite(u), np.abs(u), 0).max(1, initial=0.0)))
    dtol = tol * (1 + np.abs(q).max(axis=1, initial=0.0) + Cn)
    Pfull = np.broadcast_to(P, (N, n, n)) if P.ndim == 2 else P
    Cfull = np.broadcast_to(C, (N, m, n)) if C.ndim == 2 else C
    todo = np.arange(N)
    x = np.full((N, n), np.nan)
    z = np.zeros((N, m))
    done = np.zeros(N, dtype=bool)
    iters = np.zeros(N, dtype=int)
    group = np.full(N, -1, dtype=int)
    inverses: list[np.ndarray] = []
    offset = 0
    for _ in range(max_iter):
        if todo.size == 0:
            break
        Ps = P if shared else Pfull[todo]
        Cs = C if shared else Cfull[todo]
        xt, zt, grp, Kinv = _solve_active(Ps, q[todo], Cs, l[todo], u[todo], act[todo],
                                          shared)
        iters[todo] += 1
        Cx = (xt @ C.T) if C.ndim == 2 else np.einsum("kmn,kn->km", Cs, xt)
        a = act[todo]
        zt = zt * (a != 0)
        above = Cx > u[todo] + ftol[todo, None]
        below = Cx < l[todo] - ftol[todo, None]
        wrong = ((a > 0) & ~eq[todo] & (zt < -dtol[todo, None])) | (
            (a < 0) & (zt > dtol[todo, None]))
        finite = np.isfinite(xt).all(axis=1)
        ok = finite & ~(above.any(1) | below.any(1) | wrong.any(1))
        x[todo[ok]], z[todo[ok]] = xt[ok], zt[ok]
        done[todo[ok]] = True
        group[todo[ok]] = grp[ok] + offset
        inverses.append(Kinv)
        offset += Kinv.shape[0]
        new = a.copy()
        new[wrong] = 0
        new[above] = 1
        new[below] = -1
        act[todo] = new
        todo = todo[~ok & finite]
    used_ipm = np.zeros(N, dtype=bool)
    rest = np.flatnonzero(~done)
    if rest.size:
        used_ipm[rest] = True
        Pr, Cr = Pfull[rest], Cfull[rest]
        lr, ur, eqr = l[rest], u[rest], eq[rest]
        # Interior point form: A x = b (equalities), G x <= h (finite one-sided bounds).
        rows_eq = np.flatnonzero(eqr.all(axis=0))
        hi = np.isfinite(ur) & ~eqr
        lo = np.isfinite(lr) & ~eqr
        ipm = solve_dense_qp_batch(
            Pr, q[rest], Cr[:, rows_eq], lr[:, rows_eq],
            np.concatenate([Cr * hi[:, :, None], -Cr * lo[:, :, None]], axis=1),
            np.concatenate([np.where(hi, ur, 0.0), np.where(lo, -lr, 0.0)], axis=1),
            tol=tol,
        )
        zi = ipm.z[:, :m] - ipm.z[:, m:]
        a = np.zeros((rest.size, m), dtype=np.int8)
        a[(zi > 1e-7) & hi] = 1
        a[(zi < -1e-7) & lo] = -1
        a[eqr] = 1
        act[rest] = a
        sub = _active_set(Pr if not shared else P, q[rest], Cr if not shared else C, lr, ur,
                          a, tol, 2) if max_iter > 2 else None
        if sub is not None:
            x[rest], z[rest] = sub.x, sub.z
            act[rest] = sub.active
            done[rest] = sub.converged & ~sub.used_ipm
            iters[rest] += sub.iterations + ipm.iterations
            group[rest] = np.where(sub.group >= 0, sub.group + offset, -1)
            inverses.append(sub.kkt_inverse)
    group[~done] = -1
    Kinv = np.concatenate(inverses) if inverses else np.zeros((0, n + m, n + m))
    if shared and done.any():
        # One inverse per distinct final active set (iterations produced duplicates).
        rows = np.flatnonzero(done)
        first, grp = group_rows(np.concatenate([act[rows] > 0, act[rows] < 0], axis=1))
        Kinv = Kinv[group[rows[first]]]
        group[rows] = grp
    x[~done] = np.nan
    return ActiveSetQPResult(x=x, z=z, active=act, converged=done, iterations=iters,
                             used_ipm=used_ipm, kkt_inverse=Kinv, group=group)


def active_set_jacobian(res: ActiveSetQPResult, L_theta: np.ndarray, g_theta: np.ndarray
                        ) -> np.ndarray:
    """``dx/dtheta`` of solutions from :func:`solve_qp_batch` (implicit function theorem).

    With the KKT residual ``F = [P x + q + C^T z; D (C x - bound)]`` of the final active
    sets, ``d(x, z)/dtheta = -K^{-1} dF/dtheta``. The caller gives the partial derivatives
    at fixed ``(x, z)``: ``L_theta (N, n, k)`` of the Lagrangian's gradient
    ``P x + q + C^T z`` and ``g_theta (N, m, k)`` of ``C x - bound``; rows of inactive
    constraints are ignored. Where an active constraint holds the solution the derivative
    is that of the active branch. Non-converged instances give NaN.

    Returns
    -------
    (N, n, k) ndarray
    """
    N, n, k = L_theta.shape
    D = (res.active != 0)[:, :, None]
    rhs = np.concatenate([L_theta, g_theta * D], axis=1)
    out = np.full((N, n, k), np.nan)
    G = res.kkt_inverse.shape[0]
    with _single_thread_blas():
        if G > 64:  # per-instance matrices: one stacked product
            rows = np.flatnonzero(res.group >= 0)
            out[rows] = -(res.kkt_inverse[res.group[rows]][:, :n] @ rhs[rows])
            return out
        order = np.argsort(res.group, kind="stable")
        counts = np.bincount(res.group[res.group >= 0], minlength=G)
        starts = np.concatenate([[0], np.cumsum(counts)]) + int((res.group < 0).sum())
        for g in range(G):
            rows = order[starts[g] : starts[g + 1]]
            if rows.size:
                out[rows] = -(res.kkt_inverse[g][:n] @ rhs[rows])
    return out
