"""Table 1 of the paper on dm_control's reacher (hard): OHIO against its baselines.

Collects an HR dataset (scripted hierarchical expert: IK goals and the LQR) and an E2E
dataset (scripted flat PD expert), relabels them with the numerical, analytic and
regularised analytic inverses of the LQR (on the true model, and on a learned model
``A(x)``, ``B(x)`` fitted on each dataset with an episode split: the ``(learned)`` columns,
deployed with that model's LQR gains), and with the Observed-State baseline, trains BC on
each, and on the raw actions (End-to-End), then evaluates every policy. E2E-10C and
E2E-10S invert and deploy an LQR whose control or state cost is ten times the paper's.
Scores are ``100 × return / expert return`` (mean ± std over seeds), the paper's beside.

    python examples/reacher.py            # 50 episodes per dataset, 30 evaluation episodes, 3 seeds
    python examples/reacher.py --quick    # a smoke run for CI (about a minute)
    python examples/reacher.py --episodes 100 --verbose   # log every cell as it finishes
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import torch

from ohio_opt.problems.paper import TABLE1, cell_text
from ohio_opt.problems.reacher.experiment import COLUMNS, ROWS, TableConfig, run_table
from ohio_opt.problems.reacher.learned_model import LearnedModelConfig


def render(result, cfg: TableConfig) -> str:
    lines = [
        f"Reacher (hard), normalised score 100 × return / expert return; BC, "
        f"{len(cfg.seeds)} seed(s) × {cfg.eval_episodes} evaluation episodes; "
        f"{cfg.episodes} episodes per dataset. Ours (paper).",
        "",
        "| dataset | " + " | ".join(f"OHIO {c}" if i < 6 else c for i, c in enumerate(COLUMNS))
        + " |",
        "|---|" + "---:|" * len(COLUMNS),
    ]
    for row in cfg.rows:
        cells = []
        for column in COLUMNS:
            mean, std = result.normalised(row, column)
            paper = cell_text(TABLE1, row, column)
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes for CI")
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--eval-episodes", type=int, default=None)
    parser.add_argument("--seeds", type=int, default=None, help="number of BC seeds")
    parser.add_argument("--bc-steps", type=int, default=None)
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
        rows=ROWS,
        learned_model=base.learned_model,
    )
    t = time.perf_counter()
    result = run_table(cfg)
    text = render(result, cfg)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "reacher_table1.md").write_text(text + "\n")
    print(f"\nwritten to {args.out / 'reacher_table1.md'} in {time.perf_counter() - t:.0f} s")


if __name__ == "__main__":
    main()
