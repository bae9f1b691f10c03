"""Inverse throughput: the batched analytic and Gauss-Newton inverses against the
per-transition Adam loop of the research code, on the same data, in one process.

    python benchmarks/inverse_throughput.py [--quick] [--adam-transitions K]

1. Analytic inverse, 4 states, horizon 5 (finite-horizon LQR with one gain per step):
   transitions/s at N = 10^5 and 10^6 (target >= 10^6/s on 2 cores).
2. A saturated nonlinear controller (clipped LQR-like gains on a damped two-joint arm with
   gravity-like sin terms, 4 states, horizon 5) on 1,000 transitions: our batched
   Gauss-Newton against a faithful per-transition Adam loop in PyTorch (lr 0.01, at most
   1000 steps, stop when the loss changes by < 1e-6 at two consecutive 10-step checks,
   start at the observed s_T): the wall-time ratio (target >= 1,000x) and both median
   residuals (ours must not be worse). ``--adam-transitions K`` runs the Adam loop on the
   first K transitions only and scales its time to all of them (stated in the output).
3. Goal priors and the trajectory-level inverse on a Reacher-sized dataset (the paper's
   250 episodes of 199 five-step windows, the reacher LQR's analytic inverse with its
   per-window linearisation and gains as params; 40 episodes with ``--quick``): windows/s
   of the per-window inverse, the same with a prior toward the observed end state, and
   ``solve_trajectory`` (temporal prior, every episode jointly), each with its ratio to
   the per-window inverse (target: the trajectory-level inverse within 3x). Then the
   saturated controller of 2., Gauss-Newton per window, with a prior, and jointly.
"""

from __future__ import annotations

import argparse
import time

import casadi as ca
import numpy as np

import ohio_opt as oo
from ohio_opt.models import goal_conditioned_lqr, riccati_gains

DT = 0.05
GAIN_B = np.array([[1.0, 0.0], [0.3, 1.0]])
GRAVITY = np.array([4.0, 2.0])
DAMPING = 0.5
K_ARM = np.array([[-3.0, -0.5, -1.0, -0.2], [-0.4, -2.5, -0.1, -0.8]])
HORIZON = 5


def analytic_case(n: int, rng: np.random.Generator) -> tuple[float, float]:
    A = np.eye(4) + DT * np.array([[0, 0, 1, 0], [0, 0, 0, 1], [-1, 0.2, -0.1, 0], [0.1, -1, 0,
                                                                                  -0.1]])
    B = DT * np.array([[0, 0], [0, 0], [1, 0], [0.2, 1]])
    dyn = oo.Dynamics.linear(A, B)
    gains = riccati_gains(A, B, np.diag([10, 10, 1, 1]), 0.1 * np.eye(2), HORIZON)
    pols = goal_conditioned_lqr(gains, state=dyn.state)
    inv = oo.derive_inverse(pols, dyn, horizon=HORIZON)
    S0 = rng.standard_normal((n, 4))
    U = rng.standard_normal((n, 4))
    ST = inv.forward(S0, U) if n <= 10_000 else _lti_rollout(A, B, gains, S0, U)
    inv.solve(S0[:1000], ST[:1000])  # warm-up
    t0 = time.perf_counter()
    res = inv.solve(S0, ST)
    dt = time.perf_counter() - t0
    return n / dt, float(np.median(res.residual))


def _lti_rollout(A, B, gains, S0, U):
    s = S0.copy()
    for K in gains:
        s = s @ A.T + ((s - U) @ K.T) @ B.T
    return s


def arm_declaration():
    s, u, a = ca.SX.sym("s", 4), ca.SX.sym("u", 4), ca.SX.sym("a", 2)
    q, v = s[:2], s[2:]
    acc = ca.mtimes(ca.DM(GAIN_B), a) - ca.DM(GRAVITY) * ca.sin(q) - DAMPING * v
    v_next = v + DT * acc
    dyn = oo.Dynamics(state=s, action=a, next_state=ca.vertcat(q + DT * v_next, v_next))
    act = ca.fmin(ca.fmax(ca.mtimes(ca.DM(K_ARM), s - u), -1.0), 1.0)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=act)
    return pol, dyn


def torch_rollout(torch, s0, u):
    s = s0
    Bt = torch.tensor(GAIN_B)
    g = torch.tensor(GRAVITY)
    K = torch.tensor(K_ARM)
    for _ in range(HORIZON):
        a = torch.clamp(K @ (s - u), -1.0, 1.0)
        q, v = s[:2], s[2:]
        v_next = v + DT * (Bt @ a - g * torch.sin(q) - DAMPING * v)
        s = torch.cat([q + DT * v_next, v_next])
    return s


