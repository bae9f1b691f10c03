"""Implicit-controller inverses: transitions/s of ``dual_lp`` and ``kkt``, batched against
the per-transition paths, with a per-transition cvxpy loop beside them, in one process.

    python benchmarks/implicit_inverse_throughput.py [--quick]

1. ``dual_lp`` on a 3-source / 4-sink transport LP (state: supplies, goal: demands,
   params: the 12 edge costs, per transition): ``min c.f  s.t.  sum_j f_ij <= s_i,
   sum_i f_ij >= d_j, f >= 0``. Rows: ohio's default (tight goal in closed form, dual
   certificates in closed form grouped by complementary-slackness pattern, block HiGHS
   LPs for the rest); ohio with ``closed_form_certificate=False`` (one HiGHS LP per
   transition, the method before batching); and the cvxpy peer: for each transition the
   tight goal ``d = sum_i f_ij`` and one cvxpy solve (HiGHS, the problem compiled once
   with parameters) of the LP at that goal, whose optimal value gives the duality gap.
2. ``kkt`` on a 5-step MPC written in cvxpy (double integrator, ``|u| <= 1``, cost
   ``sum_k |x_k - goal|^2 + 0.1 u_k^2``), declared with ``ImplicitPolicy.from_cvxpy``
   with every variable (plan and predicted states) as the observed action. Rows: ohio's
   default (``qp_solver='batched'``: Gauss-Newton on batched active-set QP solves and
   sensitivities), ohio with ``qp_solver='casadi'`` (one CasADi ``qrqp`` call per
   transition), and the cvxpy peer: per transition ``scipy.optimize.least_squares`` over
   the goal, each residual a cvxpy forward solve (OSQP, tight tolerances) with
   finite-difference Jacobians. The peer runs on the first ``--peer`` transitions and
   its time is scaled to all of them (stated in the output).

Residuals: ohio's own (``InverseResult.residual``); for the peers the same quantity
(relative duality gap for the LP, ``|a(goal) - a_obs|`` for the MPC). ``--before`` times
only the default method (for code without the options above). Each ``kkt`` row is the
best of a few runs.

Measured (2-core machine, ``OMP_NUM_THREADS=1``, shared with other jobs, so absolute
rates vary with its load; the ratios are taken within one run): ``kkt`` default 42,478
transitions/s against 3,206/s for the per-transition CasADi path, 13.2x (12.9x against
the 3,281/s the per-transition path had before the batched one existed); with the
machine at a load average of 4, 11.2x (17,646/s against 1,580/s). Before the batched
solves were warm-started and their KKT inverses cached, the default ran at
18,654-21,774/s (5.7-6.6x). All 2000 converge on both paths, residuals below 4e-12,
goals equal to the CasADi path's within 3.6e-15 (median 2.5e-16).
"""

from __future__ import annotations

import argparse
import time
import warnings

import cvxpy as cp
import numpy as np

import ohio_opt as oo

NS, NK = 3, 4
HORIZON, DT = 5, 0.2


def transport() -> tuple:
    s = cp.Parameter(NS, name="supply")
    d = cp.Parameter(NK, name="demand")
    c = cp.Parameter(NS * NK, name="cost")
    f = cp.Variable(NS * NK, name="flow")
    S = np.kron(np.eye(NS), np.ones((1, NK)))
    D = np.kron(np.ones((1, NS)), np.eye(NK))
    prob = cp.Problem(cp.Minimize(c @ f), [S @ f <= s, D @ f >= d, f >= 0])
    return prob, s, d, c, f, D


def mpc() -> tuple:
    A = np.array([[1.0, DT], [0.0, 1.0]])
    B = np.array([[0.5 * DT * DT], [DT]])
    x0 = cp.Parameter(2, name="x0")
    g = cp.Parameter(2, name="goal")
    X = cp.Variable((2, HORIZON + 1), name="X")
    U = cp.Variable((1, HORIZON), name="U")
    cost = 0
    cons = [X[:, 0] == x0]
    for k in range(HORIZON):
        cost = cost + cp.sum_squares(X[:, k + 1] - g) + 0.1 * cp.sum_squares(U[:, k])
        cons += [X[:, k + 1] == A @ X[:, k] + B @ U[:, k], U[:, k] <= 1, U[:, k] >= -1]
    return cp.Problem(cp.Minimize(cost), cons), x0, g, X, U


