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

Experts: the ``paper`` preset takes the online SAC experts of
``python -m ohio_opt.problems.reacher.train_experts`` (the paper's: flat SAC for E2E,
hierarchical SAC for HR; a partially trained one is used from its latest checkpoint and
labelled with its step count) and runs only the cells the paper reports; ``quick`` and
``reduced`` use the scripted experts with behaviour noise and run every cell.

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

The table runs on the experiment runner (``ohio_opt.problems.reacher.experiment.DOMAIN``):
this script is ``ohio run reacher --preset P`` followed by ``ohio results table reacher
--preset P``; finished cells are kept in the results store (``--results``, default
``results``; for the quick preset ``quick-results`` under the cache root, ``$OHIO_CACHE``
or ``~/.cache/ohio-opt``, so that smoke runs leave the repository alone) and skipped when
run again, and an interrupted cell resumes from its BC checkpoint.

    python examples/reacher.py            # preset "reduced": scripted experts, 50 episodes
    python examples/reacher.py --quick    # preset "quick": a smoke run for CI
    # like for like with the paper, from the SAC experts (preset "paper", 250 episodes)
    python examples/reacher.py --preset paper --expert-dir results/reacher/experts
    python examples/reacher.py --preset paper --backend ray          # one Ray task per cell
    python examples/reacher.py --experts sac --expert-dir results/reacher/experts --rows HR \
        --observed-state --episodes 100 --results results/reacher
    python examples/reacher.py --curves --results results/reacher   # SAC learning curves
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from ohio_opt.experiments import (
    Store,
    build_table,
    default_store,
    render_markdown,
    run_cells,
)
from ohio_opt.problems.reacher.collect import collect, episode_seeds
from ohio_opt.problems.reacher.experiment import (
    COLUMNS,
    EVAL_SEED_OFFSET,
    PRESETS,
    ROWS,
    ReacherDomain,
    TableConfig,
    collect_datasets,
    config_of,
)


def _commit() -> str:
    from ohio_opt.experiments.store import run_info

    return str(run_info()["commit"])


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
    parser.add_argument("--preset", choices=sorted(PRESETS), default="reduced",
                        help="the table's budget (default: reduced)")
    parser.add_argument("--quick", action="store_true", help="--preset quick")
    parser.add_argument("--rows", nargs="+", choices=ROWS, default=None)
    parser.add_argument("--columns", nargs="+", choices=COLUMNS, default=None)
    parser.add_argument("--seeds", type=int, default=None, help="number of BC seeds")
    parser.add_argument("--backend", choices=("local", "ray"), default="local")
    parser.add_argument("--address", default=None, help="Ray cluster to join")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--cpus-per-cell", type=int, default=1)
    parser.add_argument("--expert-dir", default=None,
                        help="folder of the SAC experts (default ~/.cache/ohio-opt/reacher, "
                             "else results/reacher/experts)")
    parser.add_argument("--results", type=Path, default=None,
                        help="the results store (default: results; for the quick preset "
                             "CACHE/quick-results); with --observed-state or --curves, where "
                             "to write their files")
    parser.add_argument("--curves", action="store_true",
                        help="plot the SAC experts' learning curves (needs --results)")
    parser.add_argument("--observed-state", action="store_true",
                        help="measure the Observed-State baseline instead of the table")
    # Sizes of the --observed-state study (the table's sizes are its preset's).
    parser.add_argument("--experts", choices=("scripted", "sac"), default=None)
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--eval-episodes", type=int, default=None)
    parser.add_argument("--bc-steps", type=int, default=None)
    parser.add_argument("--verbose", action="store_true", help="log every cell as it finishes")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "output")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s: %(message)s")
    torch.set_num_threads(1)
    preset = "quick" if args.quick else args.preset

    if args.curves or args.observed_state:
        base = config_of(PRESETS[preset], args.expert_dir)
        cfg = replace(base, episodes=args.episodes or base.episodes,
                      eval_episodes=args.eval_episodes or base.eval_episodes,
                      bc_steps=args.bc_steps or base.bc_steps,
                      experts=args.experts or base.experts,
                      rows=tuple(args.rows or ROWS))
        (learning_curves if args.curves else observed_state)(args, cfg)
        return
    if args.experts or args.episodes or args.eval_episodes or args.bc_steps:
        parser.error("the table's sizes and experts are its preset's (--preset); "
                     "--experts/--episodes/--eval-episodes/--bc-steps size --observed-state")
    domain = ReacherDomain(expert_dir=args.expert_dir)
    store = Store(args.results or default_store(preset))
    cells = domain.cells(preset, rows=args.rows, columns=args.columns, seeds=args.seeds)
    command = " ".join([Path(sys.executable).name, *sys.argv])
    report = run_cells(cells, backend=args.backend, address=args.address, device=args.device,
                       cpus_per_cell=args.cpus_per_cell, store=store, command=command,
                       domains={"reacher": domain})
    text = render_markdown(build_table(domain, store, preset))
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "reacher_table1.md").write_text(text)
    print(report.summary())
    print(f"written to {args.out / 'reacher_table1.md'}; the cells are in {store.root}")
    if not report.ok:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
