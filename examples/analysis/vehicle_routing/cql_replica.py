"""The research OHIO CQL as ported against a line-by-line replica of the research code's.

Both train on the runner's shared NYC INF dataset of the ``curves-cql`` preset (500
episodes of the research code's data: 3-minute steps, reward pax(t+1) + reb(t), times
0.1) at the same width: ours is ``make_learner("OHIO", "CQL", ...)`` with the default
``ohio_cql="research"``; the replica is ``ResearchCQL`` of
``benchmarks/graph_learner_throughput.py``, the research ``CQL.py`` update re-implemented
line by line (per-transition graphs collated per batch, separate Adam steps and clips per
critic, the critics stepped before the actor, the concentration floor 1e-20, raw inputs)
with its min-Q weight set to the research default 1. Both are deployed through the same
rebalancing LP (the Dirichlet mean as goal shares) and scored every ``--every`` updates
on the table's evaluation episodes, normalised by the 6-step oracle on them; the mean
Q-value of the data's actions on a batch is logged beside. Writes
``results/vehicle_routing/cql_replica.json`` (``--out`` another file)::

    OHIO_CACHE=... python examples/analysis/vehicle_routing/cql_replica.py
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ohio_opt.experiments import CellContext
from ohio_opt.experiments.provenance import tree_state
from ohio_opt.problems.vehicle_routing import evaluate_policy, load_scenario
from ohio_opt.problems.vehicle_routing.agents import (
    AgentSettings,
    agent_returns,
    make_learner,
    ohio_dataset,
)
from ohio_opt.problems.vehicle_routing.experiment import DOMAIN, EVAL_SEED

CITY, ROW = "nyc_brooklyn", "nyc_brooklyn INF"
ROOT = Path(__file__).resolve().parents[3]
RESULTS = ROOT / "results" / "vehicle_routing"


def _replica(width: int, n: int) -> tuple[Any, Any]:
    """The benchmark module and its ``ResearchCQL`` at ``width``, min-Q weight 1
    (``main_CQL.py``'s default)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import graph_learner_throughput as gl
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    return gl, gl.ResearchCQL(n, width=width, min_q_weight=1.0)


def main() -> dict[str, object]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=5000)
    parser.add_argument("--every", type=int, default=1000)
    parser.add_argument("--out", type=Path, default=RESULTS / "cql_replica.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    preset = DOMAIN.preset("curves-cql")
    cell = DOMAIN.cells("curves-cql", rows=[ROW], columns=["OHIO CQL"])[0]
    ctx = CellContext(cell, preset)
    b = ctx.budget
    sc = load_scenario(CITY)
    n, width, evals = sc.n_regions, int(b["width"]), int(b["eval_episodes"])
    oracle = float(np.mean(ctx.shared(
        ("oracle", CITY, evals, EVAL_SEED, sc.settings.step_minutes),
        lambda: [s.profit for s in evaluate_policy(sc, "oracle", evals, EVAL_SEED)])))
    _, high = DOMAIN._datasets(ctx, CITY, "INF")
    ours = make_learner("OHIO", "CQL", sc, 0, AgentSettings(hidden=width))
    data = ohio_dataset(high, n, ours, reward="research")
    gl, replica = _replica(width, n)
    edges = torch.as_tensor(sc.topology, dtype=torch.long)
    obs = torch.as_tensor(data["observations"], dtype=torch.float32)
    nxt = torch.as_tensor(data["next_observations"], dtype=torch.float32)
    replay = gl.ReplayData([
        gl.PairData(obs[i], edges, nxt[i], edges,
                    torch.tensor(float(data["rewards"][i]) * ours.config.reward_scale),
                    torch.as_tensor(data["actions"][i], dtype=torch.float32))
        for i in range(len(obs))])

    class ReplicaPolicy:
        """The replica's actor as a deployable policy (the Dirichlet mean)."""

        action_support = ours.action_support

        def act(self, observations: np.ndarray, deterministic: bool = True) -> np.ndarray:
            x = torch.as_tensor(np.asarray(observations), dtype=torch.float32)
            flat = x.reshape(-1, n, x.shape[-1])
            with torch.no_grad():
                c = torch.stack([replica.actor(s, edges) for s in flat]).reshape(-1, n)
            shares = (c / c.sum(-1, keepdim=True)).numpy()
            return shares[0] if x.dim() == 2 else shares

    def score(learner: object) -> float:
        return round(float(100 * agent_returns("OHIO", learner, sc, evals, EVAL_SEED).mean()
                           / oracle), 1)

    tree = tree_state(DOMAIN.__module__)
    out: dict[str, object] = {"row": ROW, "width": width, "oracle": oracle,
                              "eval_episodes": evals, "transitions": len(obs),
                              "commit": tree.commit, "changed": list(tree.changed),
                              "command": " ".join(["cql_replica.py", *sys.argv[1:]])}
    random.seed(0)
    torch.manual_seed(0)
    # (updates, normalised score, mean Q of the data's actions on a batch)
    curve: list[tuple[int, float, float | None]] = [(0, score(ReplicaPolicy()), None)]
    t0 = time.perf_counter()
    for step in range(1, args.updates + 1):
        batch = replay.sample_batch(ours.config.batch_size)
        replica.update(batch)
        if step % args.every == 0:
            with torch.no_grad():
                q = float(replica.critic1(batch.x_s, batch.edge_index_s,
                                          batch.action.reshape(-1, n)).mean())
            curve.append((step, score(ReplicaPolicy()), round(q, 1)))
            print("replica", curve[-1], f"{time.perf_counter() - t0:.0f} s", flush=True)
    out["replica"] = {"curve": curve, "seconds": time.perf_counter() - t0}
    curve, t0, done = [(0, score(ours), None)], time.perf_counter(), 0
    logged: float | None
    for target in range(args.every, args.updates + 1, args.every):
        history = ours.fit(data, target - done, progress=False)
        done = target
        logged = history[-1].get("critic/q_data_mean") if history else None
        curve.append((target, score(ours),
                      None if logged is None else round(float(logged), 1)))
        print("ours", curve[-1], f"{time.perf_counter() - t0:.0f} s", flush=True)
    out["ours"] = {"curve": curve, "seconds": time.perf_counter() - t0}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