def timed(fn, repeat: int = 2):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def derive(pol, before: bool, **options):
    if before:
        return oo.derive_inverse(pol)
    return oo.derive_inverse(pol, **options)


def lp_case(N: int, K: int, before: bool, rng: np.random.Generator) -> None:
    prob, s, d, c, f, D = transport()
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=s, goal=d, action=f)
    inv = oo.derive_inverse(pol)
    sup = rng.uniform(5, 10, (N, NS))
    dem = rng.dirichlet(np.ones(NK), N) * sup.sum(1, keepdims=True) * rng.uniform(0.5, 0.95,
                                                                                  (N, 1))
    cost = rng.uniform(1, 5, (N, NS * NK))
    F = inv.forward(sup, dem, params=cost)
    rows = [("ohio dual_lp (default)", inv)]
    if not before:
        rows.append(("ohio dual_lp, one HiGHS LP per transition",
                     derive(pol, before, closed_form_certificate=False)))
    print(f"## dual_lp: transport LP {NS}x{NK}, N = {N}")
    print("| method | s | transitions/s | converged | median residual | max residual | "
          "max goal error |")
    print("|---|---|---|---|---|---|---|")
    rates = {}
    goals = {}
    for name, iv in rows:
        iv.solve(sup[:50], actions=F[:50], params=cost[:50])  # warm-up
        dt, r = timed(lambda iv=iv: iv.solve(sup, actions=F, params=cost))
        rates[name] = N / dt
        goals[name] = r.goals
        print(f"| {name} | {dt:.3f} | {N / dt:,.0f} | {r.converged.mean():.1%} | "
              f"{np.median(r.residual):.1e} | {np.max(r.residual):.1e} | "
              f"{np.abs(r.goals - dem).max():.1e} |")
    # Peer: tight goal in closed form, then one cvxpy LP solve per transition for the gap.
    sp_, dp_, cp_ = (cp.Parameter(NS), cp.Parameter(NK), cp.Parameter(NS * NK))
    fv = cp.Variable(NS * NK)
    S = np.kron(np.eye(NS), np.ones((1, NK)))
    peer = cp.Problem(cp.Minimize(cp_ @ fv), [S @ fv <= sp_, D @ fv >= dp_, fv >= 0])
    t0 = time.perf_counter()
    res_peer, g_peer = np.zeros(K), np.zeros((K, NK))
    for i in range(K):
        g_peer[i] = D @ F[i]
        sp_.value, dp_.value, cp_.value = sup[i], g_peer[i], cost[i]
        peer.solve(solver=cp.HIGHS)
        obj = cost[i] @ F[i]
        res_peer[i] = max(obj - peer.value, 0.0) / (1 + abs(obj))
    t_peer = (time.perf_counter() - t0) * N / K
    rates["peer"] = N / t_peer
    print(f"| per-transition cvxpy (ran {K}, scaled to {N}) | {t_peer:.3f} | {N / t_peer:,.0f} "
          f"| {np.mean(res_peer <= 1e-6):.1%} | {np.median(res_peer):.1e} | "
          f"{np.max(res_peer):.1e} | {np.abs(g_peer - dem[:K]).max():.1e} |")
    base = rates["ohio dual_lp (default)"]
    for name, r in rates.items():
        if name != "ohio dual_lp (default)":
            print(f"default / {name}: {base / r:,.1f}x")
    if not before:
        print("max |goal difference| default vs per-LP path: "
              f"{np.abs(goals[rows[0][0]] - goals[rows[1][0]]).max():.1e}")


