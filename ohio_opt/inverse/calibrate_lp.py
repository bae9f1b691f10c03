"""``calibrate`` for LP controllers: unknown cost coefficients with latent goals.

The controller is ``min_x c(s, p, theta)^T x`` over ``A_ub x <= b0_ub + B_ub u``, ``A_eq x
= b0_eq + B_eq u``, ``x >= 0`` (free actions split, as ``dual_lp`` does), with ``c``
affine in ``theta``. For fixed goals the observed ``x_i`` are optimal exactly when dual
certificates ``(lambda_i <= 0, mu_i)`` with ``A_ub^T lambda_i + A_eq^T mu_i <= c_i(theta)``
close the duality gap ``c_i^T x_i - b_ub,i^T lambda_i - b_eq,i^T mu_i``, which is linear in
``(theta, lambda_i, mu_i)``: one sparse LP over theta and every transition's certificate
minimises the summed gap. Goals come from ``dual_lp`` at the current ``theta``; the two
steps alternate until ``theta`` settles.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sp

from ..errors import IdentifiabilityWarning, InverseError, MethodNotApplicableError
from .contract import Batch
from .derive import Inverse
from .result import InverseResult

__all__ = ["calibrate_lp", "LPCalibration"]

# The summed duality gap may exceed its minimum by this fraction of the observed
# actions' total cost (plus 1) in the stages that pick a point and the ranges.
GAP_SLACK = 1e-7


@dataclass(frozen=True)
class LPCalibration:
    """What the LP path finds; ``calibrate`` turns it into a ``CalibrationResult``."""

    theta: np.ndarray
    theta_range: np.ndarray
    """``(k, 2)``: each component's interval over the near-optimal set of costs."""
    gap: float
    """The least summed duality gap at the last goals."""
    goals: InverseResult
    converged: bool
    message: str
    iterations: int


def _check_structure(inverse: Inverse, theta_index: Sequence[int]) -> None:
    from .implicit import DualLP

    if not isinstance(inverse._impl, DualLP):
        raise MethodNotApplicableError(
            "calibrate does not take LPs with auxiliary decision variables (the "
            "certificates would have to absorb the unobserved auxiliaries); declare the "
            "LP over the observed action alone."
        )
    syms = [inverse._fmap.layout.symbols[i] for i in theta_index]
    flat = ca.vertcat(*[ca.vec(s) for s in syms])
    for t, pol in enumerate(inverse._fmap.policies):  # type: ignore[union-attr]
        own = [s for s in syms if any(s is q or (type(s) is type(q) and s.shape == q.shape
                                                and ca.is_equal(s, q)) for q in pol.params)]
        if not own:
            continue
        if ca.depends_on(pol.constraint_expr, flat):
            raise MethodNotApplicableError(
                f"the parameters enter the constraints of step {t}'s LP; calibrate "
                f"estimates LP cost coefficients only (parameters in the objective)."
            )
        c = ca.gradient(pol.objective, pol.decision)
        if not ca.is_linear(c, flat):
            raise MethodNotApplicableError(
                f"step {t}'s LP cost is not affine in the parameters; calibrate needs "
                f"c(s, p, theta) affine in theta."
            )


def _vectors(inverse: Inverse, batch: Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                      np.ndarray]:
    """``(X, C, b0_ub, b0_eq)`` per transition in the split (non-negative) variables, as
    ``DualLP.solve`` forms them (``DualLP.standard_form``)."""
    impl: Any = inverse._impl
    return impl.standard_form(batch)  # type: ignore[no-any-return]


def _linprog(c: np.ndarray, A_ub: Any, b_ub: np.ndarray, A_eq: Any, b_eq: np.ndarray,
             bounds: list[tuple[float | None, float | None]], unbounded: bool = False
             ) -> np.ndarray | None:
    """HiGHS's solution; None where the LP is unbounded and ``unbounded`` allows it."""
    from scipy.optimize import linprog

    out = linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=b_eq, bounds=bounds,
                  method="highs")
    if out.status == 3 and unbounded:
        return None
    if out.status != 0:
        raise InverseError(
            f"the cost-calibration LP failed ({out.message}); check that the observed "
            f"actions are feasible for their goals and that the bounds on theta admit a "
            f"cost whose sum equals that of initial."
        )
    return np.asarray(out.x, dtype=float)


