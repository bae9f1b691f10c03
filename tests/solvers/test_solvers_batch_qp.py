"""The batched interior-point QP solver against proxsuite, and its failure reporting."""

from __future__ import annotations

import numpy as np
import pytest

from ohio_opt.solvers import QuadraticProgram, polish
from ohio_opt.solvers.batch_qp import solve_dense_qp_batch


def _batch(seed: int, N: int = 40, n: int = 12, me: int = 3, mi: int = 20):
    rng = np.random.default_rng(seed)
    L = rng.normal(size=(n, n))
    P = L @ L.T / n + 0.1 * np.eye(n)
    A = rng.normal(size=(me, n))
    G = rng.normal(size=(mi, n))
    x0 = rng.normal(size=(N, n)) * 0.1
    q = rng.normal(size=(N, n))
    b = x0 @ A.T
    h = x0 @ G.T + rng.uniform(0.0, 0.3, (N, mi))

    def stack(M: np.ndarray) -> np.ndarray:
        return np.broadcast_to(M, (N, *M.shape))

    return stack(P), q, stack(A), b, stack(G), h


def test_ipm_matches_proxsuite_and_polishes_to_machine_precision() -> None:
    P, q, A, b, G, h = _batch(0)
    r = solve_dense_qp_batch(P, q, A, b, G, h)
    assert r.converged.all()
    ref = QuadraticProgram(P[0], q[0], A[0], b[0], G[0], None, h[0]).solve_many(q=q, b=b, u=h)
    np.testing.assert_allclose(r.x, ref.x, atol=1e-4)
    xp, _, zp, ok = polish(P, q, A, b, G, np.full_like(h, -np.inf), h, r.x, r.z)
    assert ok.mean() > 0.9
    np.testing.assert_allclose(xp[ok], ref.x[ok], atol=1e-7)
    assert np.all(zp[ok] >= -1e-12)
    stationarity = (np.einsum("kij,kj->ki", P, xp) + q + np.einsum("kmn,km->kn", A, _)
                    + np.einsum("kmn,km->kn", G, zp))
    assert np.abs(stationarity[ok]).max() < 1e-9


def test_ipm_reports_infeasible_instances_as_not_converged() -> None:
    P, q, A, b, G, h = _batch(1, N=6, me=0)
    G = np.concatenate([G, G[:, :1], -G[:, :1]], axis=1)
    h = np.concatenate([h, np.full((6, 2), 10.0)], axis=1)
    h[3, -2:] = -1.0  # g x <= -1 and -g x <= -1: infeasible
    r = solve_dense_qp_batch(P, q, A, b, G, h, max_iter=40)
    assert not r.converged[3]
    assert r.converged[[0, 1, 2, 4, 5]].all()


# --------------------------------------------------------------- active set (solve_qp_batch)


