"""LinearProgram, QuadraticProgram and NonlinearProgram: agreement with cvxpy, batches,
warm starts, statuses and input errors."""

from __future__ import annotations

import casadi as ca
import cvxpy as cp
import numpy as np
import pytest
import scipy.sparse as sp
from solver_checks import random_lp

from ohio_opt.solvers import (
    LinearProgram,
    NonlinearProgram,
    QPSettings,
    QuadraticProgram,
    SolveFailedError,
    SolverError,
    SolverInputError,
    SolverTypeError,
    Status,
)

# --------------------------------------------------------------------------- LP


@pytest.mark.parametrize("seed", range(5))
def test_lp_matches_cvxpy_highs_on_random_instances(seed: int) -> None:
    rng = np.random.default_rng(seed)
    c, A, b = random_lp(rng, 12, 8)
    lp = LinearProgram(c, A_ub=sp.csr_matrix(A), b_ub=b, lb=0.0, ub=5.0)
    r = lp.solve()
    x = cp.Variable(8)
    prob = cp.Problem(cp.Minimize(c @ x), [A @ x <= b, x >= 0, x <= 5])
    prob.solve(solver=cp.HIGHS)
    assert r.status is Status.OPTIMAL
    assert r.objective == pytest.approx(prob.value, abs=1e-7)
    # cvxpy's duals of A x <= b are the Lagrange multipliers (>= 0).
    np.testing.assert_allclose(r.ineq_multipliers, prob.constraints[0].dual_value, atol=1e-7)


def test_lp_solve_many_equals_single_solves_and_warm_start_saves_iterations() -> None:
    rng = np.random.default_rng(3)
    c, A, b = random_lp(rng, 30, 20)
    lp = LinearProgram(c, A_ub=A, b_ub=b, ub=5.0)
    B = b + rng.uniform(0, 0.05, (20, b.size))
    batch = lp.solve_many(b_ub=B)
    assert all(s is Status.OPTIMAL for s in batch.status)
    cold_iters = []
    for i in range(5):
        ref = LinearProgram(c, A_ub=A, b_ub=B[i], ub=5.0).solve()
        assert batch.objective[i] == pytest.approx(ref.objective, abs=1e-8)
        cold_iters.append(ref.iterations)
    assert batch.iterations[1:5].sum() < sum(cold_iters[1:5])
    assert batch[2].objective == pytest.approx(batch.objective[2])


def test_lp_changes_costs_and_bounds() -> None:
    lp = LinearProgram([-1.0, -2.0], A_ub=[[1.0, 1.0]], b_ub=[4.0])
    assert lp.solve().objective == pytest.approx(-8.0)
    assert lp.solve(c=[-3.0, -2.0]).objective == pytest.approx(-12.0)
    assert lp.solve(ub=[1.0, 1.0]).objective == pytest.approx(-5.0)
    batch = lp.solve_many(c=[[-1.0, 0.0], [0.0, -1.0]], ub=[np.inf, np.inf])
    np.testing.assert_allclose(batch.objective, [-4.0, -4.0])


def test_lp_infeasible_unbounded_nan_are_per_instance_statuses() -> None:
    lp = LinearProgram([-1.0], A_ub=[[1.0]], b_ub=[1.0], lb=-np.inf)
    batch = lp.solve_many(b_ub=[[1.0], [np.nan], [2.0]])
    assert batch.status == [Status.OPTIMAL, Status.INVALID_INPUT, Status.OPTIMAL]
    np.testing.assert_allclose(batch.objective[[0, 2]], [-1.0, -2.0])
    assert np.isnan(batch.x[1]).all()
    infeas = LinearProgram([1.0], A_ub=[[1.0]], b_ub=[-1.0])  # x <= -1, x >= 0
    assert infeas.solve().status is Status.INFEASIBLE
    unb = LinearProgram([-1.0], A_ub=[[-1.0]], b_ub=[0.0])
    assert unb.solve().status in (Status.UNBOUNDED, Status.INFEASIBLE_OR_UNBOUNDED)
    with pytest.raises(SolveFailedError, match="infeasible"):
        infeas.solve(raise_on_failure=True)


