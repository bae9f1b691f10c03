"""Would a wider command range let OHIO hold under a modified OSC? One seed, measured.

Usage (about 25 minutes per task on a loaded core, most of it the relabelling)::

    OMP_NUM_THREADS=1 python examples/analysis/robosuite/wide_range.py TASK "modified damping" 4

Not the paper's setting: robosuite 1.4.1 and 1.5.2 both default to ±0.05 m / ±0.5 rad per
unit command. Here the deployed OSC has the row's gains *and* ``output_max`` widened
``SCALE`` times (``RobosuiteEnv(output_max=SCALE)``), so a unit command asks for SCALE
times the pose offset. OHIO's targets are the reduced dataset's commands recovered by the
inverse of that controller (``osc_inverse(gains, output_max=SCALE)``); IQL's are the raw
commands, deployed through the same wide controller. Each is trained for the reduced
preset's 2,000 IQL updates with seed 0 and evaluated on the 4 resets of the seed-0 cells
(``eval_seed(0)``), so the returns compare with the table's seed-0 records. Prints one
JSON line per stage and appends the final one to ``results/robosuite/wide_range.jsonl``
(under the repository root, wherever it is run from; ``--out`` another file). The dataset
is read from the runner's cache (``--cache``, the ``<task>_data.npz`` written by the
table's runs) or collected here.
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path

import numpy as np

import ohio_opt as oo
from ohio_opt.agent import HierarchicalAgent
from ohio_opt.problems.robosuite.env import CONTROLLER_SETTINGS, HORIZON, TASKS, RobosuiteEnv
from ohio_opt.problems.robosuite.experiment import (
    PRESETS,
    EnvOSC,
    collect_dataset,
    config_of,
    eval_seed,
    train_iql,
    training_targets,
)
from ohio_opt.problems.robosuite.inverses import osc_inverse, relabel_osc

RESULTS = Path(__file__).resolve().parents[3] / "results" / "robosuite"
SEED = 0
EPISODES = 4


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("task", choices=TASKS)
    parser.add_argument("setting", choices=sorted(CONTROLLER_SETTINGS))
    parser.add_argument("scale", type=float, help="output_max's widening (robosuite's is 1)")
    parser.add_argument("--cache", type=Path,
                        default=Path(os.environ.get("OHIO_CACHE", "~/.cache/ohio-opt"))
                        .expanduser() / "robosuite")
    parser.add_argument("--out", type=Path, default=RESULTS / "wide_range.jsonl")
    args = parser.parse_args()
    task, setting, scale = args.task, args.setting, args.scale
    warnings.simplefilter("ignore", oo.IdentifiabilityWarning)
    cfg = config_of(PRESETS["reduced"])
    t0 = time.perf_counter()
    path = args.cache / task / f"{task}_data.npz"
    traj = oo.Trajectories.load(path) if path.exists() else collect_dataset(task, cfg)
    ds = relabel_osc(traj, osc_inverse(CONTROLLER_SETTINGS[setting], output_max=scale),
                     progress=False)
    rows, res = ds.start_index, np.asarray(ds.residual)
    ohio = {"observations": ds.observations, "rewards": ds.rewards,
            "next_observations": ds.next_observations, "terminals": ds.terminals,
            "timeouts": ds.timeouts,
            "actions": np.hstack([ds.goals, traj.commands[rows, 6:7]])}
    out: dict[str, object] = {
        "task": task, "setting": setting, "output_max_scale": scale,
        "relabel_s": round(time.perf_counter() - t0, 1),
        "share_residual_over_1e-3": float(np.mean(res > 1e-3)),
        "median_residual": float(np.median(res)),
        "share_on_face": float(np.mean(np.any(np.abs(ds.goals) > 1 - 1e-6, axis=1)))}
    print(json.dumps(out), flush=True)

    def make() -> RobosuiteEnv:
        return RobosuiteEnv(task, CONTROLLER_SETTINGS[setting], horizon=HORIZON,
                            seed=eval_seed(SEED), output_max=scale)

    for name, targets in (("OHIO", ohio), ("IQL", training_targets(traj, "IQL"))):
        policy = train_iql(targets, task, SEED, cfg.iql_steps)
        agent = HierarchicalAgent(policy, EnvOSC(), 1, goal_low=-np.ones(7),
                                  goal_high=np.ones(7))
        result = oo.evaluate(agent, make, EPISODES, eval_seed(SEED), record_infos=True,
                             max_steps=HORIZON)
        out[name] = {"returns": [round(float(x), 2) for x in result.returns],
                     "success": (result.info_totals("success") > 0).astype(int).tolist()}
        print(json.dumps({name: out[name]}), flush=True)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out), flush=True)
    with open(args.out, "a") as f:
        f.write(json.dumps(out) + "\n")


if __name__ == "__main__":
    main()