def _box_qp(seed: int, N: int = 60, n: int = 6, m: int = 10):
    """Strictly convex QPs with shared matrices: one-sided and two-sided bounds and one
    equality row, many of them active."""
    rng = np.random.default_rng(seed)
    L = rng.normal(size=(n, n))
    P = L @ L.T / n + 0.2 * np.eye(n)
    C = rng.normal(size=(m, n))
    q = rng.normal(size=(N, n)) * 3
    x0 = rng.normal(size=(N, n)) * 0.1
    lo = x0 @ C.T - rng.uniform(0.05, 0.5, (N, m))
    hi = x0 @ C.T + rng.uniform(0.05, 0.5, (N, m))
    lo[:, : m // 2] = -np.inf  # upper bounds only
    lo[:, -1] = hi[:, -1]  # an equality
    return P, q, C, lo, hi


def _reference(P, q, C, lo, hi):
    from ohio_opt.solvers.batch_qp import solve_qp_batch

    return solve_qp_batch(P, q, C, lo, hi, max_iter=100)


def test_active_set_matches_the_interior_point_solution_and_is_exact() -> None:
    from ohio_opt.solvers.batch_qp import solve_qp_batch

    P, q, C, lo, hi = _box_qp(0)
    r = solve_qp_batch(P, q, C, lo, hi)
    assert r.converged.all() and (np.abs(r.active).sum(1) > 1).any()
    stationarity = r.x @ P + q + r.z @ C
    assert np.abs(stationarity).max() < 1e-10
    Cx = r.x @ C.T
    assert np.all(Cx <= hi + 1e-10) and np.all(Cx >= lo - 1e-10)
    eq = lo == hi
    assert np.all(r.z[~eq & (r.active > 0)] >= -1e-10)
    assert np.all(r.z[~eq & (r.active < 0)] <= 1e-10)
    G = np.concatenate([C, -C])
    h = np.concatenate([hi, -lo], axis=1)
    keep = np.isfinite(h).all(0)
    ipm = solve_dense_qp_batch(np.broadcast_to(P, (60, 6, 6)), q, np.zeros((60, 0, 6)),
                               np.zeros((60, 0)), np.broadcast_to(G[keep], (60, keep.sum(), 6)),
                               h[:, keep], tol=1e-11)
    np.testing.assert_allclose(r.x, ipm.x, atol=1e-7)


def test_interior_point_fallback_finds_active_sets_with_one_sided_bounds() -> None:
    """Instances the active-set iteration leaves to the interior-point method: its active
    set must not be hidden by the rows that stand for absent bounds."""
    from ohio_opt.solvers.batch_qp import solve_qp_batch

    P, q, C, lo, hi = _box_qp(1)
    ref = _reference(P, q, C, lo, hi)
    r = solve_qp_batch(P, q, C, lo, hi, max_iter=3)
    assert r.used_ipm.any()
    assert r.converged.all()
    np.testing.assert_allclose(r.x, ref.x, atol=1e-10)


def test_warm_starts_and_the_inverse_cache_do_not_change_solutions() -> None:
    from ohio_opt.solvers.batch_qp import KKTInverseCache, solve_qp_batch

    P, q, C, lo, hi = _box_qp(2)
    cold = solve_qp_batch(P, q, C, lo, hi)
    cache = KKTInverseCache(P, C)
    first = solve_qp_batch(P, q, C, lo, hi, cache=cache)
    stored = len(cache)
    assert 0 < stored <= cold.kkt_inverse.shape[0] + cold.iterations.sum()
    # Perturbed data, started from the previous active sets, inverses from the cache.
    rng = np.random.default_rng(0)
    q2 = q + rng.normal(size=q.shape) * 0.05
    again = solve_qp_batch(P, q2, C, lo, hi, active=first.active, cache=cache)
    fresh = solve_qp_batch(P, q2, C, lo, hi)
    np.testing.assert_allclose(first.x, cold.x, atol=1e-12)
    np.testing.assert_allclose(again.x, fresh.x, atol=1e-12)
    np.testing.assert_array_equal(again.active, fresh.active)
    assert again.iterations.sum() < fresh.iterations.sum()
    # Each result's inverses are one per distinct final pattern of active rows.
    pats = {tuple(row) for row in (again.active != 0)}
    assert again.kkt_inverse.shape[0] == len(pats)
    with pytest.raises(ValueError, match="other P and C"):
        solve_qp_batch(2 * P, q, C, lo, hi, cache=cache)


def test_shared_derivatives_give_the_per_instance_jacobian() -> None:
    from ohio_opt.solvers.batch_qp import active_set_jacobian, solve_qp_batch

    P, q, C, lo, hi = _box_qp(3, N=30)
    rng = np.random.default_rng(1)
    k = 3
    # q(theta) = q + Bq theta, bounds move with Bb theta: derivatives shared by all.
    Bq, Bb = rng.normal(size=(6, k)), rng.normal(size=(10, k))
    r = solve_qp_batch(P, q, C, lo, hi)
    shared = active_set_jacobian(r, Bq, -Bb)
    each = active_set_jacobian(r, np.broadcast_to(Bq, (30, 6, k)).copy(),
                               np.broadcast_to(-Bb, (30, 10, k)).copy())
    np.testing.assert_allclose(shared, each, atol=1e-12)
    h = 1e-6
    th = np.zeros(k)
    th[1] = h
    plus = solve_qp_batch(P, q + Bq @ th, C, lo + Bb @ th, hi + Bb @ th)
    minus = solve_qp_batch(P, q - Bq @ th, C, lo - Bb @ th, hi - Bb @ th)
    same = (plus.active == r.active).all(1) & (minus.active == r.active).all(1)
    assert same.mean() > 0.8
    fd = (plus.x - minus.x) / (2 * h)
    np.testing.assert_allclose(shared[same, :, 1], fd[same], atol=1e-6)