def calibrate_lp(inverse: Inverse, theta_index: Sequence[int],
                 split: Callable[[np.ndarray], list[np.ndarray]], batch: Batch,
                 theta0: np.ndarray, lo: np.ndarray, hi: np.ndarray, g0: np.ndarray | None,
                 iters: int, tol: float) -> LPCalibration:
    """The LP path of ``calibrate`` (see its docstring): ``theta_index`` are the layout
    positions of theta's symbols and ``split`` cuts the flat theta into their values."""
    _check_structure(inverse, theta_index)
    total = float(np.sum(theta0))
    if total == 0.0:
        raise InverseError(
            "an LP's cost scale is not identifiable, so theta is normalised to the sum of "
            "initial; give initial values whose sum is not 0 (for costs, positive ones)."
        )
    impl: Any = inverse._impl
    k, n = theta0.size, batch.n

    def at(th: np.ndarray) -> Batch:
        p = list(batch.p)
        for i, v in zip(theta_index, split(th), strict=True):
            p[i] = np.tile(v, (1, n))
        return Batch(z=batch.z, y=batch.y, p=p, init=None)

    def solve_goals(th: np.ndarray) -> InverseResult:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", IdentifiabilityWarning)
            return impl.solve(at(th))  # type: ignore[no-any-return]

    # c_i(theta) = c0_i + Cth_i theta, read off at theta = 0 and the unit vectors.
    X, c_zero, b0_ub, b0_eq = _vectors(inverse, at(np.zeros(k)))
    Cth = np.stack([_vectors(inverse, at(np.eye(k)[j]))[1] - c_zero for j in range(k)],
                   axis=2)  # (N, nx, k)
    A_ub, A_eq = impl._A_ub, impl._A_eq
    B_ub, B_eq = impl._B_ub, impl._B_eq
    m_eq = A_eq.shape[0]
    ref = theta0 if g0 is None else g0
    scale_cost = 1.0 + float(np.sum(np.abs(np.einsum("ni,ni->n", X,
                                                     c_zero + Cth @ theta0))))
    th = theta0.copy()
    converged, message, done = False, "alternation limit reached", iters
    res = solve_goals(th)
    ranges = np.column_stack([lo, hi])
    gap = float("nan")
    for count in range(1, iters + 1):
        U = np.nan_to_num(res.goals)
        b_ub = b0_ub + np.asarray(B_ub @ U.T).T
        b_eq = b0_eq + (np.asarray(B_eq @ U.T).T if m_eq else np.zeros((n, 0)))
        th_new, gap, ranges = _theta_step(X, c_zero, Cth, b_ub, b_eq, A_ub, A_eq, lo, hi,
                                          total, ref, scale_cost, g0 is not None)
        res = solve_goals(th_new)
        step = float(np.linalg.norm(th_new - th))
        th = th_new
        if step <= max(tol, 1e-9) * (1.0 + float(np.linalg.norm(th))):
            converged, message, done = True, "theta settled", count
            break
    return LPCalibration(theta=th, theta_range=ranges, gap=gap, goals=res,
                         converged=converged, message=message, iterations=done)


