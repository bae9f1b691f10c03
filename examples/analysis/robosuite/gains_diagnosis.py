"""Why the logged torques have no exact goal under the modified OSC gains: measurements.

Usage (about 15 minutes on one core)::

    OMP_NUM_THREADS=1 python examples/analysis/robosuite/gains_diagnosis.py [--per-level 50]

Writes ``results/robosuite/gains_diagnosis.md`` (under the repository root, wherever it is
run from; ``--out`` another file). Two measurements:

1. On the reduced preset's datasets (scripted expert under the original OSC, 100 Hz,
   5 substeps per control step; ``--per-level`` windows drawn at random from each of the
   4 noise levels), the OSC's inverse for each controller setting
   (:func:`~ohio_opt.problems.robosuite.inverses.osc_inverse`) with the command range
   widened ``B`` times (robosuite's ``output_max``; ``B = 1`` is robosuite's ±0.05 m /
   ±0.5 rad), fitting the window's 5 substeps or only its first. Reported: the share of
   windows with an exact goal (torque residual below 1e-3 Nm, the norm over the window's
   torques), the share within the research code's stopping loss (the sum over substeps of
   the mean squared error of the 7 torques below 1e-4, i.e. a residual below
   √7e-4 ≈ 0.026 Nm), the median residual and the share of goals on a face of the command
   box; per noise level the share exact.
2. One fresh episode per task at robosuite's default 20 Hz (25 substeps per control step,
   expert at noise 0.3, 100 steps): the same inverse fitted to the first 1, 5 and all 25
   substeps of the *same* windows, so the number of substeps is the only change.

The datasets are read from the runner's cache (``--cache``, the ``<task>_data.npz``
written by the table's runs) or collected here (a few minutes per task).
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

import ohio_opt as oo
from ohio_opt.models.osc import ARM_DOF, policy_params
from ohio_opt.problems.robosuite.collect import collect
from ohio_opt.problems.robosuite.env import CONTROLLER_SETTINGS, TASKS, RobosuiteEnv
from ohio_opt.problems.robosuite.experiment import PRESETS, collect_dataset, config_of
from ohio_opt.problems.robosuite.inverses import osc_inverse

SCRIPT = "examples/analysis/robosuite/gains_diagnosis.py"
RESULTS = Path(__file__).resolve().parents[3] / "results" / "robosuite"
EXACT = 1e-3
#: The research code's GD stops at sum_substeps mean_joints (torque error)^2 < 1e-4.
PAPER_STOP = float(np.sqrt(7e-4))
SCALES = (1.0, 2.0, 4.0, 8.0)


def _solve(x: np.ndarray, tau: np.ndarray, q0: np.ndarray, substeps: int, setting: str,
           scale: float) -> tuple[np.ndarray, np.ndarray, float]:
    state, params = policy_params(x[:, :substeps], q0, terms=True,
                                  torques=tau[:, :ARM_DOF * substeps])
    inverse = osc_inverse(CONTROLLER_SETTINGS[setting], substeps=substeps, output_max=scale)
    t0 = time.perf_counter()
    result = inverse.solve(state, actions=tau[:, :ARM_DOF * substeps], params=params)
    return np.asarray(result.goals), np.asarray(result.residual), time.perf_counter() - t0


def dataset_windows(traj: oo.Trajectories, per_level: int, levels: int,
                    seed: int = 0) -> list[dict[str, Any]]:
    """Measurement 1 on ``per_level`` random windows of each noise level's block."""
    per = len(traj) // levels
    rng = np.random.default_rng(seed)
    idx = np.concatenate([rng.choice(np.arange(k * per, (k + 1) * per), per_level,
                                     replace=False) for k in range(levels)])
    level = idx // per
    x, tau, q0 = traj.substep_states[idx], traj.actions[idx], traj.initial_joints[idx]
    rows = []
    for substeps in (x.shape[1], 1):
        for setting in CONTROLLER_SETTINGS:
            for scale in SCALES:
                goals, res, seconds = _solve(x, tau, q0, substeps, setting, scale)
                rows.append({
                    "substeps": substeps, "setting": setting, "scale": scale,
                    "exact": float(np.mean(res < EXACT)),
                    "paper_stop": float(np.mean(res < PAPER_STOP)),
                    "median": float(np.median(res)),
                    "on_face": float(np.mean(np.any(np.abs(goals) > 1 - 1e-6, axis=1))),
                    "exact_per_level": [float(np.mean(res[level == k] < EXACT))
                                        for k in range(levels)],
                    "seconds": round(seconds, 1)})
                print(json.dumps(rows[-1]), flush=True)
    return rows


