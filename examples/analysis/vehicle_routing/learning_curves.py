"""How the NYC INF scores move with more updates (OHIO / E2E IQL) and episodes (OHIO SAC).

At the ``reduced`` preset's width (64) on the runner's shared NYC INF dataset (500
episodes) and evaluation episodes (5, from ``EVAL_SEED``), normalised by the 6-step
oracle on the same episodes: IQL evaluated after 250, 500, 1,000, 2,000 and 4,000
updates; SAC trained online from scratch (100 warm-up steps) and evaluated after 5, 10,
20 and 40 episodes. Writes ``results/vehicle_routing/learning_curves.json`` (under the
repository root, wherever it is run from; ``--out`` another file)::

    OHIO_CACHE=... python examples/analysis/vehicle_routing/learning_curves.py
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from ohio_opt.experiments import CellContext
from ohio_opt.problems.vehicle_routing import POLICIES, evaluate_policy, load_scenario
from ohio_opt.problems.vehicle_routing.agents import (
    AgentSettings,
    agent_returns,
    e2e_dataset,
    make_env,
    make_learner,
    make_sac,
    node_features,
    ohio_dataset,
)
from ohio_opt.problems.vehicle_routing.experiment import DOMAIN, EVAL_SEED

CITY, ROW = "nyc_brooklyn", "nyc_brooklyn INF"
UPDATES = (250, 500, 1000, 2000, 4000)
EPISODES = (5, 10, 20, 40)
RESULTS = Path(__file__).resolve().parents[3] / "results" / "vehicle_routing"


def main() -> dict[str, object]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=RESULTS / "learning_curves.json")
    args = parser.parse_args()
    preset = DOMAIN.preset("reduced")
    cell = DOMAIN.cells("reduced", rows=[ROW], columns=["OHIO IQL"])[0]
    ctx = CellContext(cell, preset)
    b = ctx.budget
    sc = load_scenario(CITY)
    evals = int(b["eval_episodes"])
    oracle = float(np.mean(ctx.shared(
        ("oracle", CITY, evals, EVAL_SEED, sc.settings.step_minutes),
        lambda: [s.profit for s in evaluate_policy(sc, "oracle", evals, EVAL_SEED)])))
    traj, high = DOMAIN._datasets(ctx, CITY, "INF")
    settings = AgentSettings(hidden=int(b["width"]))
    out: dict[str, object] = {"oracle": oracle, "width": settings.hidden,
                              "eval_episodes": evals}

    def score(kind: str, learner: object) -> float:
        return round(float(100 * agent_returns(kind, learner, sc, evals, EVAL_SEED).mean()
                           / oracle), 1)

    for kind in ("OHIO", "E2E"):
        learner = make_learner(kind, "IQL", sc, 0, settings)
        data = (ohio_dataset(high, sc.n_regions, learner) if kind == "OHIO"
                else e2e_dataset(traj, sc, learner))
        done, curve, t0 = 0, [], time.perf_counter()
        for target in UPDATES:
            learner.fit(data, target - done, progress=False)
            done = target
            curve.append((target, score(kind, learner)))
            print(kind, "IQL", curve[-1], f"{time.perf_counter() - t0:.0f} s", flush=True)
        out[f"{kind} IQL"] = curve
    features = np.concatenate([node_features(DOMAIN._datasets(ctx, CITY, p)[0].observations,
                                             sc.n_regions) for p in POLICIES])
    sac = make_sac(sc, 0, settings=settings, kind="OHIO", warmup_steps=int(b["sac_warmup"]))
    sac.normalizer.fit(features)
    curve = []

    def check(episode: int, _: float) -> None:
        if episode + 1 in EPISODES:
            curve.append((episode + 1, score("OHIO", sac)))
            print("OHIO SAC", curve[-1], flush=True)

    sac.train_online(make_env("OHIO", sc, sac), max(EPISODES), seed=1, progress=False,
                     callback=check)
    out["OHIO SAC"] = curve
    args.out.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