def _theta_step(X: np.ndarray, c_zero: np.ndarray, Cth: np.ndarray, b_ub: np.ndarray,
                b_eq: np.ndarray, A_ub: Any, A_eq: Any, lo: np.ndarray, hi: np.ndarray,
                total: float, ref: np.ndarray, scale_cost: float, use_ref: bool
                ) -> tuple[np.ndarray, float, np.ndarray]:
    """theta for fixed goals: the least summed gap; each component's range over the
    near-optimal set; and a point of it: the nearest to ``ref`` in L1 (``use_ref``: a
    prior), else the mean of the ranges' extreme points (nearest ``ref`` where a range
    is unbounded)."""
    n, nx, k = Cth.shape
    m_ub, m_eq = A_ub.shape[0], A_eq.shape[0]
    m = m_ub + m_eq
    # Variables: theta (k), then per transition (lambda_i (m_ub), mu_i (m_eq)).
    At = sp.hstack([sp.csr_matrix(A_ub).T, sp.csr_matrix(A_eq).T], format="csr")  # (nx, m)
    cert = sp.kron(sp.identity(n, format="csr"), At, format="csr")  # (n nx, n m)
    dual_feas = sp.hstack([sp.csr_matrix(-Cth.reshape(n * nx, k)), cert], format="csr")
    rhs = c_zero.reshape(-1)
    # Summed gap: sum_i (c0_i + Cth_i theta)^T x_i - b_i^T (lambda_i, mu_i).
    gap_theta = np.einsum("nik,ni->k", Cth, X)
    gap_const = float(np.sum(c_zero * X))
    b_all = np.hstack([b_ub, b_eq])  # (n, m)
    obj = np.concatenate([gap_theta, -b_all.reshape(-1)])
    norm_row = sp.csr_matrix(np.concatenate([np.ones(k), np.zeros(n * m)])[None, :])
    bounds: list[tuple[float | None, float | None]] = [
        (None if not np.isfinite(a) else float(a), None if not np.isfinite(b) else float(b))
        for a, b in zip(lo, hi, strict=True)]
    dual_bounds = ([(None, 0.0)] * m_ub + [(None, None)] * m_eq) * n
    z = _linprog(obj, dual_feas, rhs, norm_row, np.array([total]), bounds + dual_bounds)
    if z is None:  # pragma: no cover - the gap is bounded below by weak duality
        raise InverseError("internal: the summed duality gap is unbounded below")
    best = float(obj @ z) + gap_const
    slack = GAP_SLACK * scale_cost
    # Stage 2: among near-optimal costs, the nearest to ref in L1 (t >= |theta - ref|).
    nv = k + n * m
    gap_row = sp.csr_matrix(np.concatenate([obj, np.zeros(k)])[None, :])
    pad = sp.csr_matrix((n * nx, k))
    A2 = sp.vstack([
        sp.hstack([dual_feas, pad]),
        gap_row,
        sp.hstack([sp.identity(k), sp.csr_matrix((k, n * m)), -sp.identity(k)]),
        sp.hstack([-sp.identity(k), sp.csr_matrix((k, n * m)), -sp.identity(k)]),
    ], format="csr")
    b2 = np.concatenate([rhs, [best - gap_const + slack], ref, -ref])
    eq2 = sp.hstack([norm_row, sp.csr_matrix((1, k))], format="csr")
    obj2 = np.concatenate([np.zeros(nv), np.ones(k)])
    z2 = _linprog(obj2, A2, b2, eq2, np.array([total]),
                  bounds + dual_bounds + [(0.0, None)] * k)
    if z2 is None:  # pragma: no cover - an L1 distance is bounded below
        raise InverseError("internal: the L1 stage is unbounded")
    theta = z2[:k]
    # Ranges: min and max of each component over the near-optimal set.
    A3 = sp.vstack([dual_feas, gap_row[:, :nv]], format="csr")
    b3 = np.concatenate([rhs, [best - gap_const + slack]])
    ranges = np.empty((k, 2))
    extremes = []
    for j in range(k):
        for side, sign in ((0, 1.0), (1, -1.0)):
            e = np.zeros(nv)
            e[j] = sign
            zj = _linprog(e, A3, b3, norm_row, np.array([total]), bounds + dual_bounds,
                          unbounded=True)
            ranges[j, side] = -sign * np.inf if zj is None else zj[j]
            if zj is not None:
                extremes.append(zj[:k])
    if not use_ref and extremes and np.all(np.isfinite(ranges)):
        # Without a prior: the mean of the extreme points, inside the (convex) set.
        theta = np.mean(extremes, axis=0)
    return theta, best, ranges
