"""Why OHIO-IL trails HIL on the combined Door data: per-controller blocks of the dataset.

For each block of the ``reduced`` preset's combined dataset (original, modified stiffness,
modified damping) this prints how the OHIO relabelling for the deployed original OSC
changes the targets, then trains HIL and OHIO-IL (``train_bc``, the table's settings) on
chosen subsets of the blocks and deploys them under the original OSC exactly as the
table's cells do (same evaluation resets, same reference), printing the normalised score
and the doors opened per subset. It reuses the table's shared dataset and targets (built
on first use, otherwise loaded from the runner's cache).

    OMP_NUM_THREADS=1 python examples/analysis/robosuite_door_expert/block_diagnosis.py
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ohio_opt.experiments import CellContext
from ohio_opt.problems.robosuite.experiment import deploy, eval_seed, expert_reference
from ohio_opt.problems.robosuite.expert_data import (
    COMBINED_SETTINGS,
    DEPLOYED,
    DOMAIN,
    TASK,
    config_of,
    train_bc,
)

SUBSETS = {"damping only": ("modified damping",),
           "original + stiffness": ("original", "modified stiffness")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="reduced")
    parser.add_argument("--subsets", nargs="+", choices=sorted(SUBSETS), default=list(SUBSETS))
    args = parser.parse_args()
    preset = DOMAIN.preset(args.preset)
    cfg = config_of(preset)
    cell = DOMAIN.cells(args.preset, rows=["combined"], columns=["OHIO-IL"])[0]
    context = CellContext(cell, preset)
    traj = DOMAIN.dataset("combined", context)
    hil, _ = DOMAIN.targets("combined", "HIL", context)
    ohio, _ = DOMAIN.targets("combined", "OHIO-IL", context)
    cmd, goal = hil["actions"][:, :6], ohio["actions"][:, :6]
    print("| block | doors opened by the expert | goal = command (1e-4) | torque residual "
          "> 1e-3 Nm | mean ‖position command‖ | mean ‖recovered position goal‖ |")
    print("|---|---|---|---|---|---|")
    success = traj.metadata["success_per_controller"]
    for c, name in enumerate(COMBINED_SETTINGS):
        m = traj.controller == c
        same = np.all(np.abs(goal[m] - cmd[m]) < 1e-4, axis=1).mean()
        print(f"| {name} | {success[c]:.0%} | {same:.1%} | "
              f"{np.mean(ohio['residual'][m] > 1e-3):.1%} | "
              f"{np.linalg.norm(cmd[m, :3], axis=1).mean():.2f} | "
              f"{np.linalg.norm(goal[m, :3], axis=1).mean():.2f} |")
    seeds = preset.seeds
    reference = float(np.mean(context.shared(
        ("expert reference", TASK, DEPLOYED, seeds, cfg.eval_episodes, cfg.horizon),
        lambda: [expert_reference(TASK, DEPLOYED, cfg.eval_episodes, eval_seed(k),
                                  cfg.horizon).returns.tolist() for k in seeds])))
    print("\n| trained on | learner | score (mean ± std over seeds) | doors opened | seconds |")
    print("|---|---|---|---|---|")
    for subset in args.subsets:
        rows = np.isin(traj.controller, [COMBINED_SETTINGS.index(s) for s in SUBSETS[subset]])
        for label, targets in (("HIL", hil), ("OHIO-IL", ohio)):
            t0 = time.perf_counter()
            part = {k: np.asarray(v)[rows] for k, v in targets.items()}
            means, opened = [], 0
            for seed in seeds:
                policy = train_bc(part, seed, cfg.bc_steps, cfg.hidden)
                result = deploy(policy, TASK, DEPLOYED, cfg.eval_episodes, eval_seed(seed),
                                cfg.horizon)
                means.append(100.0 * float(np.mean(result.returns)) / reference)
                opened += int((result.info_totals("success") > 0).sum())
            print(f"| {subset} | {label} | {np.mean(means):.1f} ± {np.std(means):.1f} | "
                  f"{opened}/{len(seeds) * cfg.eval_episodes} | "
                  f"{time.perf_counter() - t0:.0f} |", flush=True)


if __name__ == "__main__":
    main()
