"""One-off: convert the Table 1 runs of ``table1_sac_paper_*.json`` into the results store.

Each old file holds one run (command, commit, budget, wall time) with every evaluation
return per BC seed for each cell; this writes one store record per (row, column, seed) under
``results/reacher/paper/``, keeping the original command, commit and budget and marking the
record as migrated (``"migrated": {...}``, with the file it came from). The cell's wall time
is its share of the run's (the run's wall time over its cells and seeds). Run from the
repository root:

    python results/reacher/migrate_table1.py
"""

from __future__ import annotations

import json
from pathlib import Path

from ohio_opt.experiments import CellOutcome, CellRecord, Store
from ohio_opt.problems.reacher.experiment import DOMAIN

HERE = Path(__file__).resolve().parent
FILES = ("table1_sac_paper_HR.json", "table1_sac_paper_E2E.json",
         "table1_sac_paper_E2E-10C_E2E-10S.json")


def main() -> None:
    store = Store(HERE.parent)
    preset = DOMAIN.preset("paper")
    cells = {(c.dataset, c.column, c.seed): c for c in DOMAIN.cells("paper")}
    written = 0
    for name in FILES:
        run = json.loads((HERE / name).read_text())
        seeds = run["budget"]["seeds"]
        share = run["wall_seconds"] / (len(run["cells"]) * len(seeds))
        for key, entry in run["cells"].items():
            row, column = key.split(" / ", 1)
            source = "HR" if row == "HR" else "E2E"
            for index, seed in enumerate(seeds):
                cell = cells[(row, column, seed)]
                metrics = {"experts": run["experts"][source],
                           "dataset_return_std": run["dataset_returns"][source]["std"]}
                if key in run.get("relabel", {}):
                    metrics["relabel"] = run["relabel"][key]
                outcome = CellOutcome(
                    scores=entry["returns"][index],
                    reference=run["dataset_returns"][source]["mean"], metrics=metrics,
                    budget={**preset.budget(), **run["budget"]})
                info = {"command": run["command"], "commit": run["commit"],
                        "machine": {"cores": 2, "device": "cpu"}, "versions": None,
                        "migrated": {"from": f"results/reacher/{name}",
                                     "run_wall_seconds": run["wall_seconds"],
                                     "note": "wall_seconds is this cell's share of the run's"}}
                store.write(CellRecord(cell, outcome, share, info))
                written += 1
    print(f"{written} records written to {store.root / 'reacher' / 'paper'}")


if __name__ == "__main__":
    main()
