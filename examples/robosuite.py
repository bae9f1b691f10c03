"""Tables 2 and 3 of the paper on robosuite Lift and Door: IQL, OHIO and Observed State.

Collects each task's behaviour data (the scripted expert at several exploration-noise
levels under the original OSC), relabels it with the OSC's inverse for every controller
setting, trains IQL (the paper's settings) on the raw commands ("IQL"), on the recovered
goals ("OHIO", one policy per deployed controller) and on the observed next pose
("Observed State"), deploys every policy through robosuite's OSC under the original,
modified-stiffness and modified-damping gains with ``ohio_opt.evaluate``, and prints
Tables 2 and 3 and the scripted expert's rows beside the paper's. Scores are
``100 × return / the noise-free scripted expert's return under the original OSC`` (the
paper's reference is its online SAC agent, which costs hours per task here), mean ± std
over IQL seeds; each cell also shows the share of evaluation episodes that succeeded.
The HRL baselines with a learned low level are not run (their paper figures are shown).
See ``ohio_opt.problems.robosuite.experiment`` for every setting.

    python examples/robosuite.py --quick                 # CI-sized (about 30 s)
    python examples/robosuite.py --results results/robosuite --cache ~/.cache/ohio-opt/robosuite
    python examples/robosuite.py --tasks Door --results results/robosuite   # one task

A run saves its dataset, targets and every finished cell under ``--cache`` and resumes
from them; ``--results`` receives ``table.md`` and ``<task>.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import replace
from pathlib import Path

# This file's name is the package's: without its folder on the path, `import robosuite`
# finds the installed robosuite rather than this script.
_HERE = str(Path(__file__).resolve().parent)
sys.path[:] = [p for p in sys.path if str(Path(p or ".").resolve()) != _HERE]

from ohio_opt.problems.robosuite.experiment import (  # noqa: E402
    COLUMNS,
    QUICK,
    SETTINGS,
    TableConfig,
    markdown_tables,
    run_task,
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="CI-sized run")
    parser.add_argument("--tasks", default="Lift,Door")
    parser.add_argument("--settings", default=",".join(SETTINGS))
    parser.add_argument("--columns", default=",".join(COLUMNS))
    parser.add_argument("--episodes-per-level", type=int, default=None)
    parser.add_argument("--seeds", type=int, default=None, help="number of IQL seeds")
    parser.add_argument("--iql-steps", type=int, default=None)
    parser.add_argument("--eval-episodes", type=int, default=None)
    parser.add_argument("--cache", default=None, help="folder of data, targets and cells")
    parser.add_argument("--results", default=None, help="folder for table.md and JSON")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    for name in ("robosuite_logs", "ohio_opt.rl.base", "ohio_opt.evaluate"):
        logging.getLogger(name).setLevel(logging.WARNING)
    cfg = QUICK if args.quick else TableConfig()
    changes: dict = {"tasks": tuple(args.tasks.split(",")),
                     "settings": tuple(args.settings.split(",")),
                     "columns": tuple(args.columns.split(","))}
    for key, value in (("episodes_per_level", args.episodes_per_level),
                       ("iql_steps", args.iql_steps), ("eval_episodes", args.eval_episodes)):
        if value is not None:
            changes[key] = value
    if args.seeds is not None:
        changes["seeds"] = tuple(range(args.seeds))
    cfg = replace(cfg, **changes)
    t0 = time.perf_counter()
    cache = Path(args.cache).expanduser() if args.cache else None
    runs = {task: run_task(task, cfg, cache) for task in cfg.tasks}
    table = markdown_tables(runs)
    print(table)
    wall = time.perf_counter() - t0
    print(f"\nwall time {wall:.0f} s; per task: " + ", ".join(
        f"{t}: " + ", ".join(f"{k} {v:.0f} s" for k, v in r["wall_s"].items())
        for t, r in runs.items()))
    if args.results:
        out = Path(args.results)
        out.mkdir(parents=True, exist_ok=True)
        (out / "table.md").write_text(table + "\n")
        for task, run in runs.items():
            (out / f"{task}.json").write_text(json.dumps(run, indent=1))


if __name__ == "__main__":
    main()
