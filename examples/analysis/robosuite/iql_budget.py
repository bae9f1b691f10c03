"""IQL's learning curve on an online SAC expert's replay buffer, to pick the `sac` budget.

Usage (about an hour per 100,000 updates on a loaded core)::

    OMP_NUM_THREADS=1 python examples/analysis/robosuite/iql_budget.py --task Lift \\
        [--dir SAC_RUNS] [--steps 100000] [--points 10] [--episodes 3]

Reads the replay as it stands in the task's SAC training folder (``--dir``, default
``sac_experts.default_directory()``; a run still training is fine: its checkpointed
episodes), trains IQL on the raw commands (the ``IQL`` column's targets) with the
research code's settings (``iql "research"``) and scores the deployed policy under the
original OSC on ``--episodes`` validation resets of seed 0 (``validation_seed(0)``, never
the evaluation resets) before training and every ``steps / points`` updates. Prints one
line per validation and, at the end, the curve as JSON; nothing is written to disk.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from ohio_opt.problems.robosuite import experiment as ex
from ohio_opt.problems.robosuite.env import HORIZON, TASKS
from ohio_opt.problems.robosuite.sac_experts import default_directory, replay_trajectories


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=TASKS, required=True)
    parser.add_argument("--dir", type=Path, default=None,
                        help="parent of the SAC training folders (default: the cache's)")
    parser.add_argument("--steps", type=int, default=100_000, help="IQL updates")
    parser.add_argument("--points", type=int, default=10, help="validations after the first")
    parser.add_argument("--episodes", type=int, default=3, help="validation episodes")
    args = parser.parse_args()
    traj = replay_trajectories(Path(args.dir or default_directory()) / args.task)
    print(f"{len(traj)} transitions, {traj.metadata['episodes']} episodes", flush=True)
    data = ex.training_targets(traj, "IQL")
    t0 = time.perf_counter()

    def validate(agent: object) -> float:
        result = ex.deploy(agent, args.task, "original", args.episodes, ex.validation_seed(0),
                           HORIZON)
        success = float((result.info_totals("success") > 0).mean())
        print(f"{time.perf_counter() - t0:.0f} s: validation return {result.mean:.1f}, "
              f"success {success:.2f}", flush=True)
        return float(result.mean)

    agent = ex.train_iql(data, args.task, 0, args.steps, validate=validate,
                         validation_points=args.points, settings="research")
    print(json.dumps(agent.validation_curve, default=float))


if __name__ == "__main__":
    main()