def test_lp_input_errors_say_what_to_fix() -> None:
    with pytest.raises(SolverInputError, match="A_ub has 3 columns but c has 2"):
        LinearProgram([1.0, 2.0], A_ub=np.ones((1, 3)), b_ub=[1.0])
    with pytest.raises(SolverInputError, match=r"b_ub must have shape \(1,\)"):
        LinearProgram([1.0, 2.0], A_ub=np.ones((1, 2)), b_ub=[1.0, 2.0])
    with pytest.raises(SolverInputError, match="NaN"):
        LinearProgram([np.nan, 2.0])
    with pytest.raises(SolverInputError, match="NaN or infinite"):
        LinearProgram([1.0, 2.0], A_ub=[[np.nan, 1.0]], b_ub=[1.0])
    with pytest.raises(SolverTypeError, match="numeric array"):
        LinearProgram([1.0, 2.0], A_ub=[["a", "b"]], b_ub=[1.0])
    lp = LinearProgram([1.0, 2.0], A_ub=np.ones((1, 2)), b_ub=[1.0])
    with pytest.raises(SolverInputError, match="c has 2, b_ub has 3; give every"):
        lp.solve_many(c=np.ones((2, 2)), b_ub=np.ones((3, 1)))
    with pytest.raises(ValueError):  # SolverError is a ValueError
        lp.solve(b_ub=[1.0, 2.0])
    assert issubclass(SolverTypeError, TypeError) and issubclass(SolverError, ValueError)


# --------------------------------------------------------------------------- QP


def _random_qp(rng: np.random.Generator, n: int, me: int, mi: int) -> tuple[np.ndarray, ...]:
    L = rng.normal(size=(n, n))
    P = L @ L.T + 0.1 * np.eye(n)
    q = rng.normal(size=n)
    A = rng.normal(size=(me, n))
    x0 = rng.normal(size=n) * 0.1
    b = A @ x0
    C = rng.normal(size=(mi, n))
    h = C @ x0 + rng.uniform(0.05, 0.5, mi)
    return P, q, A, b, C, h


@pytest.mark.parametrize("backend", ["dense", "sparse"])
@pytest.mark.parametrize("seed", range(3))
def test_qp_matches_cvxpy_clarabel(backend: str, seed: int) -> None:
    rng = np.random.default_rng(10 + seed)
    P, q, A, b, C, h = _random_qp(rng, 10, 3, 15)
    qp = QuadraticProgram(P, q, A, b, C, None, h, settings=QPSettings(backend=backend))
    r = qp.solve()
    x = cp.Variable(10)
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, cp.psd_wrap(P)) + q @ x),
                      [A @ x == b, C @ x <= h])
    prob.solve(solver=cp.CLARABEL)
    assert r.status is Status.OPTIMAL
    assert r.objective == pytest.approx(prob.value, abs=1e-6)
    np.testing.assert_allclose(r.x, x.value, atol=1e-5)
    np.testing.assert_allclose(r.z, prob.constraints[1].dual_value, atol=1e-5)


def test_qp_solve_many_matches_single_and_handles_bad_instances() -> None:
    rng = np.random.default_rng(7)
    P, q, A, b, C, h = _random_qp(rng, 8, 2, 10)
    # Two extra rows c0 x <= h0, -c0 x <= h1 that instance 2 makes contradictory.
    C = np.vstack([C, C[0], -C[0]])
    h = np.concatenate([h, [100.0, 100.0]])
    qp = QuadraticProgram(P, q, A, b, C, None, h)
    Q = q + rng.normal(size=(6, 8))
    Q[4] = np.nan
    H = np.tile(h, (6, 1))
    H[2, -2:] = -1.0
    batch = qp.solve_many(q=Q, u=H)
    assert batch.status[4] is Status.INVALID_INPUT
    assert batch.status[2] is not Status.OPTIMAL
    for i in (0, 1, 3, 5):
        assert batch.status[i] is Status.OPTIMAL
        single = qp.solve(q=Q[i], u=H[i])
        np.testing.assert_allclose(batch.x[i], single.x, atol=1e-7)
    sparse_qp = QuadraticProgram(sp.csc_matrix(P), q, sp.csc_matrix(A), b, sp.csc_matrix(C),
                                 None, h)
    sparse_batch = sparse_qp.solve_many(q=Q, u=H)
    assert sparse_batch.status == batch.status
    np.testing.assert_allclose(sparse_batch.x[batch.ok], batch.x[batch.ok], atol=1e-6)
    # Per-instance matrices.
    Ps = np.stack([P, 2 * P])
    b2 = qp.solve_many(P=Ps, q=q, u=h)
    assert b2.ok.all()
    assert not np.allclose(b2.x[0], b2.x[1])


