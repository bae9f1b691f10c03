"""Table 1 of the paper on dm_control's reacher (hard): OHIO against its baselines.

Collects an HR dataset (hierarchical expert: goals tracked by the LQR) and an E2E dataset
(flat expert), relabels them with the numerical, analytic and regularised analytic
inverses of the LQR (on the true model, and on a learned model ``A(x)``, ``B(x)`` fitted
on each dataset with an episode split: the ``(learned)`` columns, deployed with that
model's LQR gains), and with the Observed-State baseline, trains BC on each, and on the
raw actions (End-to-End), then evaluates every policy. E2E-10C and E2E-10S invert and
deploy an LQR whose control or state cost is ten times the paper's. Scores are
``100 × return / dataset return``: mean over seeds ± std over every evaluation episode,
the paper's beside in parentheses.

Experts: ``--experts sac`` takes the online SAC experts of
``python -m ohio_opt.problems.reacher.train_experts`` (the paper's: flat SAC for E2E,
hierarchical SAC for HR; a partially trained one is used from its latest checkpoint and
labelled with its step count); ``--experts scripted`` (default) the scripted experts with
behaviour noise. ``--cells paper`` runs only the cells the paper reports.

Observed State. Its goal is the state observed 5 steps later, ``z = x_5`` (angles and
velocities). Measured on the SAC hierarchical expert's data (100 episodes,
``--observed-state``): that step is small (median |q_5 - q_0| 0.19 rad; 0.44 rad while the
arm approaches the target) where OHIO's goal lies 2.3 rad (2.8) ahead, because the LQR has
to be told far more than where the arm should be in 0.1 s. Told ``x_5``, the LQR regulates
toward it at every step, velocities included, and covers only 66 % (72 %) of the step, so
deployed the arm gets to the target about half as fast (median 64 against 32 steps to
the first reward) and then stays there: the baseline scores about as OHIO does (105 vs
110 % of the data's return there; 99.8 in the HR row of the table), not the paper's
≈ 0. Neither the research code's parameterisation (absolute goals scaled to ±4π from the
raw observation: 79), nor the state one step later (92), nor the angles 5 steps later at
rest (40, it creeps) brings it near 0; ours follows the stated definition.

    python examples/reacher.py            # 50 episodes per dataset, 30 evaluation episodes, 3 seeds
    python examples/reacher.py --quick    # a smoke run for CI (about a minute)
    # like for like with the paper, from the shipped SAC experts (results/reacher/experts)
    python examples/reacher.py --experts sac --expert-dir results/reacher/experts \
        --cells paper --episodes 250 --results results/reacher
    python examples/reacher.py --experts sac --expert-dir results/reacher/experts --rows HR \
        --observed-state --episodes 100 --results results/reacher
    python examples/reacher.py --curves --results results/reacher   # SAC learning curves
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ohio_opt.problems.paper import TABLE1, cell_text
from ohio_opt.problems.reacher.collect import collect, episode_seeds
from ohio_opt.problems.reacher.experiment import (
    COLUMNS,
    EVAL_SEED_OFFSET,
    ROWS,
    TableConfig,
    collect_datasets,
    run_table,
    table_cells,
)
from ohio_opt.problems.reacher.learned_model import LearnedModelConfig


def _expert_text(name: str, info: dict) -> str:
    if "env_steps" not in info:
        return f"{name}: {info['behaviour']}"
    state = "trained" if info["finished"] else "partially trained, latest checkpoint"
    return (f"{name}: {info['behaviour']}, {state} ({info['env_steps']} env steps, "
            f"{info['updates']} updates)")


def render(result, cfg: TableConfig) -> str:
    ran = set(table_cells(cfg))
    lines = [
        f"Reacher (hard), normalised score 100 × return / dataset return (mean over seeds ± "
        f"std over all evaluation episodes); BC, {len(cfg.seeds)} seed(s) × "
        f"{cfg.eval_episodes} evaluation episodes; {cfg.episodes} episodes per dataset. "
        "Ours (paper).",
        "Experts: " + "; ".join(_expert_text(n, i) for n, i in result.experts.items()) + ".",
        "",
        "| dataset | " + " | ".join(f"OHIO {c}" if i < 6 else c for i, c in enumerate(COLUMNS))
        + " |",
        "|---|" + "---:|" * len(COLUMNS),
    ]
    for row in cfg.rows:
        cells = []
        for column in COLUMNS:
            paper = cell_text(TABLE1, row, column)
            if (row, column) not in ran:
                cells.append(f"– ({paper})")
                continue
            mean, std = result.normalised(row, column, spread="episodes")
            cells.append(f"{mean:.1f} ± {std:.1f} ({paper})")
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    lines.append("")
    for name, ret in result.expert_returns.items():
        lines.append(f"- expert return on {name} data: {ret.mean():.1f} ± {ret.std():.1f} "
                     f"({result.dataset_sizes[name]} steps)")
    for name, m in result.model_metrics.items():
        lines.append(
            f"- learned model on {name} data ({m['train_transitions']:.0f} training "
            f"transitions, {m['validation_episodes']:.0f} held-out episodes): one-step mse "
            f"train {m['train_mse']:.2e}, validation {m['validation_mse']:.2e} (no-motion "
            f"predictor {m['still_mse']:.2e}), {m['seconds']:.0f} s")
    lines.append("")
    lines.append("(learned): inverse and deployed LQR gains from the learned model; "
                 "mean closed-loop residual below is measured with those gains.")
    lines.append("")
    lines.append("| relabelling | windows | kept | mean residual (own model) | "
                 "mean closed-loop residual (true reacher) | seconds |")
    lines.append("|---|---:|---:|---:|---:|---:|")
    for (row, column), rec in result.relabel.items():
        lines.append(f"| {row} / {column} | {rec['windows']:.0f} | {rec['kept']:.0f} | "
                     f"{rec['residual_mean']:.2e} | {rec['closed_loop_residual_mean']:.2e} | "
                     f"{rec['seconds']:.2f} |")
    lines.append("")
    lines.append(f"total time {result.seconds:.0f} s")
    return "\n".join(lines)


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).parent, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, cwd=Path(__file__).parent,
                               timeout=10).stdout.strip()
        return out.stdout.strip() + (" (with uncommitted changes)" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def table_record(result, cfg: TableConfig, seconds: float) -> dict:
    """The run as JSON: command, commit, budget, experts, every cell ours and the paper's."""
    cells = {}
    for row, column in table_cells(cfg):
        mean, std = result.normalised(row, column, spread="episodes")
        _, seed_std = result.normalised(row, column)
        cells[f"{row} / {column}"] = {
            "mean": mean, "std_episodes": std, "std_seeds": seed_std,
            "paper": cell_text(TABLE1, row, column),
            "returns": [r.tolist() for r in result.scores[(row, column)]]}
    return {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "commit": _commit(),
        "budget": {"episodes": cfg.episodes, "eval_episodes": cfg.eval_episodes,
                   "seeds": list(cfg.seeds), "bc_steps": cfg.bc_steps, "cells": cfg.cells},
        "wall_seconds": seconds,
        "experts": result.experts,
        "dataset_returns": {n: {"mean": float(r.mean()), "std": float(r.std())}
                            for n, r in result.expert_returns.items()},
        "cells": cells,
        "relabel": {f"{r} / {c}": v for (r, c), v in result.relabel.items()},
    }