def substep_prefixes(task: str) -> list[dict[str, Any]]:
    """Measurement 2: one 20 Hz episode, prefixes of 1, 5 and 25 substeps."""
    env = RobosuiteEnv(task, control_freq=20, horizon=100, seed=3)
    traj = collect(env, 1, noise=0.3, seed=7)
    env.close()
    rows = []
    for substeps in (1, 5, env.substeps):
        for setting in CONTROLLER_SETTINGS:
            for scale in (1.0, 4.0):
                _, res, _ = _solve(traj.substep_states, traj.actions, traj.initial_joints,
                                   substeps, setting, scale)
                rows.append({"substeps": substeps, "setting": setting, "scale": scale,
                             "exact": float(np.mean(res < EXACT)),
                             "median": float(np.median(res))})
                print(json.dumps(rows[-1]), flush=True)
    return rows


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def write_markdown(results: dict[str, Any], path: Path, command: str) -> None:
    lines = ["# Exact goals under the modified OSC gains: measurements", "",
             f"Made by `{command}` (`{SCRIPT}`; its docstring "
             "says what is measured).", ""]
    for task in TASKS:
        r = results[task]
        lines += [f"## {task}: {r['windows']} windows of the reduced dataset "
                  f"({r['per_level']} per noise level {r['noise_levels']})", "",
                  "| fitted substeps | controller | output_max × | exact (%) | within the "
                  "research code's stop (%) | median residual (Nm) | goal on a face (%) | "
                  "exact per noise level (%) |", "|---|---|---|---|---|---|---|---|"]
        for row in r["dataset"]:
            lines.append(
                f"| {row['substeps']} | {row['setting']} | {row['scale']:g} | "
                f"{_pct(row['exact'])} | {_pct(row['paper_stop'])} | {row['median']:.3g} | "
                f"{_pct(row['on_face'])} | "
                + " / ".join(_pct(v) for v in row["exact_per_level"]) + " |")
        lines += ["", f"{task}, one 20 Hz episode (25 substeps per step, noise 0.3, 100 "
                  "steps): the same windows fitted on their first 1, 5 or 25 substeps.", "",
                  "| fitted substeps | controller | output_max × | exact (%) | median "
                  "residual (Nm) |", "|---|---|---|---|---|"]
        for row in r["prefixes"]:
            lines.append(f"| {row['substeps']} | {row['setting']} | {row['scale']:g} | "
                         f"{_pct(row['exact'])} | {row['median']:.3g} |")
        lines.append("")
    path.write_text("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--per-level", type=int, default=50)
    parser.add_argument("--cache", type=Path,
                        default=Path(os.environ.get("OHIO_CACHE", "~/.cache/ohio-opt"))
                        .expanduser() / "robosuite")
    parser.add_argument("--out", type=Path, default=RESULTS / "gains_diagnosis.md")
    args = parser.parse_args()
    warnings.simplefilter("ignore", oo.IdentifiabilityWarning)
    cfg = config_of(PRESETS["reduced"])
    results: dict[str, Any] = {}
    t0 = time.perf_counter()
    for task in TASKS:
        path = args.cache / task / f"{task}_data.npz"
        traj = oo.Trajectories.load(path) if path.exists() else collect_dataset(task, cfg)
        levels = len(traj.metadata.get("noise_levels", cfg.noise_levels))
        results[task] = {"windows": levels * args.per_level, "per_level": args.per_level,
                         "noise_levels": list(traj.metadata.get("noise_levels",
                                                                cfg.noise_levels)),
                         "dataset": dataset_windows(traj, args.per_level, levels),
                         "prefixes": substep_prefixes(task)}
    command = f"OMP_NUM_THREADS=1 python {SCRIPT}"
    if args.per_level != 50:
        command += f" --per-level {args.per_level}"
    write_markdown(results, args.out, command)
    print(f"wrote {args.out} in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
