"""One-off: store the cells of the first ``reduced`` run (before the runner) as records.

That run (``examples/robosuite.py`` at commit 2a056ba, one process per task) computed the
``reduced`` preset's cells with the same functions, seeds and sizes as
``RobosuiteDomain.run_cell`` and kept each finished cell as a JSON file in its cache
folder (``<cache>/<task>/cells/``: ``<learner>_<setting>_seed<k>.json`` with the episode
returns, successes and timings, ``expert_<setting>.json`` with the expert's returns per
seed). This writes one store record per (row, column, seed) under
``results/robosuite/reduced/``, marked as migrated (the file it came from, the run's
command and commit). A cell's wall time is its evaluation plus its policy's training (an
IQL or Observed-State policy, trained once per seed, is counted in each row it serves).
``--skip`` leaves cells out (for instance ones whose code changed since), which the runner
then computes. Run from the repository root:

    python results/robosuite/migrate_cells.py --cache ~/.cache/ohio-opt/robosuite \
        --skip "modified damping/Door expert"
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ohio_opt import Trajectories
from ohio_opt.experiments import CellOutcome, CellRecord, Store
from ohio_opt.problems.robosuite.experiment import DOMAIN

HERE = Path(__file__).resolve().parent
COMMIT = "2a056ba"
COMMAND = ("python examples/robosuite.py --tasks {task} --cache ~/.cache/ohio-opt/robosuite "
           "--results /tmp/rsrun/{task}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, default=Path("~/.cache/ohio-opt/robosuite"))
    parser.add_argument("--skip", nargs="*", default=[], help='"<row>/<column>" to leave out')
    parser.add_argument("--results", type=Path, default=HERE.parent, help="the store's root")
    args = parser.parse_args()
    cache = args.cache.expanduser()
    store = Store(args.results)
    preset = DOMAIN.preset("reduced")
    cells = {(c.dataset, c.column, c.seed): c for c in DOMAIN.cells("reduced")}
    written = 0
    for task in ("Lift", "Door"):
        folder = cache / task / "cells"
        if not folder.exists():
            continue
        experts = {p.stem[len("expert_"):].replace("_", " "): json.loads(p.read_text())
                   for p in folder.glob("expert_*.json")}
        reference = float(np.mean([x for s in experts["original"]["per_seed"]
                                   for x in s["returns"]]))
        data = Trajectories.load(cache / task / f"{task}_data.npz")
        base_metrics = {"dataset": dict(data.metadata), "transitions": len(data)}
        entries: list[tuple[str, str, int, dict, Path]] = []
        for setting, value in experts.items():
            for k, per in zip(preset.seeds, value["per_seed"], strict=True):
                entries.append((setting, f"{task} expert", k,
                                {"scores": per["returns"], "success": per["success"],
                                 "wall": value["wall_s"] / len(preset.seeds)},
                                folder / f"expert_{setting.replace(' ', '_')}.json"))
        for path in folder.glob("*_seed*.json"):
            stem, seed = path.stem.rsplit("_seed", 1)
            for setting in DOMAIN.rows:
                tag = "_" + setting.replace(" ", "_")
                if stem.endswith(tag):
                    learner = stem[: -len(tag)].replace("_", " ")
                    break
            else:
                raise SystemExit(f"unrecognised cell file {path}")
            row = json.loads(path.read_text())
            entries.append((setting, f"{task} {learner}", int(seed),
                            {"scores": row["returns"], "success": row["success"],
                             "wall": row["wall_s"] + row.get("train_s", 0.0),
                             "residual": row.get("share_residual_over_1e-3")}, path))
        for setting, column, seed, row, path in entries:
            if f"{setting}/{column}" in args.skip:
                continue
            cell = cells[(setting, column, seed)]
            metrics = {"success": row["success"]}
            if not column.endswith("expert"):
                metrics.update(base_metrics)
            if row.get("residual") is not None:
                metrics["share_residual_over_1e-3"] = row["residual"]
            outcome = CellOutcome(scores=row["scores"], reference=reference, metrics=metrics,
                                  budget=preset.budget())
            info = {"command": COMMAND.format(task=task), "commit": COMMIT,
                    "machine": {"cores": 2, "device": "cpu"}, "versions": None,
                    "migrated": {"from": f"<cache>/{task}/cells/{path.name}",
                                 "note": "wall_seconds: evaluation plus the policy's training"}}
            store.write(CellRecord(cell, outcome, row["wall"], info))
            written += 1
    print(f"{written} records written to {store.root / 'robosuite' / 'reduced'}")


if __name__ == "__main__":
    main()