def observed_state(args, cfg: TableConfig) -> None:
    """Measure the Observed-State goal, the LQR's response and deployment; plot one episode."""
    from ohio_opt.problems.reacher.diagnostics import observed_state_study

    if cfg.experts == "sac":
        traj = collect_datasets(cfg)[0]["HR"]
    else:
        from ohio_opt.problems.reacher.experts import HR_GOAL_NOISE, hierarchical_expert

        traj = collect(hierarchical_expert(goal_noise=HR_GOAL_NOISE, seed=cfg.data_seed),
                       cfg.episodes, seed=cfg.data_seed)
    t = time.perf_counter()
    study = observed_state_study(traj, episode_seeds(cfg.eval_episodes, EVAL_SEED_OFFSET),
                                 bc_steps=cfg.bc_steps, alternatives=True)
    expert = float(traj.rewards.sum() / cfg.episodes)
    lines = [f"Observed State on HR data ({cfg.experts} expert, {cfg.episodes} episodes, "
             f"return {expert:.0f}); BC {cfg.bc_steps} steps, {cfg.eval_episodes} evaluation "
             "episodes.", ""]
    for label, key in (("all windows", "windows"), ("approach windows (fingertip ≥ 5 cm from "
                                                    "the target)", "approach_windows")):
        w = study[key]
        if not w.get("observed_step"):
            continue
        lines += [
            f"{label} ({w['windows']:.0f}): observed step |x5 - x0| {w['observed_step']:.3f} rad; "
            f"goal offset |z - x0|: Observed State {w['os_goal_offset']:.3f}, OHIO "
            f"{w['goal_offset']:.3f} rad; the LQR covers {100 * w['os_progress']:.0f} % of the "
            f"step toward the Observed-State goal (OHIO's goal: {100 * w['goal_progress']:.0f} "
            f"%), ending {w['os_miss']:.3f} from x5 (OHIO {w['goal_miss']:.2e}); fingertip to "
            f"target: start {100 * w['tip_start']:.1f} cm, observed {100 * w['tip_observed']:.1f},"
            f" Observed-State goal {100 * w['tip_os']:.1f}, OHIO goal {100 * w['tip_goal']:.1f}."]
    lines += ["", "| goal source / BC parameterisation | score | steps to first reward "
              "(median) | BC goal error (rad) | goal offset (rad) |", "|---|---:|---:|---:|---:|"]
    for name, v in study["variants"].items():
        lines.append(f"| {name} | {100 * np.mean(v['returns']) / expert:.1f} | "
                     f"{v['steps_to_first_reward']:.0f} | {v['goal_error']:.3f} | "
                     f"{v['goal_offset']:.3f} |")
    lines.append(f"\n{time.perf_counter() - t:.0f} s")
    text = "\n".join(lines)
    print(text)
    if args.results:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        args.results.mkdir(parents=True, exist_ok=True)
        fig, ax = plt.subplots(figsize=(8, 3.5))
        for name, v in study["variants"].items():
            ax.plot(np.arange(1, 1001) * 0.02, 100 * np.asarray(v["trace"]), label=name, lw=1)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("fingertip to target (cm)")
        ax.set_yscale("log")
        ax.legend(fontsize=7)
        ax.set_title("one evaluation episode, HR data")
        fig.tight_layout()
        fig.savefig(args.results / "observed_state_fingertip.png", dpi=120)
        record = {"command": " ".join([Path(sys.executable).name, *sys.argv]),
                  "commit": _commit(), "expert_return": expert, **{
                      k: v for k, v in study.items() if k != "variants"},
                  "variants": {k: {kk: vv for kk, vv in v.items() if not kk.startswith("trace")}
                               for k, v in study["variants"].items()}}
        (args.results / "observed_state.json").write_text(json.dumps(record, indent=1))
        (args.results / "observed_state.md").write_text(text + "\n")
        print(f"written to {args.results}")


