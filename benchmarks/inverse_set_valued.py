"""Set-valued inverses: is every goal reported as determined right, and every goal that the
data do not determine reported as such? True goals known, in one process.

    python benchmarks/inverse_set_valued.py [--rows N] [--seed S]

1. ``kkt`` on a QP whose goal enters the linear cost (``cp.multiply``): ``min 1/2 |a -
   s|^2 - u.a`` subject to ``-1 <= a <= 1`` and ``sum(a) <= 1.5``, so the action is the
   projection of ``s + u`` onto that set. Where a constraint is active at the true
   action, every goal ``u + n`` with ``n`` in that constraint's normal cone gives the same
   action: the true goal is not determined there, and nowhere else.
2. ``dual_lp`` on a transport LP with L1 deviation auxiliaries: two sources with
   supplies ``s`` (the state), four sinks with delivery goals ``u``, per-transition edge
   costs in ``[1, 3]`` (params) and ``10 |delivered - u|_1`` in the cost. Where the total
   supply falls short of the total goal, some sink is short and raising its goal changes
   nothing: those rows are not determined; elsewhere every goal is delivered exactly.
3. ``kkt`` on box-constrained tracking QPs (``min |a - 2 (u - s)|^2 + 0.1 |M a|^2``,
   ``|a| <= 1``, goal widths 2 and 3): rows whose observed action is inside the box have
   one goal (in closed form); the share of them recovered is the check of the inverse
   running on the relaxed QPs (before it, 10-16 % of them stalled unconverged).

For 1 and 2 each row prints as: rows whose true goal is not determined, rows reported not
determined (``InverseResult.determined`` False), the misses (truth not determined but
reported determined; must be 0) and the wrong ones (reported determined, goal off the
truth by more than 1e-6; must be 0). The exit status is 1 if either count is not 0.

Measured (2-core machine shared with other jobs, ``OMP_NUM_THREADS=1``, defaults, seed
0, 300 rows): the QP has 53 rows whose goal is not determined, 53 reported (before: 2;
51 missed, each reported determined with a goal off by a median 0.149); the transport LP
113 such rows, 113 reported (before: 0; median goal error 0.95), no miss and no wrong
determined goal in either, 0.03 s and 0.87 s (before 0.01 s and 0.12 s: the LP's goal
ranges cost LP probes along each goal component). Box tracking, 1200 rows each: every
one of the 578 (width 2) and 449 (width 3) actions inside the box recovered, none via the
fallback, all rows converged, 0.03 s and 0.04 s (before: 519/578 and 312/449 recovered,
454 and 370 rows via CEM, 1123 and 986 of 1200 converged, 2.5 s and 9.5 s).
"""

from __future__ import annotations

import argparse
import time
import warnings

import cvxpy as cp
import numpy as np

import ohio_opt as oo

TOL = 1e-6


def _report(name: str, truth_free: np.ndarray, res: oo.InverseResult, true: np.ndarray,
            seconds: float) -> int:
    det = res.determined
    err = np.abs(res.goals - true).max(axis=1)
    missed = int(np.sum(truth_free & det))
    wrong = int(np.sum(det & (err > TOL)))
    print(f"{name}: {len(res)} rows, {int(truth_free.sum())} with a goal the data do not "
          f"determine, {int((~det).sum())} reported not determined; missed {missed}, "
          f"reported determined but wrong {wrong}; converged {int(res.converged.sum())}; "
          f"{seconds:.2f} s")
    if truth_free.any():
        print(f"  median goal error on the rows not determined: "
              f"{float(np.median(err[truth_free])):.3g} (a point of the range)")
    return missed + wrong


def linear_cost_qp(n: int, rng: np.random.Generator) -> int:
    s, u, a = cp.Parameter(3), cp.Parameter(3), cp.Variable(3)
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(a - s) - cp.sum(cp.multiply(u, a))),
                      [a <= 1.0, a >= -1.0, cp.sum(a) <= 1.5])
    inv = oo.derive_inverse(oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=u, action=a),
                            method="kkt")
    S, U = rng.normal(0, 0.3, (n, 3)), rng.normal(0, 0.4, (n, 3))
    A = inv.forward(S, U)
    tight = (np.abs(A) > 1 - 1e-7).any(axis=1) | (A.sum(axis=1) > 1.5 - 1e-7)
    t0 = time.perf_counter()
    res = inv.solve(S, actions=A)
    return _report("QP, goal in the linear cost (kkt)", tight, res, U,
                   time.perf_counter() - t0)


def transport_lp(n: int, rng: np.random.Generator) -> int:
    ni, nj = 2, 4
    supply, goal = cp.Parameter(ni), cp.Parameter(nj)
    cost = cp.Parameter((ni, nj))
    f = cp.Variable((ni, nj), nonneg=True)
    prob = cp.Problem(cp.Minimize(cp.sum(cp.multiply(cost, f))
                                  + 10.0 * cp.norm1(cp.sum(f, axis=0) - goal)),
                      [cp.sum(f, axis=1) <= supply])
    inv = oo.derive_inverse(oo.ImplicitPolicy.from_cvxpy(prob, state=supply, goal=goal,
                                                         action=f))
    S, U = rng.uniform(2, 6, (n, ni)), rng.uniform(0.5, 3.0, (n, nj))
    C = rng.uniform(1, 3, (n, ni * nj))
    A = inv.forward(S, U, params=C)
    short = S.sum(axis=1) < U.sum(axis=1) - 1e-9
    t0 = time.perf_counter()
    res = inv.solve(S, actions=A, params=C)
    return _report(f"transport LP with L1 deviation auxiliaries ({inv.method})", short, res,
                   U, time.perf_counter() - t0)


def box_tracking(n: int, rng: np.random.Generator) -> None:
    for nu in (2, 3):
        s, u, a = cp.Parameter(nu), cp.Parameter(nu), cp.Variable(nu)
        M = rng.normal(size=(nu, nu))
        prob = cp.Problem(cp.Minimize(cp.sum_squares(a - 2.0 * (u - s))
                                      + 0.1 * cp.sum_squares(M @ a)), [a <= 1.0, a >= -1.0])
        inv = oo.derive_inverse(oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=u,
                                                             action=a), method="kkt")
        S = rng.normal(0, 1, (n, nu))
        U = S + rng.normal(0, 0.6, (n, nu))
        A = inv.forward(S, U)
        inside = (np.abs(A) < 1 - 1e-6).all(axis=1)
        t0 = time.perf_counter()
        res = inv.solve(S, actions=A)
        dt = time.perf_counter() - t0
        right = np.abs(res.goals - U).max(axis=1) <= TOL
        print(f"box tracking QP, goal width {nu} (kkt): {int(inside.sum())} of {n} actions "
              f"inside the box, {int((inside & right & res.converged).sum())} of them "
              f"recovered within {TOL:g}, {int((inside & res.fallback_used).sum())} via the "
              f"CEM fallback; all rows converged {int(res.converged.sum())}/{n}; {dt:.2f} s")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rows", type=int, default=300, help="rows per case (300)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    with warnings.catch_warnings():
        # The inverse warns about the rows it reports; this script counts them instead.
        warnings.simplefilter("ignore", oo.IdentifiabilityWarning)
        bad = linear_cost_qp(args.rows, rng) + transport_lp(args.rows, rng)
        box_tracking(args.rows * 4, rng)
    print("every reported-determined goal right and every undetermined goal reported:",
          "yes" if bad == 0 else "NO")
    return 0 if bad == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