def mpc_case(N: int, K: int, before: bool, rng: np.random.Generator) -> None:
    prob, x0, g, X, U = mpc()
    pol = oo.ImplicitPolicy.from_cvxpy(prob, state=x0, goal=g, action=[X, U])
    inv = derive(pol, before, qp_solver="casadi")
    S0 = rng.uniform(-1, 1, (N, 2))
    G = S0 + rng.uniform(-0.6, 0.6, (N, 2))
    Aobs = inv.forward(S0, G)
    sat = np.mean(np.abs(Aobs[:, -HORIZON:]).max(axis=1) >= 1 - 1e-6)
    rows = [("ohio kkt (default)", derive(pol, False) if not before else inv)]
    if not before:
        rows.append(("ohio kkt, qp_solver='casadi' (per transition)", inv))
    print(f"\n## kkt: {HORIZON}-step double-integrator MPC (cvxpy), N = {N}, "
          f"{sat:.0%} with a saturated input")
    print("| method | s | transitions/s | converged | median residual | max residual | "
          "median goal error |")
    print("|---|---|---|---|---|---|---|")
    rates, goals = {}, {}
    for name, iv in rows:
        iv.solve(S0[:20], actions=Aobs[:20])  # warm-up
        # Best of a few runs for each row (the machine's load varies between runs).
        dt, r = timed(lambda iv=iv: iv.solve(S0, actions=Aobs),
                      repeat=3 if "default" in name else 2)
        rates[name] = N / dt
        goals[name] = r.goals
        print(f"| {name} | {dt:.3f} | {N / dt:,.0f} | {r.converged.mean():.1%} | "
              f"{np.median(r.residual):.1e} | {np.max(r.residual):.1e} | "
              f"{np.median(np.abs(r.goals - G).max(axis=1)):.1e} |")
    # Peer: scipy least_squares over the goal, each residual one cvxpy forward solve.
    from scipy.optimize import least_squares

    def fwd(s0, goal):
        x0.value, g.value = s0, goal
        prob.solve(solver=cp.OSQP, eps_abs=1e-10, eps_rel=1e-10, max_iter=100000)
        return np.concatenate([X.value.ravel(order="F"), U.value.ravel(order="F")])

    t0 = time.perf_counter()
    res_peer, err_peer = np.zeros(K), np.zeros(K)
    for i in range(K):
        sol = least_squares(lambda u, i=i: fwd(S0[i], u) - Aobs[i], x0=Aobs[i, -HORIZON - 2:
                                                                           -HORIZON],
                            method="lm", xtol=1e-12, ftol=1e-12)
        res_peer[i] = np.linalg.norm(sol.fun)
        err_peer[i] = np.abs(sol.x - G[i]).max()
    t_peer = (time.perf_counter() - t0) * N / K
    rates["peer"] = N / t_peer
    print(f"| per-transition scipy least_squares + cvxpy (ran {K}, scaled to {N}) | "
          f"{t_peer:.3f} | {N / t_peer:,.0f} | - | {np.median(res_peer):.1e} | "
          f"{np.max(res_peer):.1e} | {np.median(err_peer):.1e} |")
    base = rates["ohio kkt (default)"]
    for name, r in rates.items():
        if name != "ohio kkt (default)":
            print(f"default / {name}: {base / r:,.1f}x")
    if not before:
        ok = np.isfinite(goals[rows[0][0]]).all(1)
        diff = np.abs(goals[rows[0][0]] - goals[rows[1][0]])[ok]
        print(f"|goal difference| default vs casadi path: median {np.median(diff):.1e}, "
              f"max {diff.max(initial=0.0):.1e}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes")
    parser.add_argument("--before", action="store_true",
                        help="time only the default methods (code without the options)")
    parser.add_argument("--peer", type=int, default=None, help="transitions the peers run")
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore")
    rng = np.random.default_rng(0)
    n_lp, n_mpc = (1000, 300) if args.quick else (10_000, 2000)
    k = args.peer or (20 if args.quick else 200)
    lp_case(n_lp, min(k, n_lp), args.before, rng)
    mpc_case(n_mpc, min(max(k // 10, 5), n_mpc), args.before, rng)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