def test_qp_warm_start_reaches_same_solution() -> None:
    rng = np.random.default_rng(8)
    P, q, A, b, C, h = _random_qp(rng, 12, 0, 20)
    qp = QuadraticProgram(P, q, C=C, u=h)
    qp.solve()
    warm = qp.solve(q=q + 0.01, warm_start=True)
    cold = QuadraticProgram(P, q + 0.01, C=C, u=h).solve()
    np.testing.assert_allclose(warm.x, cold.x, atol=1e-7)


def test_qp_statuses_and_errors() -> None:
    infeas = QuadraticProgram(np.eye(1), [0.0], C=[[1.0], [-1.0]], u=[-1.0, -1.0])
    assert infeas.solve().status is Status.INFEASIBLE
    unbounded = QuadraticProgram(np.zeros((1, 1)), [1.0], C=[[1.0]], u=[1.0],
                                 settings=QPSettings(max_iter=200))
    assert unbounded.solve().status is not Status.OPTIMAL
    with pytest.raises(SolverInputError, match="P must be square"):
        QuadraticProgram(np.ones((2, 3)), [0.0, 0.0])
    with pytest.raises(SolverInputError, match="C has 3 columns but P is 2x2"):
        QuadraticProgram(np.eye(2), [0.0, 0.0], C=np.ones((1, 3)), u=[1.0])
    with pytest.raises(SolverInputError, match="l exceeds u"):
        QuadraticProgram(np.eye(1), [0.0], C=[[1.0]], l=[2.0], u=[1.0])
    with pytest.raises(SolverInputError, match="NaN"):
        QuadraticProgram(np.full((1, 1), np.nan), [0.0])


# --------------------------------------------------------------------------- NLP


