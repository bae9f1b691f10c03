"""Our relabelled OHIO goals against the goals the research code's OHIO datasets store.

The research code's ``create_dataset.py`` runs no inverse for its OHIO (``_distr``)
datasets: for INF and DTV it stores ``flow_to_dist(flows, acc)``, the idle vehicles after
the applied flows as shares of the fleet, and for DISP (and PROP) the behaviour policy's
own goal before it is rounded to vehicles. On the runner's shared NYC datasets of the
``curves-cql`` preset this script compares ``goal_fractions`` of our dual-LP relabelling
with ``flow_to_dist`` of the same rows and, for DISP, with the Dirichlet draws replayed
from the policy's seeds (the draws are reproduced exactly: every row's rounding lies
within 1 / fleet of its draw). Prints one line per row and writes
``results/vehicle_routing/research_goals.json`` (``--out`` another file)::

    OHIO_CACHE=... python examples/analysis/vehicle_routing/research_goals.py
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ohio_opt.experiments import CellContext
from ohio_opt.problems.vehicle_routing import load_scenario
from ohio_opt.problems.vehicle_routing.collect import SEED_STRIDE, goal_fractions
from ohio_opt.problems.vehicle_routing.controller import incidence
from ohio_opt.problems.vehicle_routing.experiment import DOMAIN

CITY = "nyc_brooklyn"
PRESET = "curves-cql"
RESULTS = Path(__file__).resolve().parents[3] / "results" / "vehicle_routing"


def flow_to_dist(idle: np.ndarray, flows: np.ndarray) -> np.ndarray:
    """The research code's ``flow_to_dist``, batched: ``(idle - out + in) / sum(idle)``,
    the flows' out- and in-degrees from the rebalancing LP's ``incidence``."""
    _, _, out, in_ = incidence(idle.shape[1])
    after = idle - (out @ flows.T).T + (in_ @ flows.T).T
    total = idle.sum(axis=1, keepdims=True)
    return after / np.where(total > 0, total, 1.0)


def disp_draws(traj, n: int) -> np.ndarray:
    """DISP's Dirichlet(1) draw of every row, replayed from its episode's seed."""
    episode = np.asarray(traj["episode"]).astype(int)
    step = np.asarray(traj["step"]).astype(int)
    seed, steps = int(traj.metadata["seed"]), int(step.max()) + 1
    # One generator per episode, as the policy draws them: (episodes, steps, n).
    draws = np.stack([np.random.default_rng(seed * SEED_STRIDE + e).dirichlet(np.ones(n), steps)
                      for e in range(int(episode.max()) + 1)])
    return draws[episode, step]


def compare(policy: str) -> dict[str, float]:
    cell = DOMAIN.cells(PRESET, rows=[f"{CITY} {policy}"], columns=["OHIO CQL"])[0]
    ctx = CellContext(cell, DOMAIN.preset(PRESET))
    traj, high = DOMAIN._datasets(ctx, CITY, policy)
    sc = load_scenario(CITY)
    ours = goal_fractions(high)
    idle = np.asarray(traj["idle"], dtype=float)
    research = flow_to_dist(idle, np.asarray(traj.actions, dtype=float))
    fleet = idle.sum(axis=1)
    out = {"rows": len(ours), "stations": sc.n_regions, "median_fleet": float(np.median(fleet)),
           "max_abs_vs_flow_to_dist": float(np.abs(ours - research).max()),
           "zero_shares": float(np.mean(ours <= 0.0)), "mean_share": 1.0 / sc.n_regions}
    if policy == "DISP":
        draws = disp_draws(traj, sc.n_regions)
        gap = np.abs(ours - draws)
        out.update(mean_abs_vs_draws=float(gap.mean()), max_abs_vs_draws=float(gap.max()),
                   rows_within_one_vehicle=float(np.mean(gap.max(axis=1)
                                                         <= 1.0 / fleet + 1e-9)),
                   draws_below_one_vehicle=float(np.mean(draws < 1.0 / fleet[:, None])))
    return out


def main() -> dict[str, object]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", nargs="+", default=["INF", "DISP"],
                        choices=["INF", "DTV", "PROP", "DISP"])
    parser.add_argument("--out", type=Path, default=RESULTS / "research_goals.json")
    args = parser.parse_args()
    report: dict[str, object] = {"city": CITY, "preset": PRESET}
    for policy in args.rows:
        report[policy] = row = compare(policy)
        print(policy, json.dumps(row))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    return report


if __name__ == "__main__":
    main()