def adam_per_transition(S0: np.ndarray, ST: np.ndarray) -> tuple[np.ndarray, float]:
    """The research code's recipe: one torch Adam loop per transition."""
    import torch

    torch.set_num_threads(1)
    goals = np.zeros_like(S0)
    t0 = time.perf_counter()
    for i in range(S0.shape[0]):
        s0 = torch.tensor(S0[i])
        target = torch.tensor(ST[i])
        u = target.clone().requires_grad_(True)
        opt = torch.optim.Adam([u], lr=0.01)
        last, stalled = None, 0
        for step in range(1, 1001):
            opt.zero_grad()
            loss = torch.nn.functional.mse_loss(torch_rollout(torch, s0, u), target)
            loss.backward()
            opt.step()
            if step % 10 == 0:
                value = float(loss.detach())
                if last is not None and abs(last - value) < 1e-6:
                    stalled += 1
                    if stalled >= 2:
                        break
                else:
                    stalled = 0
                last = value
        goals[i] = u.detach().numpy()
    return goals, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, for CI")
    parser.add_argument("--adam-transitions", type=int, default=None)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)

    print("## Analytic inverse (4 states, horizon 5, finite-horizon LQR)")
    print("| N | transitions/s | median residual |")
    print("|---|---|---|")
    for n in ((10_000, 100_000) if args.quick else (100_000, 1_000_000)):
        rate, med = analytic_case(n, rng)
        print(f"| {n:,} | {rate:,.0f} | {med:.1e} |")

    n = 100 if args.quick else 1000
    k = min(n, args.adam_transitions or (20 if args.quick else n))
    pol, dyn = arm_declaration()
    inv = oo.derive_inverse(pol, dyn, horizon=HORIZON)
    S0 = np.column_stack([rng.uniform(-1, 1, (n, 2)), rng.uniform(-1, 1, (n, 2))])
    U = S0 + rng.uniform(-0.6, 0.6, (n, 4))
    ST = inv.forward(S0, U)
    inv.solve(S0[:10], ST[:10])  # warm-up (map construction)
    t0 = time.perf_counter()
    res = inv.solve(S0, ST)
    t_gn = time.perf_counter() - t0
    goals_adam, t_adam = adam_per_transition(S0[:k], ST[:k])
    res_adam = np.linalg.norm(inv.forward(S0[:k], goals_adam) - ST[:k], axis=1)
    t_adam_all = t_adam * n / k
    print(f"\n## Saturated nonlinear controller ({n} transitions, horizon {HORIZON})")
    print("| method | wall time (s) | per transition (ms) | median residual | converged |")
    print("|---|---|---|---|---|")
    print(f"| ohio-opt gauss_newton (batched) | {t_gn:.3f} | {1e3 * t_gn / n:.3f} | "
          f"{np.median(res.residual):.2e} | {res.converged.mean():.1%} |")
    scaled = "" if k == n else f" (ran {k}, scaled to {n})"
    print(f"| per-transition torch Adam{scaled} | {t_adam_all:.1f} | {1e3 * t_adam / k:.1f} | "
          f"{np.median(res_adam):.2e} | - |")
    print(f"\nspeed-up: {t_adam_all / t_gn:,.0f}x (target >= 1,000x); median residual on the "
          f"same {k} transitions: ours {np.median(res.residual[:k]):.1e}, Adam "
          f"{np.median(res_adam):.1e}")
    prior_and_trajectory(args.quick, rng, inv, S0, ST)
    return 0


def _best_of(fn, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def prior_and_trajectory(quick: bool, rng: np.random.Generator, gn_inv, S0, ST) -> None:
    """Section 3: priors and the trajectory-level inverse beside the per-window inverse."""
    import warnings

    from ohio_opt.errors import IdentifiabilityWarning
    from ohio_opt.problems.reacher import reacher_inverse

    warnings.simplefilter("ignore", IdentifiabilityWarning)
    episodes, windows = (40 if quick else 250), 199
    n = episodes * windows
    ri = reacher_inverse("analytic")
    x0 = rng.uniform(-1, 1, (n, 4))
    params = ri.params(x0)
    inv = ri.inverse
    xT = inv.forward(x0, x0 + rng.normal(0, 0.5, (n, 4)), params=params)
    xT = xT + rng.normal(0, 0.01, xT.shape)
    labels = np.repeat(np.arange(episodes), windows)
    inv.solve(x0[:64], xT[:64], params={k: v[:64] for k, v in params.items()})  # warm-up
    rows = [
        ("analytic, per window", lambda: inv.solve(x0, xT, params=params)),
        ("analytic + prior (end state, W = 0.1)",
         lambda: inv.solve(x0, xT, params=params, prior=xT, prior_weight=0.1)),
        ("trajectory-level (temporal prior 0.1)",
         lambda: inv.solve_trajectory(x0, xT, params=params, episodes=labels,
                                      temporal_prior=0.1)),
        ("trajectory-level + prior",
         lambda: inv.solve_trajectory(x0, xT, params=params, episodes=labels,
                                      temporal_prior=0.1, prior=xT, prior_weight=0.1)),
    ]
    print(f"\n## Priors and the trajectory-level inverse (reacher LQR, analytic, {episodes} "
          f"episodes x {windows} windows = {n:,})")
    print("| inverse | wall time (s) | windows/s | time / per-window |")
    print("|---|---|---|---|")
    base = None
    for label, fn in rows:
        t = _best_of(fn)
        base = base or t
        print(f"| {label} | {t:.3f} | {n / t:,.0f} | {t / base:.2f}x |")
    print("target: the trajectory-level inverse within 3x of the per-window one")

    m = S0.shape[0]
    per_episode = 20
    labels = np.repeat(np.arange(m // per_episode + 1), per_episode)[:m]
    rows = [
        ("gauss_newton, per window", lambda: gn_inv.solve(S0, ST)),
        ("gauss_newton + prior (end state, W = 0.1)",
         lambda: gn_inv.solve(S0, ST, prior=ST, prior_weight=0.1)),
        ("trajectory-level Levenberg-Marquardt (temporal prior 0.1)",
         lambda: gn_inv.solve_trajectory(S0, ST, episodes=labels, temporal_prior=0.1)),
    ]
    print(f"\n## Priors and the trajectory-level inverse (saturated controller, {m} windows, "
          f"episodes of {per_episode})")
    print("| inverse | wall time (s) | windows/s | time / per-window |")
    print("|---|---|---|---|")
    base = None
    for label, fn in rows:
        t = _best_of(fn, 1 if quick else 2)
        base = base or t
        print(f"| {label} | {t:.3f} | {m / t:,.0f} | {t / base:.2f}x |")
    print("(the joint solve includes the per-window solve that starts it)")


if __name__ == "__main__":
    raise SystemExit(main())