def _rosenbrock() -> NonlinearProgram:
    x = ca.SX.sym("x", 2)
    p = ca.SX.sym("p", 1)
    f = (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2
    return NonlinearProgram(x, f, g=x[0] ** 2 + x[1] ** 2 - p, p=p, lbg=-np.inf, ubg=0.0)


def test_nlp_rosenbrock_known_optimum_and_batch() -> None:
    nlp = _rosenbrock()
    r = nlp.solve(p=[3.0], x0=[0.0, 0.0])  # constraint inactive: optimum (1, 1)
    assert r.status is Status.OPTIMAL
    np.testing.assert_allclose(r.x, [1.0, 1.0], atol=1e-6)
    assert abs(r.lam_g[0]) < 1e-6
    batch = nlp.solve_many(p=[[3.0], [1.0], [np.nan], [-1.0]])
    assert batch.status[0] is Status.OPTIMAL and batch.status[1] is Status.OPTIMAL
    assert batch.status[2] is Status.INVALID_INPUT
    assert batch.status[3] is Status.INFEASIBLE  # x0^2 + x1^2 <= -1
    np.testing.assert_allclose(np.sum(batch.x[1] ** 2), 1.0, atol=1e-7)  # active circle
    assert batch.lam_g[1, 0] > 0


def test_nlp_sensitivity_matches_central_differences() -> None:
    nlp = _rosenbrock()
    p0 = 0.8
    r = nlp.solve(p=[p0], x0=[0.5, 0.5])
    dx_dp, dlam_dp = nlp.sensitivity(r, p=[p0])
    h = 1e-5
    xp = nlp.solve(p=[p0 + h], x0=r.x)
    xm = nlp.solve(p=[p0 - h], x0=r.x)
    np.testing.assert_allclose(dx_dp[:, 0], (xp.x - xm.x) / (2 * h), atol=1e-5)
    np.testing.assert_allclose(dlam_dp[:, 0], (xp.lam_g - xm.lam_g) / (2 * h), atol=1e-4)


def test_nlp_batched_sensitivity_equals_single() -> None:
    x = ca.SX.sym("x", 2)
    p = ca.SX.sym("p", 2)
    f = ca.sumsqr(x - p) + x[0] ** 4
    nlp = NonlinearProgram(x, f, g=x[0] + 2 * x[1] - p[0] * p[1], p=p, lbg=-np.inf, ubg=0.0)
    P = np.array([[1.0, 2.0], [0.5, -1.0], [np.nan, 0.0], [2.0, 0.3]])
    batch = nlp.solve_many(p=P)
    jx, jl = nlp.sensitivity_many(batch, p=P)
    assert np.isnan(jx[2]).all()
    for i in (0, 1, 3):
        single = nlp.solve(p=P[i])
        sx, sl = nlp.sensitivity(single, p=P[i])
        np.testing.assert_allclose(jx[i], sx, atol=1e-7)
        np.testing.assert_allclose(jl[i], sl, atol=1e-7)
    h = 1e-6
    e = np.array([0.0, h])
    fd = (nlp.solve(p=P[0] + e).x - nlp.solve(p=P[0] - e).x) / (2 * h)
    np.testing.assert_allclose(jx[0][:, 1], fd, atol=1e-5)


def test_nlp_input_errors() -> None:
    x = ca.SX.sym("x", 2)
    with pytest.raises(SolverTypeError, match="casadi SX or MX"):
        NonlinearProgram(np.zeros(2), ca.sumsqr(x))
    nlp = NonlinearProgram(x, ca.sumsqr(x))
    with pytest.raises(SolverInputError, match=r"x0 must have shape \(2,\)"):
        nlp.solve(x0=[1.0, 2.0, 3.0])
    with pytest.raises(SolverInputError, match="exceeds"):
        nlp.solve(lbx=[1.0, 1.0], ubx=[0.0, 0.0])
    with pytest.raises(SolverTypeError, match="put the parameter into g"):
        NonlinearProgram(x, ca.sumsqr(x), g=x[0], ubg=x[1])


@pytest.mark.parametrize("seed", range(3))
def test_lp_basis_codes_agree_with_highs(seed: int) -> None:
    from ohio_opt.solvers import Basis

    rng = np.random.default_rng(seed)
    c, A, b = random_lp(rng, 10, 7)
    lp = LinearProgram(c, A_ub=A[:7], b_ub=b[:7], A_eq=A[7:], b_eq=A[7:] @ np.ones(7),
                       lb=0.0, ub=3.0)
    r = lp.solve()
    assert r.status is Status.OPTIMAL
    ref = lp._highs.getBasis()
    ref_col = np.array([int(s.value) for s in ref.col_status])
    ref_row = np.array([int(s.value) for s in ref.row_status])
    np.testing.assert_array_equal(r.col_basis == Basis.BASIC, ref_col == Basis.BASIC)
    np.testing.assert_array_equal(r.row_basis == Basis.BASIC, ref_row == Basis.BASIC)
    nb = ref_col != Basis.BASIC
    np.testing.assert_array_equal(r.col_basis[nb], ref_col[nb])
    nb_ub = (ref_row != Basis.BASIC)[:7]
    np.testing.assert_array_equal(r.row_basis[:7][nb_ub], ref_row[:7][nb_ub])


def test_lp_solves_after_another_highs_user_started_the_thread_pool():
    """HiGHS's thread pool is process-wide; cvxpy's HiGHS starting it first must not break us."""
    x = cp.Variable(2)
    cp.Problem(cp.Minimize(cp.sum(x)), [x >= 1]).solve(solver=cp.HIGHS)
    lp = LinearProgram(c=[1.0, 1.0], A_ub=[[-1.0, -1.0]], b_ub=[-2.0])
    batch = lp.solve_many(b_ub=np.array([[-2.0], [-3.0]]))
    assert all(s is Status.OPTIMAL for s in batch.status)
    np.testing.assert_allclose(batch.objective, [2.0, 3.0])


@pytest.mark.parametrize(("env", "expected"), [("3", 3), ("1,2", 1), ("", None), ("x", None)])
def test_batched_qp_threads_honour_omp_num_threads(monkeypatch, env, expected) -> None:
    """Without num_threads a large batch uses OMP_NUM_THREADS, else all cores."""
    import os

    import proxsuite

    rng = np.random.default_rng(3)
    P, q, A, b, C, h = _random_qp(rng, 4, 1, 3)
    qp = QuadraticProgram(P, q, A, b, C, None, h)
    seen: list[int] = []
    real = proxsuite.proxqp.dense.solve_in_parallel

    def spy(batch, num_threads):
        seen.append(num_threads)
        return real(batch, num_threads=num_threads)

    monkeypatch.setattr(proxsuite.proxqp.dense, "solve_in_parallel", spy)
    monkeypatch.setenv("OMP_NUM_THREADS", env)
    batch = qp.solve_many(q=q + rng.normal(size=(40, 4)))
    assert all(s is Status.OPTIMAL for s in batch.status)
    assert seen == [expected or max(1, os.cpu_count() or 1)]