def learning_curves(args, cfg: TableConfig) -> None:
    """The SAC experts' learning curves: training returns and deterministic evaluations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ohio_opt.problems.reacher.train_experts import default_directory, read_curve

    root = Path(cfg.expert_dir) if cfg.expert_dir else default_directory()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5), sharey=True)
    summary = {}
    for ax, kind in zip(axes, ("flat", "hierarchical"), strict=True):
        if not (root / kind / "curve.csv").exists():
            ax.set_title(f"{kind}: no training yet")
            continue
        rows = read_curve(root / kind)
        steps = np.array([r["env_steps"] for r in rows])
        ret = np.array([r["return"] for r in rows])
        ev = np.array([r["eval_return"] for r in rows])
        k = min(20, len(ret))
        smooth = np.convolve(ret, np.ones(k) / k, mode="valid")
        ax.plot(steps, ret, ".", ms=2, alpha=0.3, label="training episode (stochastic)")
        ax.plot(steps[k - 1:], smooth, lw=1, label=f"training, mean of {k}")
        have = np.isfinite(ev)
        ax.plot(steps[have], ev[have], "o-", ms=3, label="evaluation (deterministic, 5 episodes)")
        ax.set_title(f"SAC {kind}: {int(steps[-1])} env steps, {int(rows[-1]['updates'])} "
                     "updates", fontsize=9)
        ax.set_xlabel("environment steps")
        summary[kind] = {"env_steps": int(steps[-1]), "updates": int(rows[-1]["updates"]),
                         "seconds": rows[-1]["seconds"],
                         "last_evaluations": ev[have][-5:].tolist(),
                         "last_20_training_returns_mean": float(ret[-20:].mean())}
    axes[0].set_ylabel("episode return")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    print(json.dumps(summary, indent=1))
    if args.results:
        args.results.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.results / "sac_learning_curves.png", dpi=120)
        (args.results / "sac_learning_curves.json").write_text(json.dumps(summary, indent=1))
        print(f"written to {args.results}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes for CI")
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--eval-episodes", type=int, default=None)
    parser.add_argument("--seeds", type=int, default=None, help="number of BC seeds")
    parser.add_argument("--bc-steps", type=int, default=None)
    parser.add_argument("--experts", choices=("scripted", "sac"), default="scripted")
    parser.add_argument("--expert-dir", default=None,
                        help="folder of the SAC experts (default ~/.cache/ohio-opt/reacher)")
    parser.add_argument("--cells", choices=("all", "paper"), default="all")
    parser.add_argument("--rows", nargs="+", choices=ROWS, default=list(ROWS))
    parser.add_argument("--curves", action="store_true",
                        help="plot the SAC experts' learning curves (needs --results)")
    parser.add_argument("--observed-state", action="store_true",
                        help="measure the Observed-State baseline instead of the table")
    parser.add_argument("--results", type=Path, default=None,
                        help="also write JSON and markdown (command, commit, budget) here")
    parser.add_argument("--verbose", action="store_true", help="log every cell as it finishes")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "output")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s: %(message)s")
    torch.set_num_threads(1)

    base = (TableConfig(episodes=2, eval_episodes=2, seeds=(0,), bc_steps=100,
                        learned_model=LearnedModelConfig(epochs=3, max_transitions=1000))
            if args.quick else TableConfig())
    cfg = TableConfig(
        episodes=args.episodes or base.episodes,
        eval_episodes=args.eval_episodes or base.eval_episodes,
        seeds=tuple(range(args.seeds)) if args.seeds else base.seeds,
        bc_steps=args.bc_steps or base.bc_steps,
        rows=tuple(args.rows),
        learned_model=base.learned_model,
        experts=args.experts,
        expert_dir=args.expert_dir,
        cells=args.cells,
    )
    if args.curves:
        learning_curves(args, cfg)
        return
    if args.observed_state:
        observed_state(args, cfg)
        return
    t = time.perf_counter()
    result = run_table(cfg)
    seconds = time.perf_counter() - t
    text = render(result, cfg)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "reacher_table1.md").write_text(text + "\n")
    print(f"\nwritten to {args.out / 'reacher_table1.md'} in {seconds:.0f} s")
    if args.results:
        record = table_record(result, cfg, seconds)
        args.results.mkdir(parents=True, exist_ok=True)
        name = f"table1_{cfg.experts}_{cfg.cells}" + (
            "" if cfg.rows == ROWS else "_" + "_".join(cfg.rows))
        (args.results / f"{name}.json").write_text(json.dumps(record, indent=1))
        (args.results / f"{name}.md").write_text(
            f"`{record['command']}` at commit {record['commit']}, {seconds:.0f} s\n\n"
            + text + "\n")
        print(f"written to {args.results / name}.json/.md")


if __name__ == "__main__":
    main()
