"""Per-step inference time of OHIO's low-level controller on large synthetic cities.

The paper's runtime table times, per step, OHIO's inference (policy + rebalancing LP), the
E2E network's and the MPC oracle's over 6 and 12 steps ("MPC-Oracle (T = 6)" and
"(T = 12)") on complete graphs with about 16,000, 10,000, 40,000 and 90,000 edges (its
column order; CPLEX, their machine); every cell here prints the paper's figure
(``ohio_opt.problems.paper.RUNTIME``) in parentheses beside ours. Here the rebalancing
LP is the declared ``oo.ImplicitPolicy`` of ``problems/vehicle_routing/controller.py``
solved through ``ohio_opt.solvers`` (network structure detected once, then OR-Tools
min-cost flow on integer data). Per graph we report

* build: declaring the CasADi policy, reading its matrices, detecting the network (once);
* LP per step: median over steps of a solve with fresh idle vehicles, goal and edge times;
* GCN per step: a numpy forward pass of the paper's high-level network (one graph
  convolution with a residual, a 256-unit MLP per node, softplus concentrations) with
  random weights, standing in for the trained policy, whose cost it shares.
* E2E per step: the end-to-end baseline's inference (``problems/vehicle_routing/
  agents.py``, ``ohio_opt.rl``'s edge-wise actor): the same graph convolution, then per
  edge ``relu(W_o h_i + W_d h_j + b)``, a second 256-unit layer, a tanh mean as the share
  of the origin's idle vehicles and ``shares_to_flows`` (no LP), with random weights.

* oracle per step: the MPC oracle's planning LP (``planning_lp`` of
  ``problems/vehicle_routing/policies.py``: passenger, rebalancing and carry-over flows on a
  time-expanded network over each of ``--oracle-horizons`` steps, default 6 and 12, the
  paper's two oracles) built from synthetic requests, prices and trip times and solved
  with HiGHS, as the oracle does. It is told the realised requests, so it bounds what any
  policy can earn; it is not a deployable policy. With 90,000 edges and 6 steps the LP has
  about 1.1 million columns.

Stations ``n`` give ``n (n - 1)`` edges (no self-loops: staying is free).

    python benchmarks/dvr_inference_runtime.py            # 16k, 10k, 40k, 90k edges
    python benchmarks/dvr_inference_runtime.py --quick    # small graphs, seconds
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np

from ohio_opt.problems.paper import RUNTIME
from ohio_opt.problems.vehicle_routing import N_FEATURES, RebalancingLP, apportion
from ohio_opt.problems.vehicle_routing.agents import shares_to_flows
from ohio_opt.problems.vehicle_routing.policies import planning_lp
from ohio_opt.solvers import Status, solve_lp_auto

HIDDEN = 256
# Stations of the complete graphs and the paper's edge column each stands for (its order).
SIZES = ((127, 16_000), (101, 10_000), (201, 40_000), (300, 90_000))
QUICK_SIZES = ((20, None), (40, None))


def _paper(method: str, edges: int | None) -> str:
    cell = RUNTIME.get((method, edges)) if edges is not None else None
    return "" if cell is None else f" ({cell})"


def gcn_forward(x: np.ndarray, adj: np.ndarray, weights: list[np.ndarray]) -> np.ndarray:
    """Dirichlet concentrations from node features (the paper's GNN architecture)."""
    w_conv, w1, w2, w3 = weights
    h = np.maximum(adj @ x @ w_conv, 0.0) + x
    h = np.maximum(h @ w1, 0.0)
    h = np.maximum(h @ w2, 0.0)
    return np.logaddexp(0.0, h @ w3).ravel()


def e2e_forward(x: np.ndarray, adj: np.ndarray, weights: list[np.ndarray],
                origins: np.ndarray, destinations: np.ndarray, idle: np.ndarray) -> np.ndarray:
    """Integer edge flows of the E2E baseline's network (per-edge head on node embeddings)."""
    w_conv, w_o, w_d, b, w_h, w2 = weights
    h = np.maximum(adj @ x @ w_conv, 0.0) + x
    pre = (h @ w_o)[origins] + (h @ w_d)[destinations] + b
    mean = np.tanh(np.maximum(np.maximum(pre, 0.0) @ w_h, 0.0) @ w2).ravel()
    return shares_to_flows((mean + 1.0) / 2.0, idle, origins)


def oracle_step(n: int, horizon: int, rng: np.random.Generator) -> float:
    """Seconds to build and solve one oracle planning LP on a synthetic complete graph."""
    origins, destinations = np.nonzero(~np.eye(n, dtype=bool))
    E = origins.size
    trip = rng.integers(1, 6, (horizon, E))
    price = rng.uniform(5.0, 30.0, (horizon, E))
    requests = rng.poisson(0.05, (horizon, E)).astype(float)
    reb = rng.integers(1, 12, E).astype(float)
    idle = rng.integers(0, 40, n)
    incoming = rng.integers(0, 5, (horizon - 1, n))
    t0 = time.perf_counter()
    cost, A, b, ub = planning_lp(idle, incoming, trip, price, requests, reb, 0.5,
                                 origins, destinations)
    res = solve_lp_auto(cost, A_eq=A, b_eq=b, lb=0.0, ub=ub, network=False)
    seconds = time.perf_counter() - t0
    if res.status is not Status.OPTIMAL:
        raise RuntimeError(f"oracle LP {res.status.value} on n={n}")
    return seconds


def run(n: int, steps: int, rng: np.random.Generator,
        oracle_horizons: tuple[int, ...]) -> dict[str, Any]:
    t0 = time.perf_counter()
    lp = RebalancingLP(n)
    build = time.perf_counter() - t0
    # Symmetric-normalised adjacency of the complete graph with self-loops.
    adj = np.full((n, n), 1.0 / n)
    weights = [rng.normal(0, 0.1, (N_FEATURES, N_FEATURES)),
               rng.normal(0, 0.1, (N_FEATURES, HIDDEN)),
               rng.normal(0, 0.1, (HIDDEN, HIDDEN)),
               rng.normal(0, 0.1, (HIDDEN, 1))]
    e2e_weights = [weights[0], rng.normal(0, 0.1, (N_FEATURES, HIDDEN)),
                   rng.normal(0, 0.1, (N_FEATURES, HIDDEN)), rng.normal(0, 0.1, HIDDEN),
                   rng.normal(0, 0.1, (HIDDEN, HIDDEN)), rng.normal(0, 0.1, (HIDDEN, 1))]
    origins, destinations = np.nonzero(~np.eye(n, dtype=bool))
    e2e_times = []
    lp_times, gcn_times, backends = [], [], set()
    reb = rng.integers(1, 12, n * (n - 1)).astype(float)
    for _ in range(steps):
        q = rng.integers(0, 40, n)
        x = rng.uniform(0, 1, (n, N_FEATURES))
        t0 = time.perf_counter()
        conc = gcn_forward(x, adj, weights)
        goal = apportion(rng.dirichlet(conc + 1e-3), int(q.sum()))
        gcn_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        e2e_flows = e2e_forward(x, adj, e2e_weights, origins, destinations, q)
        e2e_times.append(time.perf_counter() - t0)
        assert np.all(np.bincount(origins, weights=e2e_flows, minlength=n) <= q)
        t0 = time.perf_counter()
        flows, status = lp.solve(q, goal, reb)
        lp_times.append(time.perf_counter() - t0)
        if status is not Status.OPTIMAL:
            raise RuntimeError(f"rebalancing LP {status.value} on n={n}")
        backends.add(lp.last_backend)
    oracle = {h: statistics.median(oracle_step(n, h, rng) for _ in range(max(1, steps // 2)))
              for h in oracle_horizons}
    return {"edges": n * (n - 1), "build": build, "lp": statistics.median(lp_times),
            "gcn": statistics.median(gcn_times), "e2e": statistics.median(e2e_times),
            "oracle": oracle, "backend": ",".join(sorted(backends))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--oracle-horizons", default="6,12",
                        help="comma-separated steps of the oracle's planning LP (default "
                             "6,12: the paper's two oracles)")
    parser.add_argument("--oracle-horizon", type=int, default=None,
                        help="a single oracle horizon (replaces --oracle-horizons)")
    args = parser.parse_args(argv)
    try:
        horizons = ((args.oracle_horizon,) if args.oracle_horizon is not None else
                    tuple(int(h) for h in args.oracle_horizons.split(",") if h.strip()))
    except ValueError:
        parser.error("--oracle-horizons takes comma-separated positive integers")
    if args.steps < 1 or not horizons or min(horizons) < 1:
        parser.error("--steps and the oracle horizons must be positive")
    sizes = QUICK_SIZES if args.quick else SIZES
    rng = np.random.default_rng(0)
    print("Seconds per step, ours (the paper's in parentheses, its graph of about the same "
          "edge count)\n")
    print("| edges | stations | build s | LP s/step | GCN s/step | OHIO s/step | E2E s/step | "
          + " | ".join(f"oracle s/step (H={h})" for h in horizons) + " | solver |")
    print("|---|---|---|---|---|---|---|" + "---|" * len(horizons) + "---|")
    for n, paper_key in sizes:
        r = run(n, args.steps, rng, horizons)
        oracle = " | ".join(f"{r['oracle'][h]:.3f}{_paper(f'MPC-Oracle (T = {h})', paper_key)}"
                            for h in horizons)
        print(f"| {r['edges']:,} | {n} | {r['build']:.2f} | {r['lp']:.4f} | {r['gcn']:.4f} | "
              f"{r['lp'] + r['gcn']:.4f}{_paper('OHIO', paper_key)} | "
              f"{r['e2e']:.4f}{_paper('E2E', paper_key)} | {oracle} | {r['backend']} |",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
